"""Typed errors of the stereo core and of ``relief depth``: every bad image, disparity range,
mask or option is a :class:`common.errors.StereoInputError` (a ``ReliefError`` and still a
``ValueError``) naming the argument, and through the real ``relief`` CLI each ends in one
error line and exit status 2, without a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from testpairs import plane_pair

from capture_client.stereo.filterbank import FilterBankConfig, gaussian_derivative_1d
from capture_client.stereo.matcher import FilterBankMatcher, MatcherConfig, make_config
from capture_client.stereo.postprocess import DisparityPostprocessor, PostprocessConfig
from common.app import cli
from common.errors import ConfigError, ReliefError, StereoInputError

_BIN = Path(sys.executable).parent / "relief"
RELIEF = [str(_BIN)] if _BIN.exists() else [sys.executable, "-m", "common.app.cli"]


def _typed(info: pytest.ExceptionInfo[BaseException], field: str) -> str:
    """The error is the typed one, still a ValueError, and names ``field``."""
    exc = info.value
    assert isinstance(exc, StereoInputError) and isinstance(exc, ReliefError)
    assert isinstance(exc, ValueError)
    assert exc.field == field, (exc.field, str(exc))
    return str(exc)


# ---- the stereo core --------------------------------------------------------------------

def test_bad_images_range_and_mask_given_to_match() -> None:
    p = plane_pair(64, 48, 2.0, seed=1)
    with FilterBankMatcher("fast") as m:
        with pytest.raises(ValueError) as info:
            m.match(p.left, p.right, 6, 2)
        assert "min_disparity 6 > max_disparity 2" in _typed(info, "min_disparity")
        assert "hint:" in str(info.value)
        with pytest.raises(ValueError) as info:
            m.match(p.left, p.right, 0, float("inf"))  # type: ignore[arg-type]
        _typed(info, "max_disparity")
        with pytest.raises(ValueError) as info:
            m.match(p.left, p.right[:, :-1], 0, 4)
        assert "differ in shape" in _typed(info, "right")
        with pytest.raises(ValueError) as info:
            m.match(p.left, p.right, 0, 4, np.ones((10, 10), bool))
        assert "mask shape (10, 10)" in _typed(info, "mask")
        with pytest.raises(ValueError) as info:
            m.match(p.left.astype(bool), p.right.astype(bool), 0, 4)
        assert "integer or float" in _typed(info, "left")
        with pytest.raises(ValueError) as info:
            m.match(np.zeros((48, 64, 2)), np.zeros((48, 64, 2)), 0, 4)
        assert "got shape (48, 64, 2)" in _typed(info, "left")


def test_bad_presets_and_options() -> None:
    with pytest.raises(ValueError) as info:
        make_config("fastest-ever")
    assert "choose one of" in _typed(info, "preset")
    with pytest.raises(ValueError) as info:
        make_config(windw_px=5)
    assert "Invalid stereo option 'windw_px'" in _typed(info, "windw_px")
    with pytest.raises(ValueError) as info:
        MatcherConfig(window_px=4)
    assert "odd" in _typed(info, "window_px")
    with pytest.raises(ValueError) as info:
        MatcherConfig(aggregation="sgm", sgm_p1=200.0, sgm_p2=100.0)
    _typed(info, "sgm_p1")
    with pytest.raises(ValueError) as info:
        FilterBankConfig(sigmas_px=(0.0,))
    _typed(info, "sigmas_px")
    with pytest.raises(ValueError) as info:
        FilterBankConfig(orders=(1, 2), orientations_deg=((0.0,),))
    assert "2 orders and 1 tuples" in _typed(info, "orientations_deg")
    with pytest.raises(ValueError) as info:
        gaussian_derivative_1d(5, 2.0, 5)
    _typed(info, "orders")


def test_bad_postprocessing_inputs() -> None:
    with pytest.raises(ValueError) as info:
        PostprocessConfig(speck_max_px=-1)
    _typed(info, "speck_max_px")
    with pytest.raises(ValueError) as info:
        DisparityPostprocessor(smoth=True)
    assert "Invalid post-processing option 'smoth'" in _typed(info, "smoth")
    post = DisparityPostprocessor()
    with pytest.raises(ValueError) as info:
        post(np.zeros((4, 5, 2), np.float32))
    _typed(info, "disparity")
    with pytest.raises(ValueError) as info:
        post(np.zeros((4, 5), np.float32), np.ones((5, 4), bool))
    assert "silhouette shape (5, 4)" in _typed(info, "silhouette")


# ---- relief depth, through the real CLI -------------------------------------------------

def _pair(tmp_path: Path) -> list[str]:
    p = plane_pair(64, 48, 2.0, seed=1)
    cv2.imwrite(str(tmp_path / "l.png"), p.left)
    cv2.imwrite(str(tmp_path / "r.png"), p.right)
    return ["--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"),
            "--out", str(tmp_path / "d.npy"), "--preset", "fast"]


def _error_line(done: subprocess.CompletedProcess[str], *needles: str) -> str:
    out = done.stdout + done.stderr
    assert done.returncode == 2, out
    assert "Traceback" not in out, out
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("relief depth: error:"), out
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _depth(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RELIEF, "depth", *args], capture_output=True, text=True,
                          timeout=120)


def test_relief_depth_missing_left_file_is_one_line(tmp_path: Path) -> None:
    args = _pair(tmp_path)
    args[1] = str(tmp_path / "nope.png")
    done = _depth(*args, "--min-disparity", "0", "--max-disparity", "4")
    _error_line(done, "nope.png", "'--left'", "not found", "hint:")
    assert not (tmp_path / "d.npy").exists()


def test_relief_depth_mask_of_the_wrong_size_is_one_line(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "m.png"), np.full((20, 30), 255, np.uint8))
    done = _depth(*_pair(tmp_path), "--min-disparity", "0", "--max-disparity", "4",
                  "--mask", str(tmp_path / "m.png"))
    _error_line(done, "m.png", "'--mask'", "(20, 30)", "(48, 64)")
    assert not (tmp_path / "d.npy").exists()


@pytest.mark.parametrize("case, needles", [
    ("min_over_max", ("'--min-disparity'", "7 > --max-disparity 3", "hint:")),
    ("not_an_image", ("l.png", "'--left'", "cannot be decoded")),
    ("bad_npy", ("l.npy", "'--left'", "not a readable .npy")),
    ("npy_1d", ("l.npy", "'--left'", "not a grey or color image")),
    ("two_channels", ("left image must be", "got shape (48, 64, 2)")),
])
def test_relief_depth_bad_inputs_end_in_one_line(tmp_path: Path, case: str,
                                                 needles: tuple[str, ...],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The same one-line handling in process (common.app.cli.main) for the other bad inputs,
    including one the stereo core itself refuses (a two-channel array)."""
    args = _pair(tmp_path)
    lo, hi = ("7", "3") if case == "min_over_max" else ("0", "4")
    if case == "not_an_image":
        (tmp_path / "l.png").write_text("not an image")
    elif case == "bad_npy":
        (tmp_path / "l.npy").write_bytes(b"\x93NUMPY garbage")
        args[1] = str(tmp_path / "l.npy")
    elif case == "npy_1d":
        np.save(tmp_path / "l.npy", np.zeros(10, np.float32))
        args[1] = str(tmp_path / "l.npy")
    elif case == "two_channels":
        for side in ("l", "r"):
            np.save(tmp_path / f"{side}.npy", np.zeros((48, 64, 2), np.float32))
        args[1], args[3] = str(tmp_path / "l.npy"), str(tmp_path / "r.npy")
    rc = cli.main(["depth", *args, "--min-disparity", lo, "--max-disparity", hi])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.startswith("relief depth: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_relief_depth_errors_are_config_errors_in_process(tmp_path: Path) -> None:
    """Called as a function, the CLI's own checks raise ConfigError (a ValueError too)."""
    from capture_client.stereo.cli import main as depth_main
    with pytest.raises(ConfigError) as info:
        depth_main([*_pair(tmp_path), "--min-disparity", "5", "--max-disparity", "1"])
    assert info.value.key == "--min-disparity" and isinstance(info.value, ValueError)
