"""Refinement by warping (capture_client/stereo/refine.py): it converges on the truth from a
biased start under a camera gain and offset, lowers the error on a curved surface, changes
only finite pixels inside the mask and within its bound, and is deterministic."""

from __future__ import annotations

import numpy as np
import pytest
from testpairs import plane_pair, walker_pair

from capture_client.stereo import FilterBankMatcher, make_config, match
from capture_client.stereo.inputs import to_grey
from capture_client.stereo.refine import RefineParams, refine_disparity
from common.errors import StereoInputError


def _grey(img: np.ndarray) -> np.ndarray:
    return to_grey(img, "test")[0]


def test_converges_from_a_biased_start_under_gain_and_offset() -> None:
    """A slanted plane whose right camera is 15 % brighter and 10 levels lifted, started
    0.4 px off everywhere: three passes land within 0.1 px (a fit without the gain and
    offset, or with the wrong sign, stays off or runs away)."""
    p = plane_pair(160, 96, 6.0, slant=8.0, seed=2, noise=1.0)
    left = _grey(p.left)
    right = np.clip(_grey(p.right) * 1.15 + 10.0, 0, 255).astype(np.float32)
    m = np.isfinite(p.disparity_gt)
    start = np.where(m, p.disparity_gt + 0.4, np.nan).astype(np.float32)
    out = refine_disparity(left, right, start, m, RefineParams(iters=3), p.min_disparity,
                           p.max_disparity)
    err = (out - p.disparity_gt)[m]
    assert abs(float(np.median(err))) < 0.05
    assert float(np.median(np.abs(err))) < 0.1


def test_lowers_the_error_on_a_curved_surface() -> None:
    """The walker blob's curved disparity field with occlusions beside its limb: the default
    preset with the refinement beats the same preset without it (median 0.18 -> 0.12 px)."""
    p = walker_pair(128, 128, 0.35, seed=1)
    errs = {}
    for iters in (0, 3):
        d = match(p.left, p.right, p.min_disparity, p.max_disparity, mask=p.silhouette,
                  refine_iters=iters)
        errs[iters] = float(np.nanmedian(np.abs(d - p.disparity_gt)[p.valid]))
    assert errs[3] < 0.8 * errs[0]


def test_changes_only_finite_mask_pixels_within_the_bound() -> None:
    p = plane_pair(128, 64, 5.0, seed=3)
    left, right = _grey(p.left), _grey(p.right)
    mask = np.zeros(left.shape, bool)
    mask[8:56, 20:100] = True
    start = np.full(left.shape, 5.3, np.float32)
    start[20:24, 40:44] = np.nan
    params = RefineParams(iters=2, step_px=0.25)
    out = refine_disparity(left, right, start, mask, params, 0, 12)
    np.testing.assert_array_equal(out[~mask], start[~mask])          # outside untouched
    assert np.all(np.isnan(out[20:24, 40:44]))                          # holes stay holes
    inside = mask & np.isfinite(start)
    assert np.all(np.abs(out[inside] - start[inside]) <= 2 * 0.25 + 1e-6)
    assert np.median(np.abs(out[inside] - 5.0)) < np.median(np.abs(start[inside] - 5.0))
    again = refine_disparity(left, right, start, mask, params, 0, 12)
    np.testing.assert_array_equal(out, again)


def test_stays_inside_the_range() -> None:
    p = plane_pair(128, 64, 5.0, seed=3)
    m = np.ones((64, 128), bool)
    m[:, :12] = False
    start = np.where(m, 4.9, np.nan).astype(np.float32)
    out = refine_disparity(_grey(p.left), _grey(p.right), start, m, RefineParams(iters=3),
                           0, 5)
    assert np.nanmax(out) <= 5.0


def test_whole_frames_are_not_refined() -> None:
    p = plane_pair(128, 64, 5.0, seed=3)
    a = match(p.left, p.right, p.min_disparity, p.max_disparity)
    b = match(p.left, p.right, p.min_disparity, p.max_disparity, refine_iters=0)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("field,value", [("refine_iters", -1), ("refine_sigma_px", 0.0),
                                         ("refine_robust_grey", -1.0),
                                         ("refine_texture_grey", -0.5)])
def test_bad_options_name_the_field(field: str, value: float) -> None:
    with pytest.raises(StereoInputError, match=field):
        make_config("balanced", **{field: value})


def test_the_matcher_box_gives_what_the_whole_frame_gives() -> None:
    """The matcher refines its own output in place within its box (roi, in_place): the same
    values as refining a copy with the frame scanned for the mask (a wrong box offset or a
    shared buffer shows here)."""
    p = walker_pair(128, 128, 0.35, seed=1)
    r = FilterBankMatcher(make_config("balanced", refine_iters=0)).match_full(
        p.left, p.right, p.min_disparity, p.max_disparity, p.silhouette)
    raw = r.disparity
    got = match(p.left, p.right, p.min_disparity, p.max_disparity, mask=p.silhouette)
    want = refine_disparity(_grey(p.left), _grey(p.right), raw, p.silhouette, RefineParams(),
                            p.min_disparity, p.max_disparity, r.confidence)
    np.testing.assert_array_equal(got, want)
    inside = p.silhouette & np.isfinite(raw)
    assert not np.array_equal(raw[inside], want[inside])
    ys, xs = np.nonzero(p.silhouette)
    box = (int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1)
    copy = raw.copy()
    out = refine_disparity(_grey(p.left), _grey(p.right), copy, p.silhouette, RefineParams(),
                           p.min_disparity, p.max_disparity, r.confidence, roi=box,
                           in_place=True)
    assert out is copy
    np.testing.assert_array_equal(out, want)
