"""Coarse-to-fine matching for wide disparity ranges over large areas (the general pair).

Used by :class:`capture_client.stereo.matcher.FilterBankMatcher` when a pair has no
silhouette and a wide range (``coarse_to_fine="auto"``) or when asked (``"on"``). The filter
descriptors are computed once at full resolution; the coarse level reuses them, pyramid-
reduced ``coarse_levels`` times, and matches densely over the whole (scaled) range with a
left-right check. Every full-resolution pixel then searches only ``2 * refine_radius_px + 1``
disparities around its own up-sampled coarse estimate: the right descriptors are gathered
per pixel with ``cv2.remap`` (integer maps, exact copies), so the full-resolution cost is
paid for five disparities instead of the whole range. Winner-take-all, equiangular subpixel
fit, texture floor and invalid-input masks as in the dense matcher; a pixel whose winner
sits at the edge of its search window, or whose coarse estimate failed the left-right
check, is NaN.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.bands import BandRunner
from capture_client.stereo.filterbank import SteerableFilterBank

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class PyramidParams:
    """The options of one coarse-to-fine match (a view of MatcherConfig)."""

    window_px: int
    coarse_window_px: int
    coarse_levels: int
    refine_radius_px: int
    lr_tolerance_px: int
    min_texture: float


def full_features(bank: SteerableFilterBank, left: F32, right: F32,
                  bands: Sequence[tuple[int, int]], run: BandRunner
                  ) -> tuple[U8, U8, F32]:
    """Descriptors (C, H, W) of both images and the left energy (H, W), one band per worker
    (each band is filtered with its context rows, so the result does not depend on the split).
    """
    h, w = left.shape
    c = bank.channels
    fl = np.empty((c, h, w), np.uint8)
    fr = np.empty((c, h, w), np.uint8)
    energy = np.empty((h, w), np.float32)
    margin = bank.margin_px

    def band(a: int, b: int) -> None:
        ia, ib = max(0, a - margin), min(h, b + margin)
        for img, out in ((left, fl), (right, fr)):
            q, e = bank.features(np.ascontiguousarray(img[ia:ib]))
            out[:, a:b] = q[:, a - ia:b - ia]
            if out is fl:
                energy[a:b] = e[a - ia:b - ia]

    run(band, bands)
    return fl, fr, energy


def reduce_features(feat: U8, levels: int) -> U8:
    """Each descriptor plane pyramid-reduced ``levels`` times (cv2.pyrDown)."""
    planes = []
    for p in feat:
        for _ in range(levels):
            p = cv2.pyrDown(p)
        planes.append(p)
    return np.ascontiguousarray(np.stack(planes))


def dense_wta(fl: U8, fr: U8, dmin: int, dmax: int, window_px: int, lr_tolerance_px: int
              ) -> tuple[F32, BoolArray]:
    """Dense L1 winner-take-all over [dmin, dmax]: subpixel disparity (H, W) of every pixel
    (NaN only where no disparity has a partner) and the left-right consistency mask."""
    c, h, w = fl.shape
    n_d = dmax - dmin + 1
    wk = window_px
    big = 255 * c * wk * wk + 1
    cap = min(big, 65535)
    key_t = np.float32 if (big + 1) * n_d < 2**24 else np.float64
    ddepth = cv2.CV_32F if key_t is np.float32 else cv2.CV_64F
    fl2, fr2 = fl.reshape(c * h, w), fr.reshape(c * h, w)
    vol = np.empty((n_d, h, w), np.float32)
    plane = np.empty((h, w), np.uint16)
    best = np.full((h, w), np.inf, key_t)
    rbest = np.full((h, w + n_d - 1), np.inf, key_t)
    for i, d in enumerate(range(dmin, dmax + 1)):
        xa, xb = max(0, d), min(w, w + d)
        plane[:, :xa] = cap
        plane[:, max(xa, xb):] = cap
        if xb > xa:
            diff = cv2.absdiff(fl2[:, xa:xb], fr2[:, xa - d:xb - d])
            np.add.reduce(diff.reshape(c, h, xb - xa), axis=0, dtype=np.uint16,
                          out=plane[:, xa:xb])
        agg = vol[i]
        cv2.boxFilter(plane, cv2.CV_32F, (wk, wk), dst=agg, normalize=False,
                      borderType=cv2.BORDER_REFLECT_101)
        agg[:, :xa] = big
        agg[:, max(xa, xb):] = big
        key = cv2.addWeighted(agg, float(n_d), agg, 0.0, float(i), dtype=ddepth)
        cv2.min(best, key, dst=best)
        off = n_d - 1 - i
        rb = rbest[:, off:off + w]
        np.minimum(rb, key, out=rb)
    k = best.astype(np.int64)
    idx = k % n_d
    c0 = (k // n_d).astype(np.float32)
    cm, cp = _neighbours(vol, idx)
    off_px = _equiangular(c0, cm, cp, (idx > 0) & (idx < n_d - 1) & (cm < big) & (cp < big))
    disp = np.where(c0 < big, idx + dmin + off_px, np.nan).astype(np.float32)
    ridx = rbest.astype(np.int64) % n_d
    back = np.take_along_axis(ridx, np.arange(w)[None, :] + (n_d - 1) - idx, axis=1)
    lr_ok = (np.abs(back - idx) <= lr_tolerance_px) & (c0 < big)
    return disp, lr_ok


def _neighbours(vol: F32, idx: NDArray[np.int64]) -> tuple[F32, F32]:
    n = vol.shape[0]
    cm = np.take_along_axis(vol, np.clip(idx - 1, 0, n - 1)[None], axis=0)[0]
    cp = np.take_along_axis(vol, np.clip(idx + 1, 0, n - 1)[None], axis=0)[0]
    return cm, cp


def _equiangular(c0: F32, cm: F32, cp: F32, interior: BoolArray) -> F32:
    with np.errstate(divide="ignore", invalid="ignore"):
        den = 2.0 * (np.maximum(cm, cp) - c0)
        off = np.where(den > 0, (cm - cp) / den, 0.0)
    return np.where(interior, np.clip(off, -0.5, 0.5), 0.0).astype(np.float32)


def pyramid_match(bank: SteerableFilterBank, p: PyramidParams, left: F32, right: F32,
                  dmin: int, dmax: int, invalid_l: BoolArray | None,
                  invalid_r: BoolArray | None, bands: Sequence[tuple[int, int]],
                  run: BandRunner) -> tuple[F32, F32, dict[str, float]]:
    """Disparity and confidence (H, W) of a whole rectified pair; NaN = no estimate."""
    t0 = time.perf_counter()
    h, w = left.shape
    fl, fr, energy = full_features(bank, left, right, bands, run)
    t1 = time.perf_counter()
    s = 2 ** p.coarse_levels
    reduced = run(lambda a, _b: reduce_features(fl if a == 0 else fr, p.coarse_levels),
                  [(0, 0), (1, 1)])
    cl, cr = reduced
    lo_c = int(np.floor(dmin / s)) - 1
    hi_c = int(np.ceil(dmax / s)) + 1
    dc, ok_c = dense_wta(cl, cr, lo_c, hi_c, p.coarse_window_px, p.lr_tolerance_px)
    dc = np.where(np.isfinite(dc), dc, 0.5 * (dmin + dmax) / s).astype(np.float32)
    # coarse pixel i covers full pixels s*i .. s*i + s - 1 (pyrDown keeps even samples)
    centre_f = cv2.resize(dc * np.float32(s), (w, h), interpolation=cv2.INTER_LINEAR)
    centre = np.clip(np.rint(centre_f), dmin, dmax).astype(np.int32)
    coarse_ok = cv2.resize(ok_c.astype(np.uint8), (w, h),
                           interpolation=cv2.INTER_NEAREST).astype(bool)
    t2 = time.perf_counter()
    disp = np.full((h, w), np.nan, np.float32)
    conf = np.zeros((h, w), np.float32)
    ra = p.window_px // 2

    def band(a: int, b: int) -> None:
        fa, fb = max(0, a - ra), min(h, b + ra)
        d_b, c_b = _refine(fl[:, fa:fb], fr[:, fa:fb], centre[fa:fb], dmin, dmax, p)
        r0, r1 = a - fa, a - fa + (b - a)
        disp[a:b], conf[a:b] = d_b[r0:r1], c_b[r0:r1]

    run(band, bands)
    t3 = time.perf_counter()
    valid = np.isfinite(disp) & coarse_ok
    if p.min_texture > 0:
        valid &= energy >= p.min_texture
    if invalid_l is not None:
        valid &= ~invalid_l
    if invalid_r is not None:
        xr = np.clip(np.rint(np.arange(w)[None, :] - np.nan_to_num(disp)).astype(np.int64),
                     0, w - 1)
        valid &= ~invalid_r[np.arange(h)[:, None], xr]
    disp[~valid] = np.nan
    conf[~valid] = 0.0
    t4 = time.perf_counter()
    return disp, conf, {"filters": (t1 - t0) * 1e3, "coarse": (t2 - t1) * 1e3,
                        "cost": (t3 - t2) * 1e3, "select": (t4 - t3) * 1e3}


def _refine(fl: U8, fr: U8, centre: NDArray[np.int32], dmin: int, dmax: int,
            p: PyramidParams) -> tuple[F32, F32]:
    """Per-pixel search of centre - R .. centre + R on a band of rows (with context rows)."""
    c, h, w = fl.shape
    rad = p.refine_radius_px
    n_k = 2 * rad + 1
    wk = p.window_px
    big = 255 * c * wk * wk + 1
    cap = min(big, 65535)
    fl2 = fl.reshape(c * h, w)
    xs = np.arange(w, dtype=np.int32)[None, :]
    base = xs - centre                     # right column for k = 0
    # candidates k with a partner inside the image and the range: k_lo <= k <= k_hi
    k_lo = np.maximum(dmin - centre, base - (w - 1)).clip(-rad - 1, rad + 1).astype(np.int8)
    k_hi = np.minimum(dmax - centre, base).clip(-rad - 1, rad + 1).astype(np.int8)
    xy0 = np.empty((h, w, 2), np.int16)
    xy0[..., 0] = np.clip(base, -32768 + rad, 32767 - rad)
    xy0[..., 1] = np.arange(h, dtype=np.int16)[:, None]
    warped = np.empty((c, h, w), np.uint8)
    plane = np.empty((h, w), np.uint16)
    vol = np.empty((n_k, h, w), np.float32)
    best = np.full((h, w), np.inf, np.float32)
    for i, k in enumerate(range(-rad, rad + 1)):
        oob = (k_lo > k) | (k_hi < k)
        xy = cv2.subtract(xy0, (float(k), 0.0, 0.0, 0.0))
        for ch in range(c):
            cv2.remap(fr[ch], xy, None, cv2.INTER_NEAREST, dst=warped[ch],
                      borderMode=cv2.BORDER_REPLICATE)
        diff = cv2.absdiff(fl2, warped.reshape(c * h, w))
        np.add.reduce(diff.reshape(c, h, w), axis=0, dtype=np.uint16, out=plane)
        plane[oob] = cap
        agg = vol[i]
        cv2.boxFilter(plane, cv2.CV_32F, (wk, wk), dst=agg, normalize=False,
                      borderType=cv2.BORDER_REFLECT_101)
        agg[oob] = big
        key = cv2.addWeighted(agg, float(n_k), agg, 0.0, float(i), dtype=cv2.CV_32F)
        cv2.min(best, key, dst=best)
    # keys cost * n_k + k are exact float32 integers: decode without int64 arithmetic
    c0 = np.floor(best * np.float32(1.0 / n_k))
    idx_f = best - c0 * np.float32(n_k)
    idx = idx_f.astype(np.intp)
    cm, cp = _neighbours(vol, idx)
    interior = (idx > 0) & (idx < n_k - 1) & (cm < big) & (cp < big)
    hi = np.maximum(cm, cp)
    curv = hi - c0
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.clip((cm - cp) / (2.0 * curv), -0.5, 0.5)
    interior &= curv > 0
    disp = (centre + (idx_f - np.float32(rad)) + off).astype(np.float32)
    disp[~interior] = np.nan
    conf = curv / (curv + c0 * np.float32(1.0 / max(1, wk)) + np.float32(1.0))
    conf[~interior] = 0.0
    return disp, conf
