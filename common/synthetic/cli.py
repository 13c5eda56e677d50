"""``relief synth``: write a synthetic ground-truth dataset of a scene to a folder.

For every frame and camera pair it renders the rectified stereo pair with exact ground
truth (common.synthetic.groundtruth) and writes::

    DIR/calibration.json                  every pair's cameras, rectification and range
    DIR/<pair>/NNNN_left.png, _right.png  rectified color (BGR PNG)
    DIR/<pair>/NNNN_disparity.npy         float32 px, x_right = x_left - d, NaN = no object
    DIR/<pair>/NNNN_depth_mm.npy          float32 rectified-left z in mm, NaN = no object
    DIR/<pair>/NNNN_silhouette.png        255 = object
    DIR/<pair>/NNNN_occluded.png          255 = object pixel hidden from the right camera

The walker moves at the scene's frame rate, so consecutive frames form a dynamic stream.
``--look NAME`` dresses it in a named look (common.synthetic.looks; seen through the DV
camera model unless ``--camera ideal``), ``--camera`` picks ideal | dv | dv_progressive.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from common.cliargs import parse_size, summary
from common.errors import ConfigError
from common.scene import default_scene_path, load_scene
from common.synthetic import HARD_CASES
from common.synthetic.dvcamera import CAMERAS
from common.synthetic.groundtruth import stereo_sample
from common.synthetic.looks import LOOKS


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief synth", description=summary(__doc__))
    parser.add_argument("--scene", default=str(default_scene_path()),
                        help="scene TOML (default: the built-in 4-pair synthetic scene)")
    parser.add_argument("--frames", type=int, default=4, help="number of frames (default 4)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--size", type=parse_size, default=None, help="WxH (default: scene's)")
    parser.add_argument("--hard-case", choices=HARD_CASES, default=None,
                        help="render one of the hard cases")
    parser.add_argument("--pairs", default=None, help="comma-separated pair names (default all)")
    parser.add_argument("--no-noise", action="store_true", help="exact images, no sensor noise")
    parser.add_argument("--look", choices=list(LOOKS), default=None,
                        help="a named studio look (default: the original camouflage)")
    parser.add_argument("--camera", choices=CAMERAS, default=None,
                        help="camera model (default: dv with --look, else ideal)")
    args = parser.parse_args(list(argv))
    if args.frames < 1:
        raise ConfigError(f"must be at least 1, got {args.frames}", key="--frames")

    scene = load_scene(args.scene)
    names = [p.face for p in scene.pairs] if args.pairs is None else args.pairs.split(",")
    for n in names:
        scene.pair(n)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    calib: dict[str, object] = {"scene": scene.name, "scene_id": scene.scene_id,
                                "fps": scene.frames.fps, "look": args.look,
                                "camera": args.camera or ("dv" if args.look else "ideal"),
                                "pairs": {}}
    t0 = time.perf_counter()
    with tqdm(total=args.frames * len(names), desc="synth", unit="pair-frame") as bar:
        for i in range(args.frames):
            time_s = i / scene.frames.fps
            for name in names:
                s = stereo_sample(scene, name, time_s, size=args.size, hard_case=args.hard_case,
                                  seed=scene.seed, noise=not args.no_noise, look=args.look,
                                  camera=args.camera)
                d = out / name
                d.mkdir(exist_ok=True)
                stem = f"{i:04d}"
                for suffix, img in (("left", s.left), ("right", s.right)):
                    if img.dtype != np.uint8:   # float hard cases (NaN/inf) keep their values
                        np.save(d / f"{stem}_{suffix}.npy", img)
                    else:
                        cv2.imwrite(str(d / f"{stem}_{suffix}.png"), img)
                np.save(d / f"{stem}_disparity.npy", s.disparity_gt)
                np.save(d / f"{stem}_depth_mm.npy", s.depth_mm)
                cv2.imwrite(str(d / f"{stem}_silhouette.png"), s.silhouette.astype(np.uint8) * 255)
                cv2.imwrite(str(d / f"{stem}_occluded.png"), s.occluded.astype(np.uint8) * 255)
                if name not in calib["pairs"]:  # type: ignore[operator]
                    calib["pairs"][name] = {  # type: ignore[index]
                        "calibration_id": s.rig.calibration_id,
                        "left": s.rig.left.to_dict(), "right": s.rig.right.to_dict(),
                        "rect_left": s.rig.rect_left.to_dict(),
                        "rect_right": s.rig.rect_right.to_dict(),
                        "baseline_m": s.rig.baseline_m,
                        "disparity_offset_px": s.rig.disparity_offset_px,
                        "min_disparity": s.min_disparity, "max_disparity": s.max_disparity,
                        "box_roi_px": s.rig.box_roi_px()}
                bar.update(1)
    (out / "calibration.json").write_text(json.dumps(calib, indent=2))
    dt = time.perf_counter() - t0
    print(f"wrote {args.frames} frames x {len(names)} pairs to {out} "
          f"({dt / max(1, args.frames):.2f} s per frame)")
    return 0
