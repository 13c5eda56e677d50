"""The shared bench flags (``common.bench.bench_parser``): one spelling and one help text
in every ``relief bench KIND``, the old ``--repeats`` spelling as a hidden alias, and counts
checked before a bench starts."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

from common.app.bench_cli import BENCHES
from common.bench import bench_parser

#: the shared flags each bench has beside --json and --quick
SHARED = {"stereo": {"--plot", "--repeat", "--frames"}, "client": {"--plot", "--repeat",
                                                                    "--frames"},
          "codec": {"--plot", "--repeat", "--frames"}, "render": {"--plot"},
          "e2e": {"--plot", "--repeat"}, "transport": set(), "export": {"--frames"},
          "calibration": set(), "take": {"--plot", "--frames"}}


def _help(kind: str, capsys: pytest.CaptureFixture[str]) -> str:
    module = importlib.import_module(BENCHES[kind])
    with pytest.raises(SystemExit) as done:
        module.main(["--help"])
    assert done.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("kind", sorted(BENCHES))
def test_every_bench_spells_the_shared_flags_alike(kind: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    text = " ".join(_help(kind, capsys).split())
    assert f"relief bench {kind}" in text
    assert "--json PATH write the bench JSON here" in text
    assert "--quick a short run: " in text
    for flag, shown in (("--plot", "--plot PNG write the figure here: "),
                        ("--repeat", "--repeat N "), ("--frames", "--frames N ")):
        assert (shown in text) == (flag in SHARED[kind]), (kind, flag)
    assert "--repeats" not in text   # the alias is hidden


def test_repeats_is_an_alias_of_repeat_and_counts_are_checked(
        capsys: pytest.CaptureFixture[str]) -> None:
    ap = bench_parser("x", "A bench.", quick="q", json_required=True, plot="p", repeat="r",
                      frames="f")
    args = ap.parse_args(["--json", "o.json", "--repeats", "3", "--frames", "2"])
    assert args.repeat == 3 and args.frames == 2 and args.json == Path("o.json")
    assert ap.parse_args(["--json", "o.json", "--repeat", "4"]).repeat == 4
    assert ap.parse_args(["--json", "o.json"]).repeat is None
    for bad in (["--json", "o.json", "--repeat", "0"], ["--json", "o.json", "--frames", "x"],
                ["--quick"]):
        with pytest.raises(SystemExit):
            ap.parse_args(bad)
    err = capsys.readouterr().err
    assert "must be at least 1, got 0" in err and "expected a whole number, got 'x'" in err
    assert "--json" in err   # required where the bench needs it
