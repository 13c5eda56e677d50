"""``relief client``: the capture client of one camera pair (one process per pair).

capture (two sources) -> trigger sync (pairer + gate) -> PairProcessor on worker threads
(rectify, matte, stereo, post-process, relief, encode) -> ZeroMQ PUSH to the server. The
client only knows the server's address (from the scene, or ``--server`` e.g. a network
simulator in between); it sends a hello on start and its counters every second, and on
SIGTERM / SIGINT / end of the sources it drains what is in flight and exits 0. A server that
refuses the client (its key, the server key, plain against CURVE) ends it with one line
naming the key files and exit status 2; so does a ``--record`` that failed, after the live
stream went on to the end. This module
is the composition root (options, signals, the stats file); the client itself is
``capture_client.client``, which ``relief record`` runs too.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from capture_client.client import CaptureClient, ClientOptions
from common.cliargs import parse_size, summary
from common.errors import RecordingError
from common.scene import SceneConfig, load_scene


async def _main_async(scene: SceneConfig, face: str,
                      opts: ClientOptions) -> tuple[CaptureClient, dict[str, Any]]:
    client = CaptureClient(scene, face, opts)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, client.stop)
        except (NotImplementedError, RuntimeError):  # not the main thread
            pass
    return client, await client.run()


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief client", description=summary(__doc__))
    parser.add_argument("--scene", required=True, help="scene TOML")
    parser.add_argument("--pair", required=True, help="which camera pair (box face) this is")
    parser.add_argument("--server", default=None,
                        help="server (or network simulator) address; default: the scene's")
    parser.add_argument("--frames", type=int, default=None, help="stop after N frames")
    parser.add_argument("--size", type=parse_size, default=None,
                        help="synthetic sources: render at WxH instead of the scene's size")
    parser.add_argument("--preset", default=None, help="stereo preset (default: the pair's)")
    parser.add_argument("--workers", type=int, default=2, help="pairs processed in parallel")
    parser.add_argument("--stereo-threads", type=int, default=1,
                        help="threads each pair's matcher splits its rows over")
    parser.add_argument("--record", default=None, help="also record the stream to this file")
    parser.add_argument("--stats", default=None, help="write the client's counters here")
    parser.add_argument("--cache-dir", default=None,
                        help="synthetic sources: where rendered cycles are cached")
    parser.add_argument("--synthetic-frames", type=int, default=50,
                        help="synthetic sources: frames in the rendered walking loop")
    args = parser.parse_args(list(argv))
    scene = load_scene(args.scene)
    pair = scene.pair(args.pair)
    preset = args.preset or pair.stereo_preset   # "default" is the stereo core's default
    from capture_client.sources.synthetic import default_cache_dir
    opts = ClientOptions(server=args.server or scene.server.address, frames=args.frames,
                         size=args.size, preset=preset, workers=max(1, args.workers),
                         stereo_threads=max(1, args.stereo_threads),
                         record=Path(args.record) if args.record else None,
                         stats_out=Path(args.stats) if args.stats else None,
                         cache_dir=Path(args.cache_dir) if args.cache_dir else default_cache_dir(),
                         synthetic_frames=args.synthetic_frames)
    client, result = asyncio.run(_main_async(scene, args.pair, opts))
    rejection = client.sender.rejection if client.sender is not None else None
    if rejection is not None:
        result["rejected"] = str(rejection)
    if opts.stats_out is not None:
        opts.stats_out.parent.mkdir(parents=True, exist_ok=True)
        opts.stats_out.write_text(json.dumps(result, indent=2, default=str))
    keys = ("pair", "processed", "sent", "dropped_busy", "record_failed", "rejected")
    print(json.dumps({k: result[k] for k in keys if k in result}))
    if rejection is not None:
        raise rejection          # one line naming the key files, exit status 2
    if result.get("record_failed"):
        # the stream went on; the exit status says the recording did not
        raise RecordingError(f"{result['record_error']} (live streaming went on: "
                             f"{result['frames_sent']} frames sent)")
    return 0
