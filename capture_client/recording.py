"""``relief record``: write a pair's stream to a recording file, exactly as it goes on the wire.

Two ways to fill a recording:

- ``--depth estimated`` (default): the real client pipeline (sources -> sync -> rectify ->
  matte -> stereo -> relief -> encode) runs on its own clock and every frame message is
  appended to the file instead of (or, with ``--server``, as well as) being sent;
- ``--depth gt``: for benchmarks of the network and the server, the synthetic scene's
  exact relief is encoded directly (no stereo), so a small machine can record five
  720x576 pairs quickly. Records are stamped at the scene's frame period.

The file format is ``common.recording`` (length-prefixed, CRC-checked wire messages); a
recording cut anywhere still replays every complete record.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common import wire
from common.cli import parse_size, summary
from common.errors import ConfigError
from common.geometry import StereoRig
from common.groundtruth import walker_for
from common.recording import RecordingWriter
from common.scene import SceneConfig, load_scene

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
        calibration_id=rig.calibration_id, bgr=view.colour, mask=sil, height01=height,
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
    parser.add_argument("--frames", type=int, default=50, help="frames to record (default 50)")
    parser.add_argument("--depth", choices=("estimated", "gt"), default="estimated",
                        help="stereo pipeline (estimated) or synthetic ground truth (gt)")
    parser.add_argument("--size", type=parse_size, default=None,
                        help="synthetic sources: frame size WxH (default: the scene's)")
    parser.add_argument("--server", default=None, help="also stream to this server")
    parser.add_argument("--preset", default="fast", help="stereo preset (estimated depth)")
    args = parser.parse_args(list(argv))
    if args.frames < 1:
        raise ConfigError(f"must be at least 1, got {args.frames}", key="--frames")
    scene = load_scene(args.scene)
    scene.pair(args.pair)
    out = Path(args.out)
    if args.depth == "gt":
        n = record_ground_truth(scene, args.pair, out, args.frames, size=args.size)
        print(f"recorded {args.frames} ground-truth frames of '{args.pair}' to {out} "
              f"({n / 1e6:.1f} MB)")
        return 0
    from capture_client.main import CaptureClient, ClientOptions
    from capture_client.sources.synthetic import default_cache_dir
    opts = ClientOptions(server=args.server, frames=args.frames, size=args.size,
                         preset=args.preset, workers=1, record=out, stats_out=None,
                         cache_dir=default_cache_dir(), synthetic_frames=min(args.frames, 50),
                         local_clock=args.server is None)
    result = asyncio.run(CaptureClient(scene, args.pair, opts).run())
    print(f"recorded {result['processed']} frames of '{args.pair}' to {out}")
    return 0
