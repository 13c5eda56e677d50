"""The stereo bench's whole-frame rows (issue 23): the walker's frames matched without a
silhouette over a widened range (``--datasets frame720``), and the whole-frame targets."""

from __future__ import annotations

import argparse

import numpy as np

from capture_client.stereo import bench
from capture_client.stereo.bench.datasets import WHOLE_FRAME_MARGIN_PX, Frame, whole_frames
from common.scene import load_scene


def test_frame720_is_named_on_request_only() -> None:
    scene = load_scene(bench._scene_path(None))
    args = argparse.Namespace(split="tune", quick=True, frames=None, datasets="frame720",
                              no_hard_cases=False, camera=None)
    ds = bench.build_datasets(args, scene)             # lazy: nothing is rendered yet
    looks, _, _ = bench.walk_split("tune")
    assert [d.name for d in ds] == [f"frame720_{lk}" for lk in looks]
    assert not any(d.roi for d in ds)
    args.datasets = None
    assert not any(d.name.startswith("frame720") for d in bench.build_datasets(args, scene))


def test_whole_frames_drop_the_silhouette_and_widen_the_range() -> None:
    gt = np.full((4, 6), 3.0, np.float32)
    sil = np.zeros((4, 6), bool)
    sil[1:3, 2:5] = True
    gt[~sil] = np.nan
    f = Frame(np.zeros((4, 6), np.uint8), np.zeros((4, 6), np.uint8), gt, sil.copy(), sil,
              -5, 7, rig="rig")
    (w,) = whole_frames([f])
    assert w.silhouette is None and w.rig == "rig"
    assert (w.dmin, w.dmax) == (-5 - WHOLE_FRAME_MARGIN_PX, 7 + WHOLE_FRAME_MARGIN_PX)
    assert np.array_equal(w.valid, sil) and np.array_equal(w.gt, gt, equal_nan=True)


def test_whole_frame_targets() -> None:
    def rec(ds: str, method: str, preset: str, bad2: float, ms: float) -> dict:
        return {"dataset": ds, "method": method, "preset": preset, "bad2": bad2,
                "ms_median": ms, "missing_pct": 0.0, "mae_px": 0.1, "finite_or_nan": True,
                "deterministic": True}

    def goals(ours_bad2: float, ours_ms: float, precise_ms: float) -> dict[str, bool]:
        recs = [rec("frame720_a", "filterbank", "balanced", ours_bad2, ours_ms),
                rec("frame720_a", "filterbank", "precise", 1.0, precise_ms),
                rec("frame720_a", "cv2_sgbm_3way", "default", 8.0, 100.0)]
        return {g["target"]: g["meets_target"] for g in bench.targets(recs, "balanced")
                if g["target"].startswith("frame720 whole")}

    ok = goals(6.0, 100.0, 300.0)
    assert list(ok.values()) == [True, True] and len(ok) == 2
    assert list(goals(6.1, 100.0, 300.0).values()) == [False, True]      # > 0.75x bad-2
    assert list(goals(6.0, 101.0, 301.0).values()) == [False, False]     # slower
