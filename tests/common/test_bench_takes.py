"""The benches' one way to record a take (``common.bench.takes``) and read it back as frame
packets (``common.protocol.tracks``): ``relief record`` processes, kept while the key holds."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.app.render_pc_feed import load_recording
from common.bench.takes import record_args, record_pairs
from common.errors import ReliefError
from common.protocol import wire
from common.protocol.recording import RecordingWriter
from common.protocol.tracks import load_track

SCENE = Path(__file__).resolve().parents[2] / "common" / "scenes" / "four_pairs.toml"


def test_a_take_is_kept_until_its_arguments_change(tmp_path: Path) -> None:
    paths = record_pairs(SCENE, ["front"], tmp_path, frames=2, depth="gt", size=(96, 80),
                         progress=False)
    assert paths == [tmp_path / "front.relrec"]
    packets = load_track(paths[0]).packets()
    assert sorted(packets) == [0, 1]
    assert {(p.pair, p.width, p.height) for p in packets.values()} == {("front", 96, 80)}
    key = (tmp_path / "key.txt").read_text()
    assert "--frames 2 --depth gt --size 96x80" in key
    stamp = paths[0].stat().st_mtime_ns
    assert record_pairs(SCENE, ["front"], tmp_path, frames=2, depth="gt", size=(96, 80),
                        progress=False) == paths
    assert paths[0].stat().st_mtime_ns == stamp            # reused, not recorded again
    record_pairs(SCENE, ["front"], tmp_path, frames=3, depth="gt", size=(96, 80),
                 progress=False)
    assert sorted(load_track(paths[0]).packets()) == [0, 1, 2]   # another take: recorded
    # the render PC's feed reads the same take through the same reader: frames by trigger
    # index with their capture -> send interval (0 for ground truth), the period, the hello
    hello = wire.ClientHello("front", "c1", "cal", 96, 80, 25.0).serialize()
    with RecordingWriter.append(paths[0]) as writer:
        writer.write(hello)
    fed = load_recording(paths[0])
    assert (fed.pair, sorted(fed.frames), fed.hello, fed.period_ns) == \
        ("front", [0, 1, 2], hello, load_track(paths[0]).period_ns)
    assert {interval for _, interval in fed.frames.values()} == {0}


def test_a_failed_record_names_the_pair_and_its_log(tmp_path: Path) -> None:
    with pytest.raises(ReliefError, match=r"pair 'nowhere' failed \(exit 2\); its log is "
                                          r".*nowhere\.log"):
        record_pairs(SCENE, ["nowhere"], tmp_path, frames=1, depth="gt", progress=False)
    assert not (tmp_path / "key.txt").exists()


def test_record_args_are_the_take_and_nothing_else() -> None:
    assert record_args(frames=5, depth="estimated", size=(360, 288), synthetic_frames=5,
                       preset="precise") == ["--frames", "5", "--depth", "estimated", "--size",
                                             "360x288", "--synthetic-frames", "5", "--preset",
                                             "precise"]
    with pytest.raises(ReliefError, match="'estimated' or 'gt'"):
        record_args(frames=1, depth="exact")
