"""Frame sources: the real DV decode path, file sources, the queue policy and error paths."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_client.sources import SourceConfig, ThreadedFrameSource, open_source
from capture_client.sources.base import MonotonicRebaser, SourceUri
from capture_client.sources.dv1394 import DvFirewireSource, detect_standard
from capture_client.sources.iidc import VIDEO_MODES, load_libdc1394, to_bgr, trigger_counter_step
from capture_client.sources.v4l2 import buffer_timestamp_ns
from common.errors import ConfigError, DeviceError, SourceEnded


async def drain(source) -> list:
    frames = []
    try:
        while True:
            frames.append(await source.recv())
    except SourceEnded:
        pass
    finally:
        await source.stop()
    return frames


# --- DV: the real decode path ------------------------------------------------------------

@pytest.fixture(scope="module")
def dv_file(tmp_path_factory) -> Path:
    if shutil.which("ffmpeg") is None:
        pytest.skip("ffmpeg not installed")
    path = tmp_path_factory.mktemp("dv") / "bars.dv"
    subprocess.run(["ffmpeg", "-hide_banner", "-loglevel", "error", "-f", "lavfi", "-i",
                    "testsrc=size=720x576:rate=25", "-t", "1", "-target", "pal-dv", str(path)],
                   check=True, timeout=60)
    return path


def _band_shift(a: np.ndarray, b: np.ndarray) -> int:
    """Horizontal shift of testsrc's scrolling rainbow band (row 470) from a to b."""
    ra, rb = a[470].astype(int), b[470].astype(int)
    errs = [np.abs(np.roll(ra, s, axis=0) - rb)[100:-100].mean() for s in range(-40, 41)]
    return int(np.argmin(errs)) - 40


def test_dv_file_decodes_every_frame_with_bars_and_motion(dv_file: Path) -> None:
    src = open_source(f"dv1394://{dv_file}?pace=0", SourceConfig(name="dv"))
    frames = asyncio.run(drain(src))
    assert len(frames) == 25
    assert [f.sequence for f in frames] == list(range(25))
    assert all(f.image.shape == (576, 720, 3) and f.image.dtype == np.uint8 for f in frames)
    assert isinstance(src, DvFirewireSource) and src.frame_size == (720, 576)
    # testsrc color bars (BGR) along row 50: red, magenta, blue, yellow(RG), green
    expected = {135: (0, 0, 255), 225: (255, 0, 255), 315: (255, 0, 0), 405: (0, 255, 255),
                495: (0, 255, 0)}
    for x, bgr in expected.items():
        assert np.abs(frames[10].image[50, x].astype(int) - bgr).max() < 30, x
    # the band scrolls by a constant step per frame: frames are distinct and in order
    shifts = [_band_shift(frames[0].image, frames[k].image) for k in range(1, 5)]
    steps = np.diff([0, *shifts])
    assert np.all(steps < 0) or np.all(steps > 0), shifts
    assert steps.max() - steps.min() <= 2, shifts  # ~4.7 px per frame, whole-pixel estimates
    stamps = np.diff([f.timestamp_ns for f in frames])
    assert np.all(stamps == 40_000_000)  # media time at 25 fps, rebased once
    assert src.stats.dropped == 0 and src.stats.delivered == 25


def test_dv_file_paced_runs_in_real_time(dv_file: Path) -> None:
    async def first_six() -> tuple[list, float]:
        src = open_source(f"dv1394://{dv_file}", SourceConfig(name="dv"))
        t0 = time.monotonic()
        frames = [await src.recv() for _ in range(6)]
        elapsed = time.monotonic() - t0
        await src.stop()
        return frames, elapsed
    frames, elapsed = asyncio.run(first_six())
    assert elapsed >= 5 * 0.040 * 0.9
    assert frames[-1].timestamp_ns - frames[0].timestamp_ns == 5 * 40_000_000


def test_dv_header_detection(dv_file: Path) -> None:
    assert detect_standard(dv_file.read_bytes()[:80]) == "pal"
    assert detect_standard(b"\xff" * 80) is None


def test_dv_non_dv_file_is_refused(tmp_path: Path) -> None:
    bogus = tmp_path / "x.dv"
    bogus.write_bytes(b"\xff" * 1000)
    with pytest.raises(ConfigError, match="not a raw DV stream"):
        asyncio.run(open_source(f"dv1394://{bogus}").start())


def test_dv_live_without_firewire_names_the_fix() -> None:
    if list(Path("/dev").glob("fw*")):
        pytest.skip("this machine has FireWire devices")
    with pytest.raises(DeviceError, match=r"/dev/fw\*.*'video' group"):
        asyncio.run(open_source("dv1394://").start())


# --- file sources ------------------------------------------------------------------------

def _write_sequence(folder: Path, n: int, start: int = 0) -> str:
    for i in range(n):
        image = np.zeros((24, 32, 3), np.uint8)
        image[:, :, 1] = 10 * (i + start)
        cv2.imwrite(str(folder / f"left_{i + start:04d}.png"), image)
    return f"file://{folder}/left_%04d.png"


def test_image_sequence_in_order_with_trigger_index(tmp_path: Path) -> None:
    uri = _write_sequence(tmp_path, 5, start=1) + "?pace=0&trigger=index&fps=10"
    frames = asyncio.run(drain(open_source(uri, SourceConfig(name="front.left"))))
    assert [int(f.image[0, 0, 1]) for f in frames] == [10, 20, 30, 40, 50]
    assert [f.trigger_id for f in frames] == [0, 1, 2, 3, 4]
    assert {f.source for f in frames} == {"front.left"}
    assert np.all(np.diff([f.timestamp_ns for f in frames]) == 100_000_000)


def test_image_sequence_loops(tmp_path: Path) -> None:
    uri = _write_sequence(tmp_path, 3) + "?pace=0&loop=1"

    async def seven() -> list[int]:
        src = open_source(uri)
        values = [int((await src.recv()).image[0, 0, 1]) for _ in range(7)]
        await src.stop()
        return values
    assert asyncio.run(seven()) == [0, 10, 20, 0, 10, 20, 0]


def test_video_file_source(tmp_path: Path) -> None:
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 20, (64, 48))
    for i in range(8):
        writer.write(np.full((48, 64, 3), 30 * i, np.uint8))
    writer.release()
    frames = asyncio.run(drain(open_source(f"file://{path}?pace=0")))
    assert len(frames) == 8
    assert [int(round(f.image.mean() / 30)) for f in frames] == list(range(8))
    assert np.all(np.diff([f.timestamp_ns for f in frames]) == 50_000_000)  # the file's 20 fps


def test_paced_source_drops_oldest_for_a_slow_consumer(tmp_path: Path) -> None:
    uri = _write_sequence(tmp_path, 12) + "?fps=200"

    async def slow() -> tuple[list[int], object]:
        src = open_source(uri, SourceConfig(queue_frames=2))
        await src.start()
        await asyncio.sleep(0.2)  # all 12 frames are due by now; only the newest 2 remain
        values = []
        try:
            while True:
                values.append(int((await src.recv()).image[0, 0, 1]) // 10)
        except SourceEnded:
            pass
        await src.stop()
        return values, src.stats
    values, stats = asyncio.run(slow())
    assert values == [10, 11]
    assert stats.captured == 12 and stats.dropped == 10 and stats.delivered == 2


def test_missing_and_malformed_file_uris(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no image of the sequence exists"):
        asyncio.run(open_source(f"file://{tmp_path}/l_%04d.png").start())
    with pytest.raises(ConfigError, match="invalid parameter 'fpss'"):
        open_source(f"file://{tmp_path}/l_%04d.png?fpss=3")
    with pytest.raises(ConfigError, match="unknown source scheme 'gopro'"):
        open_source("gopro://1")
    with pytest.raises(ConfigError, match="'fps' must be a number"):
        open_source(f"file://{tmp_path}/x.mp4?fps=fast")


# --- V4L2 / IIDC error paths and helpers ------------------------------------------------

def test_v4l2_missing_device_names_group_udev_rule_and_tool() -> None:
    with pytest.raises(DeviceError) as info:
        asyncio.run(open_source("v4l2:///dev/video97?width=640&height=480").start())
    text = str(info.value)
    assert "/dev/video97" in text and "'video' group" in text
    assert "99-relief-cameras.rules" in text and "v4l2-ctl --list-devices" in text


def test_v4l2_non_camera_path_is_refused(tmp_path: Path) -> None:
    not_a_camera = tmp_path / "video0"
    not_a_camera.write_bytes(b"")
    with pytest.raises(DeviceError, match="cannot open"):
        asyncio.run(open_source(f"v4l2://{not_a_camera}").start())


def test_v4l2_buffer_timestamps() -> None:
    assert buffer_timestamp_ns(0.0) is None
    assert buffer_timestamp_ns(float("nan")) is None
    assert buffer_timestamp_ns(123456.789) == 123_456_789_000


def test_iidc_missing_library_names_debian_package() -> None:
    with pytest.raises(DeviceError, match="libdc1394-25"):
        load_libdc1394(find=lambda _name: None)


def test_iidc_unknown_guid_lists_found_cameras() -> None:
    try:
        load_libdc1394()
    except DeviceError:
        pytest.skip("libdc1394 not installed here")
    with pytest.raises(DeviceError, match=r"no IIDC camera with GUID 00b09d0100a1b2c3.*found: "):
        asyncio.run(open_source("iidc://00b09d0100a1b2c3?trigger=hardware").start())


def test_iidc_config_errors() -> None:
    with pytest.raises(ConfigError, match="fixed rates"):
        open_source("iidc://1?fps=25")
    with pytest.raises(ConfigError, match="unknown IIDC video mode"):
        open_source("iidc://1?mode=640x480_BAYER")
    with pytest.raises(ConfigError, match="hexadecimal"):
        open_source("iidc://xyz")


def test_iidc_trigger_counter_and_color_conversion() -> None:
    assert trigger_counter_step(33_300, 1e6 / 30) == 1
    assert trigger_counter_step(66_700, 1e6 / 30) == 2  # one pulse lost in the DMA ring
    mode = VIDEO_MODES["640x480_MONO8"]
    raw = np.arange(640 * 480, dtype=np.uint32).astype(np.uint8)
    bgr = to_bgr(raw, mode)
    assert bgr.shape == (480, 640, 3) and bgr[0, 5].tolist() == [5, 5, 5]


@pytest.mark.hw
def test_iidc_hardware_camera_delivers_frames() -> None:  # pragma: no cover - needs a camera
    async def grab() -> list:
        src = open_source("iidc://?trigger=free&fps=30")
        frames = [await src.recv() for _ in range(5)]
        await src.stop()
        return frames
    frames = asyncio.run(grab())
    assert frames[0].image.shape == (480, 640, 3)


@pytest.mark.hw
def test_v4l2_camera_delivers_monotonic_frames() -> None:  # pragma: no cover - needs a camera
    async def grab() -> list:
        src = open_source("v4l2:///dev/video0?width=640&height=480&fps=30")
        frames = [await src.recv() for _ in range(5)]
        await src.stop()
        return frames
    frames = asyncio.run(grab())
    assert np.all(np.diff([f.timestamp_ns for f in frames]) > 0)
    assert abs(frames[-1].timestamp_ns - time.monotonic_ns()) < 1e9


# --- the base machinery ------------------------------------------------------------------

def test_rebaser_keeps_monotonic_and_shifts_other_clocks_once() -> None:
    now = [10_000_000_000]
    trusted = MonotonicRebaser(now_ns=lambda: now[0])
    assert trusted(now[0] - 5_000_000) == now[0] - 5_000_000
    foreign = MonotonicRebaser(now_ns=lambda: now[0])
    assert foreign(0) == now[0]
    now[0] += 7
    assert foreign(40_000_000) == 10_000_000_000 + 40_000_000  # offset fixed at frame one
    assert foreign(None) == now[0]


def test_uri_parsing() -> None:
    uri = SourceUri.parse("file://take/left_%04d.png?fps=25&loop=1")
    assert uri.location == "take/left_%04d.png"
    assert uri.get_float("fps") == 25.0 and uri.get_bool("loop", False) is True
    with pytest.raises(ConfigError, match="no scheme"):
        SourceUri.parse("/dev/video0")


class _FailingSource(ThreadedFrameSource):
    def __init__(self) -> None:
        super().__init__(SourceConfig(name="bad"))
        self.reads = 0
        self.closed = threading.Event()

    def read_frame(self):
        self.reads += 1
        if self.reads > 2:
            raise DeviceError("camera unplugged")
        time.sleep(0.01)
        return np.zeros((2, 2, 3), np.uint8), None, None

    def close_device(self) -> None:
        self.closed.set()


def test_reader_errors_reach_the_consumer_and_stop_is_idempotent() -> None:
    async def run() -> tuple[int, _FailingSource]:
        src = _FailingSource()
        got = 0
        with pytest.raises(DeviceError, match="unplugged"):
            while True:
                await src.recv()
                got += 1
        await src.stop()
        await src.stop()
        with pytest.raises(SourceEnded):
            await src.recv()
        return got, src
    got, src = asyncio.run(run())
    assert got == 2 and src.closed.is_set()


def test_stop_wakes_a_blocked_consumer(tmp_path: Path) -> None:
    uri = _write_sequence(tmp_path, 2) + "?fps=0.5"  # second frame only after 2 s

    async def run() -> float:
        src = open_source(uri)
        await src.recv()
        t0 = time.monotonic()
        waiter = asyncio.create_task(src.recv())
        await asyncio.sleep(0.05)
        await src.stop()
        with pytest.raises(SourceEnded):
            await waiter
        return time.monotonic() - t0
    assert asyncio.run(run()) < 1.0
