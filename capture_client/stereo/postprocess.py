"""Disparity error removal, silhouette-bounded smoothing and cropping.

Stage 5 of the client chain (thesis 4.4.5-4.4.7), between the matcher and the relief mapping
(``capture_client.relief``).
Each step is a small pure function on a float32 disparity map (NaN = invalid) and can be
switched off in :class:`PostprocessConfig`; :class:`DisparityPostprocessor` runs the enabled
steps in order and times each one: crop to the silhouette, remove specks (small connected
islands of similar disparity), remove spikes (pixels far from their neighbourhood median,
typical at occlusion edges), fill holes inside the silhouette from valid neighbours, and an
edge-preserving smoothing that never mixes in pixels outside the silhouette.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.holes import as_disparity, as_silhouette, fill_holes_known
from common.errors import StereoInputError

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
            raise StereoInputError(f"PostprocessConfig: speck_max_px and fill_max_iters must be "
                                   f">= 0, got {self.speck_max_px}, {self.fill_max_iters}",
                                   field="speck_max_px" if self.speck_max_px < 0
                                   else "fill_max_iters", hint="give 0 to switch the step off")
        if self.smooth_sigma_px <= 0 or self.smooth_range_px <= 0:
            raise StereoInputError(f"PostprocessConfig: smoothing sigmas must be > 0, got "
                                   f"{self.smooth_sigma_px}, {self.smooth_range_px}",
                                   field="smooth_sigma_px" if self.smooth_sigma_px <= 0
                                   else "smooth_range_px", hint="give smooth=False to skip it")


@dataclass
class PostprocessResult:
    disparity: F32
    stage_ms: dict[str, float] = field(default_factory=dict)


def crop_to_silhouette(disparity: F32, silhouette: BoolArray | None) -> F32:
    """NaN outside the silhouette (a copy)."""
    out = as_disparity(disparity)
    if silhouette is not None:
        out[~as_silhouette(silhouette, out.shape)] = np.nan  # type: ignore[operator]
    return out


def _value_range(d: F32, valid: BoolArray) -> tuple[float, float]:
    """(min, max) of the valid values of ``d`` (``valid`` non-empty)."""
    lo, hi, _, _ = cv2.minMaxLoc(d, mask=valid.view(np.uint8))
    return float(lo), float(hi)


def _fixed_point(d: F32, valid: BoolArray) -> tuple[NDArray[np.int16], float, float]:
    """``d`` in int16 fixed point relative to its valid minimum, -1 where invalid, with
    (lo, scale): value = lo + fixed / scale. 1/16 px, coarser only for absurd ranges
    (the scale keeps every valid value in 0..32000)."""
    lo, hi = _value_range(d, valid)
    scale = 16.0 if (hi - lo) * 16.0 < 32000 else 32000.0 / max(hi - lo, 1e-6)
    # addWeighted rounds half to even like np.rint; invalid pixels are overwritten below
    fixed = cv2.addWeighted(d, scale, d, 0.0, -lo * scale, dtype=cv2.CV_16S)
    np.putmask(fixed, ~valid, np.int16(-1))
    return fixed, lo, scale


def _remove_specks(out: F32, valid: BoolArray, max_size_px: int, max_diff_px: float,
                   sil: BoolArray | None, keep_thin_px: int
                   ) -> tuple[NDArray[np.int16], float] | None:
    """:func:`remove_specks` in place on ``out`` / ``valid`` (NaN exactly where not valid).
    Returns the fixed-point map after the removal and its scale (for the spike test), or
    None when nothing was examined."""
    if out.size == 0 or max_size_px <= 0 or not valid.any():
        return None
    # an island of a quarter of all estimates is no speck (tiny images, small silhouettes)
    max_size_px = min(int(max_size_px), int(np.count_nonzero(valid)) // 4)
    if max_size_px <= 0:
        return None
    fixed, _, scale = _fixed_point(out, valid)
    before = fixed.copy() if sil is not None and keep_thin_px > 1 else None
    cv2.filterSpeckles(fixed, -1, int(max_size_px), max(1, int(round(max_diff_px * scale))))
    removed = (fixed < 0) & valid
    if before is not None and sil is not None:
        s8 = sil.view(np.uint8)
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (keep_thin_px, keep_thin_px))
        thin = s8 > cv2.morphologyEx(s8, cv2.MORPH_OPEN, k)
        kept = removed & thin
        removed &= ~thin
        fixed[kept] = before[kept]
    out[removed] = np.nan
    valid &= ~removed
    return fixed, scale


def remove_specks(disparity: F32, max_size_px: int = 100, max_diff_px: float = 1.0,
                  silhouette: BoolArray | None = None, keep_thin_px: int = 0) -> F32:
    """Remove connected islands of <= ``max_size_px`` pixels (neighbours within
    ``max_diff_px`` are connected) — isolated false matches. Uses cv2.filterSpeckles on a
    1/16 px fixed-point copy.

    With a ``silhouette`` and ``keep_thin_px`` > 0, islands are kept where the silhouette
    itself is thinner than ``keep_thin_px`` (what a morphological opening of that size
    removes): a thin limb is small because the silhouette is, not because it is noise
    (thin_limbs hard case: bad-2 after post 1.92 -> see bench)."""
    out = as_disparity(disparity)
    _remove_specks(out, np.isfinite(out), max_size_px, max_diff_px,
                   as_silhouette(silhouette, out.shape), keep_thin_px)
    return out


def _remove_spikes(out: F32, valid: BoolArray, threshold_px: float,
                   fixed: tuple[NDArray[np.int16], float] | None = None) -> None:
    """:func:`remove_spikes` in place on ``out`` / ``valid``; ``fixed`` is the fixed-point
    map of exactly these valid values if the caller has it (the speck step does).

    The two 5x5 medians run on uint16 codes (OpenCV's vectorised path): the fixed-point
    values + 1 with 0 for the invalid pixels (the low bound), and the values with 65535
    for them (the high bound); a pixel is a spike when it is more than the threshold (in
    codes) above the high bound or below the low one."""
    if out.size == 0 or min(out.shape) < 5 or not valid.any():
        return
    code, scale = fixed if fixed is not None else _fixed_point(out, valid)[::2]
    hi = cv2.medianBlur(code.view(np.uint16), 5).astype(np.int32)          # invalid: 65535
    lo = cv2.medianBlur((code + np.int16(1)).view(np.uint16), 5).astype(np.int32) - 1
    c = code.astype(np.int32)
    t = threshold_px * scale
    spike = valid & ((c > hi + t) | ((lo >= 0) & (c < lo - t)))
    out[spike] = np.nan
    valid &= ~spike


def remove_spikes(disparity: F32, threshold_px: float = 2.0) -> F32:
    """Remove pixels farther than ``threshold_px`` from the median of the valid values of
    their 5x5 neighbourhood (spikes at occlusion edges and lone outliers that touch a valid
    region); a pixel is removed only when it is that far from every median the window's
    holes could give (invalid neighbours never vote: with invalid pixels set below every
    valid value the window's median is a lower bound, set above it an upper bound; with 12
    or fewer valid both are sentinels, so a sparse or thin region is never judged — a 2 px
    limb beside holes used to be compared with a median of its hole-filling and removed).
    Compared in 1/16 px fixed point."""
    out = as_disparity(disparity)
    _remove_spikes(out, np.isfinite(out), threshold_px)
    return out


def _smooth(out: F32, valid: BoolArray, sigma_px: float, range_px: float) -> F32:
    """:func:`smooth_within` on a clean map, ``valid`` the pixels to smooth and to use."""
    if out.size == 0 or not valid.any():
        res = out.copy()
        res[~valid] = np.nan
        return res
    lo, _ = _value_range(out, valid)
    # sentinel far below every valid value (in range-sigmas) but close enough that OpenCV's
    # range lookup table keeps a fine resolution over the valid values
    src = np.where(valid, out, np.float32(lo - 12.0 * range_px))
    radius = max(1, int(np.ceil(2 * sigma_px)))
    sm = cv2.bilateralFilter(src, 2 * radius + 1, float(range_px), float(sigma_px),
                             borderType=cv2.BORDER_REFLECT_101)
    return np.where(valid, sm, np.float32(np.nan))


def smooth_within(disparity: F32, silhouette: BoolArray | None = None, sigma_px: float = 1.5,
                  range_px: float = 1.0) -> F32:
    """Bilateral smoothing of the valid pixels (inside the silhouette if given): neighbours
    outside the silhouette, invalid ones, and ones across a depth edge (>> ``range_px``) get
    ~zero weight, so nothing bleeds over the silhouette. Invalid pixels stay NaN."""
    out = as_disparity(disparity)
    sil = as_silhouette(silhouette, out.shape)
    valid = np.isfinite(out)
    if sil is not None:
        valid &= sil
    return _smooth(out, valid, sigma_px, range_px)


class DisparityPostprocessor:
    """Runs the enabled steps of a :class:`PostprocessConfig` and times each (ms)."""

    def __init__(self, config: PostprocessConfig | None = None, **options: Any) -> None:
        base = config or PostprocessConfig()
        if options:
            import dataclasses
            valid = {f.name for f in dataclasses.fields(PostprocessConfig)}
            bad = sorted(set(options) - valid)
            if bad:
                raise StereoInputError(f"Invalid post-processing option {bad[0]!r}; valid: "
                                       f"{', '.join(sorted(valid))}", field=bad[0])
            base = dataclasses.replace(base, **options)
        self.config = base

    def __call__(self, disparity: NDArray[Any], silhouette: NDArray[Any] | None = None
                 ) -> PostprocessResult:
        cfg = self.config
        d_in = np.asarray(disparity)
        if d_in.ndim != 2:
            raise StereoInputError(f"disparity must be (H, W), got shape {d_in.shape}",
                                   field="disparity", hint="give one disparity map per call")
        sil = as_silhouette(silhouette, d_in.shape)
        ms: dict[str, float] = {}
        t0 = time.perf_counter()
        # crop works only inside the silhouette's bounding box: the rest is NaN anyway
        box = None
        if sil is not None and cfg.crop:
            x, y, w, h = cv2.boundingRect(sil.view(np.uint8))
            if w == 0 or h == 0:
                return PostprocessResult(np.full(d_in.shape, np.nan, np.float32),
                                         {s: 0.0 for s in STEPS})
            m = 4
            box = (max(0, y - m), min(d_in.shape[0], y + h + m),
                   max(0, x - m), min(d_in.shape[1], x + w + m))
        y0, y1, x0, x1 = box if box is not None else (0, d_in.shape[0], 0, d_in.shape[1])
        sub = as_disparity(d_in[y0:y1, x0:x1])
        ssub = None if sil is None else np.ascontiguousarray(sil[y0:y1, x0:x1])
        valid = np.isfinite(sub)     # kept equal to isfinite(sub) by every step
        fixed: tuple[NDArray[np.int16], float] | None = None

        def lap(name: str) -> None:
            nonlocal t0
            now = time.perf_counter()
            ms[name] = (now - t0) * 1e3
            t0 = now

        if cfg.crop:
            if ssub is not None:
                sub[~ssub] = np.nan
                valid &= ssub
            lap("crop")
        if cfg.remove_specks:
            fixed = _remove_specks(sub, valid, cfg.speck_max_px, cfg.speck_diff_px, ssub,
                                   cfg.speck_keep_thin_px)
            lap("remove_specks")
        if cfg.remove_spikes:
            _remove_spikes(sub, valid, cfg.spike_threshold_px, fixed)
            lap("remove_spikes")
        if cfg.fill_holes:
            if ssub is not None:
                sub[~ssub] = np.nan
                valid &= ssub
            sub = fill_holes_known(sub, valid, ssub, cfg.fill_max_iters)
            valid = np.isfinite(sub)
            lap("fill_holes")
        if cfg.smooth:
            sub = _smooth(sub, valid if ssub is None else valid & ssub, cfg.smooth_sigma_px,
                          cfg.smooth_range_px)
            lap("smooth")
        if box is not None:
            out = np.full(d_in.shape, np.nan, np.float32)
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
    d = as_disparity(disparity)
    z = np.asarray(rig.disparity_to_depth(d), dtype=np.float64) * 1e3
    return np.where(np.isfinite(z), z, np.nan).astype(np.float32)


def disparity_to_height(disparity: NDArray[Any], rig: Any) -> F32:
    """Relief height in [0, 1] for the rig's face (1 on the face plane); NaN where invalid."""
    d = as_disparity(disparity)
    h = np.asarray(rig.disparity_to_height(d), dtype=np.float32)
    h[~np.isfinite(d)] = np.nan
    return h
