"""Filter-bank stereo matcher: rectified pair -> float32 disparity map (NaN = no estimate).

Stage 5 of the client pipeline: the public API of the stereo core. Both images are
described per pixel by the steerable filter bank (filterbank.py) and the L1 distance of
those descriptors is the matching cost, for the scene's disparity range only and inside
the silhouette's bounding box only. The default preset aggregates it semi-globally
(sgm.py: dense, occlusions filled, confidence apart); the ``window`` and thesis presets
aggregate it over a square window (window.py, with pyramid.py for wide ranges over large
areas). This module holds the reusable matcher (thread pool, buffers) that checks the
inputs, finds the ROI and dispatches, and the one-shot ``match``; the options and presets
are in config.py (re-exported here).

Disparity convention: left-image coordinates, x_right = x_left - d; the range is inclusive
and may be negative (verged rigs).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.alignment import estimate_row_offset, profile_row_offset, shift_rows
from capture_client.stereo.bands import split_even
from capture_client.stereo.config import (
    DEFAULT_PRESET,
    PRESET_ALIASES,
    PRESETS,
    MatcherConfig,
    make_config,
)
from capture_client.stereo.filterbank import SteerableFilterBank
from capture_client.stereo.inputs import check_image, grey_region
from capture_client.stereo.pyramid import PyramidParams, pyramid_match
from capture_client.stereo.refine import refine_disparity
from capture_client.stereo.row_alignment import CONFIRM_ROWS, AlignmentStep, RowAlignment
from capture_client.stereo.sgm import SgmParams, Workspace, sgm_match
from capture_client.stereo.window import EdgeCosts, MatchJob, WindowAggregator
from common.errors import StereoInputError

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]
log = logging.getLogger("capture_client.stereo")

#: most matches of one frame while its row offset converges (alignment.py)
ALIGN_PASSES = 3
#: largest row offset compensated (a rig further off needs recalibrating)
MAX_ROW_SHIFT = 6.0

__all__ = ["DEFAULT_PRESET", "PRESETS", "PRESET_ALIASES", "FilterBankMatcher", "MatchResult",
           "MatcherConfig", "make_config", "match"]


@dataclass
class MatchResult:
    """Disparity (H, W) float32 (NaN = none), confidence (H, W) float32 in [0, 1] (0 where
    NaN), wall time per stage in ms (of the slowest worker), and the rows by which the right
    image was moved up to meet the left's (alignment.py; 0 when aligned)."""

    disparity: F32
    confidence: F32
    stage_ms: dict[str, float]
    row_shift_px: float = 0.0


class FilterBankMatcher:
    """Reusable matcher for a stream of same-sized frames (filter bank, thread pool, buffers).

    >>> m = FilterBankMatcher("balanced")
    >>> disp = m.match(left, right, -20, 20, mask=silhouette)
    """

    def __init__(self, config: MatcherConfig | str = DEFAULT_PRESET, *,
                 alignment: RowAlignment | None = None, **options: Any) -> None:
        if isinstance(config, str):
            config = make_config(config, **options)
        elif options:
            config = dataclasses.replace(config, **options)
        self.config = config
        self.bank = SteerableFilterBank(config.filters)
        self.mask_bank = (self.bank if config.mask_filters is None
                          else SteerableFilterBank(config.mask_filters))
        self._window = WindowAggregator(config, self.bank)
        self._refine = config.refine_params()
        self._pool: ThreadPoolExecutor | None = None
        # per thread: two pipeline workers may share one matcher
        self._workspaces = threading.local()
        # the stream's vertical misalignment (alignment.py): this matcher's own, or the
        # one a pipeline's workers share (row_alignment.py)
        self.alignment = alignment if alignment is not None else RowAlignment()

    @property
    def row_shift_px(self) -> float:
        """Rows the right image is moved up to meet the left's on this stream (alignment.py;
        0 while the rig is aligned)."""
        return self.alignment.shift_px

    def close(self) -> None:
        """Stop the worker threads (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> FilterBankMatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    # ------------------------------------------------------------------ public API
    def match(self, left: NDArray[Any], right: NDArray[Any], min_disparity: int,
              max_disparity: int, mask: NDArray[np.bool_] | None = None) -> F32:
        """Disparity (H, W) float32 of a rectified pair; NaN where there is no estimate.

        left, right: (H, W) grey or (H, W, 3) BGR, uint8 / float on the 0-255 scale, same
        shape. The range [min_disparity, max_disparity] is inclusive (may be negative).
        mask: bool (H, W); estimates only inside it (NaN elsewhere).
        """
        return self.match_full(left, right, min_disparity, max_disparity, mask).disparity

    def match_full(self, left: NDArray[Any], right: NDArray[Any], min_disparity: int,
                   max_disparity: int, mask: NDArray[np.bool_] | None = None, *,
                   step: AlignmentStep | None = None) -> MatchResult:
        """Like :meth:`match`, also returning the confidence and per-stage timings.

        ``step``: the frame's place in a stream whose row offset several matchers share
        (``RowAlignment.begin``; the caller closes it); None: the next frame of this
        matcher's own stream."""
        if step is not None or not self.config.align_rows:
            return self._match_full(left, right, min_disparity, max_disparity, mask, step)
        own = self.alignment.begin(self.alignment.next_index())
        try:
            return self._match_full(left, right, min_disparity, max_disparity, mask, own)
        finally:
            own.close()

    def _match_full(self, left: NDArray[Any], right: NDArray[Any], min_disparity: int,
                    max_disparity: int, mask: NDArray[np.bool_] | None,
                    step: AlignmentStep | None) -> MatchResult:
        t0 = time.perf_counter()
        left_a, right_a = np.asarray(left), np.asarray(right)
        if left_a.shape != right_a.shape:
            raise StereoInputError(f"left and right images differ in shape: {left_a.shape} vs "
                                   f"{right_a.shape}", field="right",
                                   hint="rectify both images with the same maps and size")
        dmin, dmax = _check_range(min_disparity, max_disparity)
        check_image(left_a, "left")
        check_image(right_a, "right")
        h, w = left_a.shape[:2]
        disp = np.full((h, w), np.nan, dtype=np.float32)
        conf = np.zeros((h, w), dtype=np.float32)
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != (h, w):
                raise StereoInputError(f"mask shape {m.shape} does not match the images "
                                       f"({h}, {w})", field="mask",
                                       hint="give a silhouette of the left image's size")
            m = m.astype(bool, copy=False)
        else:
            m = None
        stage_ms = {"prepare": 0.0, "filters": 0.0, "cost": 0.0, "select": 0.0}
        if h == 0 or w == 0:
            return MatchResult(disp, conf, stage_ms)
        # ROI: the mask's bounding box; only disparities that can land inside the image
        if m is not None:
            rows = np.flatnonzero(m.any(axis=1))
            if rows.size == 0:
                stage_ms["prepare"] = (time.perf_counter() - t0) * 1e3
                return MatchResult(disp, conf, stage_ms)
            cols = np.flatnonzero(m.any(axis=0))
            y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        else:
            y0, y1, x0, x1 = 0, h, 0, w
        dmin_e, dmax_e = max(dmin, x0 - w + 1), min(dmax, x1 - 1)
        if dmin_e > dmax_e:
            stage_ms["prepare"] = (time.perf_counter() - t0) * 1e3
            return MatchResult(disp, conf, stage_ms)
        # grey only where a descriptor is read: the ROI and every right column it can
        # reach, with the filters' and the window's context (a silhouette's box is a
        # fifth of a 720x576 frame: the whole-frame conversion cost more than its match)
        ctx = max(self.bank.margin_px, self.mask_bank.margin_px) + self.config.window_px // 2 + 2
        pyramid = self.config.aggregation == "window" and self._use_coarse_to_fine(
            y1 - y0, x1 - x0, dmax_e - dmin_e + 1, m is not None)
        region = (0, h, 0, w) if pyramid else (
            max(0, y0 - ctx), min(h, y1 + ctx),
            max(0, min(x0, x0 - dmax_e) - ctx), min(w, max(x1, x1 - dmin_e) + ctx))
        gl, bad_l = grey_region(left_a, "left", region)
        gr, bad_r = grey_region(right_a, "right", region)
        # a non-finite input pixel has no measurement, but its neighbours' descriptors are
        # sound (it was filled from them): bad_l / bad_r invalidate it alone (nan_inf hard
        # case: dilating by 1 px lost ~31 % of the estimates, bad-2 2.71 vs 0.76 % after post)
        agg_mask = m if (m is not None and self.config.masked_aggregation) else None
        stage_ms["prepare"] = (time.perf_counter() - t0) * 1e3
        roi = (y0, y1, x0, x1)
        if not self.config.align_rows or step is None:
            job = MatchJob(gl, gr, dmin_e, dmax_e, x0, x1, bad_l, bad_r, agg_mask)
            return self._dispatch(job, m, roi, pyramid, stage_ms)
        # the right image moved by the stream's row offset (alignment.py); the frames the
        # schedule names measure it again (row_alignment.py), and one whose own match shows
        # half a row more is matched again with it
        shift, check = step.shift_px, step.measure
        align_ms = 0.0     # the measurements, and every pass after the first
        if check and step.index == 0:
            # a stream's first frame starts from the rows' own profiles, so a misaligned
            # pair is not matched twice or three times (one photographed pair: 2.2x SGBM's
            # time); an offset below what would call for another pass is left to the match
            t_a = time.perf_counter()
            prior = profile_row_offset(gl, gr, roi)
            if prior is not None and abs(prior) >= CONFIRM_ROWS:
                shift = float(np.clip(prior, -MAX_ROW_SHIFT, MAX_ROW_SHIFT))
            align_ms += (time.perf_counter() - t_a) * 1e3
        for k in range(ALIGN_PASSES):
            t_p = time.perf_counter()
            gr_s, bad_rs = shift_rows(gr, shift, bad_r)
            job = MatchJob(gl, gr_s, dmin_e, dmax_e, x0, x1, bad_l, bad_rs, agg_mask)
            res = self._dispatch(job, m, roi, pyramid, dict(stage_ms))
            if k > 0:
                align_ms += (time.perf_counter() - t_p) * 1e3
            if not check:
                break
            t_a = time.perf_counter()
            off = estimate_row_offset(gl, gr_s, res.disparity, res.confidence, roi)
            align_ms += (time.perf_counter() - t_a) * 1e3
            res.stage_ms["align"] = align_ms
            if off is None or abs(off) < 0.5 or k == ALIGN_PASSES - 1:
                break
            shift = float(np.clip(shift + off, -MAX_ROW_SHIFT, MAX_ROW_SHIFT))
        if abs(shift - step.shift_px) >= CONFIRM_ROWS:
            log.warning("stereo: the right image's rows lie %.1f px %s the left's (the rig's "
                        "rectification is off: recalibrate); matching with them moved back",
                        abs(shift), "below" if shift > 0 else "above")
        step.report(shift)
        res.row_shift_px = shift
        return res

    def _dispatch(self, job: MatchJob, m: BoolArray | None, roi: tuple[int, int, int, int],
                  pyramid: bool, stage_ms: dict[str, float]) -> MatchResult:
        """One match of a prepared job by the configured aggregation."""
        y0, y1, x0, x1 = roi
        if self.config.aggregation == "sgm":
            return self._refined(job, m, self._match_sgm(job, roi, m, stage_ms), roi)
        if pyramid:
            return self._match_pyramid(job, m, stage_ms)
        h, w = job.left.shape
        disp = np.full((h, w), np.nan, dtype=np.float32)
        conf = np.zeros((h, w), dtype=np.float32)
        tasks = [(job, a, b) for a, b in self._split_rows(y0, y1)]
        outs = self._run(tasks)
        n_workers = max(1, min(self.config.threads, len(tasks)))
        for (tj, a, b), (d_chunk, c_chunk, _, _) in zip(tasks, outs, strict=True):
            disp[a:b, tj.x0:tj.x1] = d_chunk
            conf[a:b, tj.x0:tj.x1] = c_chunk
        if self.config.edge_window_px > 0:
            # the band comes from the whole map (not per chunk) so it does not depend on
            # the row split; each chunk then re-decides its band pixels with its small window
            t_e = time.perf_counter()
            band = self._window.edge_band(disp[y0:y1, x0:x1],
                                          None if m is None else m[y0:y1, x0:x1])
            edge_tasks = [(o[3], band[a - y0:b - y0])
                          for (_, a, b), o in zip(tasks, outs, strict=True)]
            fixes = self._map_bands(lambda k, _: self._window.edge_select(*edge_tasks[k]),
                                    [(k, k) for k in range(len(edge_tasks))])
            for (_, a, _), (ys, xs, d3, c3) in zip(tasks, fixes, strict=True):
                disp[a + ys, x0 + xs] = d3
                conf[a + ys, x0 + xs] = c3
            stage_ms["edge"] = (time.perf_counter() - t_e) * 1e3
        for _, (_, _, ms, _) in zip(tasks, outs, strict=True):
            for k, v in ms.items():
                # one chunk per worker: the slowest; many tiles: their share of the wall
                stage_ms[k] = (max(stage_ms[k], v) if len(tasks) <= n_workers
                               else stage_ms[k] + v / n_workers)
        if m is not None:
            disp[~m] = np.nan
            conf[~m] = 0.0
        return self._refined(job, m, MatchResult(disp, conf, stage_ms), roi)

    def _refined(self, job: MatchJob, m: BoolArray | None, res: MatchResult,
                 roi: tuple[int, int, int, int] | None = None) -> MatchResult:
        """``res`` with the refinement by warping (refine.py) inside the mask, if any."""
        params = self._refine
        if m is None or params.iters == 0:
            return res
        t0 = time.perf_counter()
        refine_disparity(job.left, job.right, res.disparity, m, params, job.dmin, job.dmax,
                         res.confidence, roi, in_place=True)
        res.stage_ms["refine"] = (time.perf_counter() - t0) * 1e3
        return res

    def _match_sgm(self, job: MatchJob, roi: tuple[int, int, int, int], m: BoolArray | None,
                   stage_ms: dict[str, float]) -> MatchResult:
        """Semi-global aggregation of the filter-bank cost (sgm.py), filled and dense."""
        cfg = self.config
        params = SgmParams(cfg.sgm_p1, cfg.sgm_p2, cfg.sgm_p2_edge_grey, cfg.sgm_uniqueness,
                           cfg.lr_tolerance_px if cfg.lr_check else -1, cfg.fill,
                           cfg.sgm_max_cells, cfg.subpixel, cfg.sgm_min_texture,
                           cfg.sgm_subpixel_window_px, cfg.sgm_reduced_p1,
                           cfg.sgm_reduced_edge_window_px, cfg.sgm_reduced_band_px,
                           cfg.interlace, cfg.sgm_interlaced_p1, cfg.sgm_interlaced_p2)
        bank = self.bank if m is None else self.mask_bank
        res = sgm_match(bank, params, job.left, job.right, job.dmin, job.dmax, roi, m,
                        job.invalid_l, job.invalid_r, self._map_bands, cfg.threads,
                        self._workspace())
        stage_ms.update(res.stage_ms)
        return MatchResult(res.disparity, res.confidence, stage_ms)

    def _workspace(self) -> Workspace:
        ws = getattr(self._workspaces, "ws", None)
        if ws is None:
            ws = self._workspaces.ws = Workspace()
        return ws

    def _run(self, tasks: list[tuple[MatchJob, int, int]]
             ) -> list[tuple[F32, F32, dict[str, float], EdgeCosts | None]]:
        if len(tasks) == 1 or self.config.threads == 1:
            return [self._window.match_rows(j, a, b) for j, a, b in tasks]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.config.threads, thread_name_prefix="stereo")
        futs = [self._pool.submit(self._window.match_rows, j, a, b) for j, a, b in tasks]
        return [f.result() for f in futs]

    def _use_coarse_to_fine(self, rows: int, cols: int, n_d: int, masked: bool) -> bool:
        mode = self.config.coarse_to_fine
        if mode == "off":
            return False
        s = 2 ** self.config.coarse_levels
        big_enough = rows >= 16 * s and cols >= 16 * s and n_d >= 4 * s
        if mode == "on":
            return big_enough
        # auto: a wide range over a large area without a silhouette (a general pair); a
        # silhouette ROI with the scene's range is cheaper matched directly (bench)
        return big_enough and not masked and n_d >= 48 and rows * cols >= 150_000

    def _match_pyramid(self, job: MatchJob, m: BoolArray | None, stage_ms: dict[str, float]
                       ) -> MatchResult:
        """The whole frame coarse-to-fine (pyramid.py); the mask only crops the output."""
        cfg = self.config
        h = job.left.shape[0]
        params = PyramidParams(cfg.window_px, cfg.coarse_window_px, cfg.coarse_levels,
                               cfg.refine_radius_px, cfg.lr_tolerance_px, cfg.min_texture)
        if cfg.fine_level == 0:
            disp, conf, ms = pyramid_match(self.bank, params, job.left, job.right, job.dmin,
                                           job.dmax, job.invalid_l, job.invalid_r,
                                           self._split_rows(0, h), self._map_bands)
        else:
            disp, conf, ms = self._match_reduced(job, params)
        stage_ms.update(ms)
        if m is not None:
            disp[~m] = np.nan
            conf[~m] = 0.0
        return self._refined(job, m, MatchResult(disp, conf, stage_ms))

    def _match_reduced(self, job: MatchJob, params: PyramidParams
                       ) -> tuple[F32, F32, dict[str, float]]:
        """Coarse-to-fine on the images reduced ``fine_level`` times, the disparity scaled
        back and spread to full resolution (each output pixel takes the estimate of the
        reduced pixel that covers it: no mixing across depth edges or holes)."""
        t0 = time.perf_counter()
        h, w = job.left.shape
        s = 2 ** self.config.fine_level
        gl, gr = job.left, job.right
        for _ in range(self.config.fine_level):
            gl, gr = cv2.pyrDown(gl), cv2.pyrDown(gr)
        inv_l = _reduce_mask(job.invalid_l, gl.shape)
        inv_r = _reduce_mask(job.invalid_r, gr.shape)
        lo, hi = int(np.floor(job.dmin / s)), int(np.ceil(job.dmax / s))
        t_prep = (time.perf_counter() - t0) * 1e3
        d_s, c_s, ms = pyramid_match(self.bank, params, gl, gr, lo, hi, inv_l, inv_r,
                                     self._split_rows(0, gl.shape[0]), self._map_bands)
        t1 = time.perf_counter()
        disp = cv2.resize(d_s * np.float32(s), (w, h), interpolation=cv2.INTER_NEAREST)
        conf = cv2.resize(c_s, (w, h), interpolation=cv2.INTER_NEAREST)
        outside = (disp < job.dmin) | (disp > job.dmax)
        disp[outside] = np.nan
        conf[outside] = 0.0
        ms["select"] += (time.perf_counter() - t1) * 1e3
        ms["filters"] += t_prep
        return disp, conf, ms

    def _map_bands(self, fn: Callable[[int, int], Any], bands: Sequence[tuple[int, int]]
                   ) -> list[Any]:
        if len(bands) == 1 or self.config.threads == 1:
            return [fn(a, b) for a, b in bands]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.config.threads, thread_name_prefix="stereo")
        futs = [self._pool.submit(fn, a, b) for a, b in bands]
        return [f.result() for f in futs]

    # ------------------------------------------------------------------ internals
    def _split_rows(self, y0: int, y1: int) -> list[tuple[int, int]]:
        # below ~32 rows per worker the overlap costs more than the second core gains
        return split_even(y0, y1, self.config.threads, 32)

def _check_range(min_disparity: int, max_disparity: int) -> tuple[int, int]:
    try:
        lo, hi = float(min_disparity), float(max_disparity)
    except (TypeError, ValueError) as exc:
        raise StereoInputError(f"disparity range must be numbers, got {min_disparity!r}, "
                               f"{max_disparity!r}", field="min_disparity") from exc
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise StereoInputError(f"disparity range must be finite, got [{lo}, {hi}]",
                               field="min_disparity" if not np.isfinite(lo)
                               else "max_disparity")
    if lo > hi:
        raise StereoInputError(f"min_disparity {min_disparity} > max_disparity "
                               f"{max_disparity}", field="min_disparity",
                               hint="give the smaller disparity first (it may be negative)")
    return int(np.floor(lo)), int(np.ceil(hi))


def _reduce_mask(bad: BoolArray | None, shape: tuple[int, ...]) -> BoolArray | None:
    """A full-resolution invalid mask on a reduced grid: a reduced pixel is invalid when any
    full-resolution pixel it covers is."""
    if bad is None:
        return None
    s = bad.shape[0] // shape[0] if shape[0] else 1
    grown = _dilate(bad, max(1, s // 2))
    assert grown is not None
    return cv2.resize(grown.astype(np.uint8), (shape[1], shape[0]),
                      interpolation=cv2.INTER_NEAREST).astype(bool)


def _dilate(bad: BoolArray | None, radius: int) -> BoolArray | None:
    if bad is None:
        return None
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(bad.astype(np.uint8), k).astype(bool)


def match(left: NDArray[Any], right: NDArray[Any], min_disparity: int, max_disparity: int,
          mask: NDArray[np.bool_] | None = None, *, preset: str = DEFAULT_PRESET,
          **options: Any) -> F32:
    """Disparity map of a rectified pair: float32 (H, W), x_right = x_left - d, NaN = none.

    One-shot form of :class:`FilterBankMatcher` (build one of those for a video stream).
    ``preset``: one of :data:`PRESETS` (fast, balanced, accurate); ``options``: overrides of
    :class:`MatcherConfig` / :class:`FilterBankConfig` fields, e.g. ``window_px=9``.
    """
    with FilterBankMatcher(make_config(preset, **options)) as m:
        return m.match(left, right, min_disparity, max_disparity, mask)
