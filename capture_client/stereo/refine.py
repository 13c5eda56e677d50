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
OpenCV primitives only (remap, Gaussian blur): about 5 ms for a silhouette's box at
720x576.

On whole frames without a silhouette the step is not run: on the realtex tuning pairs it
left bad-2 unchanged and made bad-1 worse on two of four (occlusions and the shaded cloth
give it nothing to fit), at 40-70 ms a frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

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
                     confidence: F32 | None = None) -> F32:
    """``disparity`` (H, W float32, NaN = none) refined in place of a copy inside ``mask``.

    left, right: the rectified pair's grey images (H, W) float32, 0-255, valid wherever a
    pixel of ``mask`` or its match in ``right`` can be read. Only finite disparities inside
    ``mask`` change, each by at most ``iters * step_px`` and never outside [dmin, dmax].
    """
    out = disparity.copy()
    if params.iters == 0:
        return out
    m_full = mask & np.isfinite(disparity)
    rows = np.flatnonzero(m_full.any(axis=1))
    if rows.size == 0:
        return out
    cols = np.flatnonzero(m_full.any(axis=0))
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    w = left.shape[1]
    m = m_full[y0:y1, x0:x1]
    d0 = disparity[y0:y1, x0:x1]
    d = np.where(m, d0, 0.0).astype(np.float32)
    # the right image's rows of the box and every column a match can reach, with its
    # horizontal gradient (central difference), as one 2-channel image for one remap
    rx0 = max(0, int(np.floor(x0 - dmax)) - 2)
    rx1 = min(w, int(np.ceil(x1 - dmin)) + 2)
    r_band = right[y0:y1, rx0:rx1]
    grad = cv2.Sobel(r_band, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
    r_pair = cv2.merge([r_band, grad])
    xs = (np.arange(x0, x1, dtype=np.float32) - rx0)[None, :]
    ys = np.repeat(np.arange(y1 - y0, dtype=np.float32)[:, None], x1 - x0, axis=1)
    lm = left[y0:y1, x0:x1]
    weight = m.astype(np.float32)
    k = 2 * int(np.ceil(3 * params.sigma_px)) + 1
    floor = params.texture_grey ** 2 * cv2.GaussianBlur(weight, (k, k), params.sigma_px)
    inv_rob2 = np.float32(1.0 / params.robust_grey ** 2)
    lo = np.maximum(d0 - params.iters * params.step_px, dmin)
    hi = np.minimum(d0 + params.iters * params.step_px, dmax)
    # the cameras' gain and offset are fitted on the pixels the matcher is sure of (filled
    # occlusions would compare the left surface with whatever hides it on the right)
    sure = m if confidence is None else m & (confidence[y0:y1, x0:x1] > 0)
    if not sure.any():
        sure = m
    l_in = lm[sure]
    gain, offset = 1.0, None
    for it in range(params.iters):
        warped = cv2.remap(r_pair, xs - d, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        rw, gw = warped[..., 0], warped[..., 1]
        if offset is None:
            # to start, an offset alone: the median difference, which the pixels matched
            # onto the background beside the person do not move while they are few
            offset = float(np.median(l_in - rw[sure]))
        # left(x) = right(x - d - delta) ~ warped - delta * gradient  =>  res = -delta * grad
        res = lm - (gain * rw + offset)
        g = gain * gw
        wr = weight / (1.0 + res * res * inv_rob2)
        sums = cv2.GaussianBlur(cv2.merge([wr * g * res, wr * g * g]), (k, k), params.sigma_px)
        delta = -sums[..., 0] / (sums[..., 1] + floor + 1e-6)
        np.clip(delta, -params.step_px, params.step_px, out=delta)
        d = np.where(m, np.clip(d + delta, lo, hi), 0.0).astype(np.float32)
        if it + 1 < params.iters:
            gain, offset = _gain_offset(l_in, rw[sure], wr[sure], gain, offset)
    box = out[y0:y1, x0:x1]
    box[m] = d[m]
    return out


def _gain_offset(left: F32, warped: F32, weight: F32, gain: float, offset: float
                 ) -> tuple[float, float]:
    """The right camera's gain and offset onto the left: the ratio of the two images' spreads
    and the difference of their means, weighted by the residual's robust weight (occluded
    pixels, matched to the wrong surface, weigh little). A spread ratio, not a regression:
    a regression's slope is pulled below 1 by the residual misalignment (0.2 px of a fine
    texture is a large 'noise'). The previous values where there is no spread."""
    sw = float(weight.sum())
    if sw <= 0:
        return gain, offset
    ma = float(weight @ left) / sw
    mb = float(weight @ warped) / sw
    va = float(weight @ ((left - ma) ** 2))
    vb = float(weight @ ((warped - mb) ** 2))
    if va <= 1e-6 * sw or vb <= 1e-6 * sw:
        return gain, offset
    g = float(np.sqrt(va / vb))
    return g, ma - g * mb
