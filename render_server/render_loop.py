"""The render loop: take the next frame set, draw it, hand it to the viewer, count it.

One :class:`RenderLoop` per server run, on the thread that owns the OpenGL context. Each
:meth:`RenderLoop.step` takes the next set in order from the dual buffer (or times out for a
camera-only redraw, see :class:`RedrawPolicy`), uploads the faces that are new on screen,
draws from the virtual camera into the viewer (which saves it headless), waits for the image
to be finished (latency ends there), and records per-pair latency and stage times in the
server stats (receive -> display among them: the render PC's own share of the latency). The
ingest hears where the view is (``ViewInterest``) so it can skip what the view cannot use.
Everything that touches OpenGL sits behind the renderer, the viewer and the ``finish``
callable it is given, so a test drives the loop with fakes of those and real buffers and
stats. :class:`HudFeed` turns the stats into the HUD's lines.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from common.camera import PinholeCamera
from common.errors import ConfigError
from render_server.dual_buffer import DualBuffer, FrameSet
from render_server.services import check_out_space
from render_server.stats import ServerStats
from render_server.viewer.hud import HudState


class ReliefDrawer(Protocol):
    """What the loop needs of the renderer (``ReliefRenderer``)."""

    def update_face(self, face: Any) -> None: ...

    def render(self, view: PinholeCamera) -> Any: ...


class ViewCamera(Protocol):
    """Where the virtual camera is at ``t_s`` after ``dt_s`` (``services.ViewControl``)."""

    def camera(self, t_s: float, dt_s: float) -> PinholeCamera: ...


class ViewListener(Protocol):
    """Told where the virtual camera is every drawn frame (``ingest.ViewInterest``)."""

    def look_from(self, eye_m: Any) -> None: ...


class LiveView(Protocol):
    """A side view fed every new set without blocking (``FoxgloveLivePublisher``)."""

    def offer(self, frame_set: Any) -> None: ...


class HudFeed:
    """HUD lines from the stats, refreshed a few times a second (percentiles are not free)."""

    def __init__(self, stats: ServerStats, buffer: DualBuffer, refresh_s: float = 0.3) -> None:
        self.stats = stats
        self.buffer = buffer
        self.refresh_s = refresh_s
        self._at = -1e9
        self._state = HudState()

    def state(self, fs: FrameSet | None, fps: float) -> HudState:
        now = time.monotonic()
        # the first set replaces the waiting card at once, not a refresh later
        if now - self._at >= self.refresh_s or (fs is not None and self._state.waiting_for):
            self._state = hud_state(fs, self.stats, fps, self.buffer.waiting_for())
            self._at = now
        return self._state


def hud_state(fs: FrameSet | None, stats: ServerStats, fps: float,
               waiting_for: tuple[str, ...] = ()) -> HudState:
    recent = stats.recent()
    latency = {name: p["latency_ms"] for name, p in recent.items()
               if p["latency_ms"] is not None}
    drops = {name: p["drops"] for name, p in recent.items()}
    rejects = stats.reject_count()
    if fs is None:
        sync = "waiting"
    elif fs.by_deadline:
        sync = "deadline"
    else:
        sync = "locked" if fs.complete else "partial"
    extra = (f"rejects {rejects}",) if rejects else ()
    return HudState(fps=fps, latency_ms=latency, drops=drops,
                    stale=fs.stale | fs.missing if fs is not None else frozenset(),
                    sync=sync, trigger_index=None if fs is None else fs.trigger_index,
                    extra=extra, waiting_for=waiting_for)


class RedrawPolicy:
    """When the render loop draws a frame without a new frame set (camera motion only).

    With no stream it redraws at the display rate. While frame sets arrive, a redraw between
    two sets costs what the next set needs (on a CPU renderer it delays that set by up to a
    render and takes cores from decoding), so the loop waits for the next set up to
    ``hold_periods`` set periods, unless rendering is cheap (under ``cheap_fraction`` of a
    set period, as on a GPU): then the camera also moves between sets.
    """

    def __init__(self, display_fps: float, set_fps: float, *, hold_periods: float = 1.5,
                 cheap_fraction: float = 0.25) -> None:
        if display_fps <= 0 or set_fps <= 0:
            raise ConfigError(f"display and frame rates must be positive, got {display_fps} "
                              f"and {set_fps}", key="--display-fps")
        self.display_period_s = 1.0 / display_fps
        self.set_period_s = 1.0 / set_fps
        self.hold_s = hold_periods * self.set_period_s
        self.cheap_s = cheap_fraction * self.set_period_s
        self.render_s = 0.0   # running mean of a render's duration

    def rendered(self, seconds: float) -> None:
        self.render_s = seconds if self.render_s == 0 else 0.9 * self.render_s + 0.1 * seconds

    def wait_s(self, now: float, last_render: float, last_set: float | None) -> float:
        """How long to wait for a new set before drawing a camera-only frame."""
        due = last_render + self.display_period_s
        if last_set is not None and self.render_s >= self.cheap_s:
            due = max(due, last_set + self.hold_s)
        return max(0.0, due - now)

@dataclass
class Taken:
    """What one step took from the buffer."""

    #: the new set (None: a camera-only redraw)
    frame_set: FrameSet | None
    #: monotonic time just after the wait (s)
    now_s: float
    #: wall clock when it was taken (ns): the queue stage ends, the render stage begins
    taken_ns: int
    #: (pair, capture_ns, trigger_index, receive wall ns or 0) of every face first on
    #: screen with this set
    newly: list[tuple[str, int, int, int]] = field(default_factory=list)


class RenderLoop:
    """The server's display loop: state between frames and the small steps of one frame.

    buffer: the dual buffer the ingest fills. renderer / viewer / finish: the GL side (a
    ``ReliefRenderer``, a viewer from ``render_server.viewer.open_viewer``, and a callable
    that blocks until the GPU finished the frame). control: the virtual camera. frames /
    duration_s: stop after that many displayed sets or seconds (None: no limit). out: the
    ``--out`` folder whose free space is checked every second for ``frame_bytes``.
    plate_bgr: the color of the waiting card shown before the first set. interest: told
    where the view is every frame (the ingest's ``ViewInterest``), or None.
    """

    def __init__(self, buffer: DualBuffer, renderer: ReliefDrawer, viewer: Any,
                 stats: ServerStats, control: ViewCamera, redraw: RedrawPolicy, *,
                 finish: Callable[[], None], plate_bgr: tuple[int, int, int],
                 frames: int | None = None, duration_s: float | None = None,
                 out: Path | None = None, frame_bytes: int = 0,
                 live: LiveView | None = None, hud: HudFeed | None = None,
                 interest: ViewListener | None = None) -> None:
        self.buffer = buffer
        self.renderer = renderer
        self.viewer = viewer
        self.stats = stats
        self.control = control
        self.redraw = redraw
        self.finish = finish
        self.plate_bgr = plate_bgr
        self.frames = frames
        self.duration_s = duration_s
        self.out = out
        self.frame_bytes = frame_bytes
        self.live = live
        self.interest = interest
        self.hud = hud if hud is not None else HudFeed(stats, buffer)
        #: sets displayed so far (each new set counts once, camera-only redraws do not)
        self.sets_displayed = 0
        self.fps_ema = 0.0
        self._seq = -1
        self._shown: dict[str, int] = {}   # pair -> trigger index on screen
        self._have_faces = False
        self._last_set_s: float | None = None
        self._fs: FrameSet | None = None
        self._t_start = self._last_s = self._disk_checked_s = time.monotonic()

    def begin(self) -> None:
        """Start the run's clock (after the services are up)."""
        self._t_start = self._last_s = self._disk_checked_s = time.monotonic()

    def run(self, stop: threading.Event) -> None:
        """Steps until ``stop`` is set, the viewer closes or :meth:`done` says so."""
        while not stop.is_set() and not self.viewer.should_close:
            if not self.step(stop):
                break

    def step(self, stop: threading.Event | None = None) -> bool:
        """One display frame; False when the run is over (nothing drawn then)."""
        now = time.monotonic()
        self.check_disk(now)
        if self.done(now):
            return False
        taken = self.take(now)
        display_ns, render_s = self.draw(taken.now_s)
        self.record(taken, display_ns, render_s)
        for event in self.viewer.poll_events():
            if event.kind == "close" and stop is not None:
                stop.set()
        return True

    def check_disk(self, now: float) -> None:
        """DiskFullError once a second-old check finds ``out`` without room for a frame."""
        if self.out is not None and now - self._disk_checked_s >= 1.0:
            self._disk_checked_s = now
            check_out_space(self.out, self.frame_bytes)

    def done(self, now: float) -> bool:
        if self.duration_s is not None and now - self._t_start >= self.duration_s:
            return True
        return self.frames is not None and self.sets_displayed >= self.frames

    def take(self, now: float) -> Taken:
        """The next set in order (the buffer's short backlog), waiting as long as
        :class:`RedrawPolicy` allows; faces new on screen are uploaded to the renderer."""
        newer = self.buffer.wait_next(
            self._seq, timeout_s=self.redraw.wait_s(now, self._last_s, self._last_set_s))
        taken = Taken(newer, time.monotonic(), time.time_ns())
        if newer is not None:
            self._last_set_s = taken.now_s
            self._fs = newer
            self._seq = newer.sequence
            taken.newly = self._upload(newer)
            self._have_faces = True
            if self.live is not None:
                self.live.offer(newer)   # O(1) hand-over; its own thread publishes
        elif self._fs is None:
            self._fs = self.buffer.front()
        return taken

    def _upload(self, fs: FrameSet) -> list[tuple[str, int, int, int]]:
        newly = []
        for name, pf in fs.frames.items():
            if self._shown.get(name) != pf.trigger_index:
                # first time on screen (stale here if the set that brought it was skipped):
                # it counts as displayed
                self.renderer.update_face(pf.payload)
                self._shown[name] = pf.trigger_index
                newly.append((name, pf.capture_ns, pf.trigger_index, pf.receive_wall_ns))
        return newly

    def draw(self, now: float) -> tuple[int, float]:
        """Draw the view at ``now`` into the viewer and wait until the image is finished:
        (wall ns when it was, seconds the render took)."""
        dt = now - self._last_s
        self._last_s = now
        if dt > 0:
            self.fps_ema = 1 / dt if self.fps_ema == 0 else 0.95 * self.fps_ema + 0.05 / dt
        view = self.control.camera(now - self._t_start, dt)
        if self.interest is not None:
            self.interest.look_from(view.centre_m)
        t0 = time.perf_counter()
        hud = self.hud.state(self._fs, self.fps_ema)   # inside the render time, as it was
        if self._have_faces:
            self.viewer.show(lambda v=view: self.renderer.render(v), hud=hud)
        else:   # the waiting card: shown in a window, never saved
            self.viewer.show(self._clear_to_plate, hud=hud, keep=False)
        self.finish()   # latency ends when the image is done, not when it is queued
        display_ns = time.time_ns()
        render_s = time.perf_counter() - t0
        self.redraw.rendered(render_s)
        return display_ns, render_s

    def _clear_to_plate(self) -> None:
        self.viewer.ctx.clear(*(c / 255 for c in self.plate_bgr[::-1]))

    def record(self, taken: Taken, display_ns: int, render_s: float) -> None:
        """Render time, per-pair latency of the faces first shown, stage times."""
        newer = taken.frame_set
        self.stats.rendered(render_s * 1e3, newer is not None)
        for name, cap_ns, index, rx_ns in taken.newly:
            self.stats.displayed(name, cap_ns, display_ns, stale=False, trigger_index=index)
            if rx_ns:
                self.stats.stage("receive_display", display_ns - rx_ns)
        if newer is None:
            return
        if taken.newly:
            self.stats.stage("assemble",
                             newer.swapped_wall_ns - min(n[1] for n in taken.newly))
        self.stats.stage("queue", taken.taken_ns - newer.swapped_wall_ns)
        self.stats.stage("render", display_ns - taken.taken_ns)
        for name in newer.stale:
            self.stats.displayed(name, 0, display_ns, stale=True)
        self.sets_displayed += 1
