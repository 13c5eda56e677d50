"""Stereo bench methods: the filter-bank presets (raw and with the product's
post-processing) and OpenCV's BM / SGBM_3WAY on equal terms (minDisparity, range rounded
up to 16 with padding, conversions outside the timed call, reduced-resolution rows).
"""


from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.bench.datasets import F32, BoolArray, Frame


# ---------------------------------------------------------------------------- methods
def cv2_range(dmin: int, dmax: int) -> tuple[int, int]:
    """OpenCV's (minDisparity, numDisparities): dmin, the range rounded up to 16."""
    num = int(math.ceil((dmax - dmin + 1) / 16.0)) * 16
    return dmin, max(16, num)


def cv2_left_pad(dmin: int, dmax: int, block_px: int) -> int:
    """Columns to add on the left so OpenCV's first valid column (minDisparity +
    numDisparities, plus its window) is no later than the scene band's edge max(0, dmax):
    rounding the range up to 16 would otherwise cost it up to 15 columns no other method
    loses. The padding (reflected) adds that many columns of work to OpenCV's call."""
    mind, num = cv2_range(dmin, dmax)
    return max(0, max(0, mind + num) + block_px // 2 + 1 - max(0, dmax))


def _u8(img: NDArray[Any]) -> NDArray[np.uint8]:
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    a = np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0, posinf=255.0, neginf=0.0)
    return np.clip(a, 0, 255).astype(np.uint8)


def _grey_u8(img: NDArray[Any]) -> NDArray[np.uint8]:
    a = _u8(img)
    return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY) if a.ndim == 3 else a


def _bgr_u8(img: NDArray[Any]) -> NDArray[np.uint8]:
    a = _u8(img)
    return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR) if a.ndim == 2 else a[..., :3].copy()


def product_postprocessor() -> Callable[[F32, BoolArray | None], tuple[F32, dict[str, float]]]:
    """The post-processing the client applies (capture_client.pipeline): the default
    DisparityPostprocessor, with the frame's silhouette (or none); returns the disparity and
    its per-step ms."""
    from capture_client.stereo.postprocess import DisparityPostprocessor, PostprocessConfig
    post = DisparityPostprocessor(PostprocessConfig())

    def run(d: F32, mask: BoolArray | None) -> tuple[F32, dict[str, float]]:
        r = post(d, mask)
        return r.disparity, dict(r.stage_ms)
    return run


@dataclass
class Prepared:
    """What a method's timed call needs, made before the clock starts."""

    args: tuple[Any, ...]
    finish: Callable[[Any], F32]          # untimed: raw output -> float32 disparity (NaN)
    mask: BoolArray | None


@dataclass
class Method:
    """One bench row: ``prepare`` (untimed) then ``call`` (timed). A ``post`` row shares the
    calls of the raw row ``shares`` (method, preset) in the same run and adds the product's
    post-processing, timed apart, to each run's time."""

    method: str
    preset: str
    prepare: Callable[[Frame], Prepared]
    call: Callable[..., Any]
    post: bool = False
    scale: float = 1.0
    roi: bool = False
    shares: tuple[str, str] | None = None
    close: Callable[[], None] = field(default=lambda: None)

    @property
    def key(self) -> tuple[str, str]:
        return self.method, self.preset

    def with_post(self) -> Method:
        return Method(self.method + "+post", self.preset, self.prepare, self.call, post=True,
                      scale=self.scale, roi=self.roi, shares=self.key)


def filterbank_method(preset: str, *, use_roi: bool) -> Method:
    from capture_client.stereo import FilterBankMatcher
    matcher = FilterBankMatcher(preset)

    def prepare(f: Frame) -> Prepared:
        mask = f.silhouette if use_roi else None
        left, right = np.ascontiguousarray(f.left), np.ascontiguousarray(f.right)
        return Prepared((left, right, f.dmin, f.dmax, mask), lambda r: r.disparity, mask)

    return Method("filterbank", preset, prepare, matcher.match_full, roi=use_roi,
                  close=matcher.close)


def cv2_method(kind: str, *, level: int = 0, use_roi: bool = False) -> Method:
    """``kind`` = "bm" or "sgbm"; ``level`` > 0 runs it on the pair pyrDown-ed that many
    times (range scaled, estimates spread back to full resolution like our reduced path).
    ``use_roi`` only decides which mask post-processing gets."""
    cache: dict[tuple[int, int, int], Any] = {}
    s = 2 ** level

    def matcher(mind: int, num: int, rows: int) -> Any:
        key = (mind, num, rows)
        if key not in cache:
            if kind == "bm":
                bm = cv2.StereoBM_create(numDisparities=num, blockSize=_bm_block(rows))
                bm.setMinDisparity(mind)
                bm.setUniquenessRatio(10)
                bm.setSpeckleWindowSize(100)
                bm.setSpeckleRange(2)
                bm.setDisp12MaxDiff(1)
                cache[key] = bm
            else:
                bs, cn = 5, 3
                cache[key] = cv2.StereoSGBM_create(
                    minDisparity=mind, numDisparities=num, blockSize=bs, P1=8 * cn * bs * bs,
                    P2=32 * cn * bs * bs, disp12MaxDiff=1, preFilterCap=63,
                    uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        return cache[key]

    def prepare(f: Frame) -> Prepared:
        h, w = f.left.shape[:2]
        conv = _grey_u8 if kind == "bm" else _bgr_u8
        left, right = conv(f.left), conv(f.right)
        for _ in range(level):
            left, right = cv2.pyrDown(left), cv2.pyrDown(right)
        lo, hi = int(np.floor(f.dmin / s)), int(np.ceil(f.dmax / s))
        mind, num = cv2_range(lo, hi)
        rows = left.shape[0]
        block = _bm_block(rows) if kind == "bm" else 5
        pad = cv2_left_pad(lo, hi, block)
        # BM also leaves its window's half-width unmatched at the other borders: pad those too
        edge = block // 2 + 1 if kind == "bm" else 0
        rows_r, cols_r = left.shape[:2]
        if pad or edge:
            left = cv2.copyMakeBorder(left, edge, edge, pad, edge, cv2.BORDER_REFLECT_101)
            right = cv2.copyMakeBorder(right, edge, edge, pad, edge, cv2.BORDER_REFLECT_101)
        mask = f.silhouette if use_roi else None
        m = None
        if opencv_fits(left.shape[1], left.shape[0], mind, num, block):
            try:
                m = matcher(mind, num, rows)
            except cv2.error:
                m = None

        def finish(raw: NDArray[np.int16] | None) -> F32:
            if raw is None:
                return np.full((h, w), np.nan, np.float32)
            r = raw[edge:edge + rows_r, pad:pad + cols_r]
            d = r.astype(np.float32) * np.float32(s / 16.0)
            d[r < mind * 16] = np.nan
            if level:
                d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
                d[(d < f.dmin) | (d > f.dmax)] = np.nan
            return d
        return Prepared((m, left, right), finish, mask)

    def call(m: Any, left: NDArray[np.uint8], right: NDArray[np.uint8]) -> Any:
        if m is None:
            return None
        try:
            return m.compute(left, right)
        except cv2.error:        # e.g. an image narrower than the range: no estimate
            return None

    name = "cv2_bm" if kind == "bm" else "cv2_sgbm_3way"
    if level:
        name += {1: "_half", 2: "_quarter"}.get(level, f"_level{level}")
    return Method(name, "default", prepare, call, scale=1.0 / s)


def opencv_fits(width: int, height: int, mind: int, num: int, block_px: int) -> bool:
    """Whether OpenCV's matchers may be called on a (padded) image this size: SGBM_3WAY
    (4.x) segfaults on an image with (almost) no column where the whole range fits
    (e.g. 15 px wide, range -3..12). Below these sizes the row gets no estimate instead
    (the 'tiny' hard case); probed from the matchable width w - max(0, maxD) + min(0, minD)."""
    matchable = width - max(0, mind + num) + min(0, mind)
    return matchable >= 2 * block_px + 8 and height >= max(3, block_px)


def _bm_block(rows: int) -> int:
    return 11 if rows < 400 else 15


def reduced_level(preset: str) -> int:
    """How many times ``preset`` may halve the images before matching (0 = full resolution),
    read from its public config: coarse-to-fine with ``fine_level`` > 0, or semi-global
    aggregation with a cell budget (``sgm_max_cells``: above it the pair is matched once
    pyrDown-ed). Whether a given frame is reduced depends on its size and range, so the
    reduced SGBM row is added wherever the preset may reduce."""
    from capture_client.stereo import PRESETS
    cfg = PRESETS[preset]
    level = 0
    if getattr(cfg, "coarse_to_fine", "off") != "off":
        level = int(getattr(cfg, "fine_level", 0) or 0)
    if getattr(cfg, "aggregation", "window") == "sgm" and (getattr(cfg, "sgm_max_cells", 0)
                                                           or 0) > 0:
        level = max(level, 1)
    return level


def make_methods(presets: Sequence[str], use_roi: bool) -> list[Method]:
    """The rows of one dataset: each preset raw and + post, then OpenCV (BM, SGBM, SGBM +
    post, SGBM at a preset's reduced resolution)."""
    out: list[Method] = []
    for p in presets:
        fb = filterbank_method(p, use_roi=use_roi)
        out += [fb, fb.with_post()]
    sgbm = cv2_method("sgbm", use_roi=use_roi)
    out += [cv2_method("bm", use_roi=use_roi), sgbm, sgbm.with_post()]
    for level in sorted({reduced_level(p) for p in presets} - {0}):
        out.append(cv2_method("sgbm", level=level, use_roi=use_roi))
    return out
