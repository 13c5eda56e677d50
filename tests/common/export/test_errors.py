"""relief export on bad input: typed errors, and what was exported before a bad record
stays valid (each output is read back by its independent reader)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.app.cli import main as relief
from common.app.launch import write_run_scene
from common.errors import ConfigError, RecordingError
from common.export import export_take
from common.export.take import Take, parse_frames
from common.protocol import wire
from common.protocol.recording import RecordingReader, RecordingWriter

FRAMES = 4


def _copy(src: Path, dst: Path, *, skip: set[int] = frozenset()) -> None:  # type: ignore[assignment]
    """A copy of a recording without the frames of the trigger indices in ``skip``."""
    with RecordingReader(src) as r:
        header = r.header
        with RecordingWriter(dst, scene=header.scene, pairs=header.pairs,
                             extra=dict(header.extra), overwrite=True) as w:
            for rec in r:
                msg = wire.parse(rec.parts)
                if isinstance(msg, wire.FramePacket) and msg.trigger_index in skip:
                    continue
                w.write(rec.parts, rec.timestamp_ns)


def _truncated(src: Path, dst: Path, keep_frames: int) -> None:
    """``src`` cut in the middle of the record of frame ``keep_frames``."""
    with RecordingReader(src) as r:
        offsets = [rec.offset for rec in r]
    data = src.read_bytes()
    dst.write_bytes(data[:offsets[keep_frames] + 30])


def test_truncated_recording_keeps_what_came_before(small_take: Any, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    trimesh = pytest.importorskip("trimesh")
    recs = list(small_take.recordings)
    cut = tmp_path / "right_cut.relrec"
    _truncated(recs[1], cut, keep_frames=2)
    recs[1] = cut
    out = tmp_path / "ply"
    status = relief(["export", *map(str, recs), "--scene", str(small_take.scene_path),
                     "--format", "ply", "--out", str(out), "--no-progress"])
    assert status == 2
    err = capsys.readouterr().err
    assert "right_cut.relrec" in err and "truncated record" in err and err.count("\n") == 1
    files = sorted(out.glob("frame_*.ply"))
    assert [f.name for f in files] == ["frame_000000.ply", "frame_000001.ply"]
    for f in files:                      # complete, readable clouds, nothing half-written
        assert len(trimesh.load(f).vertices) > 1000
    assert not list(out.glob("*.part"))
    index = json.loads((out / "frames_ply.json").read_text())["frame_sets"]
    assert [s["pairs"] for s in index] == [["front", "right", "back"]] * 2


def test_truncated_take_leaves_a_valid_mcap(small_take: Any, tmp_path: Path) -> None:
    reader_mod = pytest.importorskip("mcap.reader")
    recs = list(small_take.recordings)
    cut = tmp_path / "front_cut.relrec"
    _truncated(recs[0], cut, keep_frames=3)
    recs[0] = cut
    take = Take(recs, small_take.scene)
    assert take.triggers == [0, 1, 2]
    with pytest.raises(RecordingError, match="front_cut.relrec: truncated record"):
        export_take(take, "mcap", tmp_path, progress=False)
    with open(tmp_path / "take.mcap", "rb") as f:
        summary = reader_mod.make_reader(f).get_summary()
    counts = summary.statistics.channel_message_counts
    assert {summary.channels[c].topic: n for c, n in counts.items()}["/points"] == 3
    # --frames inside the good part is no error at all
    res = export_take(Take(recs, small_take.scene), "ply", tmp_path / "ok", stop=2,
                      progress=False)
    assert res.frame_sets == 2


@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffmpeg is not installed")
def test_missing_frame_keeps_the_mkv_aligned(small_take: Any, tmp_path: Path) -> None:
    recs = list(small_take.recordings)
    holey = tmp_path / "right.relrec"
    _copy(recs[1], holey, skip={1})
    recs[1] = holey
    take = Take(recs, small_take.scene)
    export_take(take, "mkv", tmp_path, progress=False)
    raw = subprocess.run(["ffmpeg", "-v", "error", "-i", str(tmp_path / "right.mkv"), "-map",
                          "0:v:1", "-f", "rawvideo", "-pix_fmt", "gray16le", "-"],
                         capture_output=True, check=True).stdout
    depth = np.frombuffer(raw, "<u2").reshape(FRAMES, 128, 160)
    assert [bool(d.any()) for d in depth] == [True, False, True, True]
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-dump_attachment:t:1",
                    str(tmp_path / "frames.json"), "-i", str(tmp_path / "right.mkv")],
                   capture_output=True, check=False)
    frames = json.loads((tmp_path / "frames.json").read_text())["frames"]
    assert [f["present"] for f in frames] == [True, False, True, True]
    assert [f["trigger_index"] for f in frames] == [0, 1, 2, 3]


def test_not_a_recording_is_refused_before_writing(small_take: Any, tmp_path: Path) -> None:
    bogus = tmp_path / "bogus.relrec"
    bogus.write_bytes(b"this is not a recording at all")
    with pytest.raises(RecordingError, match="bogus.relrec: not a relief recording"):
        Take([small_take.recordings[0], bogus], small_take.scene)
    empty = tmp_path / "empty.relrec"
    RecordingWriter(empty, scene="x", pairs=["front"]).close()
    with pytest.raises(RecordingError, match="empty.relrec: holds no frame messages"):
        Take([empty], small_take.scene)


def test_wrong_scene_and_duplicate_pairs_are_config_errors(small_take: Any,
                                                           tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="two recordings are of the same pair"):
        Take([small_take.recordings[0], small_take.recordings[0]], small_take.scene)
    one = write_run_scene(tmp_path / "one.toml", pairs=1, fps=25, size=(160, 128),
                          server_port=5591, trigger_port=5592)
    with pytest.raises(ConfigError, match="pair 'right', which scene"):
        Take(small_take.recordings, one)
    other = write_run_scene(tmp_path / "other.toml", pairs=3, fps=25, size=(192, 160),
                            server_port=5591, trigger_port=5592)
    take = Take(small_take.recordings, other)
    # the frames are 160x128: the rig at that size of a 192x160 scene has another id
    with pytest.raises(ConfigError, match="recorded with calibration"):
        export_take(take, "ply", tmp_path / "x", progress=False)
    with pytest.raises(ConfigError, match="not a bundled scene"):
        relief_scene = Path(small_take.recordings[0])
        from common.export.take import resolve_scene
        resolve_scene([relief_scene], None)


def test_frames_option_is_checked() -> None:
    assert parse_frames("2:5") == (2, 5) and parse_frames(":3") == (0, 3)
    assert parse_frames("4:") == (4, None) and parse_frames("10") == (0, 10)
    for bad in ("a:b", "5:2", "-1:3", "3:3"):
        with pytest.raises(ConfigError, match="--frames"):
            parse_frames(bad)
