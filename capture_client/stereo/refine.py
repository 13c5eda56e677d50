"""Per-pixel subpixel refinement of a dense disparity map inside a silhouette, by warping.

Stage 5 of the client pipeline, after the aggregation. A matching window (the filter bank's
taps, the subpixel re-fit's window) assumes one disparity over its support. On a person the
surface curves away towards the silhouette, so over that support the disparity is concave
and the window's answer lies behind the surface: on the walker's tuning looks the band 3-8
px inside the silhouette came out -0.2 px too far, and in a 45 deg novel view those points
project off the person (the missed and phantom pixels of ``relief bench render``).

This step corrects the map with the map itself: the right image is warped onto the left by
the current per-pixel disparity (so the slant and curvature are in the warp, not assumed
away), and a small Gauss-weighted least-squares fit of the remaining shift along the
epipolar line is added (Lucas-Kanade in one dimension), a few times. Pixels outside the
silhouette have no weight, so the blue screen beside the person never enters a fit; a
robust weight on the grey residual keeps occluded pixels (seen by the left camera only) from
pulling their neighbours; a texture floor keeps plain regions where the aggregation put them.
A global gain and offset between the two cameras (their exposure and white balance differ)
start as the median grey difference over the pixels the matcher was sure of (filled
occlusions left out) and are refitted after each pass, weighted by the same robust weight.
Two small numba kernels do the per-pixel work (the warp is a linear interpolation along
the row, fused with the residual, its weights and the fit's products: numpy and cv2.remap
took 5-8 ms a frame in temporaries), OpenCV's Gaussian blur the window sums.

On whole frames without a silhouette the step is not run: on the realtex tuning pairs it
left bad-2 unchanged and made bad-1 worse on two of four (occlusions and the shaded cloth
give it nothing to fit), at 26-54 ms a frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.sgm_kernels import JIT_OPTIONS
from common.errors import StereoInputError

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class RefineParams:
    """``iters``: warp-and-fit passes (0 = off). ``sigma_px``: spatial sigma of the fit's
    Gaussian window. ``robust_grey``: grey-level scale of the residual's Cauchy weight
    (residuals of this size weigh one half). ``texture_grey``: squared-gradient floor (grey
    levels per px) added to each fit's denominator, so a window without texture keeps its
    disparity. ``step_px``: largest change per pass."""

    iters: int = 3
    sigma_px: float = 1.5
    robust_grey: float = 8.0
    texture_grey: float = 2.0
    step_px: float = 0.5

    def __post_init__(self) -> None:
        if self.iters < 0:
            raise StereoInputError(f"refine_iters must be >= 0, got {self.iters}",
                                   field="refine_iters", hint="give 0 (off) or a few passes")
        for name, v in (("refine_sigma_px", self.sigma_px),
                        ("refine_robust_grey", self.robust_grey)):
            if not v > 0:
                raise StereoInputError(f"{name} must be > 0, got {v}", field=name)
        if not self.texture_grey >= 0:
            raise StereoInputError(f"refine_texture_grey must be >= 0, got "
                                   f"{self.texture_grey}", field="refine_texture_grey")


def refine_disparity(left: F32, right: F32, disparity: F32, mask: BoolArray,
                     params: RefineParams, dmin: float, dmax: float,
                     confidence: F32 | None = None,
                     roi: tuple[int, int, int, int] | None = None, in_place: bool = False
                     ) -> F32:
    """``disparity`` (H, W float32, NaN = none) refined inside ``mask``: a copy, or the
    array itself with ``in_place``.

    left, right: the rectified pair's grey images (H, W) float32, 0-255, valid wherever a
    pixel of ``mask`` or its match in ``right`` can be read. Only finite disparities inside
    ``mask`` change, each by at most ``iters * step_px`` and never outside [dmin, dmax].
    confidence: the matcher's (0 = filled, left out of the gain fit). roi: (y0, y1, x0, x1)
    known to hold the whole mask (the matcher's box), so the frame is not scanned for it.
    """
    out = disparity if in_place else disparity.copy()
    if params.iters == 0:
        return out
    ry0, ry1, rx0_, rx1_ = roi if roi is not None else (0, mask.shape[0], 0, mask.shape[1])
    m_roi = mask[ry0:ry1, rx0_:rx1_] & np.isfinite(disparity[ry0:ry1, rx0_:rx1_])
    rows = np.flatnonzero(m_roi.any(axis=1))
    if rows.size == 0:
        return out
    cols = np.flatnonzero(m_roi.any(axis=0))
    # contiguous, as the kernels were compiled for (a strided view would compile anew)
    m = np.ascontiguousarray(m_roi[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1])
    y0, y1 = ry0 + int(rows[0]), ry0 + int(rows[-1]) + 1
    x0, x1 = rx0_ + int(cols[0]), rx0_ + int(cols[-1]) + 1
    w = left.shape[1]
    d0 = disparity[y0:y1, x0:x1]
    d = np.where(m, d0, 0.0).astype(np.float32)
    # the right image's rows of the box and every column a match can reach, with its
    # horizontal gradient (central difference)
    rx0 = max(0, int(np.floor(x0 - dmax)) - 2)
    rx1 = min(w, int(np.ceil(x1 - dmin)) + 2)
    r_band = np.ascontiguousarray(right[y0:y1, rx0:rx1], dtype=np.float32)
    r_grad = cv2.Sobel(r_band, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    lm = np.ascontiguousarray(left[y0:y1, x0:x1], dtype=np.float32)
    weight = m.astype(np.float32)
    k = 2 * int(np.ceil(3 * params.sigma_px)) + 1
    floor = params.texture_grey ** 2 * cv2.GaussianBlur(weight, (k, k), params.sigma_px)
    lo = np.maximum(d0 - params.iters * params.step_px, dmin).astype(np.float32)
    hi = np.minimum(d0 + params.iters * params.step_px, dmax).astype(np.float32)
    # the cameras' gain and offset are fitted on the pixels the matcher is sure of (filled
    # occlusions would compare the left surface with whatever hides it on the right)
    sure = m if confidence is None else np.ascontiguousarray(
        m & (confidence[y0:y1, x0:x1] > 0))
    if not sure.any():
        sure = m
    terms = np.zeros(m.shape + (2,), np.float32)
    stats = np.zeros(5, np.float64)
    diff = np.zeros(m.shape, np.float32)
    gain, offset = 1.0, float("nan")
    for it in range(params.iters):
        if np.isnan(offset):
            # to start, an offset alone: the median difference, which the pixels matched
            # onto the background beside the person do not move while they are few
            warp_terms(lm, r_band, r_grad, d, m, sure, x0 - rx0, 1.0, 0.0, 0.0, terms,
                       stats, diff)
            # (every other row and column: the median of a quarter is as good, 4x cheaper)
            offset = float(np.median(diff[::2, ::2][sure[::2, ::2]]))
        # left(x) = right(x - d - delta) ~ warped - delta * gradient  =>  res = -delta * grad
        warp_terms(lm, r_band, r_grad, d, m, sure, x0 - rx0, gain, offset,
                   1.0 / params.robust_grey ** 2, terms, stats, diff)
        sums = cv2.GaussianBlur(terms, (k, k), params.sigma_px)
        apply_shift(d, m, sums, floor, lo, hi, params.step_px)
        if it + 1 < params.iters:
            gain, offset = _gain_offset(stats, gain, offset)
    box = out[y0:y1, x0:x1]
    box[m] = d[m]
    return out


@numba.njit(**JIT_OPTIONS)
def warp_terms(left: F32, right: F32, grad: F32, d: F32, m: BoolArray, sure: BoolArray,
               shift: int, gain: float, offset: float, inv_rob2: float, terms: F32,
               stats: NDArray[np.float64], diff: F32) -> None:
    """One pass's per-pixel terms: the right image and its gradient read at x - d (linear
    interpolation along the row, clamped at the band's ends), the residual
    ``left - (gain * right + offset)`` and its robust weight w; ``terms`` gets w g res and
    w g g (g the gradient times the gain), ``diff`` the residual, ``stats`` the weighted
    sums over ``sure`` (w, w l, w r, w l^2, w r^2) for the gain fit."""
    rows, cols = left.shape
    last = right.shape[1] - 1
    stats[:] = 0.0
    for y in range(rows):
        for x in range(cols):
            if not m[y, x]:
                terms[y, x, 0] = 0.0
                terms[y, x, 1] = 0.0
                continue
            xr = x + shift - d[y, x]
            i = int(np.floor(xr))
            f = xr - i
            if i < 0:
                i, f = 0, 0.0
            elif i >= last:
                i, f = last - 1, 1.0
            rw = right[y, i] + f * (right[y, i + 1] - right[y, i])
            gw = grad[y, i] + f * (grad[y, i + 1] - grad[y, i])
            res = left[y, x] - (gain * rw + offset)
            g = gain * gw
            wr = 1.0 / (1.0 + res * res * inv_rob2)
            terms[y, x, 0] = wr * g * res
            terms[y, x, 1] = wr * g * g
            diff[y, x] = res
            if sure[y, x]:
                lv = left[y, x]
                stats[0] += wr
                stats[1] += wr * lv
                stats[2] += wr * rw
                stats[3] += wr * lv * lv
                stats[4] += wr * rw * rw


@numba.njit(**JIT_OPTIONS)
def apply_shift(d: F32, m: BoolArray, sums: F32, floor: F32, lo: F32, hi: F32,
                step: float) -> None:
    """d += the window's least-squares shift -sum(w g res) / (sum(w g g) + floor), at most
    ``step`` and kept within [lo, hi], on the mask pixels."""
    rows, cols = d.shape
    for y in range(rows):
        for x in range(cols):
            if m[y, x]:
                delta = -sums[y, x, 0] / (sums[y, x, 1] + floor[y, x] + 1e-6)
                delta = min(max(delta, -step), step)
                d[y, x] = min(max(d[y, x] + delta, lo[y, x]), hi[y, x])


def _gain_offset(stats: NDArray[np.float64], gain: float, offset: float
                 ) -> tuple[float, float]:
    """The right camera's gain and offset onto the left from ``warp_terms``' weighted sums:
    the ratio of the two images' spreads and the difference of their means, weighted by the
    residual's robust weight (occluded pixels, matched to the wrong surface, weigh little).
    A spread ratio, not a regression: a regression's slope is pulled below 1 by the residual
    misalignment (0.2 px of a fine texture is a large 'noise'). The previous values where
    there is no spread."""
    sw, sl, sr, sll, srr = (float(v) for v in stats)
    if sw <= 0:
        return gain, offset
    ma, mb = sl / sw, sr / sw
    va, vb = sll / sw - ma * ma, srr / sw - mb * mb
    if va <= 1e-6 or vb <= 1e-6:
        return gain, offset
    g = float(np.sqrt(va / vb))
    return g, ma - g * mb
