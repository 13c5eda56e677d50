"""``relief server``: the central render server — ingest, dual buffer, relief view, stats.

Threads: an asyncio loop in a background thread runs the trigger clock (software trigger
ticks) and the ZeroMQ ingest (decoding on a worker pool) that fills the dual buffer; the
main thread owns the OpenGL context and draws the newest complete front frame set every
display frame from the virtual camera (wheel / keyboard / scripted orbit), in a glfw window
or headless into ``--out`` (PNG frames and ``stats.json``). Per-pair latency is capture ->
displayed: the moment the first rendered image that shows the frame is finished. While it
runs, ``stats.json`` is rewritten every ``--status-every`` seconds (atomically) and the log
says when a pair goes stale, comes back, or has not appeared ``--absent-after`` seconds
after the start (``render_server.stats.LiveStatus``).

This module is the composition root: the command line and the wiring of one run. The
services it builds live in ``render_server.services``, the display loop in
``render_server.render_loop``.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from common.cliargs import parse_size, summary
from common.errors import ConfigError, DiskFullError, RecordingError
from common.scene import SceneConfig, load_scene
from render_server.dual_buffer import DualBuffer
from render_server.render import GilFreeFinish, ReliefConfig, ReliefRenderer
from render_server.render_loop import RedrawPolicy, RenderLoop
from render_server.services import (
    FaceCache,
    ServerOptions,
    ServerServices,
    ViewControl,
    load_plate,
)
from render_server.stats import LiveStatus, LiveStatusConfig, ServerStats, write_json_atomic

log = logging.getLogger(__name__)

__all__ = ["ServerOptions", "main", "run_server"]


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
    loop = RenderLoop(buffer, renderer, viewer, stats, control,
                      RedrawPolicy(opts.display_fps, scene.frames.fps),
                      finish=GilFreeFinish(viewer.ctx), plate_bgr=scene.background.plate_bgr,
                      frames=opts.frames, duration_s=opts.duration_s, out=opts.out,
                      frame_bytes=3 * opts.width * opts.height, live=live,
                      interest=services.interest)
    def snapshot(final: bool = False) -> dict[str, object]:
        snap = stats.snapshot()
        snap["running"] = not final
        snap["dual_buffer"] = buffer.stats.as_dict()
        snap["frame_sets"] = loop.sets_displayed
        snap["client_stats"] = dict(services.receiver.client_stats)
        snap["client_stats_at_start"] = dict(at_start)
        if services.clock is not None:
            snap["trigger"] = {"late_ticks": services.clock.late_ticks,
                               "skipped_ticks": services.clock.skipped_ticks}
        return snap

    status = LiveStatus(stats, LiveStatusConfig(every_s=opts.status_every_s,
                                                stale_s=max(2.0, 10 / scene.frames.fps),
                                                absent_s=opts.absent_after_s),
                        snapshot=snapshot, out=opts.out,
                        hello=lambda: set(services.receiver.clients))
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        services.start()   # inside: a bind error still closes the viewer and the renderer
        if live is not None:
            live.start()
        status.start()
        loop.begin()
        loop.run(stop)
    finally:
        status.stop()
        services.stop()
        if live is not None:
            live.stop()
        control.close()
        renderer.release()
        viewer_stats = viewer.stats()
        viewer.close()
    snap = snapshot(final=True)
    snap["viewer"] = viewer_stats
    snap["status_writes"] = status.writes
    if live is not None:
        snap["foxglove"] = live.stats()
    if opts.out is not None:
        write_stats(opts.out, snap, stats)
    return snap


def write_stats(out: Path, snap: dict[str, object], stats: ServerStats) -> None:
    """``stats.json`` and ``timeline.json`` into ``--out``; a full disk is a DiskFullError."""
    try:
        write_json_atomic(out / "stats.json", snap)
        write_json_atomic(out / "timeline.json", stats.timelines(), indent=None)
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(str(out), option="--out") from None
        raise RecordingError(f"{out}: cannot write stats.json: {exc.strerror} (hint: "
                             f"give --out a writable folder)") from None


def _positive_s(value: float, option: str) -> float:
    if not value > 0:
        raise ConfigError(f"must be a positive number of seconds, got {value}", key=option)
    return value


def _decode_reduction(text: str) -> int | None:
    if text == "auto":
        return None
    if text not in ("1", "2", "4", "8"):
        raise ConfigError(f"must be 'auto', 1, 2, 4 or 8, got '{text}'", key="--decode-reduction")
    return int(text)


def _render_scale(text: str, width: int) -> float:
    if text == "auto":
        return 0.4 if width >= 640 else 1.0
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
                             "(auto: 0.4 for views 640 px wide or more: on llvmpipe 0.3x the "
                             "CPU of a full-size render, the 45 deg view within 1 dB of it "
                             "(relief bench e2e --render-pc); else 1)")
    parser.add_argument("--no-video", action="store_true",
                        help="headless: PNG frames only, no video file")
    parser.add_argument("--decode-reduction", default="auto",
                        help="decode frames at 1/N of their size, N in 1, 2, 4, 8 (auto: what "
                             "the view drawn at --render-scale needs); pairs the view sees "
                             "obliquely or not at all at 1/2N unless --uniform-decode")
    parser.add_argument("--uniform-decode", action="store_true",
                        help="decode every pair at --decode-reduction, whatever the view sees")
    parser.add_argument("--status-every", type=float, default=2.0, metavar="S",
                        help="with --out: rewrite stats.json every S seconds while running "
                             "(default 2)")
    parser.add_argument("--absent-after", type=float, default=10.0, metavar="S",
                        help="log each pair that has sent no frame S seconds after the start "
                             "(default 10)")
    parser.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None,
                        metavar="HOST:PORT",
                        help="also serve a live Foxglove WebSocket view (color, depth, fused "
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
                         decode_reduction=_decode_reduction(args.decode_reduction),
                         uniform_decode=args.uniform_decode,
                         foxglove=args.foxglove,
                         status_every_s=_positive_s(args.status_every, "--status-every"),
                         absent_after_s=_positive_s(args.absent_after, "--absent-after"))
    snap = run_server(scene, opts)
    print(json.dumps({k: snap[k] for k in ("frames_received", "frames_displayed", "drops",
                                           "rejects", "render_fps")}))
    return 0
