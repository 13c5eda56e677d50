"""``relief demo``: the whole system on one machine, no hardware, one command.

Starts the render server, the network simulator (``--net``) and one real capture-client
process per synthetic camera pair; each client renders the walker in one of the studio's
looks (``--look``, default plain tee, jeans, skin and short hair under soft light, through
the DV camera model) through its two cameras, rectifies, mattes, matches and streams; the
server assembles frame sets and renders the novel view on a scripted orbit — in a window
when a display exists, otherwise headless into ``--out`` (PNG frames, a video and
``stats.json``). Nothing is saved or counted before every pair has delivered its first
frame (the server's start gate). It stops after ``--frames`` displayed frame sets (or
``--duration`` seconds) and says how it went: frame sets, every lost frame by the place it
was lost (``common.losses``; ``drops`` is their sum), latency, how many saved frames show
no object, the exit status of every process, where the video and the stats are, and last
what the view showed and how to steer it (the window's title names the look, its HUD the
controls). It fails (status 1) when a process did not exit 0.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.app.launch import ProcessGroup, free_port, write_run_scene
from common.cliargs import parse_size
from common.cliargs import summary as cli_summary
from common.errors import ConfigError
from common.losses import (
    attribute,
    client_losses,
    drops,
    link_dropped,
    server_losses,
    total,
)
from common.scene import PairConfig, SceneConfig, load_scene
from common.synthetic.looks import LOOKS

#: the look a first run shows: plain fabric, skin and hair, as people come to a studio
DEMO_LOOK = "tee_jeans"
STEERING = ("in the window: left/right arrows (or a USB wheel) orbit, up/down raise, "
            "PgUp/PgDn zoom, R resets, H hides the HUD")


def dress(scene_path: Path, look: str) -> SceneConfig:
    """The run scene with every synthetic camera in ``look``, named for the window title."""
    text = re.sub(r'"(synthetic://[a-z]+/(?:left|right))"', rf'"\1?look={look}"',
                  scene_path.read_text())
    text = re.sub(r'^name = ".*"$', f'name = "demo: the walker in {look}"', text, count=1,
                  flags=re.M)
    scene_path.write_text(text)
    return load_scene(scene_path)


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief demo", description=cli_summary(__doc__))
    parser.add_argument("--pairs", type=int, default=4, help="camera pairs (1-5, default 4)")
    parser.add_argument("--fps", type=float, default=10.0,
                        help="capture rate (default 10: four live pairs on a 2-core machine)")
    parser.add_argument("--size", default="256x256", help="camera frame size (default 256x256)")
    parser.add_argument("--view-size", default="720x576", help="rendered view size")
    parser.add_argument("--headless", action="store_true", help="no window even with a display")
    parser.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    parser.add_argument("--frames", type=int, default=100,
                        help="stop after this many displayed frame sets (default 100)")
    parser.add_argument("--duration", type=float, default=None, help="or after seconds")
    parser.add_argument("--net", default=None,
                        help="simulated network, e.g. 'rate=100mbit,delay=5ms,jitter=2ms'")
    parser.add_argument("--loop-frames", type=int, default=30,
                        help="frames in each client's rendered walking loop (default 30)")
    parser.add_argument("--preset", default="fast", help="stereo preset of the clients")
    parser.add_argument("--look", choices=list(LOOKS), default=DEMO_LOOK,
                        help=f"what the walker wears (common.synthetic.looks; default "
                             f"{DEMO_LOOK}: {LOOKS[DEMO_LOOK].description})")
    parser.add_argument("--timeout", type=float, default=600.0,
                        help="give up after this many seconds (default 600)")
    args = parser.parse_args(list(argv))
    size = parse_size(args.size)
    view = parse_size(args.view_size)
    if args.frames < 1:
        raise ConfigError(f"must be at least 1, got {args.frames}", key="--frames")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    headless = args.headless or not os.environ.get("DISPLAY")

    server_port, trigger_port = free_port(), free_port()
    scene_path = out / "scene.toml"
    # the catch-up bound skips frame sets older than it when a newer one waits; at the demo's
    # rate a host hiccup of one period would cost a set, so it gets three periods
    scene = write_run_scene(scene_path, pairs=args.pairs, fps=args.fps, size=size,
                            server_port=server_port, trigger_port=trigger_port,
                            catch_up_ms=max(100.0, 3000.0 / args.fps))
    scene = dress(scene_path, args.look)
    group = ProcessGroup(out / "logs")
    server_args = ["server", "--scene", str(scene_path), "--out", str(out / "server"),
                   "--frames", str(args.frames), "--size", f"{view[0]}x{view[1]}",
                   "--save-every", "1"]
    if headless:
        server_args.append("--headless")
    if args.duration is not None:
        server_args += ["--duration", str(args.duration)]
    group.start("server", *server_args)
    client_target = scene.server.address
    if args.net:
        proxy_port = free_port()
        client_target = f"tcp://127.0.0.1:{proxy_port}"
        group.start("netsim", "netsim", "--listen", client_target, "--forward",
                    scene.server.address, "--net", args.net, "--stats",
                    str(out / "netsim.json"))
    cache = out / "cache"
    for p in scene.pairs:
        group.start(f"client-{p.face}", "client", "--scene", str(scene_path), "--pair", p.face,
                    "--server", client_target, "--preset", args.preset,
                    "--stats", str(out / "clients" / f"{p.face}.json"),
                    "--synthetic-frames", str(args.loop_frames), "--cache-dir", str(cache))
    print(f"relief demo: {len(scene.pairs)} pairs at {size[0]}x{size[1]} {args.fps:g} fps, "
          f"view {view[0]}x{view[1]}, {'headless into ' + str(out) if headless else 'window'}"
          f"{', net ' + args.net if args.net else ''}", flush=True)
    t0 = time.monotonic()
    rc = None
    try:
        while rc is None and time.monotonic() - t0 < args.timeout:
            rc = group.wait("server", 1.0)
            for name, proc in group.procs.items():
                if name.startswith("client") and proc.poll() not in (None, 0):
                    print(f"relief demo: {name} exited with {proc.returncode}:\n"
                          f"{group.tail(name)}", file=sys.stderr)
                    group.stop()
                    return 1
    finally:
        codes = group.stop()
    if rc is None:
        print(f"relief demo: the server did not finish within {args.timeout:g} s:\n"
              f"{group.tail('server')}", file=sys.stderr)
        return 1
    if rc != 0:
        print(f"relief demo: the server failed ({rc}):\n{group.tail('server')}", file=sys.stderr)
        return 1
    stats_path = out / "server" / "stats.json"
    stats = json.loads(stats_path.read_text())
    summary = _summary(stats, scene.pairs, out, codes, time.monotonic() - t0,
                       scene.background.plate_bgr)
    (out / "stats.json").write_text(json.dumps({"summary": summary, "server": stats},
                                               indent=2))
    print(json.dumps(summary, indent=2))
    video = stats.get("viewer", {}).get("video")
    print(f"relief demo: {summary['frame_sets']} frame sets, {summary['drops']} drops, latency "
          f"p95 {summary['latency_ms_p95'] or 0:.0f} ms; video {video or '(none)'}, frames "
          f"{out / 'server' / 'frames'}, stats {out / 'stats.json'}")
    failed = {k: v for k, v in codes.items() if v != 0}
    if failed:
        print(f"relief demo: process(es) did not exit cleanly: {failed}", file=sys.stderr)
        return 1
    missing = [p.face for p in scene.pairs
               if stats.get("pairs", {}).get(p.face, {}).get("displayed", 0) == 0]
    if missing:
        print(f"relief demo: no frame of pair(s) {', '.join(missing)} was displayed",
              file=sys.stderr)
        return 1
    print(f"relief demo: you saw a person walking in the box ({LOOKS[args.look].description})"
          f", captured by {len(scene.pairs)} stereo pairs and rendered from a virtual camera "
          f"orbiting it; "
          + ("headless, the orbit was scripted: run without --headless on a display to "
             "steer (" + STEERING.removeprefix("in the window: ") + ")" if headless
             else STEERING), flush=True)
    return 0


def _summary(stats: dict[str, Any], pairs: Sequence[PairConfig], out: Path,
             codes: dict[str, int], seconds: float, plate_bgr: tuple[int, int, int]
             ) -> dict[str, Any]:
    """The run in a few figures: sets, every loss by place (``drops`` their sum), latency,
    and how many saved frames show no person."""
    at_start = stats.get("client_stats_at_start", {})
    at_end = stats.get("client_stats", {})
    net: dict[str, int] = {}
    if (out / "netsim.json").exists():
        n = json.loads((out / "netsim.json").read_text())
        net = {"network": link_dropped(n.get("link", {})) + int(n.get("dropped_forward", 0))}
    # the frames lost before the server, exactly (trigger gaps), where the counters say
    upstream = [attribute(stats["pairs"].get(p.face, {}).get("upstream_gaps", 0),
                          client_losses(at_end.get(p.face, {}), at_start.get(p.face)), net)
                for p in pairs]
    losses = total(server_losses(stats), *upstream)
    frames = sorted((out / "server" / "frames").glob("frame_*.png"))
    empty = [f.name for f in frames if not shows_object(f, plate_bgr)]
    return {"pairs": len(pairs), "frame_sets": stats.get("frame_sets"),
            "frames_received": stats["frames_received"],
            "frames_displayed": stats["frames_displayed"],
            "frames_before_start": stats.get("frames_before_start"),
            "frames_after_end": stats.get("frames_after_end"),
            "drops": drops(losses), "losses": losses, "rejects": stats["rejects"],
            "latency_ms_p50": stats["latency_ms"]["p50"],
            "latency_ms_p95": stats["latency_ms"]["p95"], "render_fps": stats["render_fps"],
            "displayed_per_pair": {k: v["displayed"] for k, v in stats.get("pairs", {}).items()},
            "saved_frames": len(frames), "saved_frames_without_object": len(empty),
            "first_empty_frames": empty[:5],
            "exit_codes": codes, "seconds": round(seconds, 1)}


def shows_object(png: Path, plate_bgr: tuple[int, int, int], *, min_share: float = 0.002,
                 tolerance: int = 30) -> bool:
    """Whether a saved frame shows anything but the plate: at least ``min_share`` of the
    pixels outside the HUD corner (top-left quarter) differ from the plate color."""
    import cv2
    import numpy as np
    img = cv2.imread(str(png), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError("cannot read a saved frame", file=str(png))
    h, w = img.shape[:2]
    differs = (np.abs(img.astype(np.int16) - np.asarray(plate_bgr, np.int16)) > tolerance
               ).any(axis=2)
    differs[: h // 4, : w // 2] = False
    return bool(differs.mean() >= min_share)
