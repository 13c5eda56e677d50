"""Window aggregation of the filter-bank cost: the sparse matcher of the earlier releases.

Used by :class:`capture_client.stereo.matcher.FilterBankMatcher` for the ``window``,
``thesis``, ``fast`` and ``accurate`` presets (``aggregation="window"``). For each disparity
of the scene's range only, the L1 distance between left and right descriptors is computed
for the silhouette's bounding box only (uint8 SIMD absdiff over all channels in one call),
aggregated over a square window (running-sum box filter), and the winner taken per pixel;
equiangular subpixel refinement, a left-right consistency check, a texture floor and a
uniqueness ratio mark unreliable pixels NaN. The row bands a worker thread matches overlap
by the window's half-width so the result does not depend on the split. An optional edge
band re-decides the pixels near depth and silhouette edges with a smaller window.

The winner's subpixel fit, its confidence and its uniqueness margin are the pure functions
at the top, shared by the whole-plane selection and the edge band's gathered one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.filterbank import SteerableFilterBank

if TYPE_CHECKING:
    from capture_client.stereo.config import MatcherConfig

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]


def subpixel_offset(c0: F32, cm: F32, cp: F32, interior: BoolArray, method: str) -> F32:
    """Offset in (-0.5, 0.5) of the cost minimum from the winner, from the winner's cost
    ``c0`` and its neighbours' ``cm`` (d - 1) and ``cp`` (d + 1), any matching shapes:
    ``"equiangular"`` (right for L1 costs), ``"parabola"`` or ``"none"``; 0 where not
    ``interior`` (a winner at the range's edge or next to a partnerless candidate)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if method == "equiangular":
            den = 2.0 * (np.maximum(cm, cp) - c0)
        elif method == "parabola":
            den = 2.0 * (cm - 2.0 * c0 + cp)
        else:
            den = np.zeros_like(c0)
        off = np.where(den > 0, (cm - cp) / den, 0.0)
    return np.where(interior, np.clip(off, -0.5, 0.5), 0.0).astype(np.float32)


def curvature_confidence(c0: F32, cm: F32, cp: F32, interior: BoolArray, valid: BoolArray,
                         window_px: int) -> F32:
    """Confidence in [0, 1): the cost curve's curvature at the winner relative to its
    level (0 where not ``valid``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        curv = np.where(interior, np.maximum(cm, cp) - c0, 0.0)
        conf = np.where(valid, curv / (curv + c0 / max(1, window_px) + 1.0), 0.0)
    return conf.astype(np.float32)


def uniqueness_margin(c0: F32, second: F32) -> F32:
    """(second - best) / second, the second best taken more than 1 px from the winner;
    1 where there is no second candidate."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(second), (second - c0) / second, 1.0).astype(np.float32)


@dataclass
class MatchJob:
    left: F32
    right: F32
    dmin: int
    dmax: int
    x0: int
    x1: int
    invalid_l: BoolArray | None
    invalid_r: BoolArray | None
    mask: BoolArray | None = None


@dataclass
class EdgeCosts:
    """A chunk's small-window sums (n_d, rows with context, ROI cols), its output rows
    starting at ``r0``, and what its band select needs (scale, floor on the same grid)."""

    vol: NDArray[np.uint16]
    r0: int
    scale: F32 | None
    floor: F32 | None
    big: int
    job: MatchJob
    ya: int
    energy: F32




class WindowAggregator:
    """Window matching of row bands for one :class:`MatcherConfig` and filter bank (no
    state between calls: bands of one frame may run on several threads at once)."""

    def __init__(self, config: MatcherConfig, bank: SteerableFilterBank) -> None:
        self.config = config
        self.bank = bank

    def match_rows(self, job: MatchJob, ya: int, yb: int
                    ) -> tuple[F32, F32, dict[str, float], EdgeCosts | None]:
        cfg = self.config
        bank = self.bank
        t0 = time.perf_counter()
        h, w = job.left.shape
        ra = cfg.window_px // 2
        margin = bank.margin_px
        # rows with aggregation context, then filter context around those
        fa, fb = max(0, ya - ra), min(h, yb + ra)
        ia, ib = max(0, fa - margin), min(h, fb + margin)
        # columns: the left ROI and every right column it can match
        cx0 = max(0, min(job.x0, job.x0 - job.dmax))
        cx1 = min(w, max(job.x1, job.x1 - job.dmin))
        ix0, ix1 = max(0, cx0 - margin), min(w, cx1 + margin)
        feats = []
        energies = []
        for img in (job.left, job.right):
            q, e = bank.features(np.ascontiguousarray(img[ia:ib, ix0:ix1]))
            feats.append(np.ascontiguousarray(q[:, fa - ia:fb - ia, cx0 - ix0:cx1 - ix0]))
            energies.append(e[fa - ia:fb - ia, cx0 - ix0:cx1 - ix0])
        fl, fr = feats
        t1 = time.perf_counter()

        c = bank.channels
        hf, wc = fb - fa, cx1 - cx0
        wr = job.x1 - job.x0
        hh = yb - ya
        fl2 = fl.reshape(c * hf, wc)
        fr2 = fr.reshape(c * hf, wc)
        wk = cfg.window_px
        n_d = job.dmax - job.dmin + 1
        # costs are exact integers: a pixel with no partner gets `big`, more than any real cost
        big = 255 * c * wk * wk + 1
        # winner-take-all on packed keys cost * n_d + i: one min per plane instead of a
        # compare/min/select triple (4x faster); exact while keys fit the float mantissa
        key_t = np.float32 if (big + 1) * n_d < 2**24 else np.float64
        vol_full = np.empty((n_d, hf, wr), dtype=np.float32)
        plane = np.empty((hf, wr), dtype=np.uint16)
        r0, r1 = ya - fa, ya - fa + hh
        best = np.full((hh, wr), np.inf, dtype=key_t)
        wrr = wr + n_d - 1          # right columns xr = x - d, stored at xr - (x0 - dmax)
        rbest = np.full((hh, wrr), np.inf, dtype=key_t)
        ddepth = cv2.CV_32F if key_t is np.float32 else cv2.CV_64F
        keep = None
        we = cfg.edge_window_px
        vol_e = np.empty((n_d, hf, wr), dtype=np.uint16) if we > 0 else None
        if job.mask is not None:
            mwin = job.mask[fa:fb, job.x0:job.x1]
            keep = np.where(mwin, np.uint16(0xFFFF), np.uint16(0))
            # masked sums differ in pixel count between pixels; the right-view winner compares
            # different left pixels, so rescale to a full window (rounded: keys stay exact)
            count = cv2.boxFilter(mwin.astype(np.float32), cv2.CV_32F, (wk, wk),
                                  normalize=False, borderType=cv2.BORDER_REFLECT_101)[r0:r1]
            inside = mwin[r0:r1] & (count > 0.5)
            scale = np.where(inside, np.float32(wk * wk) / np.maximum(count, 1.0),
                             0.0).astype(np.float32)
            floor = np.where(inside, 0.0, np.float32(big)).astype(np.float32)
        for i, d in enumerate(range(job.dmin, job.dmax + 1)):
            xa, xb = max(job.x0, d), min(job.x1, w + d)      # left columns with a partner
            pa, pb = max(0, xa - job.x0), min(wr, max(0, xb - job.x0))
            if pb > pa:
                la, lb = xa - cx0, xb - cx0
                diff = cv2.absdiff(fl2[:, la:lb], fr2[:, la - d:lb - d])
                np.add.reduce(diff.reshape(c, hf, lb - la), axis=0, dtype=np.uint16,
                              out=plane[:, pa:pb])
            plane[:, :pa] = min(big, 65535)
            plane[:, pb:] = min(big, 65535)
            if keep is not None:
                cv2.bitwise_and(plane, keep, dst=plane)
            agg = vol_full[i]
            cv2.boxFilter(plane, cv2.CV_32F, (wk, wk), dst=agg, normalize=False,
                          borderType=cv2.BORDER_REFLECT_101)
            if pa > 0 or pb < wr:
                agg[:, :pa] = big
                agg[:, pb:] = big
            if keep is not None:
                a_out = agg[r0:r1]
                cv2.multiply(a_out, scale, dst=a_out)
                np.rint(a_out, out=a_out)
                np.minimum(a_out, np.float32(big), out=a_out)
                cv2.max(a_out, floor, dst=a_out)
            if vol_e is not None:
                # small-window sums for the edge band (edge_window_px): one box filter per
                # plane here; the winner is taken later for the band's pixels only
                # uint16 sums saturate at 65535: only windows with a partnerless pixel
                # (cost min(big, 65535)) get there, and those are marked below
                cv2.boxFilter(plane, cv2.CV_16U, (we, we), dst=vol_e[i], normalize=False,
                              borderType=cv2.BORDER_REFLECT_101)
                if pa > 0 or pb < wr:
                    vol_e[i][:, :pa] = 65535
                    vol_e[i][:, pb:] = 65535
            key = cv2.addWeighted(agg[r0:r1], float(n_d), agg[r0:r1], 0.0, float(i),
                                  dtype=ddepth)
            cv2.min(best, key, dst=best)
            off = n_d - 1 - i
            rb = rbest[:, off:off + wr]
            np.minimum(rb, key, out=rb)
        t2 = time.perf_counter()

        vol = vol_full[:, r0:r1]
        disp, conf = self._select(vol, best, rbest, big, job, ya, yb,
                                  energies[0][r0:r1, job.x0 - cx0:job.x1 - cx0])
        t3 = time.perf_counter()
        ms = {"filters": (t1 - t0) * 1e3, "cost": (t2 - t1) * 1e3, "select": (t3 - t2) * 1e3}
        edge = None
        if vol_e is not None:
            scale_e = floor_e = None
            if job.mask is not None:
                cnt = cv2.boxFilter(mwin.astype(np.float32), cv2.CV_32F, (we, we),
                                    normalize=False, borderType=cv2.BORDER_REFLECT_101)
                ins = mwin & (cnt > 0.5)
                scale_e = np.where(ins, np.float32(we * we) / np.maximum(cnt, 1.0),
                                   0.0).astype(np.float32)
                floor_e = np.where(ins, 0.0, np.float32(big)).astype(np.float32)
            edge = EdgeCosts(vol_e, r0, scale_e, floor_e, big, job, ya,
                              energies[0][r0:r1, job.x0 - cx0:job.x1 - cx0])
        return disp, conf, ms, edge

    def edge_band(self, disp: F32, mask: BoolArray | None) -> BoolArray:
        """Pixels within ``edge_band_px`` of a disparity jump > ``edge_jump_px`` (3x3
        max - min, a missing neighbour counts as a jump) or of the silhouette's inner edge."""
        cfg = self.config
        k3 = np.ones((3, 3), np.uint8)
        hi = cv2.dilate(np.nan_to_num(disp, nan=-1e6), k3)
        lo = cv2.erode(np.nan_to_num(disp, nan=1e6), k3)
        edge = (hi - lo) > cfg.edge_jump_px
        if mask is not None:
            m8 = mask.astype(np.uint8)
            edge |= (m8 > 0) & (cv2.erode(m8, k3, borderType=cv2.BORDER_REPLICATE) == 0)
        r = cfg.edge_band_px
        band = cv2.dilate(edge.astype(np.uint8),
                          np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)
        if mask is not None:
            band &= mask
        return band

    def edge_select(self, ec: EdgeCosts | None, band: BoolArray
                     ) -> tuple[NDArray[np.intp], NDArray[np.intp], F32, F32]:
        """Winner, subpixel offset, left-right check and confidence of the band's pixels
        (chunk rows, ROI columns) from the small-window sums, gathered for them alone."""
        cfg = self.config
        ys, xs = np.nonzero(band)
        if ec is None or ys.size == 0:
            return ys, xs, np.empty(0, np.float32), np.empty(0, np.float32)
        job, big = ec.job, ec.big
        n_d, hp, wr = ec.vol.shape
        flat = ec.vol.reshape(-1)
        bigf = np.float32(big)
        lin = (ys + ec.r0) * wr + xs               # in the (rows with context, cols) plane
        planes = np.arange(n_d) * (hp * wr)
        scale = None if ec.scale is None else ec.scale.reshape(-1)
        floor = None if ec.floor is None else ec.floor.reshape(-1)

        raw = flat.take(planes + lin[:, None])              # (n, n_d) uint16 window sums
        # one pixel's candidates share its rescale factor: the winner on the raw sums
        idx = np.argmin(raw, axis=1)
        n = np.arange(xs.size)
        s_px = np.ones(xs.size, np.float32) if scale is None else scale.take(lin)

        def rescaled(v: NDArray[np.uint16]) -> F32:
            out = np.minimum(np.rint(v * s_px), bigf).astype(np.float32)
            out[v >= 65535] = bigf
            return out

        cv_ = raw if cfg.uniqueness > 0 else None
        c0 = rescaled(raw[n, idx])
        cm = rescaled(raw[n, np.clip(idx - 1, 0, n_d - 1)])
        cp = rescaled(raw[n, np.clip(idx + 1, 0, n_d - 1)])
        interior = (idx > 0) & (idx < n_d - 1) & (cm < big) & (cp < big)
        off = subpixel_offset(c0, cm, cp, interior, cfg.subpixel)
        disp = (idx + job.dmin).astype(np.float32) + off
        valid = c0 < big
        if cfg.lr_check and n_d > 1:
            # right pixel x - d is matched by left pixel x - idx + i at candidate i; those
            # pixels differ in window pixel count, so compare rescaled sums
            cols = (xs - idx)[:, None] + np.arange(n_d)[None, :]
            px = np.clip(cols, 0, wr - 1) + (lin - xs)[:, None]
            rc = flat.take(planes + px).astype(np.float32)
            if scale is not None and floor is not None:
                rc *= scale.take(px)
                rc += floor.take(px)
            rc[(cols < 0) | (cols >= wr)] = np.inf
            back = np.argmin(rc, axis=1)
            valid &= np.abs(back - idx) <= cfg.edge_lr_tolerance_px
        if cfg.min_texture > 0:
            valid &= ec.energy.reshape(-1).take(lin - ec.r0 * wr) >= cfg.min_texture
        conf = curvature_confidence(c0, cm, cp, interior, valid, cfg.window_px)
        if cfg.uniqueness > 0 and n_d > 3:
            far = np.abs(np.arange(n_d)[None, :] - idx[:, None]) > 1
            second = np.where(far, cv_ * s_px[:, None], np.inf).min(axis=1)
            valid &= uniqueness_margin(c0, second) >= cfg.uniqueness
        if job.invalid_l is not None:
            valid &= ~job.invalid_l[ec.ya + ys, job.x0 + xs]
        if job.invalid_r is not None:
            xr = np.clip(job.x0 + xs - (idx + job.dmin), 0, job.right.shape[1] - 1)
            valid &= ~job.invalid_r[ec.ya + ys, xr]
        disp[~valid] = np.nan
        conf = np.where(valid, conf, 0.0).astype(np.float32)
        return ys, xs, disp, conf

    def _select(self, vol: F32, best: NDArray[np.floating], rbest: NDArray[np.floating],
                big: int, job: MatchJob, ya: int, yb: int, energy: F32) -> tuple[F32, F32]:
        cfg = self.config
        n_d, hh, wr = vol.shape
        k = best.astype(np.int64)
        idx = k % n_d
        c0 = (k // n_d).astype(np.float32)
        plane_px = hh * wr
        lin = np.arange(plane_px).reshape(hh, wr)
        flat = vol.reshape(n_d, -1) if vol.flags["C_CONTIGUOUS"] else None
        im = np.clip(idx - 1, 0, n_d - 1)
        ip = np.clip(idx + 1, 0, n_d - 1)
        if flat is not None:
            cm = flat.reshape(-1).take(im * plane_px + lin)
            cp = flat.reshape(-1).take(ip * plane_px + lin)
        else:
            cm = np.take_along_axis(vol, im[None], axis=0)[0]
            cp = np.take_along_axis(vol, ip[None], axis=0)[0]
        interior = (idx > 0) & (idx < n_d - 1) & (cm < big) & (cp < big)
        off = subpixel_offset(c0, cm, cp, interior, cfg.subpixel)
        disp = (idx + job.dmin).astype(np.float32) + off
        valid = c0 < big
        if cfg.lr_check and n_d > 1:
            ridx = rbest.astype(np.int64) % n_d
            cols = np.arange(wr)[None, :] + (n_d - 1) - idx
            back = np.take_along_axis(ridx, cols, axis=1)
            valid &= np.abs(back - idx) <= cfg.lr_tolerance_px
        if cfg.min_texture > 0:
            valid &= energy >= cfg.min_texture
        conf = curvature_confidence(c0, cm, cp, interior, valid, cfg.window_px)
        if cfg.uniqueness > 0 and n_d > 3:
            second = np.full((hh, wr), np.inf, dtype=np.float32)
            for i in range(n_d):
                far = np.abs(idx - i) > 1
                np.minimum(second, np.where(far, vol[i], np.inf), out=second)
            valid &= uniqueness_margin(c0, second) >= cfg.uniqueness
        rows = np.arange(hh)[:, None]
        if job.invalid_l is not None:
            valid &= ~job.invalid_l[ya:yb, job.x0:job.x1]
        if job.invalid_r is not None:
            xr = np.clip(job.x0 + np.arange(wr)[None, :] - (idx + job.dmin), 0,
                         job.right.shape[1] - 1)
            valid &= ~job.invalid_r[ya + rows, xr]
        disp[~valid] = np.nan
        conf = np.where(valid, conf, 0.0).astype(np.float32)
        return disp, conf


