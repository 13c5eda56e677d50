"""Matcher: subpixel accuracy on exact planes, the output convention, option handling,
determinism, dtype agreement, and a bad-2 regression guard on the synthetic walker."""

from __future__ import annotations

import numpy as np
import pytest
from guard_figures import GUARDS, walker720_bad2
from testpairs import plane_pair, walker_pair

from capture_client.stereo import PRESETS, FilterBankMatcher, make_config, match


@pytest.mark.parametrize("shift", [3.25, -4.5, 0.5, 7.75, 12.1])
def test_fronto_parallel_subpixel_shift(shift: float) -> None:
    p = plane_pair(160, 96, shift, seed=int(shift * 4) % 7)
    d = match(p.left, p.right, p.min_disparity, p.max_disparity)
    err = (d - p.disparity_gt)[p.valid]
    assert np.isnan(err).mean() < 0.02
    assert np.nanmedian(np.abs(err)) < 0.1
    assert abs(float(np.nanmedian(err))) < 0.05       # no systematic bias


@pytest.mark.parametrize("preset", list(PRESETS))
def test_presets_on_a_slanted_plane(preset: str) -> None:
    p = plane_pair(160, 96, 6.0, slant=8.0, seed=2, noise=1.0)
    d = match(p.left, p.right, p.min_disparity, p.max_disparity, preset=preset)
    err = np.abs(d - p.disparity_gt)[p.valid]
    bad2 = np.mean(np.nan_to_num(err, nan=99.0) > 2.0)
    assert bad2 < 0.03 and np.nanmedian(err) < 0.15


def test_output_convention_and_mask() -> None:
    p = walker_pair(128, 128, 0.35, seed=1)
    d = match(p.left, p.right, p.min_disparity, p.max_disparity, mask=p.silhouette)
    assert d.dtype == np.float32 and d.shape == (128, 128)
    assert np.all(np.isnan(d[~p.silhouette]))
    inside = d[p.silhouette]
    assert np.isfinite(inside).mean() > 0.8
    fin = inside[np.isfinite(inside)]
    assert fin.min() >= p.min_disparity - 0.5 and fin.max() <= p.max_disparity + 0.5
    # x_right = x_left - d: the truth of the right image is reproduced
    err = np.abs(d - p.disparity_gt)[p.valid]
    assert np.nanmedian(err) < 0.3


def test_range_is_only_what_is_given() -> None:
    """Only the given range is searched: the same pair is found when its shift is inside
    the range (so an all-NaN matcher fails here), and a range that excludes it gives no
    value outside the range and no confident match."""
    p = plane_pair(128, 64, 10.0, seed=3)
    with FilterBankMatcher() as m:
        inside = m.match(p.left, p.right, 6, 14)
        assert np.isfinite(inside[p.valid]).mean() > 0.95
        assert np.nanmedian(np.abs(inside - 10.0)[p.valid]) < 0.15
        r = m.match_full(p.left, p.right, -5, 3)
    fin = r.disparity[np.isfinite(r.disparity)]
    assert fin.size > 0 and fin.min() >= -5.5 and fin.max() <= 3.5
    # nothing in the range fits: the left-right check and the margin reject most pixels
    assert np.mean(r.confidence[p.valid] > 0.5) < 0.2


def test_invalid_inputs_raise_value_error() -> None:
    a = np.zeros((20, 30), np.uint8)
    with pytest.raises(ValueError, match="shape"):
        match(a, np.zeros((20, 31), np.uint8), 0, 4)
    with pytest.raises(ValueError, match="min_disparity"):
        match(a, a, 5, 1)
    with pytest.raises(ValueError, match="mask"):
        match(a, a, 0, 4, mask=np.ones((5, 5), bool))
    with pytest.raises(ValueError, match="windw_px"):
        match(a, a, 0, 4, windw_px=5)
    with pytest.raises(ValueError, match="preset"):
        match(a, a, 0, 4, preset="turbo")
    with pytest.raises(ValueError, match="image"):
        match(np.zeros((4, 4, 2)), np.zeros((4, 4, 2)), 0, 1)


def test_options_and_alias() -> None:
    cfg = make_config("default", window_px=9, gain=40.0)
    assert cfg.window_px == 9 and cfg.filters.gain == 40.0
    assert make_config("fast").filters.orders == (1, 2)


def test_threads_and_reruns_are_identical() -> None:
    p = walker_pair(160, 140, 0.6, seed=4)
    outs = []
    for threads in (1, 2, 3):
        with FilterBankMatcher("balanced", threads=threads) as m:
            outs.append(m.match(p.left, p.right, p.min_disparity, p.max_disparity,
                                p.silhouette))
            outs.append(m.match(p.left, p.right, p.min_disparity, p.max_disparity,
                                p.silhouette))
    for o in outs[1:]:
        np.testing.assert_array_equal(o, outs[0])


def test_dtypes_agree() -> None:
    p = walker_pair(96, 96, 0.5, seed=5)
    ref = match(p.left, p.right, p.min_disparity, p.max_disparity, p.silhouette)
    for dt in (np.float32, np.float64):
        d = match(p.left.astype(dt), p.right.astype(dt), p.min_disparity, p.max_disparity,
                  p.silhouette)
        assert np.array_equal(np.isnan(d), np.isnan(ref))
        assert np.nanmax(np.abs(d - ref)) <= 0.01
    # float64 values that are not float32-representable: agreement on almost all pixels
    rng = np.random.default_rng(0)
    l64 = p.left.astype(np.float64) + rng.uniform(-1e-4, 1e-4, p.left.shape)
    r64 = p.right.astype(np.float64) + rng.uniform(-1e-4, 1e-4, p.right.shape)
    d64 = match(l64, r64, p.min_disparity, p.max_disparity, p.silhouette)
    d32 = match(l64.astype(np.float32), r64.astype(np.float32), p.min_disparity,
                p.max_disparity, p.silhouette)
    both = np.isfinite(d64) & np.isfinite(d32)
    assert np.mean(np.abs(d64[both] - d32[both]) <= 0.01) > 0.995


def test_grey_and_color_inputs() -> None:
    p = walker_pair(96, 96, 0.5, seed=6)
    import cv2
    gl = cv2.cvtColor(p.left, cv2.COLOR_BGR2GRAY)
    gr = cv2.cvtColor(p.right, cv2.COLOR_BGR2GRAY)
    d_grey = match(gl, gr, p.min_disparity, p.max_disparity, p.silhouette)
    d_1ch = match(gl[..., None], gr[..., None], p.min_disparity, p.max_disparity, p.silhouette)
    d_bgra = match(cv2.cvtColor(p.left, cv2.COLOR_BGR2BGRA),
                   cv2.cvtColor(p.right, cv2.COLOR_BGR2BGRA), p.min_disparity,
                   p.max_disparity, p.silhouette)
    np.testing.assert_array_equal(d_grey, d_1ch)
    fin = np.isfinite(d_grey) & np.isfinite(d_bgra)
    assert fin.mean() > 0.1 and np.nanmedian(np.abs(d_grey[fin] - d_bgra[fin])) < 0.05


def test_walker_bad2_regression_guard(four_pair_scene) -> None:  # type: ignore[no-untyped-def]
    """Two 720x576 walker frames of tuning looks (interlaced DV camera), default preset +
    the product's post-processing against SGBM_3WAY with the same post-processing, same
    pixels: ours at most its recorded figure + 15 % (tests/guard_figures.py) and fewer
    bad-2 than SGBM (the depth core's target)."""
    ours, peer = walker720_bad2(four_pair_scene)
    guard = GUARDS["walker720_bad2_pct"]
    assert guard.holds(ours), (ours, guard)
    assert ours < peer, (ours, peer)
