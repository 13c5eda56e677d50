"""RenderLoop driven without OpenGL: real dual buffer, stats, redraw policy and scripted view
control; the renderer and the viewer are recording fakes (the GL-facing parts the loop is
given). Sets go in through the buffer; draw calls, saved frames and stats come out."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest

from common.camera import PinholeCamera
from common.errors import DiskFullError
from common.scene import SceneConfig
from render_server.dual_buffer import DualBuffer, FrameSet
from render_server.render_loop import RedrawPolicy, RenderLoop
from render_server.services import ServerOptions, ViewControl
from render_server.stats import ServerStats
from render_server.viewer.base import ViewerEvent


class RecordingRenderer:
    def __init__(self) -> None:
        self.uploads: list[Any] = []
        self.views: list[PinholeCamera] = []

    def update_face(self, face: Any) -> None:
        self.uploads.append(face)

    def render(self, view: PinholeCamera) -> None:
        self.views.append(view)


class RecordingCtx:
    def __init__(self) -> None:
        self.clears: list[tuple[float, ...]] = []

    def clear(self, *rgb: float) -> None:
        self.clears.append(rgb)


class RecordingViewer:
    """Runs each draw like a viewer does and keeps what it would save (keep=True)."""

    def __init__(self) -> None:
        self.ctx = RecordingCtx()
        self.should_close = False
        self.shown: list[bool] = []
        self.huds: list[Any] = []
        self.events: list[ViewerEvent] = []

    def show(self, draw: Any, hud: Any = None, keep: bool = True) -> None:
        draw()
        self.shown.append(keep)
        self.huds.append(hud)

    @property
    def saved(self) -> int:
        return sum(self.shown)

    def poll_events(self) -> list[ViewerEvent]:
        events, self.events = self.events, []
        return events


class RecordingLive:
    def __init__(self) -> None:
        self.offered: list[FrameSet] = []

    def offer(self, frame_set: FrameSet) -> None:
        self.offered.append(frame_set)


def _loop(scene: SceneConfig, **kw: Any) -> tuple[RenderLoop, DualBuffer, RecordingRenderer,
                                                  RecordingViewer, ServerStats]:
    pairs = [p.face for p in scene.pairs]
    stats = ServerStats(pairs)
    buffer = DualBuffer(pairs, 1.0, on_drop=stats.dropped)
    opts = ServerOptions(bind="tcp://127.0.0.1:0", headless=True, out=None, frames=None,
                         duration_s=None, width=64, height=48, display_fps=200.0, save_every=1,
                         orbit_deg_per_s=20.0, trigger=False)
    renderer, viewer = RecordingRenderer(), RecordingViewer()
    finished: list[int] = []
    loop = RenderLoop(buffer, renderer, viewer, stats, ViewControl(scene, opts),
                      RedrawPolicy(opts.display_fps, scene.frames.fps),
                      finish=lambda: finished.append(1), plate_bgr=(10, 20, 30), **kw)
    loop.begin()
    return loop, buffer, renderer, viewer, stats


def _put_set(buffer: DualBuffer, pairs: list[str], index: int, age_ms: float = 5.0) -> None:
    capture_ns = time.time_ns() - int(age_ms * 1e6)
    for pair in pairs:
        assert buffer.put(pair, index, f"{pair}-{index}", capture_ns)


def test_the_waiting_card_is_shown_but_never_saved(four_pair_scene: SceneConfig) -> None:
    loop, _, renderer, viewer, stats = _loop(four_pair_scene)
    assert loop.step()
    assert viewer.shown == [False]
    assert viewer.ctx.clears == [(30 / 255, 20 / 255, 10 / 255)]   # the plate color, RGB
    assert renderer.views == [] and renderer.uploads == []
    assert loop.sets_displayed == 0
    assert stats.snapshot()["frames_displayed"] == 0


def test_a_set_is_uploaded_once_drawn_saved_and_counted(four_pair_scene: SceneConfig) -> None:
    live = RecordingLive()
    loop, buffer, renderer, viewer, stats = _loop(four_pair_scene, live=live)
    pairs = [p.face for p in four_pair_scene.pairs]
    _put_set(buffer, pairs, 1, age_ms=20.0)
    assert loop.step()
    assert sorted(renderer.uploads) == sorted(f"{p}-1" for p in pairs)
    assert len(renderer.views) == 1 and viewer.shown == [True]
    assert [fs.trigger_index for fs in live.offered] == [1]
    assert loop.sets_displayed == 1
    snap = stats.snapshot()
    assert snap["frames_displayed"] == len(pairs)
    for pair in pairs:
        lat = snap["pairs"][pair]["latency_ms"]
        assert lat is not None and lat["p50"] >= 20.0   # capture -> finished image
    # no new set: a camera-only redraw, nothing uploaded, nothing counted as displayed
    assert loop.step()
    assert len(renderer.uploads) == len(pairs) and len(renderer.views) == 2
    assert loop.sets_displayed == 1 and viewer.saved == 2
    assert stats.snapshot()["frames_displayed"] == len(pairs)
    # the next set: only its faces go up
    _put_set(buffer, pairs, 2)
    assert loop.step()
    assert renderer.uploads[-len(pairs):] == [f"{p}-2" for p in pairs]
    assert loop.sets_displayed == 2
    assert stats.snapshot()["frames_displayed"] == 2 * len(pairs)


def test_every_set_in_order_then_the_frame_limit_ends_the_run(
        four_pair_scene: SceneConfig) -> None:
    loop, buffer, renderer, viewer, _ = _loop(four_pair_scene, frames=3)
    pairs = [p.face for p in four_pair_scene.pairs]
    for k in (1, 2, 3, 4):
        _put_set(buffer, pairs, k)
    loop.run(threading.Event())
    assert loop.sets_displayed == 3
    assert [u for u in renderer.uploads if u.startswith(pairs[0])] == \
        [f"{pairs[0]}-{k}" for k in (1, 2, 3)]
    assert viewer.saved == 3


def test_a_viewer_close_event_stops_the_run(four_pair_scene: SceneConfig) -> None:
    loop, _, _, viewer, _ = _loop(four_pair_scene)
    stop = threading.Event()
    viewer.events = [ViewerEvent("close")]
    loop.run(stop)
    assert stop.is_set() and len(viewer.shown) == 1


def test_the_duration_ends_the_run(four_pair_scene: SceneConfig) -> None:
    loop, _, _, viewer, _ = _loop(four_pair_scene, duration_s=0.0)
    loop.run(threading.Event())
    assert viewer.shown == []


def test_a_full_out_disk_stops_with_a_typed_error(four_pair_scene: SceneConfig,
                                                  tmp_path: Path) -> None:
    loop, _, _, _, _ = _loop(four_pair_scene, out=tmp_path, frame_bytes=1 << 62)
    loop.check_disk(time.monotonic())   # checked at most once a second
    with pytest.raises(DiskFullError, match="--out"):
        loop.check_disk(time.monotonic() + 1.0)
