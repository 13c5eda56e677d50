"""``relief server``: the central render server — ingest, dual buffer, relief view, stats.

Threads: an asyncio loop in a background thread runs the trigger clock (software trigger
ticks) and the ZeroMQ ingest (decoding on a worker pool) that fills the dual buffer; the
main thread owns the OpenGL context and draws the newest complete front frame set every
display frame from the virtual camera (wheel / keyboard / scripted orbit), in a glfw window
or headless into ``--out`` (PNG frames and ``stats.json``). Per-pair latency is capture ->
displayed: the moment the first rendered image that shows the frame is finished.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import logging
import math
import shutil
import signal
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.camera import PinholeCamera
from common.cli import parse_size, summary
from common.errors import ConfigError, DiskFullError, RecordingError, ReliefError
from common.geometry import StereoRig
from common.scene import SceneConfig, load_scene
from render_server.dual_buffer import DualBuffer, FrameSet
from render_server.ingest import IngestConfig, IngestedFrame, ZmqFrameReceiver
from render_server.render import FaceTexture, GilFreeFinish, ReliefConfig, ReliefRenderer
from render_server.stats import ServerStats
from render_server.trigger import TriggerClock
from render_server.viewer.hud import HudState

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServerOptions:
    """Command-line options of one server run."""

    bind: str
    headless: bool
    out: Path | None
    frames: int | None
    duration_s: float | None
    width: int
    height: int
    display_fps: float
    save_every: int
    orbit_deg_per_s: float
    trigger: bool
    control: str = "scripted"
    video: bool = True
    render_scale: float = 1.0
    #: --foxglove HOST:PORT: the live Foxglove view (render_server.foxglove_live), or None
    foxglove: str | None = None


def load_plate(scene: SceneConfig) -> tuple[int, int, int] | np.ndarray:
    """The background that replaces the blue screen: the scene's plate image, or its colour."""
    path = scene.background.plate_image
    if path is None:
        return scene.background.plate_bgr
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError("cannot read the plate image", file=str(path),
                          key="background.plate_image", hint="give a PNG or JPEG file")
    return img


class ServerServices:
    """The asyncio side (trigger clock + ingest) on its own thread; start/stop pair."""

    def __init__(self, scene: SceneConfig, opts: ServerOptions, buffer: DualBuffer,
                 stats: ServerStats, faces: FaceCache) -> None:
        self.scene = scene
        self.faces = faces
        self.opts = opts
        self.buffer = buffer
        self.stats = stats
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="server-loop",
                                        daemon=True)
        self.receiver = ZmqFrameReceiver(
            IngestConfig.for_scene(scene, opts.bind), stats,
            self._on_frame, on_pending=self._on_pending)
        self.clock = TriggerClock(scene.server.trigger_address, scene.frames.fps,
                                  file=str(scene.source_path) if scene.source_path else None) \
            if opts.trigger else None
        self.started = threading.Event()
        self._stopped = False

    def _on_pending(self, pair: str, trigger_index: int, coming: bool) -> None:
        if coming:
            self.buffer.expect(pair, trigger_index)
        else:
            self.buffer.forget(pair, trigger_index)

    def _on_frame(self, frame: IngestedFrame) -> None:
        # runs on a decode thread: the relief face and its texels are built here, so the GL
        # thread only copies them into textures
        if frame.pair not in self.buffer.pairs:
            self.stats.reject("unknown pair")
            return
        face = self.faces.face(frame)
        face.crop_texels  # noqa: B018 - computed (and cached) off the GL thread
        self.stats.stage("decode", time.time_ns() - frame.receive_ns)
        self.buffer.put(frame.pair, frame.trigger_index, face, frame.capture_ns)  # drops: on_drop

    async def _start(self) -> None:
        await self.receiver.start()
        if self.clock is not None:
            await self.clock.start()

    async def _stop(self) -> None:
        if self.clock is not None:
            await self.clock.stop()
        await self.receiver.stop()

    def start(self) -> None:
        """Bind the ingest and the trigger socket; on failure (a BindError naming the scene
        key) whatever did start is stopped again before the error goes on."""
        self._thread.start()
        try:
            asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(10)
        except BaseException:
            self.stop()
            raise
        log.info("server listening on %s (trigger ticks on %s)", self.receiver.bound_endpoint,
                 self.scene.server.trigger_address if self.clock else "off")

    def stop(self) -> None:
        if self._stopped or not self._thread.is_alive():
            return
        self._stopped = True
        try:
            asyncio.run_coroutine_threadsafe(self._stop(), self.loop).result(10)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5)


class FaceCache:
    """Turns decoded pair frames into renderer faces, one rig per pair and frame size."""

    def __init__(self, scene: SceneConfig) -> None:
        self.scene = scene
        self._rigs: dict[tuple[str, int, int], StereoRig] = {}

    def rig(self, pair: str, width: int, height: int) -> StereoRig:
        key = (pair, width, height)
        rig = self._rigs.get(key)
        if rig is None:   # decode threads may race here: both build the same rig, one wins
            rig = StereoRig.from_pair(self.scene.pair(pair), self.scene, size=(width, height))
            _ = rig.rect_left
            self._rigs[key] = rig
        return rig

    def placeholder_faces(self) -> list[FaceTexture]:
        """One face per pair at the scene's frame size (a full silhouette at mid height):
        what the renderer warms its programs up with before the first frame arrives."""
        w, h = self.scene.frames.width, self.scene.frames.height
        faces = []
        for pair in self.scene.pairs:
            rig = self.rig(pair.face, w, h)
            faces.append(FaceTexture(camera=rig.rect_left, colour=np.zeros((h, w, 3), np.uint8),
                                     alpha=np.ones((h, w), np.uint8),
                                     height01=np.full((h, w), 0.5, np.float32),
                                     face=pair.face, box=self.scene.box))
        return faces

    def face(self, frame: IngestedFrame) -> FaceTexture:
        img = frame.image
        h, w = img.mask.shape
        rig = self.rig(frame.pair, w, h)
        height = img.height01.astype(np.float32, copy=False)
        return FaceTexture(camera=rig.rect_left, colour=img.bgr, alpha=img.mask,
                           height01=height, face=frame.pair, box=self.scene.box, crop=img.crop)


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
            self._state = _hud_state(fs, self.stats, fps, self.buffer.waiting_for())
            self._at = now
        return self._state


def _hud_state(fs: FrameSet | None, stats: ServerStats, fps: float,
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


class ViewControl:
    """Where the virtual camera is: scripted orbit (headless, demos) or live inputs."""

    def __init__(self, scene: SceneConfig, opts: ServerOptions, window: Any = None) -> None:
        from render_server.input import CombinedInput, open_input
        from render_server.input.orbit import OrbitConfig, OrbitController, OrbitPose
        self.scene = scene
        self.opts = opts
        self._pose_cls = OrbitPose
        azimuths = []
        for p in scene.pairs:
            if p.rig is not None and p.rig.elevation_deg < 80:
                azimuths.append(p.rig.azimuth_deg)
        self.home_az = azimuths[0] if azimuths else 0.0
        # pairs all around: orbit; one or two pairs: swing in front of them
        self.full_orbit = len(azimuths) >= 3
        self.inputs = None
        self.orbit = None
        if opts.control != "scripted":
            table = dict(scene.input)
            orbit_cfg = OrbitConfig.from_mapping(table.get("orbit", {}))
            self.orbit = OrbitController(orbit_cfg, target_m=scene.box.centre_m,
                                         width=opts.width, height=opts.height)
            sources = []
            for kind in opts.control.split("+"):
                try:
                    sources.append(open_input(kind, table.get(kind, {}), window=window))
                except ReliefError as exc:   # a missing wheel must not stop the show
                    log.warning("input '%s' unavailable: %s", kind, exc)
            self.inputs = CombinedInput(sources) if sources else None

    def camera(self, t_s: float, dt_s: float) -> PinholeCamera:
        if self.orbit is not None and self.inputs is not None:
            return self.orbit.update(self.inputs.poll(), dt_s)
        if self.full_orbit:
            az = self.home_az + self.opts.orbit_deg_per_s * t_s
        else:
            az = self.home_az + 35.0 * math.sin(2 * math.pi * t_s * self.opts.orbit_deg_per_s
                                                / 360.0)
        pose = self._pose_cls(azimuth_deg=az, elevation_deg=10.0, radius_m=4.0)
        return pose.camera(self.scene.box.centre_m, self.opts.width, self.opts.height, 45.0)

    def close(self) -> None:
        if self.inputs is not None:
            self.inputs.close()


def run_server(scene: SceneConfig, opts: ServerOptions) -> dict[str, object]:
    """Run until ``frames`` sets were displayed, ``duration_s`` passed, or interrupted."""
    from render_server.viewer import ViewerConfig, open_viewer

    pairs = [p.face for p in scene.pairs]
    stats = ServerStats(pairs)
    at_start: dict[str, dict[str, int | float]] = {}   # client counters when the run began

    def run_began(index: int) -> None:
        at_start.update({k: dict(v) for k, v in services.receiver.client_stats.items()})
        stats.run_started(index)

    # nothing is shown, saved or counted before every pair has delivered a few consecutive
    # frames (the start gate: a client compiling its kernels is still starting)
    buffer = DualBuffer(pairs, scene.server.swap_deadline_ms / 1e3,
                        catch_up_s=scene.server.catch_up_ms / 1e3, start_gate=True,
                        start_settle_frames=3, on_drop=stats.dropped, on_start=run_began)
    faces = FaceCache(scene)
    services = ServerServices(scene, opts, buffer, stats, faces)
    live = None
    if opts.foxglove is not None:   # security checked before a window or socket opens
        from render_server.foxglove_live import open_live
        live = open_live(scene, opts.foxglove)
    if opts.out is not None:
        opts.out.mkdir(parents=True, exist_ok=True)
    viewer = open_viewer(ViewerConfig(width=opts.width, height=opts.height,
                                      title=f"relief - {scene.name}", out_dir=opts.out,
                                      png_every=opts.save_every if opts.out else 0,
                                      video=opts.video, video_fps=scene.frames.fps),
                         headless=opts.headless)
    renderer = ReliefRenderer(viewer.ctx, opts.width, opts.height, scene.box,
                              background=load_plate(scene),
                              config=ReliefConfig(render_scale=opts.render_scale))
    control = ViewControl(scene, opts, window=getattr(viewer, "glfw_window", None))
    t_warm = time.perf_counter()
    renderer.warm_up(faces.placeholder_faces(), control.camera(0.0, 0.0))
    log.info("renderer ready in %.2f s (%d relief programs)", time.perf_counter() - t_warm,
             len(scene.pairs))
    hud = HudFeed(stats, buffer)
    finish = GilFreeFinish(viewer.ctx)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())

    t_start = time.monotonic()
    seq = -1
    shown: dict[str, int] = {}
    sets_displayed = 0
    have_faces = False
    redraw = RedrawPolicy(opts.display_fps, scene.frames.fps)
    last_set_t: float | None = None
    fps_ema = 0.0
    last_t = time.monotonic()
    fs: FrameSet | None = None
    try:
        services.start()   # inside: a bind error still closes the viewer and the renderer
        if live is not None:
            live.start()
        t_start = last_t = disk_checked = time.monotonic()
        while not stop.is_set() and not viewer.should_close:
            now = time.monotonic()
            if opts.out is not None and now - disk_checked >= 1.0:
                disk_checked = now
                check_out_space(opts.out, 3 * opts.width * opts.height)
            if opts.duration_s is not None and now - t_start >= opts.duration_s:
                break
            if opts.frames is not None and sets_displayed >= opts.frames:
                break
            # every set in order (the buffer's short backlog), see RedrawPolicy for the rest
            newer = buffer.wait_next(seq, timeout_s=redraw.wait_s(now, last_t, last_set_t))
            now = time.monotonic()
            taken_ns = time.time_ns()
            newly: list[tuple[str, int, int]] = []
            if newer is not None:
                last_set_t = now
                fs = newer
                seq = fs.sequence
                for name, pf in fs.frames.items():
                    if shown.get(name) != pf.trigger_index:
                        # first time on screen (stale here if the set that brought it was
                        # skipped): it counts as displayed
                        renderer.update_face(pf.payload)
                        shown[name] = pf.trigger_index
                        newly.append((name, pf.capture_ns, pf.trigger_index))
                have_faces = True
                if live is not None:
                    live.offer(newer)   # O(1) hand-over; its own thread publishes
            elif fs is None:
                fs = buffer.front()
            dt = now - last_t
            last_t = now
            if dt > 0:
                fps_ema = 1 / dt if fps_ema == 0 else 0.95 * fps_ema + 0.05 / dt
            view = control.camera(now - t_start, dt)
            t0 = time.perf_counter()
            if have_faces:
                viewer.show(lambda v=view: renderer.render(v), hud=hud.state(fs, fps_ema))
            else:   # the waiting card: shown in a window, never saved
                viewer.show(lambda: viewer.ctx.clear(*(c / 255 for c in
                                                       scene.background.plate_bgr[::-1])),
                            hud=hud.state(fs, fps_ema), keep=False)
            finish()   # latency ends when the image is done, not when it is queued
            display_ns = time.time_ns()
            redraw.rendered(time.perf_counter() - t0)
            stats.rendered((time.perf_counter() - t0) * 1e3, newer is not None)
            for name, cap_ns, index in newly:
                stats.displayed(name, cap_ns, display_ns, stale=False, trigger_index=index)
            if newer is not None:
                if newly:
                    stats.stage("assemble", newer.swapped_wall_ns - min(c for _, c, _ in newly))
                stats.stage("queue", taken_ns - newer.swapped_wall_ns)
                stats.stage("render", display_ns - taken_ns)
                for name in newer.stale:
                    stats.displayed(name, 0, display_ns, stale=True)
                sets_displayed += 1
            for event in viewer.poll_events():
                if event.kind == "close":
                    stop.set()
    finally:
        services.stop()
        if live is not None:
            live.stop()
        control.close()
        renderer.release()
        viewer_stats = viewer.stats()
        viewer.close()
    snap = stats.snapshot()
    snap["dual_buffer"] = buffer.stats.as_dict()
    snap["frame_sets"] = sets_displayed
    snap["viewer"] = viewer_stats
    snap["client_stats"] = services.receiver.client_stats
    snap["client_stats_at_start"] = at_start
    if live is not None:
        snap["foxglove"] = live.stats()
    if services.clock is not None:
        snap["trigger"] = {"late_ticks": services.clock.late_ticks,
                           "skipped_ticks": services.clock.skipped_ticks}
    if opts.out is not None:
        try:
            (opts.out / "stats.json").write_text(json.dumps(snap, indent=2, default=str))
            (opts.out / "timeline.json").write_text(json.dumps(stats.timelines()))
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DiskFullError(str(opts.out), option="--out") from None
            raise RecordingError(f"{opts.out}: cannot write stats.json: {exc.strerror} (hint: "
                                 f"give --out a writable folder)") from None
    return snap


def check_out_space(out: Path, need_bytes: int) -> None:
    """DiskFullError when ``--out``'s disk has no room for ``need_bytes`` (the next frame):
    a headless run that can no longer save what it renders stops and says so."""
    try:
        free = shutil.disk_usage(out).free
    except OSError:
        return
    if free < need_bytes:
        raise DiskFullError(str(out), option="--out", free_bytes=free)


def _render_scale(text: str, width: int) -> float:
    if text == "auto":
        return 0.5 if width >= 640 else 1.0
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"must be 'auto' or a number in 0.1..1, got '{text}'",
                          key="--render-scale") from None
    if not 0.1 <= value <= 1.0:
        raise ConfigError(f"must be within 0.1..1, got {value}", key="--render-scale")
    return value


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief server", description=summary(__doc__))
    parser.add_argument("--scene", required=True, help="scene TOML")
    parser.add_argument("--bind", default=None, help="ZeroMQ bind address (default: scene's)")
    parser.add_argument("--headless", action="store_true", help="no window: render offscreen")
    parser.add_argument("--out", default=None, help="folder for PNG frames and stats.json")
    parser.add_argument("--frames", type=int, default=None,
                        help="stop after this many frame sets were displayed")
    parser.add_argument("--duration", type=float, default=None, help="stop after seconds")
    parser.add_argument("--size", default="720x576", help="output size WxH (default 720x576)")
    parser.add_argument("--display-fps", type=float, default=30.0)
    parser.add_argument("--save-every", type=int, default=1,
                        help="with --out: save every k-th displayed frame set")
    parser.add_argument("--orbit-deg-per-s", type=float, default=20.0,
                        help="scripted orbit speed when no wheel / keyboard drives the view")
    parser.add_argument("--no-trigger", action="store_true",
                        help="do not publish software trigger ticks")
    parser.add_argument("--control", default=None,
                        help="view control: scripted, or inputs joined by '+' (keyboard, wheel, "
                             "joystick); default: keyboard+wheel in a window, scripted headless")
    parser.add_argument("--render-scale", default="auto",
                        help="draw the relief at this fraction of the view size and upscale "
                             "(auto: 0.5 for views 640 px wide or more, where it costs ~0.5 dB "
                             "and halves the render time on a CPU; else 1)")
    parser.add_argument("--no-video", action="store_true",
                        help="headless: PNG frames only, no video file")
    parser.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None,
                        metavar="HOST:PORT",
                        help="also serve a live Foxglove WebSocket view (colour, depth, fused "
                             "points) on HOST:PORT (default 127.0.0.1:8765; off loopback only "
                             "with security = \"plain\")")
    args = parser.parse_args(list(argv))
    scene = load_scene(args.scene)
    if args.out is None and args.headless:
        raise ConfigError("--headless needs --out DIR for frames and stats.json", key="--out")
    w, h = parse_size(args.size)
    opts = ServerOptions(bind=args.bind or scene.server.address, headless=args.headless,
                         out=Path(args.out) if args.out else None, frames=args.frames,
                         duration_s=args.duration, width=w, height=h,
                         display_fps=args.display_fps, save_every=max(1, args.save_every),
                         orbit_deg_per_s=args.orbit_deg_per_s, trigger=not args.no_trigger,
                         control=args.control or ("scripted" if args.headless
                                                  else "keyboard+wheel"),
                         video=not args.no_video,
                         render_scale=_render_scale(args.render_scale, w),
                         foxglove=args.foxglove)
    snap = run_server(scene, opts)
    print(json.dumps({k: snap[k] for k in ("frames_received", "frames_displayed", "drops",
                                           "rejects", "render_fps")}))
    return 0
