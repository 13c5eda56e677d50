"""Stereo bench runner and report: interleaved timed calls per frame, records, group
summary, the issue's targets, the speed-against-error plot.
"""


from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from capture_client.stereo.bench.datasets import ALL_GROUPS, F32, Frame
from capture_client.stereo.bench.methods import Method, Prepared, product_postprocessor
from capture_client.stereo.bench.scoring import Score
from common.bench.plots import pyplot, save_figure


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
    for g in ALL_GROUPS:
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
    """Issue 12's "must show" lines this bench can judge, and issue 23's whole-frame lines
    (realtex and frame720: the default preset at most 0.75x SGBM_3WAY's bad-2 and no
    slower, precise within 3x its time), each with meets_target."""
    from capture_client.stereo import DEFAULT_PRESET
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
    # whole frames (issue 23): the preset at most 0.75x SGBM's bad-2 and no slower; precise
    # (offline) within 3x SGBM's time
    for group in ("realtex", "frame720"):
        b = summary.get((group, "cv2_sgbm_3way", "default"))
        if b is None:
            continue
        for p, bad_x, time_x in ((DEFAULT_PRESET, 0.75, 1.0), ("precise", None, 3.0)):
            a = summary.get((group, "filterbank", p))
            if a is None:
                continue
            ok_bad = bad_x is None or a["bad2"] <= bad_x * b["bad2"]
            ok_time = a["ms_median"] <= time_x * b["ms_median"]
            what = (f"bad-2 <= {bad_x:g}x cv2_sgbm_3way, time <= {time_x:g}x" if bad_x
                    else f"time <= {time_x:g}x cv2_sgbm_3way")
            out.append({"target": f"{group} whole frames: filterbank ({p}) {what}",
                        "bad2": a["bad2"], "peer_bad2": b["bad2"], "ms": a["ms_median"],
                        "peer_ms": b["ms_median"], "meets_target": bool(ok_bad and ok_time)})
    hard = [r for r in records if group_of(r["dataset"]) == "hard"
            and r["method"].startswith("filterbank")]
    if hard:
        out.append({"target": "hard cases: finite-or-NaN and deterministic (filterbank rows)",
                    "meets_target": all(r["finite_or_nan"] and r["deterministic"]
                                        for r in hard)})
    return out


def plot(records: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Speed (ms, log) against bad-2 per dataset group, one marker per row."""
    plt = pyplot()

    groups = [g for g in ALL_GROUPS if any(group_of(r["dataset"]) == g and r["bad2"] is not None
                                       for r in records)]
    if not groups:
        groups = list(ALL_GROUPS[:1])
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
            marker, color = style.get(m, ("^", "C5"))
            label = m if p in ("default",) else f"{m} ({p})"
            ax.plot([a["ms_median"]], [a["bad2"]], marker, color=color, markersize=8,
                    label=label)
            ax.annotate(f"{a['missing_pct']:.0f}% missing", (a["ms_median"], a["bad2"]),
                        fontsize=6, xytext=(4, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_xlabel("ms per frame (median; noisy 2-core host)")
        ax.set_ylabel("bad-2 % (missing = bad, same pixels)")
        ax.set_title(f"{g} ({len({r['dataset'] for r in rs})} datasets)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
    save_figure(fig, path, dpi=110)
