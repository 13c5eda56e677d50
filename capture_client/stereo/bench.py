"""``relief bench stereo``: speed against error of the filter-bank matcher and OpenCV, fairly.

Rows (DESIGN.md "Bench JSON", stereo): ``filterbank`` (the default preset, raw),
``filterbank+post`` (plus the product's post-processing, DisparityPostprocessor with the
client's defaults), ``cv2_bm``, ``cv2_sgbm_3way`` and ``cv2_sgbm_3way+post`` (SGBM's output
through exactly the same post-processing); ``--presets all`` adds the other presets; where
a preset may match at reduced resolution (``fine_level`` > 0) SGBM also runs at that
resolution (``cv2_sgbm_3way_half`` / ``_quarter``). Datasets of the chosen split
(``--split``, default ``eval``: what tuning never saw): ``walk720_<look>`` and
``walk256_<look>`` (the synthetic walker, every pair of the scene in turn), ``realtex_<photo>``
(layered photographs, common.synthetic.realtex: 720x576, full range, no mask) and
``hard_<case>`` (every hard case).

How it stays honest (DESIGN.md "How we measure"): every method gets the same frames, the
same range and the same mask for post-processing. OpenCV gets ``minDisparity = dmin`` and
the range rounded up to 16; both images are padded on the left beforehand so that the
rounding does not cost it columns. Every method is scored on the same pixels: valid truth
minus the band no method can match (left pixels whose partner x - d leaves the right image
for some d of the range); a missing estimate counts as bad. Inputs are converted before the
clock starts and only the call is timed (warm-up, then the median of several runs; post-
processing timed apart and added). Our matcher gets the silhouette as its ROI on the walker
("model only what the scene needs"), OpenCV the whole frame, as each is used.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.bench import bench_parser, format_table, write_report
from common.errors import ConfigError

SCENE_DEFAULT = "common/scenes/four_pairs.toml"
SPLITS = ("tune", "eval")
#: walker seeds while common.synthetic.looks (named looks with their own seeds) is absent;
#: the same numbers as its TUNING_SEEDS / EVAL_SEEDS begin with
FALLBACK_WALK_SEEDS = {"tune": (0, 1), "eval": (1001, 1002)}
#: dataset groups of the summary and the plot, in order
GROUPS = ("walk720", "walk256", "realtex", "hard")

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]


@dataclass
class Frame:
    """One scored stereo frame. ``valid``: pixels with a usable truth (non-occluded);
    ``valid_all``: the same with occluded pixels included (realtex only)."""

    left: NDArray[Any]
    right: NDArray[Any]
    gt: F32
    valid: BoolArray
    silhouette: BoolArray | None
    dmin: int
    dmax: int
    rig: Any = None
    valid_all: BoolArray | None = None


# ---------------------------------------------------------------------------- datasets
def _scene_path(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    return Path(__file__).resolve().parents[2] / SCENE_DEFAULT


def looks_module() -> Any | None:
    """common.synthetic.looks (named walker looks and their split) when it is built and
    ``stereo_sample`` takes ``look=``; None until then."""
    try:
        mod = importlib.import_module("common.synthetic.looks")
    except ModuleNotFoundError:
        return None
    from common.synthetic.groundtruth import stereo_sample
    if "look" not in inspect.signature(stereo_sample).parameters:
        return None
    return mod


def walk_split(split: str) -> tuple[tuple[str, ...], tuple[int, ...], bool]:
    """(looks, seeds, looks_known) of a split; without the looks module the one look the
    walker has is called ``default`` and only the seeds differ between splits."""
    if split not in SPLITS:
        raise ConfigError(f"unknown split {split!r}", key="--split", hint="use tune or eval")
    mod = looks_module()
    if mod is None:
        return ("default",), FALLBACK_WALK_SEEDS[split], False
    if split == "tune":
        return tuple(mod.TUNING_LOOKS), tuple(mod.TUNING_SEEDS), True
    return tuple(mod.EVAL_LOOKS), tuple(mod.EVAL_SEEDS), True


def walking_frames(scene: Any, pair: str, size: tuple[int, int], n: int,
                   hard_case: str | None = None, *, seed: int = 0, look: str | None = None,
                   camera: str | None = None, times: Sequence[float] | None = None
                   ) -> Iterator[Frame]:
    """``n`` frames of the walker through ``pair`` (times spread over the walk); ``look`` /
    ``camera`` go to stereo_sample when given (its defaults otherwise: a named look is seen
    through the interlaced DV camera)."""
    from common.synthetic.groundtruth import stereo_sample
    ts = list(times) if times is not None else [0.2 + 1.6 * k / max(1, n) for k in range(n)]
    for t in ts:
        kw: dict[str, Any] = {k: v for k, v in (("look", look), ("camera", camera))
                              if v is not None}
        s = stereo_sample(scene, pair, t, size=size, hard_case=hard_case, seed=seed, **kw)
        yield _sample_frame(s)


def _sample_frame(s: Any) -> Frame:
    if s.left.shape[:2] != s.disparity_gt.shape:
        # an image-level case that resizes the images has no matching truth: run the
        # matchers (they must not crash) but score nothing
        shape = s.left.shape[:2]
        return Frame(s.left, s.right, np.full(shape, np.nan, np.float32),
                     np.zeros(shape, bool), None, s.min_disparity, s.max_disparity)
    return Frame(s.left, s.right, s.disparity_gt, s.valid, s.silhouette, s.min_disparity,
                 s.max_disparity, s.rig)


def look_frames(scene: Any, size: tuple[int, int], n: int, look: str | None,
                seeds: Sequence[int], camera: str | None = None) -> list[Frame]:
    """``n`` frames of one look: the scene's pairs and the split's seeds in turn, each at
    its own instant of the walk."""
    pairs = [p.face for p in scene.pairs]
    out = []
    for k in range(n):
        t = 0.2 + 1.6 * (k + 0.5) / max(1, n)
        seed = seeds[(k // len(pairs)) % len(seeds)]     # every pair meets every seed
        out += list(walking_frames(scene, pairs[k % len(pairs)], size, 1, seed=seed,
                                   look=look, camera=camera, times=[t]))
    return out


def realtex_frames(split: str, size: tuple[int, int], n: int | None) -> list[tuple[str, Frame]]:
    from common.synthetic.realtex import realtex_pairs
    return [(p.name, Frame(p.left, p.right, p.disparity_gt, p.valid, None, p.min_disparity,
                           p.max_disparity, valid_all=np.isfinite(p.disparity_gt)))
            for p in realtex_pairs(split, size, n=n)]


# ---------------------------------------------------------------------------- scoring
def unmatchable_band(width: int, dmin: int, dmax: int) -> BoolArray:
    """(W,) columns no method can match over [dmin, dmax]: left pixels x whose partner
    x - d leaves the right image for some d of the range (x < dmax or x > W - 1 + dmin)."""
    x = np.arange(width)
    return (x < dmax) | (x > width - 1 + dmin)


def scored_pixels(f: Frame, *, include_occluded: bool = False) -> BoolArray:
    """The pixels every method is scored on for frame ``f`` (the same for all)."""
    base = f.valid_all if include_occluded and f.valid_all is not None else f.valid
    return base & ~unmatchable_band(f.gt.shape[1], f.dmin, f.dmax)[None, :]


@dataclass
class Score:
    """Running bad-1 / bad-2 / MAE / missing over frames (missing counts as bad)."""

    n: int = 0
    bad1: int = 0
    bad2: int = 0
    missing: int = 0
    abs_sum: float = 0.0
    n_est: int = 0
    depth_sq: float = 0.0
    n_depth: int = 0
    all_n: int = 0
    all_bad2: int = 0

    def add(self, disp: NDArray[np.floating], f: Frame) -> None:
        v = scored_pixels(f)
        nv = int(v.sum())
        if disp.shape != f.gt.shape:
            self.n += nv
            self.bad1 += nv
            self.bad2 += nv
            self.missing += nv
            return
        e = np.abs(disp[v].astype(np.float64) - f.gt[v])
        miss = ~np.isfinite(e)
        ee = np.where(miss, np.inf, e)
        self.n += nv
        self.missing += int(miss.sum())
        self.bad1 += int((ee > 1.0).sum())
        self.bad2 += int((ee > 2.0).sum())
        self.abs_sum += float(e[~miss].sum())
        self.n_est += int((~miss).sum())
        if f.valid_all is not None:
            va = scored_pixels(f, include_occluded=True)
            ea = np.abs(disp[va].astype(np.float64) - f.gt[va])
            self.all_n += int(va.sum())
            self.all_bad2 += int((~(ea <= 2.0)).sum())
        if f.rig is not None:
            z = f.rig.disparity_to_depth(disp[v]) * 1e3
            zt = f.rig.disparity_to_depth(f.gt[v]) * 1e3
            ok = np.isfinite(z) & np.isfinite(zt)
            self.depth_sq += float(((z[ok] - zt[ok]) ** 2).sum())
            self.n_depth += int(ok.sum())

    def fields(self) -> dict[str, Any]:
        if self.n == 0:
            out: dict[str, Any] = {"bad1": None, "bad2": None, "mae_px": None,
                                   "missing_pct": None, "depth_rmse_mm": None, "valid_px": 0}
        else:
            out = {"bad1": 100.0 * self.bad1 / self.n, "bad2": 100.0 * self.bad2 / self.n,
                   "mae_px": self.abs_sum / self.n_est if self.n_est else None,
                   "missing_pct": 100.0 * self.missing / self.n,
                   "depth_rmse_mm": math.sqrt(self.depth_sq / self.n_depth) if self.n_depth
                   else None, "valid_px": self.n}
        if self.all_n:
            out["bad2_nonocc"] = out["bad2"]
            out["bad2_all"] = 100.0 * self.all_bad2 / self.all_n
        return out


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


# ---------------------------------------------------------------------------- runner
@dataclass
class _Row:
    score: Score = field(default_factory=Score)
    ms: list[float] = field(default_factory=list)
    spread: list[float] = field(default_factory=list)
    stages: dict[str, list[float]] = field(default_factory=dict)
    deterministic: bool = True
    finite_or_nan: bool = True


def _same(a: F32, b: F32) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))


def run_dataset(name: str, frames: Sequence[Frame], methods: Sequence[Method], repeats: int,
                bar: Any = None) -> list[dict[str, Any]]:
    """Every method on every frame (methods interleaved per frame, so a load change on a
    shared host hits all alike): a warm-up call on the first frame, then ``repeats`` timed
    calls; per-frame median, record = median over frames. Scored on scored_pixels."""
    post_fn = product_postprocessor()
    rows = [_Row() for _ in methods]
    for fi, f in enumerate(frames):
        runs: dict[tuple[str, str], tuple[list[float], list[F32], Any, Prepared]] = {}
        for m, row in zip(methods, rows, strict=True):
            if m.shares is not None and m.shares in runs:
                base_ms, base_out, raw, prep = runs[m.shares]
            else:
                prep = m.prepare(f)
                if fi == 0:
                    m.call(*prep.args)               # warm-up (pools, caches, JIT)
                base_ms, base_out = [], []
                for _ in range(max(1, repeats)):
                    t0 = time.perf_counter()
                    raw = m.call(*prep.args)
                    base_ms.append((time.perf_counter() - t0) * 1e3)
                    base_out.append(prep.finish(raw))     # untimed: int16 -> float etc.
                runs[m.key] = (base_ms, base_out, raw, prep)
            samples, outs = list(base_ms), list(base_out)
            stage_ms = dict(getattr(raw, "stage_ms", None) or {})
            if m.post:
                for k, d in enumerate(outs):
                    t1 = time.perf_counter()
                    outs[k], post_ms = post_fn(d, prep.mask)
                    samples[k] += (time.perf_counter() - t1) * 1e3
                stage_ms.update({f"post_{k}": v for k, v in post_ms.items()})
            d = outs[-1]
            row.deterministic &= all(_same(o, d) for o in outs[:-1])
            row.finite_or_nan &= not bool(np.isinf(d).any())
            row.ms.append(float(np.median(samples)))
            row.spread.append(float(max(samples) - min(samples)))
            for k, v in stage_ms.items():
                row.stages.setdefault(k, []).append(float(v))
            row.score.add(d, f)
        if bar is not None:
            bar.update(1)
    h, w = frames[0].left.shape[:2]
    records: list[dict[str, Any]] = []
    for m, row in zip(methods, rows, strict=True):
        ms = float(np.median(row.ms))
        rec: dict[str, Any] = {
            "method": m.method, "preset": m.preset, "dataset": name, "width": w, "height": h,
            "scale": m.scale, "frames": len(frames), "roi": m.roi, "post": m.post,
            "min_disparity": int(min(f.dmin for f in frames)),
            "max_disparity": int(max(f.dmax for f in frames)),
            "ms_median": ms, "ms_spread": float(np.median(row.spread)),
            "runs": max(1, repeats), "fps": 1e3 / ms if ms > 0 else None,
            "deterministic": row.deterministic, "finite_or_nan": row.finite_or_nan}
        rec.update(row.score.fields())
        for k, v in row.stages.items():
            rec[f"stage_{k}_ms"] = float(np.median(v))
        records.append(rec)
    _add_ratios(records)
    return records


def _add_ratios(records: list[dict[str, Any]]) -> None:
    ref = {r["method"]: r["ms_median"] for r in records
           if r["method"] in ("cv2_sgbm_3way", "cv2_sgbm_3way+post")}
    for r in records:
        for key, base in (("ms_ratio_vs_sgbm", "cv2_sgbm_3way"),
                          ("ms_ratio_vs_sgbm_post", "cv2_sgbm_3way+post")):
            b = ref.get(base)
            r[key] = r["ms_median"] / b if b else None


# ---------------------------------------------------------------------------- summary
def group_of(dataset: str) -> str:
    return dataset.split("_", 1)[0]


def _aggregate(rs: Sequence[dict[str, Any]]) -> dict[tuple[str, str], dict[str, float]]:
    out: dict[tuple[str, str], dict[str, float]] = {}
    for k in dict.fromkeys((r["method"], r["preset"]) for r in rs):
        sel = [r for r in rs if (r["method"], r["preset"]) == k]
        out[k] = {"ms_median": float(np.median([r["ms_median"] for r in sel])),
                  "bad2": float(np.mean([r["bad2"] for r in sel])),
                  "missing_pct": float(np.mean([r["missing_pct"] for r in sel])),
                  "mae_px": float(np.nanmean([np.nan if r["mae_px"] is None else r["mae_px"]
                                              for r in sel])),
                  "datasets": float(len(sel))}
    return out


def summarise(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per dataset group: median ms and mean bad-2 / missing / MAE per row, and the time
    ratio against SGBM_3WAY (raw) of the same group."""
    out = []
    for g in GROUPS:
        rs = [r for r in records if group_of(r["dataset"]) == g and r["bad2"] is not None]
        if not rs:
            continue
        agg = _aggregate(rs)
        sg = agg.get(("cv2_sgbm_3way", "default"))
        for (m, p), a in agg.items():
            out.append({"group": g, "method": m, "preset": p, **a,
                        "fps": 1e3 / a["ms_median"] if a["ms_median"] > 0 else None,
                        "ms_ratio_vs_sgbm": a["ms_median"] / sg["ms_median"] if sg else None})
    return out


def targets(records: Sequence[dict[str, Any]], preset: str) -> list[dict[str, Any]]:
    """Issue 12's "must show" lines this bench can judge, each with meets_target."""
    summary = {(s["group"], s["method"], s["preset"]): s for s in summarise(records)}
    out = []

    def row(group: str, ours: str, peer: str, strict: bool, min_fps: float | None) -> None:
        a = summary.get((group, ours, preset))
        b = summary.get((group, peer, "default"))
        if a is None or b is None:
            return
        better = a["bad2"] < b["bad2"] if strict else a["bad2"] <= b["bad2"]
        fast = a["ms_median"] <= b["ms_median"]
        fps_ok = min_fps is None or (a["fps"] or 0.0) >= min_fps
        out.append({"target": f"{group}: {ours} bad-2 {'<' if strict else '<='} {peer}, no "
                    f"slower" + (f", >= {min_fps:g} fps" if min_fps else ""),
                    "bad2": a["bad2"], "peer_bad2": b["bad2"], "ms": a["ms_median"],
                    "peer_ms": b["ms_median"], "meets_target": bool(better and fast and fps_ok)})

    row("realtex", "filterbank", "cv2_sgbm_3way", False, None)
    row("walk720", "filterbank+post", "cv2_sgbm_3way+post", True, 25.0)
    hard = [r for r in records if group_of(r["dataset"]) == "hard"
            and r["method"].startswith("filterbank")]
    if hard:
        out.append({"target": "hard cases: finite-or-NaN and deterministic (filterbank rows)",
                    "meets_target": all(r["finite_or_nan"] and r["deterministic"]
                                        for r in hard)})
    return out


def plot(records: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Speed (ms, log) against bad-2 per dataset group, one marker per row."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [g for g in GROUPS if any(group_of(r["dataset"]) == g and r["bad2"] is not None
                                       for r in records)]
    if not groups:
        groups = list(GROUPS[:1])
    ncol = min(2, len(groups))
    nrow = (len(groups) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.0 * ncol, 4.6 * nrow), squeeze=False)
    for ax in axes.ravel()[len(groups):]:
        ax.set_visible(False)
    style = {"filterbank": ("o", "C0"), "filterbank+post": ("o", "C1"), "cv2_bm": ("s", "C2"),
             "cv2_sgbm_3way": ("s", "C3"), "cv2_sgbm_3way+post": ("s", "C4")}
    for ax, g in zip(axes.ravel(), groups, strict=False):
        rs = [r for r in records if group_of(r["dataset"]) == g and r["bad2"] is not None]
        for (m, p), a in _aggregate(rs).items():
            marker, colour = style.get(m, ("^", "C5"))
            label = m if p in ("default",) else f"{m} ({p})"
            ax.plot([a["ms_median"]], [a["bad2"]], marker, color=colour, markersize=8,
                    label=label)
            ax.annotate(f"{a['missing_pct']:.0f}% missing", (a["ms_median"], a["bad2"]),
                        fontsize=6, xytext=(4, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_xlabel("ms per frame (median; noisy 2-core host)")
        ax.set_ylabel("bad-2 % (missing = bad, same pixels)")
        ax.set_title(f"{g} ({len({r['dataset'] for r in rs})} datasets)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------- CLI
@dataclass
class _Dataset:
    name: str
    n_frames: int
    make: Callable[[], list[Frame]]
    roi: bool


def _presets(arg: str) -> list[str]:
    from capture_client.stereo import DEFAULT_PRESET, PRESETS
    if arg == "default":
        return [DEFAULT_PRESET]
    if arg == "all":
        return [DEFAULT_PRESET] + [p for p in PRESETS if p != DEFAULT_PRESET]
    names = [p.strip() for p in arg.split(",") if p.strip()]
    bad = [p for p in names if p not in PRESETS]
    if bad or not names:
        raise ConfigError(f"unknown stereo preset {bad[0] if bad else arg!r}", key="--presets",
                          hint=f"use default, all or some of {', '.join(PRESETS)}")
    return names


def build_datasets(args: argparse.Namespace, scene: Any) -> list[_Dataset]:
    looks, seeds, known = walk_split(args.split)
    quick = bool(args.quick)
    n720 = args.frames or (1 if quick else 8)
    n256 = args.frames or (2 if quick else 8)
    want = set(args.datasets.split(",")) if args.datasets else set(GROUPS)
    out: list[_Dataset] = []
    for tag, size, n in (("walk720", (720, 576), n720), ("walk256", (256, 256), n256)):
        if tag not in want:
            continue
        for look in looks:
            out.append(_Dataset(f"{tag}_{look}", n, lambda size=size, n=n, look=look:
                                look_frames(scene, size, n, look if known else None, seeds,
                                            args.camera),
                                True))
    if "realtex" in want:
        from common.synthetic.realtex import EVAL_SEEDS, TUNE_SEEDS
        n_rt = 2 if quick else len(EVAL_SEEDS if args.split == "eval" else TUNE_SEEDS)
        cache: dict[str, list[tuple[str, Frame]]] = {}

        def realtex(i: int) -> list[Frame]:
            if "all" not in cache:
                cache["all"] = realtex_frames(args.split, (720, 576), n_rt)
            return [cache["all"][i][1]]
        from common.synthetic.realtex import EVAL_PHOTOS, TUNE_PHOTOS
        photos = EVAL_PHOTOS if args.split == "eval" else TUNE_PHOTOS
        for i in range(n_rt):
            out.append(_Dataset(f"realtex_{photos[i]}", 1, lambda i=i: realtex(i), False))
    if "hard" in want and not args.no_hard_cases:
        from common.synthetic import HARD_CASES
        face = scene.pairs[0].face
        n_hard = 1 if quick else 2
        for case in HARD_CASES:
            out.append(_Dataset(f"hard_{case}", n_hard, lambda case=case: list(walking_frames(
                scene, face, (256, 256), n_hard, hard_case=case, seed=seeds[0])), True))
    return out


def main(argv: Sequence[str]) -> int:
    from tqdm import tqdm

    from common.scene import load_scene

    ap = bench_parser("stereo", __doc__, plot="speed against error", quick="few frames, about "
                      "a minute", repeat="timed runs per frame (default 3, quick 2)",
                      frames="frames per walker dataset (default 8)")
    ap.add_argument("--scene", help=f"scene TOML (default {SCENE_DEFAULT})")
    ap.add_argument("--split", choices=SPLITS, default="eval",
                    help="seeds, looks and photographs: eval (default; what tuning never "
                    "saw) or tune (for choosing presets)")
    ap.add_argument("--presets", default="default",
                    help="'default' (the default preset), 'all', or a comma list")
    ap.add_argument("--datasets", help=f"comma list of groups to run ({','.join(GROUPS)})")
    ap.add_argument("--camera", help="camera model of the walker looks (common.synthetic."
                    "dvcamera: ideal, dv, dv_progressive; default: the generator's, dv)")
    ap.add_argument("--no-hard-cases", action="store_true")
    args = ap.parse_args(list(argv))
    if args.datasets:
        bad = sorted(set(args.datasets.split(",")) - set(GROUPS))
        if bad:
            raise ConfigError(f"unknown dataset group {bad[0]!r}", key="--datasets",
                              hint=f"use some of {', '.join(GROUPS)}")

    presets = _presets(args.presets)
    scene = load_scene(_scene_path(args.scene))
    repeats = args.repeat or (2 if args.quick else 3)
    datasets = build_datasets(args, scene)
    records: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    with tqdm(total=sum(d.n_frames for d in datasets), desc="bench stereo", unit="frame",
              file=sys.stderr) as bar:
        for ds in datasets:
            bar.set_postfix_str(ds.name)
            frames = ds.make()
            methods = make_methods(presets, ds.roi)
            try:
                recs = run_dataset(ds.name, frames, methods, repeats, bar)
            finally:
                for m in methods:
                    m.close()
            for r in recs:
                r["split"] = args.split
            records += recs
    cols = ["dataset", "method", "preset", "width", "height", "ms_median", "fps", "bad1",
            "bad2", "mae_px", "missing_pct", "bad2_all", "ms_ratio_vs_sgbm"]
    print(format_table(records, cols))
    summary = summarise(records)
    print()
    print(format_table(summary, ["group", "method", "preset", "ms_median", "fps", "bad2",
                                 "missing_pct", "mae_px", "ms_ratio_vs_sgbm"]))
    goals = targets(records, presets[0])
    if goals:
        print()
        print(format_table(goals, ["target", "bad2", "peer_bad2", "ms", "peer_ms",
                                   "meets_target"]))
    looks, _seeds, known = walk_split(args.split)
    write_report(args.json, records, bench="stereo", quick=bool(args.quick), split=args.split,
                 looks=list(looks), looks_module=known, camera=args.camera or "default",
                 presets=presets, repeats=repeats,
                 summary=summary, targets=goals, seconds=time.perf_counter() - t_start)
    if args.plot:
        plot(records, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
