"""``relief depth``: disparity map of an already rectified image pair, written as .npy.

The command-line face of the stereo core for one pair of files (no calibration needed: the
images must already be rectified, epipolar lines = rows). One pair has no frame budget, so
the default preset is ``precise`` (whole frames at full resolution); ``--preset default``
gives what a client streams. Output: float32 (H, W) in
left-image coordinates, x_right = x_left - d, NaN where there is no estimate.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from common.errors import ConfigError, RecordingError

#: the preset of a single pair of files: full resolution on whole frames too (a pair of
#: files has no frame budget; README: its figures beside the real-time preset's)
OFFLINE_PRESET = "precise"


def _read(path: str, what: str) -> np.ndarray:
    """The image of option ``--what``; a ConfigError naming the file and the option when it
    is missing, cannot be decoded, or is not a grey / color image."""
    p = Path(path)
    key = f"--{what}"
    if not p.is_file():
        raise ConfigError(f"{what} image not found", file=str(p), key=key,
                          hint="give the path of a rectified image file")
    if p.suffix == ".npy":
        try:
            img = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise ConfigError(f"{what} image is not a readable .npy array ({exc})",
                              file=str(p), key=key,
                              hint="save it with numpy.save, without pickled objects") from None
    else:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ConfigError(f"{what} image cannot be decoded", file=str(p), key=key,
                              hint="use PNG / JPEG / TIFF / .npy")
    if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.dtype == np.bool_ \
            or not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise ConfigError(f"{what} image is not a grey or color image (shape "
                          f"{getattr(img, 'shape', None)}, dtype {getattr(img, 'dtype', None)})",
                          file=str(p), key=key,
                          hint="give an (H, W) or (H, W, 3) array of integer or float pixels")
    if img.dtype == np.uint16:
        img = (img / 257.0).astype(np.float32)
    return img


def main(argv: Sequence[str]) -> int:
    from capture_client.stereo.matcher import (
        DEFAULT_PRESET,
        PRESET_ALIASES,
        PRESETS,
        FilterBankMatcher,
    )
    from capture_client.stereo.postprocess import DisparityPostprocessor

    ap = argparse.ArgumentParser(prog="relief depth", description=__doc__.split("\n")[0])
    ap.add_argument("--left", required=True, help="rectified left image (PNG/JPEG/.npy)")
    ap.add_argument("--right", required=True, help="rectified right image")
    ap.add_argument("--min-disparity", type=int, required=True, help="inclusive, may be < 0")
    ap.add_argument("--max-disparity", type=int, required=True, help="inclusive")
    ap.add_argument("--out", required=True, help="output .npy (float32, NaN = no estimate)")
    ap.add_argument("--preset", default=OFFLINE_PRESET, choices=[*PRESETS, *PRESET_ALIASES],
                    help=f"speed/accuracy preset (default {OFFLINE_PRESET}: one pair has no "
                    f"frame budget; 'default' = {DEFAULT_PRESET}, the real-time preset the "
                    f"clients stream with)")
    ap.add_argument("--mask", help="optional silhouette image (non-zero = object)")
    ap.add_argument("--postprocess", action="store_true",
                    help="remove specks/spikes, fill holes, smooth inside the mask")
    ap.add_argument("--preview", help="optional color-mapped PNG of the disparity")
    args = ap.parse_args(list(argv))

    left = _read(args.left, "left")
    right = _read(args.right, "right")
    if left.shape[:2] != right.shape[:2]:
        raise ConfigError(f"left {left.shape[:2]} and right {right.shape[:2]} images differ "
                          "in size", file=args.right, key="--right",
                          hint="rectify both with the same maps")
    if args.min_disparity > args.max_disparity:
        raise ConfigError(f"--min-disparity {args.min_disparity} > --max-disparity "
                          f"{args.max_disparity}", key="--min-disparity",
                          hint="give the smaller disparity first (it may be negative)")
    mask = None
    if args.mask:
        m = _read(args.mask, "mask")
        mask = (m if m.ndim == 2 else m[..., 0]) > 0
        if mask.shape != left.shape[:2]:
            raise ConfigError(f"mask {mask.shape} does not match the images {left.shape[:2]}",
                              file=args.mask, key="--mask",
                              hint="give the silhouette of the left image, at its size")
    t0 = time.perf_counter()
    with FilterBankMatcher(args.preset) as matcher:
        disp = matcher.match(left, right, args.min_disparity, args.max_disparity, mask)
    if args.postprocess:
        disp = DisparityPostprocessor()(disp, mask).disparity
    ms = (time.perf_counter() - t0) * 1e3
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        np.save(out, disp.astype(np.float32), allow_pickle=False)
    except OSError as exc:
        raise RecordingError(f"cannot write {out}: {exc}") from exc
    valid = np.isfinite(disp)
    if args.preview:
        span = max(1, args.max_disparity - args.min_disparity)
        v = np.where(valid, (disp - args.min_disparity) * (255.0 / span), 0)
        img = cv2.applyColorMap(np.clip(v, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        img[~valid] = 0
        try:
            written = cv2.imwrite(args.preview, img)
        except cv2.error as exc:
            raise ConfigError(f"cannot write the preview: {exc.err}", file=args.preview,
                              key="--preview", hint="give a path ending in .png") from None
        if not written:
            raise RecordingError(f"cannot write the preview {args.preview} (hint: check that "
                                 f"its folder exists and is writable)")
    print(f"{out}: {disp.shape[1]}x{disp.shape[0]} float32, {100 * valid.mean():.1f}% valid, "
          f"{ms:.1f} ms ({args.preset})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
