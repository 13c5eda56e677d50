"""Disparity error removal, silhouette-bounded smoothing, cropping and relief conversion.

Stage 6 of the client pipeline (thesis 4.4.5-4.4.7), between the matcher and the encoder.
Each step is a small pure function on a float32 disparity map (NaN = invalid) and can be
switched off in :class:`PostprocessConfig`; :class:`DisparityPostprocessor` runs the enabled
steps in order and times each one: crop to the silhouette, remove specks (small connected
islands of similar disparity), remove spikes (pixels far from their neighbourhood median,
typical at occlusion edges), fill holes inside the silhouette from valid neighbours, and an
edge-preserving smoothing that never mixes in pixels outside the silhouette. Disparity ->
depth -> relief height goes through the rig geometry (common.geometry.StereoRig).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]

#: steps in the order they run (each switchable by the PostprocessConfig field of that name)
STEPS = ("crop", "remove_specks", "remove_spikes", "fill_holes", "smooth")


@dataclass(frozen=True)
class PostprocessConfig:
    """Which post-processing steps run, and their parameters (px = disparity pixels).

    ``speck_max_px``: islands up to this many pixels whose disparities differ from their
    surroundings by more than ``speck_diff_px`` are removed, except where the silhouette is
    thinner than ``speck_keep_thin_px`` (0 = nowhere). ``spike_threshold_px``: a pixel
    more than this from its 5x5 valid-neighbour median is removed. ``fill_max_iters``: hole
    filling grows valid values inward one pixel per iteration (holes wider than twice this
    stay NaN: explicit 'invalid' rather than invented depth). ``smooth_sigma_px``: spatial
    sigma of the bilateral smoothing, ``smooth_range_px``: its disparity sigma (keeps depth
    edges inside the silhouette).
    """

    crop: bool = True
    remove_specks: bool = True
    speck_max_px: int = 100
    speck_diff_px: float = 1.0
    speck_keep_thin_px: int = 5
    remove_spikes: bool = True
    spike_threshold_px: float = 2.0
    fill_holes: bool = True
    fill_max_iters: int = 24
    smooth: bool = True
    smooth_sigma_px: float = 1.5
    smooth_range_px: float = 1.0

    def __post_init__(self) -> None:
        if self.speck_max_px < 0 or self.fill_max_iters < 0:
            raise ValueError("PostprocessConfig: speck_max_px and fill_max_iters must be >= 0")
        if self.smooth_sigma_px <= 0 or self.smooth_range_px <= 0:
            raise ValueError("PostprocessConfig: smoothing sigmas must be > 0")


@dataclass
class PostprocessResult:
    disparity: F32
    stage_ms: dict[str, float] = field(default_factory=dict)


def _as_disp(disparity: NDArray[Any]) -> F32:
    d = np.asarray(disparity)
    if d.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got shape {d.shape}")
    out = d.astype(np.float32, copy=True)
    out[~np.isfinite(out)] = np.nan
    return out


def _as_mask(mask: NDArray[Any] | None, shape: tuple[int, ...]) -> BoolArray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"silhouette shape {m.shape} does not match the disparity {shape}")
    return m.astype(bool, copy=False)


def crop_to_silhouette(disparity: F32, silhouette: BoolArray | None) -> F32:
    """NaN outside the silhouette (a copy)."""
    out = _as_disp(disparity)
    if silhouette is not None:
        out[~_as_mask(silhouette, out.shape)] = np.nan  # type: ignore[operator]
    return out


def remove_specks(disparity: F32, max_size_px: int = 100, max_diff_px: float = 1.0,
                  silhouette: BoolArray | None = None, keep_thin_px: int = 0) -> F32:
    """Remove connected islands of <= ``max_size_px`` pixels (neighbours within
    ``max_diff_px`` are connected) — isolated false matches. Uses cv2.filterSpeckles on a
    1/16 px fixed-point copy.

    With a ``silhouette`` and ``keep_thin_px`` > 0, islands are kept where the silhouette
    itself is thinner than ``keep_thin_px`` (what a morphological opening of that size
    removes): a thin limb is small because the silhouette is, not because it is noise
    (thin_limbs hard case: bad-2 after post 1.92 -> see bench)."""
    out = _as_disp(disparity)
    if out.size == 0 or max_size_px <= 0:
        return out
    valid = np.isfinite(out)
    if not valid.any():
        return out
    # an island of a quarter of all estimates is no speck (tiny images, small silhouettes)
    max_size_px = min(int(max_size_px), int(valid.sum()) // 4)
    if max_size_px <= 0:
        return out
    lo = float(np.min(out[valid]))
    hi = float(np.max(out[valid]))
    # fixed point relative to the minimum keeps any range inside int16 (clip absurd ones)
    scale = 16.0 if (hi - lo) * 16.0 < 32000 else 32000.0 / max(hi - lo, 1e-6)
    fixed = np.where(valid, np.rint((out - lo) * scale), -1).astype(np.int16)
    cv2.filterSpeckles(fixed, -1, int(max_size_px), max(1, int(round(max_diff_px * scale))))
    removed = fixed < 0
    sil = _as_mask(silhouette, out.shape)
    if sil is not None and keep_thin_px > 1:
        s8 = sil.view(np.uint8)
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (keep_thin_px, keep_thin_px))
        thin = s8 > cv2.morphologyEx(s8, cv2.MORPH_OPEN, k)
        removed &= ~thin
    out[removed] = np.nan
    return out


def _valid_median5_bounds(d: F32, valid: BoolArray) -> tuple[F32, F32]:
    """Bounds (lo, hi) on the median of the valid values in each 5x5 window: cv2.medianBlur
    with the invalid pixels set far below (lo) and far above (hi) every valid value. With
    all 25 valid both are the median; with fewer the bounds widen (with 12 or fewer valid
    both are sentinels, so a sparse or thin region is never judged: a 2 px limb beside
    holes used to be compared with a median of its hole-filling and removed)."""
    vmin = float(np.min(d[valid]))
    vmax = float(np.max(d[valid]))
    span = vmax - vmin + 1.0
    lo = cv2.medianBlur(np.where(valid, d, np.float32(vmin - 4 * span)).astype(np.float32), 5)
    hi = cv2.medianBlur(np.where(valid, d, np.float32(vmax + 4 * span)).astype(np.float32), 5)
    return lo, hi


def remove_spikes(disparity: F32, threshold_px: float = 2.0) -> F32:
    """Remove pixels farther than ``threshold_px`` from the median of the valid values of
    their 5x5 neighbourhood (spikes at occlusion edges and lone outliers that touch a valid
    region); a pixel is removed only when it is that far from every median the window's
    holes could give (invalid neighbours never vote)."""
    out = _as_disp(disparity)
    if out.size == 0 or min(out.shape) < 5:
        return out
    valid = np.isfinite(out)
    if not valid.any():
        return out
    lo, hi = _valid_median5_bounds(out, valid)
    with np.errstate(invalid="ignore"):
        spike = valid & ((out > hi + threshold_px) | (out < lo - threshold_px))
    out[spike] = np.nan
    return out


def fill_holes(disparity: F32, silhouette: BoolArray | None = None, max_iters: int = 24) -> F32:
    """Fill invalid pixels inside the silhouette from valid neighbours: each iteration gives
    every hole pixel touching valid ones the mean of its valid 3x3 neighbours. Values never
    come from outside the silhouette. Without a silhouette only enclosed holes are filled
    (invalid regions that do not touch the image border: the unmatched strip beside the
    border of a general pair is no hole, and filling it was most of the 19 ms this step took
    on a maskless 720x576 frame)."""
    out = _as_disp(disparity)
    if out.size == 0:
        return out
    sil = _as_mask(silhouette, out.shape)
    known = np.isfinite(out)
    if sil is not None:
        known &= sil
        out[~sil] = np.nan
    target = ~known if sil is None else (sil & ~known)
    if not target.any() or not known.any():
        return out
    if sil is None:
        target = _enclosed(target)
        if not target.any():
            return out
    vals = np.where(known, out, 0.0).astype(np.float32)
    w = known.astype(np.float32)
    hh, ww = out.shape
    for _ in range(max_iters):
        # only the 3x3 neighbours of remaining holes are ever read: work on their box
        rows, cols = np.flatnonzero(target.any(axis=1)), np.flatnonzero(target.any(axis=0))
        y0, y1 = max(0, int(rows[0]) - 1), min(hh, int(rows[-1]) + 2)
        x0, x1 = max(0, int(cols[0]) - 1), min(ww, int(cols[-1]) + 2)
        v_c, w_c, t_c = vals[y0:y1, x0:x1], w[y0:y1, x0:x1], target[y0:y1, x0:x1]
        num = cv2.boxFilter(v_c, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(w_c, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        grow = t_c & (den > 0.5)
        if not grow.any():
            break
        v_c[grow] = num[grow] / den[grow]
        w_c[grow] = 1.0
        t_c &= ~grow
        if not target.any():
            break
    res = np.where(w > 0, vals, np.nan).astype(np.float32)
    if sil is not None:
        res[~sil] = np.nan
    return res


def _enclosed(holes: BoolArray) -> BoolArray:
    """The connected (8-neighbour) regions of ``holes`` that do not touch the image border."""
    hh, ww = holes.shape
    n, labels, stats, _ = cv2.connectedComponentsWithStats(holes.view(np.uint8), connectivity=8)
    x, y, w, h = (stats[:, i] for i in range(4))
    inner = (x > 0) & (y > 0) & (x + w < ww) & (y + h < hh)
    inner[0] = False
    return inner[labels]


def smooth_within(disparity: F32, silhouette: BoolArray | None = None, sigma_px: float = 1.5,
                  range_px: float = 1.0) -> F32:
    """Bilateral smoothing of the valid pixels (inside the silhouette if given): neighbours
    outside the silhouette, invalid ones, and ones across a depth edge (>> ``range_px``) get
    ~zero weight, so nothing bleeds over the silhouette. Invalid pixels stay NaN."""
    out = _as_disp(disparity)
    sil = _as_mask(silhouette, out.shape)
    valid = np.isfinite(out)
    if sil is not None:
        valid &= sil
    if out.size == 0 or not valid.any():
        out[~valid] = np.nan
        return out
    lo = float(np.min(out[valid]))
    # sentinel far below every valid value (in range-sigmas) but close enough that OpenCV's
    # range lookup table keeps a fine resolution over the valid values
    sentinel = lo - 12.0 * range_px
    src = np.where(valid, out, sentinel).astype(np.float32)
    radius = max(1, int(np.ceil(2 * sigma_px)))
    sm = cv2.bilateralFilter(src, 2 * radius + 1, float(range_px), float(sigma_px),
                             borderType=cv2.BORDER_REFLECT_101)
    res = np.where(valid, sm, np.nan).astype(np.float32)
    return res


class DisparityPostprocessor:
    """Runs the enabled steps of a :class:`PostprocessConfig` and times each (ms)."""

    def __init__(self, config: PostprocessConfig | None = None, **options: Any) -> None:
        base = config or PostprocessConfig()
        if options:
            import dataclasses
            valid = {f.name for f in dataclasses.fields(PostprocessConfig)}
            bad = sorted(set(options) - valid)
            if bad:
                raise ValueError(f"Invalid post-processing option {bad[0]!r}; valid: "
                                 f"{', '.join(sorted(valid))}")
            base = dataclasses.replace(base, **options)
        self.config = base

    def __call__(self, disparity: NDArray[Any], silhouette: NDArray[Any] | None = None
                 ) -> PostprocessResult:
        cfg = self.config
        d = _as_disp(disparity)
        sil = _as_mask(silhouette, d.shape)
        ms: dict[str, float] = {}
        # crop works only inside the silhouette's bounding box: the rest is NaN anyway
        box = None
        if sil is not None and cfg.crop:
            rows = np.flatnonzero(sil.any(axis=1))
            if rows.size == 0:
                return PostprocessResult(np.full_like(d, np.nan), {s: 0.0 for s in STEPS})
            cols = np.flatnonzero(sil.any(axis=0))
            m = 4
            box = (max(0, int(rows[0]) - m), min(d.shape[0], int(rows[-1]) + 1 + m),
                   max(0, int(cols[0]) - m), min(d.shape[1], int(cols[-1]) + 1 + m))
        y0, y1, x0, x1 = box if box is not None else (0, d.shape[0], 0, d.shape[1])
        sub = d[y0:y1, x0:x1]
        ssub = None if sil is None else sil[y0:y1, x0:x1]
        steps = [
            ("crop", cfg.crop, lambda x: crop_to_silhouette(x, ssub)),
            ("remove_specks", cfg.remove_specks,
             lambda x: remove_specks(x, cfg.speck_max_px, cfg.speck_diff_px, ssub,
                                     cfg.speck_keep_thin_px)),
            ("remove_spikes", cfg.remove_spikes,
             lambda x: remove_spikes(x, cfg.spike_threshold_px)),
            ("fill_holes", cfg.fill_holes, lambda x: fill_holes(x, ssub, cfg.fill_max_iters)),
            ("smooth", cfg.smooth,
             lambda x: smooth_within(x, ssub, cfg.smooth_sigma_px, cfg.smooth_range_px)),
        ]
        for name, enabled, fn in steps:
            if not enabled:
                continue
            t0 = time.perf_counter()
            sub = fn(sub)
            ms[name] = (time.perf_counter() - t0) * 1e3
        if box is not None:
            out = np.full_like(d, np.nan)
            out[y0:y1, x0:x1] = sub
        else:
            out = sub
        return PostprocessResult(out.astype(np.float32, copy=False), ms)


def postprocess(disparity: NDArray[Any], silhouette: NDArray[Any] | None = None,
                **options: Any) -> F32:
    """One-shot :class:`DisparityPostprocessor` with default steps (``options`` override)."""
    return DisparityPostprocessor(**options)(disparity, silhouette).disparity


def disparity_to_depth_mm(disparity: NDArray[Any], rig: Any) -> F32:
    """Rectified-left depth (mm) of a disparity map via ``rig.disparity_to_depth`` (a
    common.geometry.StereoRig); NaN where the disparity is invalid or at/after infinity."""
    d = _as_disp(disparity)
    z = np.asarray(rig.disparity_to_depth(d), dtype=np.float64) * 1e3
    return np.where(np.isfinite(z), z, np.nan).astype(np.float32)


def disparity_to_height(disparity: NDArray[Any], rig: Any) -> F32:
    """Relief height in [0, 1] for the rig's face (1 on the face plane); NaN where invalid."""
    d = _as_disp(disparity)
    h = np.asarray(rig.disparity_to_height(d), dtype=np.float32)
    h[~np.isfinite(d)] = np.nan
    return h
