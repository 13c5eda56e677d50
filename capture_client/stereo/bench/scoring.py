"""Stereo bench scoring: the same pixels for every method (the band no method can match is
left out for all), a missing estimate counts as bad.
"""


from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.bench.datasets import BoolArray, Frame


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
