"""Small exact stereo pairs for the stereo tests, independent of the scene renderer.

A textured surface seen by two rectified cameras is built row by row: left pixel x sees the
surface coordinate s = x, the right camera sees s at x_r = s - d(s, y), so the right image is
the texture resampled through the inverse of that (monotonic) map. Disparity ground truth is
therefore exact to interpolation precision, for fronto-parallel planes with subpixel shifts,
slanted planes, and a textured blob ("walker") moving over a flat blue background. These
are for unit tests (small, fast, one synthetic texture); ``relief bench stereo`` scores the
walker renders (common.synthetic.groundtruth.stereo_sample) and layered photographs
(common.synthetic.realtex) instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class TestPair:
    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    disparity_gt: F32          # NaN where not scored
    silhouette: NDArray[np.bool_]
    min_disparity: int
    max_disparity: int

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.silhouette & np.isfinite(self.disparity_gt)


def texture(height: int, width: int, seed: int = 0, blur_px: float = 1.2,
            contrast: float = 1.0) -> F32:
    """Band-limited random texture, float32 0-255, mean 128 (std ~40 * contrast)."""
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32), (0, 0),
                         blur_px)
    t *= 40.0 * contrast / max(float(t.std()), 1e-6)
    return np.clip(t + 128.0, 0, 255).astype(np.float32)


def _right_rows(tex: F32, disp: F32, s0: float, out_width: int) -> tuple[F32, F32]:
    """Right-view rows of a surface whose column j is the surface coordinate s = s0 + j, with
    disparity disp[:, j] there: the right image (columns 0..out_width-1) and, per right
    pixel, the surface coordinate it sees (NaN = none)."""
    h, n = tex.shape
    right = np.zeros((h, out_width), np.float32)
    seen = np.full((h, out_width), np.nan, np.float32)
    s = s0 + np.arange(n, dtype=np.float64)
    xr_cols = np.arange(out_width, dtype=np.float64)
    cols = np.arange(n, dtype=np.float64)
    for y in range(h):
        xr = s - disp[y].astype(np.float64)          # increasing when |dd/ds| < 1
        s_at = np.interp(xr_cols, xr, s, left=np.nan, right=np.nan)
        ok = np.isfinite(s_at)
        right[y, ok] = np.interp(s_at[ok] - s0, cols, tex[y].astype(np.float64))
        seen[y] = s_at
    return right, seen


def plane_pair(width: int, height: int, shift_px: float, *, slant: float = 0.0,
               seed: int = 0, noise: float = 0.0) -> TestPair:
    """A textured plane filling the view: disparity shift_px + slant * (x - W/2) / W."""
    pad = int(abs(shift_px) + abs(slant) + 8)
    tex = texture(height, width + 2 * pad, seed)
    x = np.arange(width, dtype=np.float32)
    disp = np.tile(shift_px + slant * (x - width / 2) / width, (height, 1)).astype(np.float32)
    # the texture spans s in [-pad, W + pad)
    dext = np.concatenate([np.full((height, pad), disp[0, 0]), disp,
                           np.full((height, pad), disp[0, -1])], axis=1).astype(np.float32)
    right, _ = _right_rows(tex, dext, -pad, width)
    left = tex[:, pad:pad + width]
    rng = np.random.default_rng(seed + 1)
    if noise > 0:
        left = left + rng.normal(0, noise, left.shape).astype(np.float32)
        right = right + rng.normal(0, noise, right.shape).astype(np.float32)
    lo = int(np.floor(disp.min())) - 2
    hi = int(np.ceil(disp.max())) + 2
    valid = np.ones((height, width), bool)
    valid[:, :max(0, hi) + 1] = False          # left columns whose partner may leave the image
    valid[:, width - max(0, -lo) - 1:] = False
    gt = np.where(valid, disp, np.nan).astype(np.float32)
    return TestPair(_u8(left), _u8(right), gt, np.ones((height, width), bool), lo, hi)


def walker_pair(width: int, height: int, t: float, *, seed: int = 0, noise: float = 2.0,
                base_disparity: float = 0.0, depth_span_px: float = 12.0) -> TestPair:
    """A textured blob ("walker") with a curved disparity field crossing a flat blue-grey
    background at t in [0, 1); disparities straddle ``base_disparity`` like a verged rig."""
    rng = np.random.default_rng(seed + 7)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    cx = width * (0.3 + 0.4 * t)
    cy = height * 0.5
    ax, ay = width * 0.16, height * 0.38
    r2 = ((xx - cx) / ax) ** 2 + ((yy - cy) / ay) ** 2
    body = r2 < 1.0
    # a limb swinging with t: a thin ellipse beside the body
    lx = cx + ax * 1.25 * np.cos(2 * np.pi * t)
    limb = (((xx - lx) / (ax * 0.22)) ** 2 + ((yy - cy * 1.1) / (ay * 0.7)) ** 2) < 1.0
    sil = body | limb
    bump = np.sqrt(np.clip(1.0 - r2, 0, 1))
    obj_d = base_disparity - depth_span_px / 2 + depth_span_px * bump
    obj_d = np.where(limb & ~body, base_disparity + depth_span_px * 0.7, obj_d)
    bg_d = base_disparity - depth_span_px / 2 - 2.0
    tex = texture(height, width, seed)
    left = np.where(sil, tex, 90.0).astype(np.float32)
    disp = np.where(sil, obj_d, bg_d).astype(np.float32)
    # right view: object where the right pixel sees the object, else shifted background
    _, seen = _right_rows(np.where(sil, 1.0, 0.0).astype(np.float32), disp, 0.0, width)
    right = np.full((height, width), 90.0, np.float32)
    right_obj = np.zeros((height, width), bool)
    for y in range(height):
        s = seen[y]
        ok = np.isfinite(s)
        si = np.clip(np.rint(np.where(ok, s, 0)).astype(int), 0, width - 1)
        on_obj = ok & sil[y, si]
        right[y, on_obj] = np.interp(s[on_obj], np.arange(width), tex[y].astype(np.float64))
        right_obj[y] = on_obj
    if noise > 0:
        left = left + rng.normal(0, noise, left.shape).astype(np.float32)
        right = right + rng.normal(0, noise, right.shape).astype(np.float32)
    # occluded: left object pixels whose right projection lands on a nearer object pixel
    gt = np.where(sil, disp, np.nan).astype(np.float32)
    xr = np.rint(xx - disp).astype(int)
    inside = (xr >= 0) & (xr < width)
    xrc = np.clip(xr, 0, width - 1)
    seen_s = seen[np.arange(height)[:, None], xrc]
    occluded = sil & (~inside | ~(np.abs(seen_s - xx) < 1.0))
    gt[occluded] = np.nan
    lo = int(np.floor(np.nanmin(np.where(sil, disp, np.nan)))) - 1
    hi = int(np.ceil(np.nanmax(np.where(sil, disp, np.nan)))) + 1
    return TestPair(_bgr(left, ~sil), _bgr(right, ~right_obj), gt, sil, lo, hi)


def _u8(a: NDArray[np.floating]) -> NDArray[np.uint8]:
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def _bgr(grey: F32, bg: NDArray[np.bool_]) -> NDArray[np.uint8]:
    g = _u8(grey)
    out = np.stack([g, g, g], axis=-1)
    out[bg] = np.clip(np.stack([grey[bg] + 80, grey[bg] - 20, grey[bg] - 40], -1), 0,
                      255).astype(np.uint8)
    return out
