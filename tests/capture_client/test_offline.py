"""A take in, every frame out: frame-locked files through ``relief record`` / ``relief process``
(the real CLI and the real client chain), what a missing or corrupt file costs and says, one
and two workers giving the same stream, the scene's key reaching the matte, video files
(H.264, interlaced DV-PAL) and raw takes recorded live and processed again."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capture_client.offline import OfflineSummary, run_client
from common.protocol import wire
from common.protocol.recording import RecordingReader
from common.scene import default_scene_path, load_scene
from common.synthetic.file_take import write_file_take

RELIEF = [sys.executable, "-m", "common.app.cli"]
ONE_PAIR = default_scene_path().with_name("one_pair.toml")
SIZE = (192, 160)
FRAMES = 12


def _frames(path: Path) -> list[wire.FramePacket]:
    reader = RecordingReader(path)
    try:
        msgs = [wire.parse([bytes(p) for p in rec.parts]) for rec in reader]
    finally:
        reader.close()
    return [m for m in msgs if isinstance(m, wire.FramePacket)]


def _relief(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RELIEF, *args], capture_output=True, text=True, timeout=240,
                          cwd=cwd, env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12-frame take of the walker as two frame-locked PNG sequences, and its scene."""
    return write_file_take(load_scene(ONE_PAIR), "front",
                           tmp_path_factory.mktemp("take"), FRAMES, size=SIZE)


def _copy_take(take: Path, to: Path) -> Path:
    shutil.copytree(take.parent, to)
    scene = to / "scene.toml"
    scene.write_text(scene.read_text().replace(str(take.parent.resolve()), str(to.resolve())))
    return scene


@pytest.mark.slow
def test_a_frame_locked_take_is_written_whole_at_any_preset(take: Path, tmp_path: Path) -> None:
    rec = tmp_path / "default.relrec"
    done = _relief("record", "--scene", str(take), "--pair", "front", "--out", str(rec),
                   cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"wrote {FRAMES} of {FRAMES} camera pairs" in done.stdout
    assert "lost: none" in done.stdout
    assert [f.trigger_index for f in _frames(rec)] == list(range(FRAMES))
    # the offline command, at the offline preset, from the same files
    rec = tmp_path / "precise.relrec"
    done = _relief("process", "--scene", str(take), "--pair", "front", "--out", str(rec),
                   "--preset", "precise", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"wrote {FRAMES} of {FRAMES} camera pairs" in done.stdout
    packets = _frames(rec)
    assert [f.trigger_index for f in packets] == list(range(FRAMES))
    assert all(f.decode().mask.sum() > 300 for f in packets)   # the person, every frame


@pytest.mark.slow
def test_a_missing_and_a_corrupt_file_are_named_and_the_rest_written(take: Path,
                                                                     tmp_path: Path) -> None:
    scene = _copy_take(take, tmp_path / "damaged")
    (scene.parent / "right_0005.png").unlink()
    (scene.parent / "left_0008.png").write_bytes(b"not a png")
    rec = tmp_path / "rec.relrec"
    done = _relief("record", "--scene", str(scene), "--pair", "front", "--out", str(rec),
                   cwd=tmp_path)
    assert done.returncode == 1, done.stdout + done.stderr[-2000:]
    line = done.stdout.strip().splitlines()[-1]
    assert f"wrote {FRAMES - 2} of {FRAMES} camera pairs" in line and "camera 2" in line, line
    assert "right_0005.png is missing" in line and "left_0008.png cannot be decoded" in line
    kept = [f.trigger_index for f in _frames(rec)]
    assert kept == [k for k in range(FRAMES) if k not in (5, 8)]


def test_one_and_two_workers_give_the_same_stream(tmp_path: Path) -> None:
    # a badly mounted rig (right camera 2 rows low): the row offset is learnt on the way,
    # and a worker that kept its own would match alternate frames differently
    scene = load_scene(write_file_take(load_scene(ONE_PAIR), "front", tmp_path / "take", 10,
                                       size=SIZE, misalign_rows=2))
    streams = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.relrec"
        result = run_client(scene, "front", out, workers=workers, progress=False)
        assert OfflineSummary.from_result(result, out).exit_status == 0
        assert abs(result["stereo_row_shift_px"]) > 1.0, result["stereo_row_shift_px"]
        streams[workers] = [(f.trigger_index, f.color, f.mask, f.depth) for f in _frames(out)]
    assert len(streams[1]) == 10
    assert streams[1] == streams[2]


def test_the_scenes_key_reaches_the_matte(take: Path, tmp_path: Path) -> None:
    auto = tmp_path / "auto.relrec"
    run_client(load_scene(take), "front", auto, frames=2, progress=False)
    # a green key: nothing in front of the blue screen is background any more
    green = tmp_path / "green.toml"
    green.write_text(take.read_text().replace('key = "auto"', "key = [40, 200, 40]"))
    assert load_scene(green).background.matte.key == (40, 200, 40)
    keyed = tmp_path / "green.relrec"
    run_client(load_scene(green), "front", keyed, frames=2, progress=False)
    person = [int(f.decode().mask.sum()) for f in _frames(auto)]
    screen = [int(f.decode().mask.sum()) for f in _frames(keyed)]
    assert all(300 < p < 0.3 * SIZE[0] * SIZE[1] for p in person), person
    assert all(s > 0.8 * SIZE[0] * SIZE[1] for s in screen), screen


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg to encode the videos")
def test_an_h264_take_is_written_whole(tmp_path: Path) -> None:
    scene = write_file_take(load_scene(ONE_PAIR), "front", tmp_path / "mp4", FRAMES, size=SIZE,
                            video="mp4")
    rec = tmp_path / "mp4.relrec"
    done = _relief("record", "--scene", str(scene), "--pair", "front", "--out", str(rec),
                   cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]
    assert [f.trigger_index for f in _frames(rec)] == list(range(FRAMES))


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg to encode DV")
def test_an_interlaced_dv_take_goes_to_ply_every_frame(tmp_path: Path) -> None:
    frames = 6
    scene = write_file_take(load_scene(ONE_PAIR), "front", tmp_path / "dv", frames,
                            size=(720, 576), video="dv")
    probe = subprocess.run(["ffprobe", "-v", "error", "-show_entries", "stream=codec_name",
                            "-of", "csv=p=0", str(scene.parent / "left.dv")],
                           capture_output=True, text=True, check=True)
    assert probe.stdout.strip() == "dvvideo"
    rec = tmp_path / "dv.relrec"
    done = _relief("record", "--scene", str(scene), "--pair", "front", "--out", str(rec),
                   cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]
    assert [f.trigger_index for f in _frames(rec)] == list(range(frames))
    done = _relief("export", str(rec), "--scene", str(scene), "--format", "ply",
                   "--out", str(tmp_path / "ply"), cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    plys = sorted((tmp_path / "ply").glob("*.ply"))
    assert len(plys) == frames
    assert all(p.stat().st_size > 20_000 for p in plys)   # each holds the person's points


@pytest.mark.slow
def test_a_raw_take_recorded_live_is_processed_again_every_frame(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    live = tmp_path / "live.relrec"
    done = _relief("record", "--scene", str(ONE_PAIR), "--pair", "front", "--out", str(live),
                   "--raw", str(raw), "--frames", "8", "--size", "160x128",
                   "--synthetic-frames", "8", "--cache-dir", str(tmp_path / "cache"),
                   cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]
    pairs = len((raw / "frames.jsonl").read_text().splitlines())
    assert pairs >= 6 and len(list(raw.glob("left_*.png"))) == pairs
    precise = tmp_path / "precise.relrec"
    done = _relief("process", str(raw), "--out", str(precise), "--preset", "precise",
                   cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]
    assert f"wrote {pairs} of {pairs} camera pairs" in done.stdout
    assert len(_frames(precise)) == pairs
    # the raw frames are what the cameras gave: processed at the live preset they give the
    # live stream's pictures again
    again = tmp_path / "again.relrec"
    done = _relief("process", str(raw), "--out", str(again), "--preset", "default",
                   cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]
    live_masks = [f.decode().mask for f in _frames(live)][:pairs]
    again_masks = [f.decode().mask for f in _frames(again)]
    assert len(again_masks) == pairs
    assert all(np.array_equal(a, b) for a, b in zip(live_masks, again_masks, strict=False))


def test_files_without_frame_index_pair_whole_on_their_media_times(take: Path,
                                                                   tmp_path: Path) -> None:
    # two image sequences a user named without trigger=index, paired by nearest timestamps:
    # both are read from one epoch at the same rate, so every frame finds its partner, and
    # no sync gate holds the first ones back
    free = tmp_path / "free.toml"
    free.write_text(take.read_text().replace("?trigger=index&pace=0", "?pace=0")
                    .replace('mode = "hardware"', 'mode = "free"'))
    out = tmp_path / "free.relrec"
    result = run_client(load_scene(free), "front", out, progress=False)
    summary = OfflineSummary.from_result(result, out)
    assert (summary.frames_in, summary.frames_out, summary.lost) == (FRAMES, FRAMES, 0)
    assert summary.exit_status == 0
