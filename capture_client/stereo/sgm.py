"""Semi-global aggregation of the filter-bank matching cost (Hirschmüller 2008), compiled.

Stage 5 of the client pipeline, dense form. The per-pixel matching cost stays the mission's:
the L1 distance between the left and right filter-bank descriptors (filterbank.py), for the
scene's disparity range only. A window sum cannot decide weak texture (plain cloth, a shaded
wall): its minimum is flat there. Semi-global matching adds, along 8 straight paths through
the image, a penalty P1 for a 1-px disparity step and P2 for a larger jump, so evidence from
textured edges carries across the plain regions; at intensity edges P2 is lowered (depth
edges usually sit on intensity edges).

The path recursions are sequential along each path, which numpy cannot vectorise; numba
compiles them (SIMD over the disparity axis). The 8 paths split into two sweeps that run at
the same time on two threads with no synchronisation: top-down (left-right, top, top-left,
top-right) and bottom-up (the four opposite paths), each into its own int16 volume. The
winner, subpixel offset (equiangular fit on the summed cost), right-view winner for the
left-right check and a uniqueness margin are then taken from their sum.

Pixels outside ``mask`` carry no evidence and cut the paths: a path restarts at the next
mask pixel, so depth never leaks across the background between two limbs.

The compiled kernels are in sgm_kernels.py; this module drives them: the ROI's
descriptors, the volumes (kept between frames), the split over threads, the fill, the
confidence and the half-resolution path.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.band_sgm import BAND_FILTERS, BAND_P1, band_match
from capture_client.stereo.bands import BandRunner, split_even
from capture_client.stereo.edge_layers import decide_edge_layers
from capture_client.stereo.filterbank import SteerableFilterBank
from capture_client.stereo.holes import fill_holes
from capture_client.stereo.interlace import is_interlaced
from capture_client.stereo.sgm_kernels import (
    COST_CAP,
    LR_MISMATCH,
    LR_OK,
    P2_CAP,
    cost_rows,
    fill_rows,
    lr_consistency,
    refine_subpixel,
    select_rows,
    sweep,
    upsample_rows,
)

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

__all__ = ["COST_CAP", "P2_CAP", "SgmParams", "SgmResult", "Workspace", "sgm_match"]


# ---------------------------------------------------------------------------- driver


@dataclass(frozen=True)
class SgmParams:
    """Options of one semi-global match (a view of MatcherConfig).

    p1 / p2: penalties per descriptor channel (grey levels of the uint8 descriptor) for a
    1-px step and for a larger jump; p2_edge_grey: P2 is scaled by e / (e + |dI|) across an
    intensity step dI (0 = constant P2); uniqueness: least (second - best) / second margin
    for a winner to count as sure; lr_tolerance_px: left-right check; fill: occlusion-aware
    fill of the pixels that fail it; max_cells: ROI pixels x disparities above which the
    match runs at half resolution (then the disparity is scaled back), with P1 reduced_p1;
    min_texture: filter energy below which a pixel has no evidence of its own (filled);
    subpixel_window_px: window of the subpixel re-fit on the raw cost (0 = off);
    reduced_edge_window_px: window of the full-resolution choice of surface at the depth
    edges of a half-resolution match (edge_layers.py; 0 = off); reduced_band_px: radius of
    the band of disparities a half-resolution match is searched again over at full
    resolution (band_sgm.py; 0 = off); interlace: "auto" / "on" / "off", whether a frame
    matched at half resolution is interlaced (interlace.py), then matched there with
    interlaced_p1 / interlaced_p2 instead of reduced_p1 / p2.
    """

    p1: float
    p2: float
    p2_edge_grey: float
    uniqueness: float
    lr_tolerance_px: int
    fill: bool
    max_cells: int
    subpixel: str = "equiangular"
    min_texture: float = 1.0
    subpixel_window_px: int = 5
    reduced_p1: float = 25.0
    reduced_edge_window_px: int = 7
    reduced_band_px: int = 0
    interlace: str = "auto"
    interlaced_p1: float = 10.0
    interlaced_p2: float = 30.0


@dataclass
class SgmResult:
    disparity: F32          # (H, W), NaN = none
    confidence: F32         # (H, W) in [0, 1]; 0 where filled or NaN
    sure: NDArray[np.bool_]  # passed the left-right check and the uniqueness margin
    stage_ms: dict[str, float]


class Workspace:
    """Volumes kept between the frames of a stream (a fresh 7-20 MB buffer is paged in on
    every first touch); one per matcher, not shared between threads that match at once."""

    def __init__(self) -> None:
        self._bufs: dict[tuple[str, tuple[int, ...]], NDArray[Any]] = {}
        self._band_bank: SteerableFilterBank | None = None

    def band_bank(self) -> SteerableFilterBank:
        """The filter bank of the full-resolution band pass (built once)."""
        if self._band_bank is None:
            self._band_bank = SteerableFilterBank(BAND_FILTERS)
        return self._band_bank

    def get(self, name: str, shape: tuple[int, ...], dtype: type) -> NDArray[Any]:
        key = (name, shape)
        buf = self._bufs.get(key)
        if buf is None or buf.dtype != dtype:
            # one shape per name: a new frame size replaces the old buffer
            for k in [k for k in self._bufs if k[0] == name]:
                del self._bufs[k]
            buf = self._bufs[key] = np.empty(shape, dtype)
        return buf


def sgm_match(bank: SteerableFilterBank, p: SgmParams, left: F32, right: F32, dmin: int,
              dmax: int, roi: tuple[int, int, int, int], mask: NDArray[np.bool_] | None,
              invalid_l: NDArray[np.bool_] | None, invalid_r: NDArray[np.bool_] | None,
              run: BandRunner, threads: int, ws: Workspace | None = None) -> SgmResult:
    """Dense disparity of the ROI (y0, y1, x0, x1) of a rectified grey pair (H, W) float32.

    The ROI and range must already be clipped to what can match (see FilterBankMatcher);
    mask (H, W) bool limits the estimates and cuts the aggregation paths. Above
    ``p.max_cells`` ROI pixels x disparities, the images are reduced once (cv2.pyrDown),
    matched over the halved range, and the disparity is scaled back up.
    """
    y0, y1, x0, x1 = roi
    nd = dmax - dmin + 1
    if p.max_cells > 0 and (y1 - y0) * (x1 - x0) * nd > p.max_cells and \
            min(y1 - y0, x1 - x0) >= 32 and nd >= 8:
        return _reduced(bank, p, left, right, dmin, dmax, roi, mask, invalid_l, invalid_r,
                        run, threads, ws or Workspace())
    return _full(bank, p, left, right, dmin, dmax, roi, mask, invalid_l, invalid_r, run,
                 threads, ws or Workspace())


def _full(bank: SteerableFilterBank, p: SgmParams, left: F32, right: F32, dmin: int,
          dmax: int, roi: tuple[int, int, int, int], mask: NDArray[np.bool_] | None,
          invalid_l: NDArray[np.bool_] | None, invalid_r: NDArray[np.bool_] | None,
          run: BandRunner, threads: int, ws: Workspace) -> SgmResult:
    t0 = time.perf_counter()
    h, w = left.shape
    y0, y1, x0, x1 = roi
    n_real = dmax - dmin + 1
    nd = -(-n_real // 16) * 16       # whole int16 registers (AVX2: 16 lanes)
    hr, wroi = y1 - y0, x1 - x0
    margin = bank.margin_px
    # right columns any ROI pixel can reach
    rx0, rx1 = max(0, x0 - dmax), min(w, x1 - dmin)
    ia, ib = max(0, y0 - margin), min(h, y1 + margin)
    spans = ((left, x0, x1), (right, rx0, rx1))

    def describe(k: int, _: int) -> tuple[NDArray[np.uint8], F32]:
        img, a, b = spans[k]
        ja, jb = max(0, a - margin), min(w, b + margin)
        q, e = bank.features(np.ascontiguousarray(img[ia:ib, ja:jb]))
        q = q[:, y0 - ia:y1 - ia, a - ja:b - ja]
        e = e[y0 - ia:y1 - ia, a - ja:b - ja]
        return np.ascontiguousarray(q.transpose(1, 0, 2)), e      # (H, C, W)

    (fl, energy), (fr, _) = run(describe, [(0, 0), (1, 1)])
    t1 = time.perf_counter()

    m8 = np.ones((hr, wroi), np.uint8) if mask is None else \
        np.ascontiguousarray(mask[y0:y1, x0:x1]).astype(np.uint8)
    if invalid_l is not None:
        m8[invalid_l[y0:y1, x0:x1]] = 0
    grey = np.ascontiguousarray(left[y0:y1, x0:x1])
    cost = ws.get("cost", (hr, wroi, nd), np.int16)
    d_crop = dmin - x0 + rx0
    bands = _bands(hr, threads)
    run(lambda a, b: cost_rows(fl, fr, d_crop, n_real, a, b, cost), bands)
    t2 = time.perf_counter()
    c = bank.channels
    p1 = int(round(p.p1 * c))
    p2 = int(round(p.p2 * c))
    vols = [ws.get("paths_a", cost.shape, np.int16), ws.get("paths_b", cost.shape, np.int16)]
    run(lambda k, _: sweep(cost, grey, m8, p1, p2, p.p2_edge_grey, k == 1, vols[k]),
        [(0, 0), (1, 1)])
    t3 = time.perf_counter()
    disp = np.empty((hr, wroi), np.float32)
    rdisp = np.empty((hr, wroi + nd - 1), np.int32)
    marg = np.empty((hr, wroi), np.float32)
    peak = np.empty((hr, wroi), np.float32)
    ok = np.empty((hr, wroi), np.uint8)
    filled = np.empty((hr, wroi), np.float32)

    def select(a: int, b: int) -> None:
        select_rows(vols[0], vols[1], m8, dmin, n_real, a, b, disp, rdisp, marg, peak,
                    p.subpixel == "equiangular")
        if p.lr_tolerance_px >= 0:
            lr_consistency(disp, rdisp, dmin, float(p.lr_tolerance_px), a, b, ok)
        else:
            ok[a:b] = np.isfinite(disp[a:b])

    run(select, bands)
    disp[disp > dmax + 0.5] = np.nan        # a padding candidate won: nothing real matched
    t3b = time.perf_counter()
    if p.subpixel_window_px > 0:
        rad = p.subpixel_window_px // 2
        run(lambda a, b: refine_subpixel(cost, disp, m8, dmin, n_real, rad, a, b), bands)
    t3c = time.perf_counter()
    # kept: the left-right check holds and there is texture to match (a constant patch has
    # none: its winner is arbitrary); sure: also a clear margin over the second best
    verdict = ok
    if p.min_texture > 0:
        verdict[(energy < p.min_texture) & (verdict == LR_OK)] = LR_MISMATCH
    if invalid_r is not None:
        xr = np.clip(np.arange(x0, x1)[None, :]
                     - np.rint(np.nan_to_num(disp, nan=0.0)).astype(np.intp), 0, w - 1)
        verdict[invalid_r[np.arange(y0, y1)[:, None], xr] & (verdict == LR_OK)] = LR_MISMATCH
    kept = verdict == LR_OK
    sure = kept & (marg >= p.uniqueness) if p.uniqueness > 0 else kept
    # a winner on the range's first or last candidate may be a minimum that lies outside
    # the range: kept, but not sure (a range that misses the truth ends there everywhere)
    if n_real > 2:
        sure &= (disp > dmin + 0.5) & (disp < dmax - 0.5)
    if p.fill:
        # occlusions from the surface behind (rows), then mismatches and textureless
        # pixels from all their neighbours (grown inward, never from outside the mask)
        run(lambda a, b: fill_rows(disp, verdict, m8, a, b, filled), bands)
        filled = fill_holes(filled, m8.astype(bool), max_iters=64)
    else:
        filled = np.where(kept, disp, np.float32(np.nan)).astype(np.float32)
    t4 = time.perf_counter()
    out = np.full((h, w), np.nan, np.float32)
    out[y0:y1, x0:x1] = filled
    conf = np.zeros((h, w), np.float32)
    # confidence: how far the winner stands out of its whole cost curve (walker tuning
    # looks: median peak 0.89 where right, 0.66 where wrong; 0.38 when the range misses)
    conf[y0:y1, x0:x1] = np.where(sure, np.clip((peak - 0.4) * 2.0, 0.02, 1.0),
                                  np.where(kept, 0.01, 0.0))
    sure_full = np.zeros((h, w), bool)
    sure_full[y0:y1, x0:x1] = sure
    ms = {"filters": (t1 - t0) * 1e3, "cost": (t2 - t1) * 1e3,
          "aggregate": (t3 - t2) * 1e3, "select": (t3b - t3) * 1e3,
          "subpixel": (t3c - t3b) * 1e3, "fill": (t4 - t3c) * 1e3}
    return SgmResult(out, conf, sure_full, ms)


def _reduced(bank: SteerableFilterBank, p: SgmParams, left: F32, right: F32, dmin: int,
             dmax: int, roi: tuple[int, int, int, int], mask: NDArray[np.bool_] | None,
             invalid_l: NDArray[np.bool_] | None, invalid_r: NDArray[np.bool_] | None,
             run: BandRunner, threads: int, ws: Workspace) -> SgmResult:
    """The match at half resolution, scaled back: each full-resolution pixel takes its
    reduced pixel's estimate (bilinear where the four nearest agree within 1 reduced px,
    nearest otherwise, so depth edges stay sharp and never mix); near the depth edges the
    full-resolution images then choose each pixel's surface (edge_layers.py)."""
    t0 = time.perf_counter()
    h, w = left.shape
    y0, y1, x0, x1 = roi
    gl, gr = cv2.pyrDown(left), cv2.pyrDown(right)
    h2, w2 = gl.shape
    rm = None if mask is None else _coverage(mask, (h2, w2)) > 0.0
    # a non-finite input pixel was filled from its neighbours before the reduction, so a
    # reduced pixel lacks a measurement only when all it covers do (marking it when any
    # does cut the paths at 4x the bad pixels: nan_inf on a realtex frame kept 72 % of the
    # estimates); the bad pixels themselves stay without one at full resolution (keep)
    il = None if invalid_l is None else _coverage(invalid_l, (h2, w2)) >= 1.0 - 1e-6
    ir = None if invalid_r is None else _coverage(invalid_r, (h2, w2)) >= 1.0 - 1e-6
    r_roi = (y0 // 2, min(h2, (y1 + 1) // 2), x0 // 2, min(w2, (x1 + 1) // 2))
    lo, hi = int(np.floor(dmin / 2)), int(np.ceil(dmax / 2))
    lo, hi = max(lo, r_roi[2] - w2 + 1), min(hi, r_roi[3] - 1)
    t1 = time.perf_counter()
    # the subpixel re-fit does not pay at half resolution (bad-2 on the tuning pairs
    # 2.59 % without, 2.73 % with, at ~4 ms); P1 of its own (tuning pairs: 25 per channel
    # here against 10 at full resolution on the walker's tuning looks), and lower P1 and P2
    # on an interlaced frame, whose moving parts the reduction shows twice (interlace.py)
    if is_interlaced(left, p.interlace, roi):
        p1, p2 = p.interlaced_p1, p.interlaced_p2
    else:
        p1, p2 = p.reduced_p1, p.p2
    res = _full(bank, dataclasses.replace(p, subpixel_window_px=0, p1=p1, p2=p2), gl, gr,
                lo, hi, r_roi, rm, il, ir, run, threads, ws)
    t2 = time.perf_counter()
    keep = np.zeros((h, w), np.uint8)
    keep[y0:y1, x0:x1] = 1
    if mask is not None:
        keep &= mask
    if invalid_l is not None:
        keep &= ~invalid_l
    disp = np.empty((h, w), np.float32)
    conf = np.empty((h, w), np.float32)
    sure = np.empty((h, w), np.uint8)
    d2 = res.disparity * np.float32(2.0)
    s2 = res.sure.astype(np.uint8)
    run(lambda a, b: upsample_rows(d2, res.confidence, s2, keep, float(dmin), float(dmax), a,
                                   b, disp, conf, sure), _bands(h, threads))
    t3 = time.perf_counter()
    ms = dict(res.stage_ms)
    ms["filters"] += (t1 - t0) * 1e3
    ms["upsample"] = (t3 - t2) * 1e3
    if p.reduced_band_px > 0:
        _full_band(p, left, right, disp, keep & sure, dmin, dmax, roi, run, threads, ws, ms)
        t3 = time.perf_counter()
    if p.reduced_edge_window_px > 0:
        decide_edge_layers(left, right, disp, d2, float(dmin), float(dmax), roi, mask,
                           window_px=p.reduced_edge_window_px, run=run, threads=threads)
        ms["edges"] = (time.perf_counter() - t3) * 1e3
    return SgmResult(disp, conf, sure.astype(bool), ms)


def _full_band(p: SgmParams, left: F32, right: F32, disp: F32, keep: U8, dmin: int,
               dmax: int, roi: tuple[int, int, int, int], run: BandRunner, threads: int,
               ws: Workspace, ms: dict[str, float]) -> None:
    """The upsampled ``disp`` searched again at full resolution over a band of
    ``2 * p.reduced_band_px + 1`` disparities around it (band_sgm.py), in place: the ROI's
    rows and every column its matches reach, described by the band's own bank
    (band_sgm.BAND_FILTERS), its own P1 per channel (BAND_P1) and the match's P2."""
    t0 = time.perf_counter()
    bank = ws.band_bank()
    h, w = left.shape
    y0, y1, x0, x1 = roi
    cx0, cx1 = max(0, min(x0, x0 - dmax)), min(w, max(x1, x1 - dmin))
    margin = bank.margin_px
    ia, ib = max(0, y0 - margin), min(h, y1 + margin)
    ja, jb = max(0, cx0 - margin), min(w, cx1 + margin)

    def describe(k: int, _: int) -> NDArray[np.uint8]:
        img = (left, right)[k]
        q, _e = bank.features(np.ascontiguousarray(img[ia:ib, ja:jb]))
        q = q[:, y0 - ia:y1 - ia, cx0 - ja:cx1 - ja]
        return np.ascontiguousarray(q.transpose(1, 0, 2))      # (H, C, W)

    fl, fr = run(describe, [(0, 0), (1, 1)])
    t1 = time.perf_counter()
    sub = disp[y0:y1, cx0:cx1]
    m8 = (keep[y0:y1, cx0:cx1] & np.isfinite(sub)).astype(np.uint8)
    grey = np.ascontiguousarray(left[y0:y1, cx0:cx1])
    nb = -(-(2 * p.reduced_band_px + 1) // 8) * 8
    shape = (y1 - y0, cx1 - cx0, nb)
    vols = (ws.get("band_cost", shape, np.int16), ws.get("band_a", shape, np.int16),
            ws.get("band_b", shape, np.int16))
    c = bank.channels
    band = np.ascontiguousarray(sub)
    band_match(fl, fr, grey, band, m8, p.reduced_band_px, int(round(BAND_P1 * c)),
               int(round(p.p2 * c)), p.p2_edge_grey, dmin, dmax, run, threads, vols)
    sub[...] = band
    ms["filters"] += (t1 - t0) * 1e3
    ms["band"] = (time.perf_counter() - t1) * 1e3


def _coverage(a: NDArray[np.bool_], shape: tuple[int, int]) -> F32:
    """A full-resolution mask on the half-resolution grid: for each reduced pixel, the
    fraction of the full-resolution pixels it covers that are set (0 none, 1 every one)."""
    return cv2.resize(a.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def _bands(rows: int, threads: int) -> list[tuple[int, int]]:
    return split_even(0, rows, threads, 16)

