"""Every DESIGN.md hard case through match() and the post-processing: finite or NaN,
never an exception (except ValueError for truly invalid input), identical on re-run,
float32 and float64 inputs within 0.01 px."""

from __future__ import annotations

import numpy as np
import pytest
from guard_figures import GUARDS, hard_case_bad2, hard_case_sample
from testpairs import plane_pair, walker_pair

from capture_client.stereo import FilterBankMatcher, match
from capture_client.stereo.postprocess import DisparityPostprocessor, postprocess
from common.synthetic import HARD_CASES


def _check(left, right, dmin, dmax, mask=None, **opts):  # type: ignore[no-untyped-def]
    d1 = match(left, right, dmin, dmax, mask, **opts)
    d2 = match(left, right, dmin, dmax, mask, **opts)
    h, w = np.asarray(left).shape[:2]
    assert d1.dtype == np.float32 and d1.shape == (h, w)
    assert not np.any(np.isinf(d1))
    np.testing.assert_array_equal(d1, d2)                    # deterministic
    fin = d1[np.isfinite(d1)]
    if fin.size:
        assert fin.min() >= min(dmin, 0) - 1 and fin.max() <= max(dmax, 0) + 1
    if mask is not None:
        assert np.all(np.isnan(d1[~np.asarray(mask, bool)]))
    p1 = postprocess(d1, mask)
    np.testing.assert_array_equal(p1, postprocess(d1, mask))
    assert p1.dtype == np.float32 and not np.any(np.isinf(p1))
    la, ra = np.asarray(left), np.asarray(right)
    if np.issubdtype(la.dtype, np.floating) or la.dtype == np.uint8:
        d32 = match(la.astype(np.float32), ra.astype(np.float32), dmin, dmax, mask, **opts)
        d64 = match(la.astype(np.float64), ra.astype(np.float64), dmin, dmax, mask, **opts)
        assert np.array_equal(np.isnan(d32), np.isnan(d64))
        if np.isfinite(d32).any():
            assert np.nanmax(np.abs(d32 - d64)) <= 0.01
    return d1


@pytest.mark.parametrize("case", HARD_CASES)
def test_scene_hard_cases(case: str, four_pair_scene) -> None:  # type: ignore[no-untyped-def]
    s = hard_case_sample(four_pair_scene, case)
    left, right = s.left, s.right
    mask = s.silhouette if s.silhouette.shape == left.shape[:2] else None
    d = _check(left, right, s.min_disparity, s.max_disparity, mask)
    _check(left, right, s.min_disparity, s.max_disparity, None, preset="fast")
    if case in ("constant", "empty"):
        # no signal, or no object: nothing may be claimed
        assert np.all(np.isnan(d))
        return
    # bad-2 after post-processing at most the case's recorded figure + 15 % + 0.5 points
    # (tests/guard_figures.py: 0 on most cases, thin limbs 3.1, sensor noise 0.8)
    bad2 = hard_case_bad2(s, d)
    assert bad2 is not None, case
    guard = GUARDS[f"hard_{case}_bad2_pct"]
    assert guard.holds(bad2), (case, bad2, guard)


def test_constant_and_saturated_images_give_nan() -> None:
    for v in (0, 128, 255):
        img = np.full((40, 50, 3), v, np.uint8)
        d = _check(img, img, -8, 8)
        assert np.all(np.isnan(d))


@pytest.mark.parametrize("shape", [(1, 1), (3, 4), (7, 9), (11, 11), (2, 60), (60, 2)])
def test_images_smaller_than_the_filter(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(1)
    a = rng.integers(0, 255, shape, dtype=np.uint8)
    _check(a, np.roll(a, -1, axis=1), -2, 2)


def test_empty_images() -> None:
    d = match(np.zeros((0, 10), np.uint8), np.zeros((0, 10), np.uint8), 0, 4)
    assert d.shape == (0, 10)


def test_empty_and_full_masks() -> None:
    p = walker_pair(64, 64, 0.5)
    d = _check(p.left, p.right, p.min_disparity, p.max_disparity, np.zeros((64, 64), bool))
    assert np.all(np.isnan(d))
    d = _check(p.left, p.right, p.min_disparity, p.max_disparity, np.ones((64, 64), bool))
    assert np.isfinite(d).any()


def test_one_pixel_silhouettes() -> None:
    p = plane_pair(80, 60, 3.0)
    m = np.zeros((60, 80), bool)
    m[30, 40] = True
    d = _check(p.left, p.right, p.min_disparity, p.max_disparity, m)
    assert np.isnan(d[30, 40]) or abs(d[30, 40] - 3.0) < 0.5
    m = np.zeros((60, 80), bool)
    m[10:50, 40] = True                                     # a 1-pixel-wide limb
    d = _check(p.left, p.right, p.min_disparity, p.max_disparity, m)
    assert np.nanmedian(np.abs(d[m] - 3.0)) < 0.3


def test_disparity_zero_and_range_limits() -> None:
    p = plane_pair(96, 64, 0.0, seed=2)
    d = _check(p.left, p.right, 0, 0)
    assert np.nanmax(np.abs(d)) == 0.0 and np.isfinite(d).mean() > 0.5
    p = plane_pair(96, 64, 5.0, seed=3)
    d = _check(p.left, p.right, -3, 5)                       # truth at the upper limit
    assert np.nanmedian(np.abs(d - 5.0)[p.valid]) < 0.1
    d = _check(p.left, p.right, 5, 9)                        # ... and at the lower one
    assert np.nanmedian(np.abs(d - 5.0)[p.valid]) < 0.1


def test_absurd_ranges() -> None:
    p = plane_pair(64, 32, 2.0)
    d = _check(p.left, p.right, -100000, 100000)
    assert d.shape == (32, 64)
    d = _check(p.left, p.right, 500, 600)                    # nothing lands in the image
    assert np.all(np.isnan(d))


def test_nan_and_inf_in_float_inputs() -> None:
    p = plane_pair(96, 64, 4.0, seed=4)
    left = p.left.astype(np.float32)
    right = p.right.astype(np.float32)
    left[10, 20] = np.nan
    left[30, 50] = np.inf
    right[40, 60] = -np.inf
    right[::9, ::11] = np.nan
    d = _check(left, right, p.min_disparity, p.max_disparity)
    assert np.isnan(d[10, 20]) and np.isnan(d[30, 50])
    assert np.nanmedian(np.abs(d - 4.0)[p.valid]) < 0.15
    assert np.isfinite(d[p.valid]).mean() > 0.7
    allnan = np.full((20, 20), np.nan, np.float64)
    assert np.all(np.isnan(_check(allnan, allnan, 0, 3)))


def test_noise_and_gain_mismatch() -> None:
    p = plane_pair(128, 64, 4.5, seed=5, noise=4.0)
    right = np.clip(p.right.astype(np.float32) * 0.7 + 30, 0, 255).astype(np.uint8)
    d = _check(p.left, right, p.min_disparity, p.max_disparity)
    assert np.nanmedian(np.abs(d - 4.5)[p.valid]) < 0.2


def test_vertical_misalignment() -> None:
    p = plane_pair(128, 80, 4.0, seed=6)
    right = np.roll(p.right, 1, axis=0)
    d = _check(p.left, right, p.min_disparity, p.max_disparity)
    assert np.nanmedian(np.abs(d - 4.0)[p.valid]) < 0.3


def test_repetitive_texture_does_not_crash() -> None:
    x = np.arange(128)
    stripes = (128 + 80 * np.sin(2 * np.pi * x / 8.0)).astype(np.uint8)
    img = np.tile(stripes, (48, 1))
    d = _check(img, np.roll(img, -3, axis=1), -10, 10, uniqueness=0.05)
    assert d.shape == (48, 128)


def test_matcher_object_reused_across_sizes() -> None:
    with FilterBankMatcher("fast") as m:
        for w, h in ((64, 48), (100, 80), (64, 48)):
            p = plane_pair(w, h, 2.5)
            d = m.match(p.left, p.right, p.min_disparity, p.max_disparity)
            assert d.shape == (h, w) and np.nanmedian(np.abs(d - 2.5)[p.valid]) < 0.1


def test_postprocess_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError):
        DisparityPostprocessor()(np.zeros((4, 4, 2), np.float32))
    with pytest.raises(ValueError):
        DisparityPostprocessor()(np.zeros((4, 4), np.float32), np.zeros((3, 3), bool))


def test_nonfinite_pixels_invalidate_only_themselves() -> None:
    p = plane_pair(64, 48, 3.25, seed=2)
    left = p.left.astype(np.float32)
    right = p.right.astype(np.float32)
    left[20, 30] = np.nan
    right[10, 40] = np.inf
    clean = match(p.left, p.right, p.min_disparity, p.max_disparity)
    d = match(left, right, p.min_disparity, p.max_disparity)
    assert np.isnan(d[20, 30])
    # the neighbours of the bad pixel keep their estimates
    assert np.isfinite(d[19:22, 29:32]).sum() >= np.isfinite(clean[19:22, 29:32]).sum() - 1
    lost = np.isfinite(clean) & ~np.isfinite(d)
    assert lost.sum() <= 4
