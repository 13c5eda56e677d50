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
import json
import logging
import signal
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.cli import parse_size
from common.errors import ConfigError, ReliefError
from common.geometry import StereoRig
from common.scene import SceneConfig, load_scene
from render_server.dual_buffer import DualBuffer, FrameSet
from render_server.ingest import IngestConfig, IngestedFrame, ZmqFrameReceiver
from render_server.render import FaceTexture, ReliefRenderer
from render_server.stats import ServerStats
from render_server.trigger import TriggerClock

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


class ServerServices:
    """The asyncio side (trigger clock + ingest) on its own thread; start/stop pair."""

    def __init__(self, scene: SceneConfig, opts: ServerOptions, buffer: DualBuffer,
                 stats: ServerStats) -> None:
        self.scene = scene
        self.opts = opts
        self.buffer = buffer
        self.stats = stats
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="server-loop",
                                        daemon=True)
        self.receiver = ZmqFrameReceiver(IngestConfig(bind=opts.bind), stats, self._on_frame)
        self.clock = TriggerClock(scene.server.trigger_address, scene.frames.fps) \
            if opts.trigger else None
        self.started = threading.Event()

    def _on_frame(self, frame: IngestedFrame) -> None:
        if not self.buffer.put(frame.pair, frame.trigger_index, frame, frame.capture_ns):
            self.stats.dropped(frame.pair, "late")

    async def _start(self) -> None:
        await self.receiver.start()
        if self.clock is not None:
            await self.clock.start()

    async def _stop(self) -> None:
        if self.clock is not None:
            await self.clock.stop()
        await self.receiver.stop()

    def start(self) -> None:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(10)
        log.info("server listening on %s (trigger ticks on %s)", self.receiver.bound_endpoint,
                 self.scene.server.trigger_address if self.clock else "off")

    def stop(self) -> None:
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
        if key not in self._rigs:
            self._rigs[key] = StereoRig.from_pair(self.scene.pair(pair), self.scene,
                                                  size=(width, height))
        return self._rigs[key]

    def face(self, frame: IngestedFrame) -> FaceTexture:
        img = frame.image
        h, w = img.mask.shape
        rig = self.rig(frame.pair, w, h)
        height = np.where(np.isfinite(img.height01), img.height01, np.nan).astype(np.float32)
        return FaceTexture(camera=rig.rect_left, colour=img.bgr, alpha=img.mask,
                           height01=height, face=frame.pair, box=self.scene.box)


def draw_hud(rgb: np.ndarray, fs: FrameSet | None, stats: ServerStats, fps: float) -> None:
    """Overlay fps, per-pair latency / drops and sync state (in place, RGB uint8)."""
    snap = stats.snapshot()
    lines = [f"{fps:5.1f} fps  sets {snap['frame_sets_displayed']}  rejects {snap['rejects']}"]
    for name, p in snap["pairs"].items():
        lat = p["latency_ms"]["p50"]
        state = "ok"
        if fs is not None and name in fs.stale:
            state = "STALE"
        elif fs is not None and name in fs.missing:
            state = "missing"
        lat_txt = "   -  " if lat is None else f"{lat:5.1f}"
        lines.append(f"{name:>5} {lat_txt} ms  drop {p['dropped_late'] + p['dropped_superseded']}"
                     f"  {state}")
    if fs is not None:
        lines.append(f"trigger {fs.trigger_index}" + ("  (deadline)" if fs.by_deadline else ""))
    scale = max(0.35, rgb.shape[0] / 1000)
    for i, text in enumerate(lines):
        y = int(18 * scale / 0.5 * (i + 1))
        cv2.putText(rgb, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(rgb, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 160), 1,
                    cv2.LINE_AA)


def run_server(scene: SceneConfig, opts: ServerOptions) -> dict[str, object]:
    """Run until ``frames`` sets were displayed, ``duration_s`` passed, or interrupted."""
    import moderngl

    from render_server.input.scripted import ScriptedPath, ScriptedPathConfig
    from render_server.render import offscreen_target

    pairs = [p.face for p in scene.pairs]
    stats = ServerStats(pairs)
    buffer = DualBuffer(pairs, scene.server.swap_deadline_ms / 1e3)
    services = ServerServices(scene, opts, buffer, stats)
    faces = FaceCache(scene)
    if opts.out is not None:
        opts.out.mkdir(parents=True, exist_ok=True)

    if not opts.headless:
        raise ReliefError("the window viewer is not wired in yet: run with --headless")
    ctx = moderngl.create_standalone_context(backend="egl")
    fbo = offscreen_target(ctx, opts.width, opts.height)
    renderer = ReliefRenderer(ctx, opts.width, opts.height, scene.box,
                              background=scene.background.plate_bgr)
    path = ScriptedPath(ScriptedPathConfig(azimuth_speed_deg_s=opts.orbit_deg_per_s,
                                           elevation_deg=10.0, radius_m=4.0, fov_deg=45.0),
                        target_m=scene.box.centre_m)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())

    services.start()
    t_start = time.monotonic()
    seq = -1
    shown: dict[str, int] = {}
    sets_displayed = 0
    saved = 0
    have_faces = False
    period = 1.0 / opts.display_fps
    fps_ema = 0.0
    last_t = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            if opts.duration_s is not None and now - t_start >= opts.duration_s:
                break
            if opts.frames is not None and sets_displayed >= opts.frames:
                break
            fs = buffer.wait_newer(seq, timeout_s=period)
            new_set = fs is not None
            if fs is None:
                fs = buffer.front()
            newly: list[tuple[str, int]] = []
            if new_set and fs is not None:
                seq = fs.sequence
                for name, pf in fs.frames.items():
                    if shown.get(name) != pf.trigger_index:
                        renderer.update_face(faces.face(pf.payload))
                        shown[name] = pf.trigger_index
                        if name not in fs.stale:
                            newly.append((name, pf.capture_ns))
                have_faces = True
            t0 = time.perf_counter()
            fbo.use()
            view = path.camera_at(now - t_start, opts.width, opts.height)
            if have_faces:
                renderer.render(view)
            else:
                ctx.clear(*(c / 255 for c in scene.background.plate_bgr[::-1]), 1.0)
            rgb = renderer.read_rgb(fbo)
            display_ns = time.time_ns()
            render_ms = (time.perf_counter() - t0) * 1e3
            stats.rendered(render_ms, new_set)
            for name, cap_ns in newly:
                stats.displayed(name, cap_ns, display_ns, stale=False)
            if new_set and fs is not None:
                for name in fs.stale:
                    stats.displayed(name, 0, display_ns, stale=True)
                sets_displayed += 1
            dt = now - last_t
            last_t = now
            if dt > 0:
                fps_ema = 1 / dt if fps_ema == 0 else 0.9 * fps_ema + 0.1 / dt
            if opts.out is not None and new_set and sets_displayed % opts.save_every == 0:
                draw_hud(rgb, fs, stats, fps_ema)
                cv2.imwrite(str(opts.out / f"frame_{saved:05d}.png"),
                            cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                saved += 1
    finally:
        services.stop()
        renderer.release()
        ctx.release()
    snap = stats.snapshot()
    snap["dual_buffer"] = buffer.stats.as_dict()
    snap["frames_saved"] = saved
    snap["frame_sets"] = sets_displayed
    snap["client_stats"] = services.receiver.client_stats
    if opts.out is not None:
        (opts.out / "stats.json").write_text(json.dumps(snap, indent=2))
        (opts.out / "timeline.json").write_text(json.dumps(stats.timelines()))
    return snap


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief server", description=__doc__.split("\n")[0])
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
    args = parser.parse_args(list(argv))
    scene = load_scene(args.scene)
    if args.out is None and args.headless:
        raise ConfigError("--headless needs --out DIR for frames and stats.json", key="--out")
    w, h = parse_size(args.size)
    opts = ServerOptions(bind=args.bind or scene.server.address, headless=args.headless,
                         out=Path(args.out) if args.out else None, frames=args.frames,
                         duration_s=args.duration, width=w, height=h,
                         display_fps=args.display_fps, save_every=max(1, args.save_every),
                         orbit_deg_per_s=args.orbit_deg_per_s, trigger=not args.no_trigger)
    snap = run_server(scene, opts)
    print(json.dumps({k: snap[k] for k in ("frames_received", "frames_displayed", "drops",
                                           "rejects", "render_fps")}))
    return 0
