"""``relief record``: write a pair's stream to a recording file, exactly as it goes on the wire.

Two ways to fill a recording:

- ``--depth estimated`` (default): the real client (``capture_client.client.CaptureClient``:
  sources -> sync -> rectify -> matte -> stereo -> relief -> encode, on its workers) runs in
  real time on its own clock and every frame message is appended to the file instead of
  (or, with ``--server``, as well as) being sent. Each frame keeps its real capture instant
  and the instant it was encoded for sending, so a replay keeps the capture -> send interval
  (latency from the capture instant); frames the client lost (camera, busy, stale) are
  missing from the file, and its final counters are appended as a ClientStats record so a
  replay can say where they went. The client warms up first (a short run recorded nowhere),
  so the recording does not hold its start-up;
- ``--depth gt``: for benchmarks of the network and the server alone, the synthetic scene's
  exact relief is encoded directly (no stereo), so a small machine can record five
  720x576 pairs quickly. Records are stamped at the scene's frame period with send =
  capture: a replay of it measures send -> display, and says so.

The file format is ``common.protocol.recording`` (length-prefixed, CRC-checked wire messages); a
recording cut anywhere still replays every complete record.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from capture_client.offline import OfflineSummary, run_client
from capture_client.sources.base import SourceUri
from common.cliargs import parse_size, summary
from common.errors import ConfigError
from common.geometry import StereoRig
from common.protocol import wire
from common.protocol.recording import RecordingWriter
from common.scene import SceneConfig, load_scene
from common.synthetic.groundtruth import walker_for

log = logging.getLogger(__name__)


def ground_truth_packet(scene: SceneConfig, rig: StereoRig, index: int, capture_ns: int,
                        quality: int = 90) -> wire.FramePacket:
    """The frame message a perfect client would send for frame ``index`` of the walker."""
    walker = walker_for(scene)
    view = walker.render(rig.rect_left, index / scene.frames.fps)
    sil = np.asarray(view.silhouette, bool)
    height = rig.points_to_height(np.asarray(view.points_m))
    height[~sil] = np.nan
    return wire.FramePacket.from_images(
        pair=rig.face, trigger_index=index, capture_ns=capture_ns, send_ns=capture_ns,
        calibration_id=rig.calibration_id, bgr=view.color, mask=sil, height01=height,
        quality=quality)


def record_ground_truth(scene: SceneConfig, face: str, out: Path, frames: int, *,
                        size: tuple[int, int] | None = None, progress: bool = True) -> int:
    """Record ``frames`` ground-truth frames of pair ``face``; returns bytes written."""
    rig = StereoRig.from_pair(scene.pair(face), scene, size=size)
    period_ns = int(round(1e9 / scene.frames.fps))
    out.parent.mkdir(parents=True, exist_ok=True)
    with RecordingWriter(out, scene=scene.name, pairs=[face], overwrite=True,
                         extra={"depth": "gt", "fps": scene.frames.fps,
                                "width": rig.left.width, "height": rig.left.height}) as w:
        for i in tqdm(range(frames), desc=f"record {face}", unit="frame", disable=not progress):
            t_ns = i * period_ns
            w.write(ground_truth_packet(scene, rig, i, t_ns).serialize(), timestamp_ns=t_ns)
        return w.bytes_written


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief record", description=summary(__doc__))
    parser.add_argument("--scene", required=True, help="scene TOML")
    parser.add_argument("--pair", required=True, help="camera pair (box face)")
    parser.add_argument("--out", required=True, help="recording file to write")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames to record (default: every frame of a file source, 50 "
                             "from synthetic cameras)")
    parser.add_argument("--depth", choices=("estimated", "gt"), default="estimated",
                        help="stereo pipeline (estimated) or synthetic ground truth (gt)")
    parser.add_argument("--size", type=parse_size, default=None,
                        help="synthetic sources: frame size WxH (default: the scene's)")
    parser.add_argument("--server", default=None, help="also stream to this server")
    parser.add_argument("--preset", default=None,
                        help="stereo preset (estimated depth; default: the pair's, as the client)")
    parser.add_argument("--workers", type=int, default=2,
                        help="estimated depth: pairs processed in parallel (the client's default)")
    parser.add_argument("--stereo-threads", type=int, default=1)
    parser.add_argument("--cache-dir", default=None,
                        help="synthetic sources: where rendered cycles are cached")
    parser.add_argument("--synthetic-frames", type=int, default=None,
                        help="synthetic sources: frames in the walking loop (default: up to 50)")
    parser.add_argument("--raw", default=None,
                        help="also write every synchronised camera pair, as it came, into this "
                             "raw take folder (relief process re-processes it)")
    args = parser.parse_args(list(argv))
    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"must be at least 1, got {args.frames}", key="--frames")
    scene = load_scene(args.scene)
    pair = scene.pair(args.pair)
    out = Path(args.out)
    synthetic = all(SourceUri.parse(u).scheme == "synthetic" for u in (pair.left, pair.right))
    frames = args.frames if args.frames is not None or not synthetic else 50
    if args.depth == "gt":
        n = record_ground_truth(scene, args.pair, out, frames or 50, size=args.size)
        print(f"recorded {frames or 50} ground-truth frames of '{args.pair}' to {out} "
              f"({n / 1e6:.1f} MB)")
        return 0
    result = record_pipeline(scene, args.pair, out, frames, size=args.size,
                             preset=args.preset, workers=args.workers,
                             stereo_threads=args.stereo_threads, server=args.server,
                             cache_dir=Path(args.cache_dir) if args.cache_dir else None,
                             synthetic_frames=args.synthetic_frames,
                             raw=Path(args.raw) if args.raw else None,
                             warmup_frames=12 if synthetic else 0, progress=True)
    report = OfflineSummary.from_result(result, out)
    print(f"relief record: {report.line()}")
    if args.raw:
        print(f"relief record: raw take {args.raw}: {result.get('raw_frames', 0)} camera pairs "
              f"written, {result.get('raw_dropped', 0)} lost")
    return report.exit_status


def record_pipeline(scene: SceneConfig, face: str, out: Path, frames: int | None, *,
                    size: tuple[int, int] | None = None, preset: str | None = None,
                    workers: int = 2, stereo_threads: int = 1, server: str | None = None,
                    cache_dir: Path | None = None, synthetic_frames: int | None = None,
                    warmup_frames: int = 12, raw: Path | None = None,
                    progress: bool = False) -> dict[str, Any]:
    """Record ``frames`` camera pairs of ``face`` (None: every pair its sources hold) through
    the real client (``capture_client.offline.run_client``); its final counters are appended
    to the recording (a ClientStats record) and returned.

    A short run of ``warmup_frames`` goes first in the same process, recorded nowhere: the
    stereo kernels compile on a client's first frames (over a second here), and a recording
    of live (synthetic) cameras should show the client at work, as a studio's clients are
    after their first seconds. Sources that can wait need none (nothing is lost meanwhile)."""
    import tempfile
    kwargs: dict[str, Any] = dict(preset=preset, workers=workers, stereo_threads=stereo_threads,
                                  size=size, cache_dir=cache_dir,
                                  synthetic_frames=synthetic_frames)
    if warmup_frames > 0:
        with tempfile.TemporaryDirectory() as tmp:
            run_client(scene, face, Path(tmp) / "warmup.relrec", frames=warmup_frames,
                       progress=False, **kwargs)
    return run_client(scene, face, out, frames=frames, server=server, raw=raw,
                      progress=progress, **kwargs)
