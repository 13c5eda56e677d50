"""Filter-bank stereo matcher: rectified pair -> float32 disparity map (NaN = no estimate).

Stage 5 of the client pipeline. Both images are described per pixel by the steerable
filter bank (filterbank.py). The default preset aggregates the L1 distance of those
descriptors semi-globally (sgm.py: dense, filled, with a separate confidence); the
``window`` preset and the thesis presets use the window matcher below. For each
disparity of the scene's range only, the L1 distance
between left and right descriptors is computed for the silhouette's bounding box only
(uint8 SIMD absdiff over all channels in one call), aggregated over a square window
(running-sum box filter), and the winner taken per pixel; equiangular subpixel refinement,
a left-right consistency check, a texture floor and a uniqueness ratio mark unreliable
pixels NaN. Rows are split over worker threads (OpenCV and NumPy release the GIL) with
enough overlap that the result does not depend on the split.

Disparity convention: left-image coordinates, x_right = x_left - d; the range is inclusive
and may be negative (verged rigs).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.filterbank import FilterBankConfig, SteerableFilterBank
from capture_client.stereo.pyramid import PyramidParams, pyramid_match
from capture_client.stereo.sgm import SgmParams, Workspace, sgm_match

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class MatcherConfig:
    """Options of :class:`FilterBankMatcher` (every field is also a ``match(**options)`` key).

    ``window_px``: side of the square cost-aggregation window (odd). ``subpixel``:
    ``"equiangular"`` (right for L1 costs), ``"parabola"`` or ``"none"``. ``lr_check``: keep a
    pixel only if the right view's winner points back to within ``lr_tolerance_px``.
    ``uniqueness``: minimum relative margin (second best - best) / second best, second best
    taken more than 1 px from the winner; 0 disables. ``min_texture``: local filter energy
    (grey levels^2) below which a pixel is declared textureless (NaN).
    ``masked_aggregation``: with a mask, only mask pixels enter a window's cost sum, so
    the textureless blue screen next to the silhouette cannot drag the object's edges
    (zeroing costs outside changes every candidate's sum by the same per-pixel factor, so
    no renormalisation is needed for the winner or the subpixel fit). ``threads``: worker
    threads splitting the rows (1 = run inline). ``coarse_to_fine``: ``"auto"`` (wide range
    over a large area, e.g. a general pair without silhouette), ``"on"`` or ``"off"``: match
    at half resolution first, then full-resolution tiles of ``tile_px`` (rows, cols) search
    only the disparities seen nearby at the coarse level.
    ``edge_window_px``: 0 (off) or an odd window smaller than ``window_px`` that re-decides
    the pixels within ``edge_band_px`` of a depth edge (3x3 disparity max - min above
    ``edge_jump_px``, a missing neighbour counts) or of the silhouette's inner edge, with
    its own left-right check (``edge_lr_tolerance_px``); direct (not coarse-to-fine) path
    only. Hard cases, bad-2 after post-processing at 256x256: textureless 2.31 -> 2.09 %,
    grey/black/white clothes 3.20 -> 2.59 %, thin limbs 1.24 -> 1.20 %; the walker at
    720x576: 0.866 -> 0.875 % at +10-25 % time, so the presets leave it off.

    ``aggregation``: ``"sgm"`` (the default preset) aggregates the filter-bank cost along 8
    paths (sgm.py) instead of over a window: ``sgm_p1`` / ``sgm_p2`` are the penalties per
    descriptor channel for a 1-px step and a larger jump (``sgm_reduced_p1`` at half
    resolution), ``sgm_p2_edge_grey`` lowers P2 across intensity steps,
    ``sgm_uniqueness`` is the margin a winner needs to count as sure, ``sgm_min_texture``
    the filter energy below which a pixel has no evidence of its own, ``fill`` fills the
    pixels that fail the left-right check (occlusions from the surface behind, mismatches
    from their neighbours) so the map is dense, ``sgm_max_cells`` (ROI pixels x
    disparities) switches to half resolution, ``sgm_subpixel_window_px`` the window of the
    subpixel re-fit. The window-only options above (``window_px``, coarse-to-fine, edge
    band, ``uniqueness``, ``min_texture``) belong to ``aggregation="window"``.
    """

    filters: FilterBankConfig = field(default_factory=FilterBankConfig)
    window_px: int = 7
    subpixel: str = "equiangular"
    lr_check: bool = True
    lr_tolerance_px: int = 1
    uniqueness: float = 0.0
    min_texture: float = 1.0
    masked_aggregation: bool = True
    coarse_to_fine: str = "off"
    coarse_levels: int = 2
    coarse_window_px: int = 5
    refine_radius_px: int = 2
    fine_level: int = 0
    threads: int = 2
    edge_window_px: int = 0
    edge_jump_px: float = 1.5
    edge_band_px: int = 2
    edge_lr_tolerance_px: int = 1
    aggregation: str = "window"
    sgm_p1: float = 10.0
    sgm_reduced_p1: float = 25.0
    sgm_min_texture: float = 0.05
    sgm_p2: float = 120.0
    sgm_p2_edge_grey: float = 10.0
    sgm_uniqueness: float = 0.01
    fill: bool = True
    sgm_max_cells: int = 6_000_000
    sgm_subpixel_window_px: int = 5

    def __post_init__(self) -> None:
        if self.window_px < 1 or self.window_px % 2 == 0:
            raise ValueError(f"MatcherConfig.window_px must be odd and >= 1, got {self.window_px}")
        if self.subpixel not in ("equiangular", "parabola", "none"):
            raise ValueError(f"MatcherConfig.subpixel must be 'equiangular', 'parabola' or "
                             f"'none', got {self.subpixel!r}")
        if self.coarse_to_fine not in ("auto", "on", "off"):
            raise ValueError(f"MatcherConfig.coarse_to_fine must be 'auto', 'on' or 'off', "
                             f"got {self.coarse_to_fine!r}")
        if self.coarse_levels < 1 or self.refine_radius_px < 1:
            raise ValueError(f"MatcherConfig.coarse_levels and refine_radius_px must be >= 1, "
                             f"got {self.coarse_levels}, {self.refine_radius_px}")
        if self.coarse_window_px < 1 or self.coarse_window_px % 2 == 0:
            raise ValueError(f"MatcherConfig.coarse_window_px must be odd and >= 1, got "
                             f"{self.coarse_window_px}")
        if not 0 <= self.fine_level <= 2:
            raise ValueError(f"MatcherConfig.fine_level must be 0, 1 or 2, got {self.fine_level}")
        if self.edge_window_px < 0 or (self.edge_window_px and (
                self.edge_window_px % 2 == 0 or self.edge_window_px >= self.window_px)):
            raise ValueError(f"MatcherConfig.edge_window_px must be 0 (off) or odd and smaller "
                             f"than window_px {self.window_px}, got {self.edge_window_px}")
        if self.threads < 1:
            raise ValueError(f"MatcherConfig.threads must be >= 1, got {self.threads}")
        if self.aggregation not in ("window", "sgm"):
            raise ValueError(f"MatcherConfig.aggregation must be 'window' or 'sgm', got "
                             f"{self.aggregation!r}")
        if not (0 < self.sgm_p1 <= self.sgm_p2):
            raise ValueError(f"MatcherConfig needs 0 < sgm_p1 <= sgm_p2, got {self.sgm_p1}, "
                             f"{self.sgm_p2}")
        if self.sgm_p2_edge_grey < 0 or not 0.0 <= self.sgm_uniqueness < 1.0:
            raise ValueError(f"MatcherConfig.sgm_p2_edge_grey must be >= 0 and "
                             f"sgm_uniqueness in [0, 1), got {self.sgm_p2_edge_grey}, "
                             f"{self.sgm_uniqueness}")
        if not 0.0 <= self.uniqueness < 1.0:
            raise ValueError(f"MatcherConfig.uniqueness must be in [0, 1), got {self.uniqueness}")


#: presets from fastest to most accurate; DEFAULT_PRESET is what a user gets without options
PRESETS: dict[str, MatcherConfig] = {
    "fast": MatcherConfig(filters=FilterBankConfig(
        orders=(1, 2), orientations_deg=((0.0, 90.0), (0.0, 60.0, 120.0))),
        window_px=5, uniqueness=0.0, coarse_to_fine="auto", fine_level=1),
    # dense by default: semi-global aggregation of the filter-bank cost (sgm.py), with the
    # sigma 1.5 (9x9 taps) bank; half resolution above sgm_max_cells (a full frame with a
    # wide range), full resolution inside a silhouette's box
    "balanced": MatcherConfig(filters=FilterBankConfig(sigmas_px=(1.5,)), aggregation="sgm"),
    # the window matcher of the earlier releases (sparse: NaN where the window cannot decide)
    "window": MatcherConfig(filters=FilterBankConfig(sigmas_px=(1.5,)), window_px=5,
                            coarse_to_fine="auto", fine_level=1),
    "thesis": MatcherConfig(),
    "accurate": MatcherConfig(filters=FilterBankConfig(sigmas_px=(2.0, 1.0)), window_px=9,
                              uniqueness=0.02, coarse_to_fine="auto"),
}
DEFAULT_PRESET = "balanced"
#: scene TOMLs say ``stereo_preset = "default"``
PRESET_ALIASES = {"default": DEFAULT_PRESET}

_FILTER_KEYS = {f.name for f in dataclasses.fields(FilterBankConfig)}
_MATCHER_KEYS = {f.name for f in dataclasses.fields(MatcherConfig)} - {"filters"}


def make_config(preset: str = DEFAULT_PRESET, **options: Any) -> MatcherConfig:
    """A :class:`MatcherConfig` from a preset name plus overrides of matcher or filter fields.

    Unknown names are rejected by name (``ValueError``), e.g. ``Invalid option 'windw_px'``.
    """
    preset = PRESET_ALIASES.get(preset, preset)
    if preset not in PRESETS:
        raise ValueError(f"unknown stereo preset {preset!r}; choose one of {', '.join(PRESETS)}")
    base = PRESETS[preset]
    filt = {k: v for k, v in options.items() if k in _FILTER_KEYS}
    mat = {k: v for k, v in options.items() if k in _MATCHER_KEYS}
    unknown = sorted(set(options) - set(filt) - set(mat))
    if unknown:
        raise ValueError(f"Invalid stereo option {unknown[0]!r}; valid options: "
                         f"{', '.join(sorted(_MATCHER_KEYS | _FILTER_KEYS))}")
    filters = dataclasses.replace(base.filters, **filt) if filt else base.filters
    return dataclasses.replace(base, filters=filters, **mat)


@dataclass
class MatchResult:
    """Disparity (H, W) float32 (NaN = none), confidence (H, W) float32 in [0, 1] (0 where
    NaN), and wall time per stage in ms (of the slowest worker)."""

    disparity: F32
    confidence: F32
    stage_ms: dict[str, float]


def to_grey(img: NDArray[Any], name: str) -> tuple[F32, BoolArray | None]:
    """Grey float32 (H, W) on the 0-255 scale and the mask of non-finite input pixels (or None).

    Accepts (H, W), (H, W, 1), (H, W, 3) BGR, (H, W, 4) BGRA; uint8 / uint16 / float inputs.
    """
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ValueError(f"{name} image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4); "
                         f"got shape {a.shape}")
    if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.integer)
                                   or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"{name} image must be an integer or float array, got {a.dtype}")
    bad: BoolArray | None = None
    if np.issubdtype(a.dtype, np.floating):
        finite = np.isfinite(a)
        if not finite.all():
            bad = ~finite if a.ndim == 2 else ~finite.all(axis=2)
            a = np.where(finite, a, 0.0)
        f = np.clip(a, -1e6, 1e6).astype(np.float32)
    else:
        f = a.astype(np.float32)
    if f.ndim == 3:
        f = cv2.cvtColor(f, cv2.COLOR_BGR2GRAY if f.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if bad is not None:
        f = _fill_nonfinite(f, bad)
    return np.ascontiguousarray(f), bad


def _check_image(a: NDArray[Any], name: str) -> None:
    """The checks of :func:`to_grey`, without converting (shape and dtype)."""
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"{name} image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4); "
                         f"got shape {a.shape}")
    if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.integer)
                                   or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"{name} image must be an integer or float array, got {a.dtype}")


def _grey_region(a: NDArray[Any], name: str, region: tuple[int, int, int, int]
                 ) -> tuple[F32, BoolArray | None]:
    """:func:`to_grey` of ``a[y0:y1, x0:x1]`` placed in a zero (H, W) frame (the matcher
    never reads outside the region), and its non-finite mask in the same frame."""
    y0, y1, x0, x1 = region
    h, w = a.shape[:2]
    if (y0, y1, x0, x1) == (0, h, 0, w):
        return to_grey(a, name)
    crop, bad_c = to_grey(a[y0:y1, x0:x1], name)
    grey = np.zeros((h, w), np.float32)
    grey[y0:y1, x0:x1] = crop
    bad = None
    if bad_c is not None:
        bad = np.zeros((h, w), bool)
        bad[y0:y1, x0:x1] = bad_c
    return grey, bad


def _fill_nonfinite(f: F32, bad: BoolArray) -> F32:
    """Give non-finite pixels the mean of their finite neighbours (growing inward), so one
    bad pixel spoils only itself rather than every filter window around it."""
    known = (~bad).astype(np.float32)
    vals = np.where(bad, 0.0, f).astype(np.float32)
    todo = bad.copy()
    for _ in range(64):
        if not todo.any() or not known.any():
            break
        num = cv2.boxFilter(vals, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(known, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        grow = todo & (den > 0.5)
        vals[grow] = num[grow] / den[grow]
        known[grow] = 1.0
        todo &= ~grow
    vals[todo] = 0.0
    return vals


class FilterBankMatcher:
    """Reusable matcher for a stream of same-sized frames (filter bank, thread pool, buffers).

    >>> m = FilterBankMatcher("balanced")
    >>> disp = m.match(left, right, -20, 20, mask=silhouette)
    """

    def __init__(self, config: MatcherConfig | str = DEFAULT_PRESET, **options: Any) -> None:
        if isinstance(config, str):
            config = make_config(config, **options)
        elif options:
            config = dataclasses.replace(config, **options)
        self.config = config
        self.bank = SteerableFilterBank(config.filters)
        self._pool: ThreadPoolExecutor | None = None
        # per thread: two pipeline workers may share one matcher
        self._workspaces = threading.local()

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
                   max_disparity: int, mask: NDArray[np.bool_] | None = None) -> MatchResult:
        """Like :meth:`match`, also returning the confidence and per-stage timings."""
        t0 = time.perf_counter()
        left_a, right_a = np.asarray(left), np.asarray(right)
        if left_a.shape != right_a.shape:
            raise ValueError(f"left and right images differ in shape: {left_a.shape} vs "
                             f"{right_a.shape}")
        dmin, dmax = _check_range(min_disparity, max_disparity)
        _check_image(left_a, "left")
        _check_image(right_a, "right")
        h, w = left_a.shape[:2]
        disp = np.full((h, w), np.nan, dtype=np.float32)
        conf = np.zeros((h, w), dtype=np.float32)
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != (h, w):
                raise ValueError(f"mask shape {m.shape} does not match the images ({h}, {w})")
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
        ctx = self.bank.margin_px + self.config.window_px // 2 + 2
        pyramid = self.config.aggregation == "window" and self._use_coarse_to_fine(
            y1 - y0, x1 - x0, dmax_e - dmin_e + 1, m is not None)
        region = (0, h, 0, w) if pyramid else (
            max(0, y0 - ctx), min(h, y1 + ctx),
            max(0, min(x0, x0 - dmax_e) - ctx), min(w, max(x1, x1 - dmin_e) + ctx))
        gl, bad_l = _grey_region(left_a, "left", region)
        gr, bad_r = _grey_region(right_a, "right", region)
        # a non-finite input pixel has no measurement, but its neighbours' descriptors are
        # sound (it was filled from them): invalidate it alone (nan_inf hard case: dilating
        # by 1 px lost ~31 % of the estimates and cost bad-2 2.71 vs 0.76 % after post)
        invalid_l, invalid_r = bad_l, bad_r
        agg_mask = m if (m is not None and self.config.masked_aggregation) else None
        job = _Job(gl, gr, dmin_e, dmax_e, x0, x1, invalid_l, invalid_r, agg_mask)
        stage_ms["prepare"] = (time.perf_counter() - t0) * 1e3
        if self.config.aggregation == "sgm":
            return self._match_sgm(job, (y0, y1, x0, x1), m, stage_ms)
        if pyramid:
            return self._match_pyramid(job, m, stage_ms)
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
            band = self._edge_band(disp[y0:y1, x0:x1], None if m is None else m[y0:y1, x0:x1])
            edge_tasks = [(o[3], band[a - y0:b - y0])
                          for (_, a, b), o in zip(tasks, outs, strict=True)]
            fixes = self._map_bands(lambda k, _: self._edge_select(*edge_tasks[k]),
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
        return MatchResult(disp, conf, stage_ms)

    def _match_sgm(self, job: _Job, roi: tuple[int, int, int, int], m: BoolArray | None,
                   stage_ms: dict[str, float]) -> MatchResult:
        """Semi-global aggregation of the filter-bank cost (sgm.py), filled and dense."""
        cfg = self.config
        params = SgmParams(cfg.sgm_p1, cfg.sgm_p2, cfg.sgm_p2_edge_grey, cfg.sgm_uniqueness,
                           cfg.lr_tolerance_px if cfg.lr_check else -1, cfg.fill,
                           cfg.sgm_max_cells, cfg.subpixel, cfg.sgm_min_texture,
                           cfg.sgm_subpixel_window_px, cfg.sgm_reduced_p1)
        res = sgm_match(self.bank, params, job.left, job.right, job.dmin, job.dmax, roi, m,
                        job.invalid_l, job.invalid_r, self._map_bands, cfg.threads,
                        self._workspace())
        stage_ms.update(res.stage_ms)
        return MatchResult(res.disparity, res.confidence, stage_ms)

    def _workspace(self) -> Workspace:
        ws = getattr(self._workspaces, "ws", None)
        if ws is None:
            ws = self._workspaces.ws = Workspace()
        return ws

    def _run(self, tasks: list[tuple[_Job, int, int]]
             ) -> list[tuple[F32, F32, dict[str, float], _EdgeCosts | None]]:
        if len(tasks) == 1 or self.config.threads == 1:
            return [self._match_rows(j, a, b) for j, a, b in tasks]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.config.threads, thread_name_prefix="stereo")
        futs = [self._pool.submit(self._match_rows, j, a, b) for j, a, b in tasks]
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

    def _match_pyramid(self, job: _Job, m: BoolArray | None, stage_ms: dict[str, float]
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
        return MatchResult(disp, conf, stage_ms)

    def _match_reduced(self, job: _Job, params: PyramidParams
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
        n = self.config.threads
        rows = y1 - y0
        # below ~32 rows per worker the overlap costs more than the second core gains
        n = max(1, min(n, rows // 32))
        edges = [y0 + (rows * i) // n for i in range(n + 1)]
        return [(edges[i], edges[i + 1]) for i in range(n)]

    def _match_rows(self, job: _Job, ya: int, yb: int
                    ) -> tuple[F32, F32, dict[str, float], _EdgeCosts | None]:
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
            edge = _EdgeCosts(vol_e, r0, scale_e, floor_e, big, job, ya,
                              energies[0][r0:r1, job.x0 - cx0:job.x1 - cx0])
        return disp, conf, ms, edge

    def _edge_band(self, disp: F32, mask: BoolArray | None) -> BoolArray:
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

    def _edge_select(self, ec: _EdgeCosts | None, band: BoolArray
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
        with np.errstate(divide="ignore", invalid="ignore"):
            if cfg.subpixel == "equiangular":
                den = 2.0 * (np.maximum(cm, cp) - c0)
            elif cfg.subpixel == "parabola":
                den = 2.0 * (cm - 2.0 * c0 + cp)
            else:
                den = np.zeros_like(c0)
            off = np.where(den > 0, (cm - cp) / den, 0.0)
        off = np.where(interior, np.clip(off, -0.5, 0.5), 0.0)
        disp = (idx + job.dmin).astype(np.float32) + off.astype(np.float32)
        valid = c0 < big
        if cfg.lr_check and n_d > 1:
            # right pixel x - d is matched by left pixel x - idx + i at candidate i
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
        with np.errstate(divide="ignore", invalid="ignore"):
            curv = np.where(interior, np.maximum(cm, cp) - c0, 0.0)
            conf = np.where(valid, curv / (curv + c0 / max(1, cfg.window_px) + 1.0), 0.0)
        if cfg.uniqueness > 0 and n_d > 3:
            far = np.abs(np.arange(n_d)[None, :] - idx[:, None]) > 1
            second = np.where(far, cv_ * s_px[:, None], np.inf).min(axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                margin = np.where(np.isfinite(second), (second - c0) / second, 1.0)
            valid &= margin >= cfg.uniqueness
        if job.invalid_l is not None:
            valid &= ~job.invalid_l[ec.ya + ys, job.x0 + xs]
        if job.invalid_r is not None:
            xr = np.clip(job.x0 + xs - (idx + job.dmin), 0, job.right.shape[1] - 1)
            valid &= ~job.invalid_r[ec.ya + ys, xr]
        disp[~valid] = np.nan
        conf = np.where(valid, conf, 0.0).astype(np.float32)
        return ys, xs, disp, conf

    def _select(self, vol: F32, best: NDArray[np.floating], rbest: NDArray[np.floating],
                big: int, job: _Job, ya: int, yb: int, energy: F32) -> tuple[F32, F32]:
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
        with np.errstate(divide="ignore", invalid="ignore"):
            if cfg.subpixel == "equiangular":
                den = 2.0 * (np.maximum(cm, cp) - c0)
                off = np.where(den > 0, (cm - cp) / den, 0.0)
            elif cfg.subpixel == "parabola":
                den = 2.0 * (cm - 2.0 * c0 + cp)
                off = np.where(den > 0, (cm - cp) / den, 0.0)
            else:
                off = np.zeros_like(c0)
        off = np.where(interior, np.clip(off, -0.5, 0.5), 0.0)
        disp = (idx + job.dmin).astype(np.float32) + off.astype(np.float32)
        valid = c0 < big
        if cfg.lr_check and n_d > 1:
            ridx = rbest.astype(np.int64) % n_d
            cols = np.arange(wr)[None, :] + (n_d - 1) - idx
            back = np.take_along_axis(ridx, cols, axis=1)
            valid &= np.abs(back - idx) <= cfg.lr_tolerance_px
        if cfg.min_texture > 0:
            valid &= energy >= cfg.min_texture
        # confidence: curvature of the cost at the winner relative to its level
        with np.errstate(divide="ignore", invalid="ignore"):
            curv = np.where(interior, np.maximum(cm, cp) - c0, 0.0)
            conf = np.where(valid, curv / (curv + c0 / max(1, cfg.window_px) + 1.0), 0.0)
        if cfg.uniqueness > 0 and n_d > 3:
            second = np.full((hh, wr), np.inf, dtype=np.float32)
            for i in range(n_d):
                far = np.abs(idx - i) > 1
                np.minimum(second, np.where(far, vol[i], np.inf), out=second)
            with np.errstate(divide="ignore", invalid="ignore"):
                margin = np.where(np.isfinite(second), (second - c0) / second, 1.0)
            valid &= margin >= cfg.uniqueness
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


@dataclass
class _Job:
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
class _EdgeCosts:
    """A chunk's small-window sums (n_d, rows with context, ROI cols), its output rows
    starting at ``r0``, and what its band select needs (scale, floor on the same grid)."""

    vol: NDArray[np.uint16]
    r0: int
    scale: F32 | None
    floor: F32 | None
    big: int
    job: _Job
    ya: int
    energy: F32


def _check_range(min_disparity: int, max_disparity: int) -> tuple[int, int]:
    try:
        lo, hi = float(min_disparity), float(max_disparity)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"disparity range must be numbers, got {min_disparity!r}, "
                         f"{max_disparity!r}") from exc
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise ValueError(f"disparity range must be finite, got [{lo}, {hi}]")
    if lo > hi:
        raise ValueError(f"min_disparity {min_disparity} > max_disparity {max_disparity}")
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
