"""Post-processing: each step on its own (specks, spikes, holes, smoothing, crop), the
switches, and the disparity -> depth -> relief conversion through the rig geometry."""

from __future__ import annotations

import numpy as np
import pytest

from capture_client.stereo.holes import fill_holes
from capture_client.stereo.postprocess import (
    STEPS,
    DisparityPostprocessor,
    crop_to_silhouette,
    disparity_to_depth_mm,
    disparity_to_height,
    remove_specks,
    remove_spikes,
    smooth_within,
)


def _ramp(h: int = 40, w: int = 50) -> np.ndarray:
    return np.tile(np.linspace(-5, 5, w, dtype=np.float32), (h, 1))


def test_remove_specks_drops_small_islands_only() -> None:
    d = _ramp()
    d[10:13, 10:13] = 30.0                 # 9-pixel island far from its surroundings
    d[25:35, 25:40] = 20.0                 # 150-pixel region: a real surface, kept
    out = remove_specks(d, max_size_px=40, max_diff_px=1.0)
    assert np.all(np.isnan(out[10:13, 10:13]))
    assert np.all(out[25:35, 25:40] == 20.0)
    assert np.isfinite(out).sum() == d.size - 9
    assert np.allclose(out[0], d[0], atol=1e-3)   # the ramp itself is untouched


def test_remove_spikes() -> None:
    d = _ramp()
    d[20, 20] += 6.0
    d[5, 30] -= 3.0
    out = remove_spikes(d, threshold_px=2.0)
    assert np.isnan(out[20, 20]) and np.isnan(out[5, 30])
    assert np.isfinite(out).sum() == d.size - 2


def test_fill_holes_inside_silhouette_only() -> None:
    d = _ramp()
    sil = np.zeros(d.shape, bool)
    sil[5:35, 5:45] = True
    holey = d.copy()
    holey[15:20, 15:25] = np.nan
    holey[~sil] = np.nan
    out = fill_holes(holey, sil, max_iters=24)
    assert np.all(np.isfinite(out[sil])) and np.all(np.isnan(out[~sil]))
    assert np.max(np.abs(out[15:20, 15:25] - d[15:20, 15:25])) < 0.6
    # a hole wider than the iteration budget stays invalid, not invented
    big = d.copy()
    big[4:36, 10:40] = np.nan
    out2 = fill_holes(big, None, max_iters=3)
    assert np.isnan(out2[8:32, 25]).all() and np.isfinite(out2[4:36, 12]).all()
    # without a silhouette only enclosed holes are holes: the strip at the border stays NaN
    strip = d.copy()
    strip[:, :6] = np.nan
    strip[20, 20] = np.nan
    out3 = fill_holes(strip, None)
    assert np.isnan(out3[:, :6]).all() and abs(out3[20, 20] - d[20, 20]) < 0.6


def test_smoothing_does_not_bleed_over_the_silhouette() -> None:
    rng = np.random.default_rng(0)
    d = np.full((40, 40), 10.0, np.float32) + rng.normal(0, 0.2, (40, 40)).astype(np.float32)
    sil = np.zeros((40, 40), bool)
    sil[:, :20] = True
    d[:, 20:] = -30.0                        # outside: would pull the edge down if mixed
    out = smooth_within(d, sil, sigma_px=1.5, range_px=1.0)
    assert np.all(np.isnan(out[:, 20:]))
    assert np.nanmin(out[:, :20]) > 9.0
    assert np.nanstd(out[:, 2:18]) < 0.6 * np.std(d[:, 2:18])     # it does smooth
    # a depth edge inside the silhouette is kept
    e = np.where(np.arange(40)[None, :] < 10, 5.0, 15.0).astype(np.float32) * np.ones((40, 1))
    out = smooth_within(e.astype(np.float32), None, 1.5, 1.0)
    assert np.abs(out - e).max() < 0.05


def test_crop() -> None:
    d = _ramp()
    sil = np.zeros(d.shape, bool)
    sil[3:7, 3:9] = True
    out = crop_to_silhouette(d, sil)
    assert np.isfinite(out).sum() == sil.sum() and np.all(out[sil] == d[sil])


def test_pipeline_switches_and_timings() -> None:
    d = _ramp()
    d[5, 5] = np.nan
    d[20, 20] += 8
    sil = np.ones(d.shape, bool)
    res = DisparityPostprocessor()(d, sil)
    assert set(res.stage_ms) == set(STEPS)
    assert np.all(np.isfinite(res.disparity))
    off = DisparityPostprocessor(crop=False, remove_specks=False, remove_spikes=False,
                                 fill_holes=False, smooth=False)(d, sil)
    assert off.stage_ms == {}
    np.testing.assert_array_equal(off.disparity, d)
    only_fill = DisparityPostprocessor(remove_specks=False, remove_spikes=False, smooth=False)
    r = only_fill(d, sil)
    assert set(r.stage_ms) == {"crop", "fill_holes"} and np.isfinite(r.disparity[5, 5])
    assert r.disparity[20, 20] == d[20, 20]
    with pytest.raises(ValueError, match="smoth"):
        DisparityPostprocessor(smoth=False)


def test_all_nan_and_empty_silhouette() -> None:
    d = np.full((10, 12), np.nan, np.float32)
    for sil in (None, np.zeros((10, 12), bool), np.ones((10, 12), bool)):
        out = DisparityPostprocessor()(d, sil).disparity
        assert out.shape == (10, 12) and np.all(np.isnan(out))


def test_depth_and_relief_through_the_rig(four_pair_scene) -> None:  # type: ignore[no-untyped-def]
    from common.geometry import StereoRig
    rig = StereoRig.from_pair(four_pair_scene.pair("front"), four_pair_scene, size=(128, 96))
    lo, hi = rig.disparity_range_px()
    d = np.full((96, 128), (lo + hi) / 2.0, np.float32)
    d[0, 0] = np.nan
    z = disparity_to_depth_mm(d, rig)
    assert np.isnan(z[0, 0])
    want = float(rig.disparity_to_depth((lo + hi) / 2.0)) * 1e3
    assert abs(float(z[5, 5]) - want) < 1e-3 and 500 < want < 10000
    h = disparity_to_height(d, rig)
    assert np.isnan(h[0, 0]) and np.nanmin(h) >= 0.0 and np.nanmax(h) <= 1.0


def test_thin_limb_survives_specks_and_spikes() -> None:
    """A 2 px limb beside a hole: not a speck (the silhouette is that thin) and not a spike
    (its 5x5 window has too few valid neighbours to judge it)."""
    d = np.full((40, 40), np.nan, np.float32)
    sil = np.zeros((40, 40), bool)
    sil[5:35, 5:20] = True                  # body
    sil[5:35, 24:26] = True                 # limb, 2 px wide, 3 px gap
    d[sil] = 4.0
    d[5:35, 24:26] = 9.0
    kept = remove_specks(d, 100, 1.0, sil, keep_thin_px=5)
    assert np.all(kept[5:35, 24:26] == 9.0)
    assert np.isnan(remove_specks(d, 100, 1.0, sil, keep_thin_px=0)[5:35, 24:26]).all()
    assert np.all(remove_spikes(d, 2.0)[5:35, 24:26] == 9.0)
    out = DisparityPostprocessor()(d, sil).disparity
    assert np.all(np.abs(out[5:35, 24:26] - 9.0) < 0.01)


def test_postprocessor_is_the_steps_run_one_by_one() -> None:
    """The post-processor shares work between steps (one valid mask, the speck step's fixed
    point reused by the spike test, only the silhouette's box): same result as the public
    step functions chained."""
    rng = np.random.default_rng(4)
    d = (_ramp(60, 70) * 3 + rng.normal(0, 0.3, (60, 70))).astype(np.float32)
    d[rng.random(d.shape) < 0.08] = np.nan
    d[rng.random(d.shape) < 0.01] += 9.0           # spikes
    d[30:33, 40:43] = 40.0                          # a speck
    sil = np.zeros(d.shape, bool)
    sil[6:55, 8:62] = True
    sil[20:26, 2:8] = True                          # reaches the left edge
    cfg = DisparityPostprocessor().config
    step = crop_to_silhouette(d, sil)
    step = remove_specks(step, cfg.speck_max_px, cfg.speck_diff_px, sil, cfg.speck_keep_thin_px)
    step = remove_spikes(step, cfg.spike_threshold_px)
    step = fill_holes(step, sil, cfg.fill_max_iters)
    step = smooth_within(step, sil, cfg.smooth_sigma_px, cfg.smooth_range_px)
    fused = DisparityPostprocessor()(d, sil).disparity
    np.testing.assert_array_equal(np.isnan(fused), np.isnan(step))
    assert np.nanmax(np.abs(fused - step)) < 1e-5
    assert np.all(np.abs(fused[30:33, 40:43] - 40.0) > 5)   # the speck went, then filled


def test_holes_at_the_frame_edge_and_wide_ranges() -> None:
    d = _ramp()
    sil = np.ones(d.shape, bool)
    holey = d.copy()
    holey[0:3, 0:4] = np.nan                        # a hole in the corner, inside the object
    holey[39, 20:30] = np.nan                       # and along the bottom edge
    out = fill_holes(holey, sil)
    assert np.isfinite(out).all()
    assert np.max(np.abs(out - d)) < 0.6
    # a range too wide for 1/16 px in int16 still finds its spike and keeps the rest
    wide = np.tile(np.linspace(-3000, 3000, 50, dtype=np.float32), (40, 1))
    wide[20, 20] += 2000.0
    got = remove_spikes(wide, threshold_px=500.0)
    assert np.isnan(got[20, 20]) and np.isfinite(got).sum() == wide.size - 1
