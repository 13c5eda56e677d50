"""``relief bench stereo``: speed against error of the filter-bank presets and OpenCV.

Runs every filter-bank preset (raw and with post-processing) and OpenCV StereoBM and
StereoSGBM (MODE_SGBM_3WAY) on the same rectified frames, with the same disparity range,
scored on the same pixels (object, visible in both views): synthetic walking sequences of
every pair of the 4-pair scene at 256x256 and 720x576 (common.groundtruth.stereo_sample),
every hard case, and a general rectified pair (full range, no silhouette). Our matcher gets
the silhouette as its ROI ("model only what the scene needs"); OpenCV matches the whole
frame, which is how it is used. Records follow DESIGN.md "Bench JSON" (stereo) plus
depth_rmse_mm, fps, per-stage ms and ms_ratio_vs_sgbm (same dataset, same run).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.bench import format_table, write_report

SCENE_DEFAULT = "common/scenes/four_pairs.toml"
OUR_PRESETS = ("fast", "balanced", "thesis", "accurate")


@dataclass
class Frame:
    left: NDArray[Any]
    right: NDArray[Any]
    gt: NDArray[np.float32]
    valid: NDArray[np.bool_]
    silhouette: NDArray[np.bool_] | None
    dmin: int
    dmax: int
    rig: Any = None


# ---------------------------------------------------------------------------- datasets
def _scene_path(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    here = Path(__file__).resolve().parents[2]
    return here / SCENE_DEFAULT


def walking_frames(scene: Any, pair: str, size: tuple[int, int], n: int,
                   hard_case: str | None = None) -> Iterator[Frame]:
    from common.groundtruth import stereo_sample
    for k in range(n):
        s = stereo_sample(scene, pair, 0.2 + 1.6 * k / max(1, n), size=size,
                          hard_case=hard_case, seed=0)
        if s.left.shape[:2] != s.disparity_gt.shape:
            # an image-level case that resizes the images (tiny) has no matching truth:
            # run the matchers (they must not crash) but score nothing
            shape = s.left.shape[:2]
            yield Frame(s.left, s.right, np.full(shape, np.nan, np.float32),
                        np.zeros(shape, bool), None, s.min_disparity, s.max_disparity, None)
            continue
        yield Frame(s.left, s.right, s.disparity_gt, s.valid, s.silhouette, s.min_disparity,
                    s.max_disparity, s.rig)


def general_frames(size: tuple[int, int], n: int) -> Iterator[Frame]:
    """General rectified pair: textured slanted plane with a textured blob, range 0..64."""
    from capture_client.stereo.testpairs import plane_pair
    w, h = size
    for k in range(n):
        p = plane_pair(w, h, 30.0 + 3 * k, slant=40.0, seed=k, noise=1.5)
        valid = np.isfinite(p.disparity_gt)
        yield Frame(p.left, p.right, p.disparity_gt, valid, None, 0, 64)


# ---------------------------------------------------------------------------- methods
def _cv2_range(dmin: int, dmax: int) -> tuple[int, int]:
    num = int(math.ceil((dmax - dmin + 1) / 16.0)) * 16
    return dmin, max(16, num)


def make_cv2_bm(frame: Frame) -> Callable[[Frame], NDArray[np.float32]]:
    mind, num = _cv2_range(frame.dmin, frame.dmax)
    bm = cv2.StereoBM_create(numDisparities=num, blockSize=11 if frame.left.shape[0] < 400
                             else 15)
    bm.setMinDisparity(mind)
    bm.setUniquenessRatio(10)
    bm.setSpeckleWindowSize(100)
    bm.setSpeckleRange(2)
    bm.setDisp12MaxDiff(1)

    def run(f: Frame) -> NDArray[np.float32]:
        gl, gr = _grey_u8(f.left), _grey_u8(f.right)
        return _cv2_out(bm.compute(gl, gr), mind)
    return run


def make_cv2_sgbm(frame: Frame) -> Callable[[Frame], NDArray[np.float32]]:
    mind, num = _cv2_range(frame.dmin, frame.dmax)
    bs = 5
    cn = 3
    sg = cv2.StereoSGBM_create(minDisparity=mind, numDisparities=num, blockSize=bs,
                               P1=8 * cn * bs * bs, P2=32 * cn * bs * bs, disp12MaxDiff=1,
                               preFilterCap=63, uniquenessRatio=10, speckleWindowSize=100,
                               speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def run(f: Frame) -> NDArray[np.float32]:
        return _cv2_out(sg.compute(_bgr_u8(f.left), _bgr_u8(f.right)), mind)
    return run


def _grey_u8(img: NDArray[Any]) -> NDArray[np.uint8]:
    a = np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0, posinf=255.0, neginf=0.0)
    a = np.clip(a, 0, 255).astype(np.uint8)
    return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY) if a.ndim == 3 else a


def _bgr_u8(img: NDArray[Any]) -> NDArray[np.uint8]:
    a = np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0, posinf=255.0, neginf=0.0)
    return np.clip(a, 0, 255).astype(np.uint8)


def _cv2_out(raw: NDArray[np.int16], mind: int) -> NDArray[np.float32]:
    d = raw.astype(np.float32) / 16.0
    d[raw < mind * 16] = np.nan
    return d


# ---------------------------------------------------------------------------- scoring
@dataclass
class Score:
    n: int = 0
    bad1: int = 0
    bad2: int = 0
    missing: int = 0
    abs_sum: float = 0.0
    n_est: int = 0
    depth_sq: float = 0.0
    n_depth: int = 0

    def add(self, disp: NDArray[np.float32], f: Frame) -> None:
        v = f.valid
        if disp.shape != f.gt.shape:
            self.n += int(v.sum())
            self.bad1 += int(v.sum())
            self.bad2 += int(v.sum())
            self.missing += int(v.sum())
            return
        e = np.abs(disp[v] - f.gt[v])
        miss = ~np.isfinite(e)
        self.n += int(v.sum())
        self.missing += int(miss.sum())
        ee = np.where(miss, np.inf, e)
        self.bad1 += int((ee > 1.0).sum())
        self.bad2 += int((ee > 2.0).sum())
        self.abs_sum += float(e[~miss].sum())
        self.n_est += int((~miss).sum())
        if f.rig is not None:
            z = f.rig.disparity_to_depth(disp[v]) * 1e3
            zt = f.rig.disparity_to_depth(f.gt[v]) * 1e3
            ok = np.isfinite(z) & np.isfinite(zt)
            self.depth_sq += float(((z[ok] - zt[ok]) ** 2).sum())
            self.n_depth += int(ok.sum())

    def fields(self) -> dict[str, float | None]:
        if self.n == 0:
            return {"bad1": None, "bad2": None, "mae_px": None, "missing_pct": None,
                    "depth_rmse_mm": None, "valid_px": 0}
        return {"bad1": 100.0 * self.bad1 / self.n, "bad2": 100.0 * self.bad2 / self.n,
                "mae_px": self.abs_sum / self.n_est if self.n_est else None,
                "missing_pct": 100.0 * self.missing / self.n,
                "depth_rmse_mm": math.sqrt(self.depth_sq / self.n_depth) if self.n_depth
                else None, "valid_px": self.n}


# ---------------------------------------------------------------------------- runner
def run_dataset(name: str, frames: list[Frame], methods: Sequence[str], repeats: int,
                use_roi: bool, bar: Any) -> list[dict[str, Any]]:
    from capture_client.stereo.matcher import FilterBankMatcher
    from capture_client.stereo.postprocess import DisparityPostprocessor

    h, w = frames[0].left.shape[:2]
    records: list[dict[str, Any]] = []
    post = DisparityPostprocessor()
    for method in methods:
        score = Score()
        times: list[float] = []
        stages: dict[str, list[float]] = {}
        if method.startswith("filterbank"):
            preset = method.split(":")[1]
            with_post = preset.endswith("+post")
            base = preset.removesuffix("+post")
            matcher = FilterBankMatcher(base)

            def one(f: Frame, matcher: FilterBankMatcher = matcher,
                    with_post: bool = with_post) -> tuple[NDArray[np.float32], dict[str, float]]:
                mask = f.silhouette if use_roi else None
                r = matcher.match_full(f.left, f.right, f.dmin, f.dmax, mask)
                st = dict(r.stage_ms)
                d = r.disparity
                if with_post:
                    pr = post(d, mask)
                    d = pr.disparity
                    st.update({f"post_{k}": v for k, v in pr.stage_ms.items()})
                return d, st
            label_method, label_preset = "filterbank", preset
        else:
            factory = make_cv2_bm if method == "cv2_bm" else make_cv2_sgbm
            label_method, label_preset = method, "default"
            one = None  # type: ignore[assignment]
        for fi, f in enumerate(frames):
            if one is None:
                try:
                    fn = factory(f)
                except cv2.error:
                    score.add(np.full(f.gt.shape, np.nan, np.float32), f)
                    continue

                def call(f: Frame = f, fn: Callable[[Frame], NDArray[np.float32]] = fn
                         ) -> tuple[NDArray[np.float32], dict[str, float]]:
                    try:
                        return fn(f), {}
                    except cv2.error:
                        return np.full(f.gt.shape, np.nan, np.float32), {}
            else:
                def call(f: Frame = f, one: Any = one
                         ) -> tuple[NDArray[np.float32], dict[str, float]]:
                    return one(f)
            if fi == 0:
                call()      # warm-up (thread pool, caches)
            samples = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                d, st = call()
                samples.append((time.perf_counter() - t0) * 1e3)
            times.append(float(np.median(samples)))
            for k, v in st.items():
                stages.setdefault(k, []).append(v)
            score.add(d, f)
        if method.startswith("filterbank"):
            matcher.close()
        ms = float(np.median(times)) if times else float("nan")
        rec: dict[str, Any] = {"method": label_method, "preset": label_preset, "dataset": name,
                               "width": w, "height": h, "frames": len(frames),
                               "roi": bool(use_roi and label_method == "filterbank"),
                               "min_disparity": frames[0].dmin,
                               "max_disparity": frames[0].dmax,
                               "ms_median": ms, "fps": 1e3 / ms if ms > 0 else None}
        rec.update(score.fields())
        for k, v in stages.items():
            rec[f"stage_{k}_ms"] = float(np.median(v))
        records.append(rec)
        bar.update(1)
    sg = [r["ms_median"] for r in records if r["method"] == "cv2_sgbm_3way"]
    for r in records:
        r["ms_ratio_vs_sgbm"] = r["ms_median"] / sg[0] if sg and sg[0] > 0 else None
    return records


def plot(records: list[dict[str, Any]], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = ["walk256", "walk720", "general"]
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 4.2))
    for ax, g in zip(axes, groups, strict=True):
        rs = [r for r in records if r["dataset"].startswith(g) and r["bad2"] is not None]
        if not rs:
            ax.set_visible(False)
            continue
        agg = _aggregate(rs)
        for post in (False, True):
            pts = [(agg[(m, p)]) for (m, p) in agg if m == "filterbank"
                   and p.endswith("+post") == post]
            pts.sort(key=lambda t: t[0])
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-",
                        label="filterbank" + (" + post" if post else ""))
                for (m, p), v in agg.items():
                    if m == "filterbank" and p.endswith("+post") == post:
                        ax.annotate(p.removesuffix("+post"), (v[0], v[1]), fontsize=7)
        for (m, _p), v in agg.items():
            if m != "filterbank":
                ax.plot([v[0]], [v[1]], "s", markersize=8, label=m)
        ax.set_xscale("log")
        ax.set_xlabel("ms per frame (median, 2 cores)")
        ax.set_ylabel("bad-2 % (missing = bad)")
        ax.set_title(g)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _aggregate(rs: list[dict[str, Any]]) -> dict[tuple[str, str], tuple[float, float]]:
    out: dict[tuple[str, str], tuple[float, float]] = {}
    keys = {(r["method"], r["preset"]) for r in rs}
    for k in keys:
        sel = [r for r in rs if (r["method"], r["preset"]) == k]
        out[k] = (float(np.median([r["ms_median"] for r in sel])),
                  float(np.mean([r["bad2"] for r in sel])))
    return out


def main(argv: Sequence[str]) -> int:
    from tqdm import tqdm

    from common.scene import load_scene

    ap = argparse.ArgumentParser(prog="relief bench stereo", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="few frames, about a minute")
    ap.add_argument("--json", help="write the bench JSON here")
    ap.add_argument("--plot", help="write the speed-against-error figure here (PNG)")
    ap.add_argument("--scene", help=f"scene TOML (default {SCENE_DEFAULT})")
    ap.add_argument("--frames", type=int, help="frames per walking sequence (default 20)")
    ap.add_argument("--no-hard-cases", action="store_true")
    args = ap.parse_args(list(argv))

    scene = load_scene(_scene_path(args.scene))
    n_frames = args.frames or (3 if args.quick else 20)
    repeats = 1 if args.quick else 3
    pairs = [p.face for p in scene.pairs]
    if args.quick:
        pairs = pairs[:2]
    methods = [f"filterbank:{p}" for p in OUR_PRESETS] + ["filterbank:balanced+post",
                                                         "cv2_bm", "cv2_sgbm_3way"]
    datasets: list[tuple[str, Callable[[], list[Frame]], bool]] = []
    for size, tag in (((256, 256), "walk256"), ((720, 576), "walk720")):
        for pair in pairs:
            datasets.append((f"{tag}_{pair}", lambda pair=pair, size=size:
                             list(walking_frames(scene, pair, size, n_frames)), True))
    datasets.append(("general_720x576_0-64", lambda: list(general_frames(
        (720, 576), 2 if args.quick else 5)), False))
    if not args.no_hard_cases:
        from common.synthetic import HARD_CASES
        for case in HARD_CASES:
            datasets.append((f"hard_{case}", lambda case=case: list(walking_frames(
                scene, pairs[0], (256, 256), 1 if args.quick else 2, hard_case=case)), True))

    records: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    with tqdm(total=len(datasets) * len(methods), desc="bench stereo", unit="run",
              file=sys.stderr) as bar:
        for name, make, roi in datasets:
            bar.set_postfix_str(name)
            frames = make()
            records += run_dataset(name, frames, methods, repeats, roi, bar)
    cols = ["dataset", "method", "preset", "width", "height", "ms_median", "fps", "bad1",
            "bad2", "mae_px", "missing_pct", "depth_rmse_mm", "ms_ratio_vs_sgbm"]
    print(format_table(records, cols))
    summary = summarise(records)
    print()
    print(format_table(summary, ["group", "method", "preset", "ms_median", "fps", "bad2",
                                 "ms_ratio_vs_sgbm"]))
    write_report(args.json, records, bench="stereo", quick=bool(args.quick),
                 summary=summary, seconds=time.perf_counter() - t_start)
    if args.plot:
        plot(records, args.plot)
    return 0


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per dataset group (walk256, walk720, general): median ms and mean bad-2 per method."""
    out = []
    for g in ("walk256", "walk720", "general"):
        rs = [r for r in records if r["dataset"].startswith(g) and r["bad2"] is not None]
        agg = _aggregate(rs)
        sg = agg.get(("cv2_sgbm_3way", "default"))
        for (m, p), (ms, bad2) in sorted(agg.items()):
            out.append({"group": g, "method": m, "preset": p, "ms_median": ms,
                        "fps": 1e3 / ms if ms > 0 else None, "bad2": bad2,
                        "ms_ratio_vs_sgbm": ms / sg[0] if sg else None})
    return out


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
