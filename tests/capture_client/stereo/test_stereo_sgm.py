"""Semi-global aggregation (capture_client/stereo/sgm.py), the default preset: dense in weak
texture, occlusions filled from the surface behind, paths cut by the mask, int16 arithmetic
safe at the cost and penalty caps, the half-resolution path, confidence apart from the map."""

from __future__ import annotations

import numpy as np
import pytest
from testpairs import plane_pair, texture

from capture_client.stereo import FilterBankMatcher, match
from capture_client.stereo.sgm import COST_CAP, P2_CAP


def _bad2(d: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    return float(np.mean(~(np.abs(d[valid] - gt[valid]) <= 2.0)))


def _layered(width: int = 192, height: int = 128, d_bg: float = 4.0, d_fg: float = 12.0,
             flat: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A textured background at d_bg and a nearer rectangle at d_fg (x_right = x_left - d);
    with ``flat`` the rectangle is a plain grey card with a textured 6 px border."""
    bg = texture(height, width + 64, seed=1)
    fg = texture(height, width, seed=2)
    if flat:
        inner = np.zeros_like(fg, bool)
        inner[46:86, 86:146] = True
        fg = np.where(inner, np.float32(140.0), fg)
    rect = (slice(40, 92), slice(80, 152))

    def view(shift: float) -> tuple[np.ndarray, np.ndarray]:
        # left: shift 0; right: every surface moves left by its disparity
        img = np.empty((height, width), np.float32)
        gt = np.empty((height, width), np.float32)
        xs = np.arange(width, dtype=np.float32)
        for y in range(height):
            img[y] = np.interp(xs + d_bg * shift, np.arange(width + 64), bg[y])
            gt[y] = d_bg
        ys, xsl = rect
        for y in range(ys.start, ys.stop):
            # the rectangle occupies left columns xsl; in the right view xsl - d_fg
            lo, hi = xsl.start - d_fg * shift, xsl.stop - d_fg * shift
            cols = (xs >= lo) & (xs < hi)
            img[y, cols] = np.interp(xs[cols] + d_fg * shift, np.arange(width), fg[y])
            gt[y, cols] = d_fg
        return img, gt

    left, gt = view(0.0)
    right, _ = view(1.0)
    # left pixels whose partner is hidden behind the rectangle in the right view
    occluded = np.zeros_like(gt, bool)
    occluded[rect[0], int(rect[1].start - (d_fg - d_bg)):rect[1].start] = True
    return (np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8),
            gt, occluded)


def test_dense_where_the_window_matcher_gives_up() -> None:
    left, right, gt, occ = _layered(flat=True)
    card = np.zeros_like(occ)
    card[50:82, 90:142] = True                                 # the plain card's inside
    d = match(left, right, 0, 20)
    assert np.isfinite(d[card]).all()
    assert _bad2(d, gt, card) < 0.05
    window = match(left, right, 0, 20, preset="window")
    assert np.isnan(window[card]).mean() > 0.3                 # what the default fixes


def test_occlusions_take_the_surface_behind() -> None:
    left, right, gt, occ = _layered()
    d = match(left, right, 0, 20)
    assert np.isfinite(d[occ]).all()
    # the band the right camera cannot see belongs to the background (d 4), not the card
    # (d 12); its pixel next to the card's edge and the card's corners blend
    assert np.mean(np.abs(d[occ] - 4.0) <= 1.0) > 0.6
    assert abs(float(np.median(d[occ])) - 4.0) < 1.0
    visible = ~occ
    visible[:, :20] = False                                    # partner outside the image
    assert _bad2(d, gt, visible) < 0.02


def test_confidence_is_separate_and_marks_fills() -> None:
    left, right, gt, occ = _layered()
    with FilterBankMatcher() as m:
        r = m.match_full(left, right, 0, 20)
    c = r.confidence
    assert c.dtype == np.float32 and c.shape == left.shape[:2]
    assert np.all((c >= 0) & (c <= 1))
    # filled occlusions carry no confidence of their own; matched texture does
    assert np.mean(c[occ] == 0.0) > 0.7
    assert np.mean(c[40:92, 100:150] > 0.05) > 0.9
    np.testing.assert_array_equal(r.disparity, match(left, right, 0, 20))


def test_mask_cuts_the_paths() -> None:
    """Two silhouettes 24 px apart: what is in one cannot change the other's estimates."""
    p = plane_pair(160, 96, 5.0, seed=3)
    mask = np.zeros((96, 160), bool)
    mask[10:86, 20:70] = True
    mask[10:86, 94:150] = True
    # the aggregation alone: the refinement fits one gain for the whole frame (refine.py)
    base = match(p.left, p.right, p.min_disparity, p.max_disparity, mask, refine_iters=0)
    left2, right2 = p.left.copy(), p.right.copy()
    rng = np.random.default_rng(0)
    left2[:, 90:] = rng.integers(0, 255, left2[:, 90:].shape, dtype=np.uint8)
    right2[:, 86:] = rng.integers(0, 255, right2[:, 86:].shape, dtype=np.uint8)
    other = match(left2, right2, p.min_disparity, p.max_disparity, mask, refine_iters=0)
    np.testing.assert_array_equal(base[:, :70], other[:, :70])
    assert np.all(np.isnan(base[~mask]))


def test_no_overflow_at_the_caps() -> None:
    """Binary noise at full contrast drives the costs to the cap with the 18-channel bank;
    the int16 path sums must not wrap (a wrap shows up as garbage winners)."""
    rng = np.random.default_rng(4)
    base = (rng.integers(0, 2, (80, 200)) * 255).astype(np.uint8)
    left = base[:, 20:180]
    right = base[:, 27:187]                                    # true disparity 7
    for preset_opts in ({}, {"sigmas_px": (2.0, 1.0), "sgm_p2": 500.0, "sgm_p1": 200.0}):
        d = match(left, right, -30, 30, **preset_opts)
        v = np.zeros(d.shape, bool)
        v[6:-6, 40:-6] = True
        assert np.isfinite(d[v]).all()
        assert np.mean(np.abs(d[v] - 7.0) <= 1.0) > 0.95
    assert 4 * (COST_CAP + P2_CAP) < 32768


def test_half_resolution_path_for_large_frames() -> None:
    p = plane_pair(720, 288, 21.5, slant=6.0, seed=7, noise=1.0)
    with FilterBankMatcher(sgm_max_cells=1_000_000) as m:
        r = m.match_full(p.left, p.right, 0, 60)
    assert "upsample" in r.stage_ms
    d = r.disparity
    fin = d[np.isfinite(d)]
    assert fin.min() >= -0.5 and fin.max() <= 60.5
    assert _bad2(d, p.disparity_gt, p.valid) < 0.02
    assert np.nanmedian(np.abs(d - p.disparity_gt)[p.valid]) < 0.35
    with FilterBankMatcher(sgm_max_cells=1_000_000, threads=1) as m1:
        np.testing.assert_array_equal(m1.match(p.left, p.right, 0, 60), d)


def test_half_resolution_path_leaves_only_the_bad_input_pixels_without_estimate() -> None:
    """Non-finite input pixels (2 % of each image) on a frame matched at half resolution:
    the estimates go missing at those pixels alone, not at every reduced pixel that covers
    one (that cut the paths around 4x as many and left 28 % of a realtex frame empty)."""
    p = plane_pair(480, 256, 21.5, slant=4.0, seed=3, noise=1.0)
    rng = np.random.default_rng(1)
    left, right = p.left.astype(np.float32), p.right.astype(np.float32)
    hit_l, hit_r = rng.random(left.shape[:2]) < 0.01, rng.random(left.shape[:2]) < 0.01
    left[hit_l] = np.nan
    right[hit_r] = np.inf
    with FilterBankMatcher(sgm_max_cells=1_000_000) as m:
        r = m.match_full(left, right, 0, 60)
    assert "upsample" in r.stage_ms
    v = p.valid & ~hit_l
    assert np.isfinite(r.disparity[v]).mean() > 0.97
    assert np.all(np.isnan(r.disparity[hit_l]))
    assert _bad2(r.disparity, p.disparity_gt, v) < 0.04


def test_half_resolution_estimates_at_the_range_ends_are_kept() -> None:
    """A surface at the first disparity of an odd-started range: the halved range starts
    half a reduced pixel lower, and its estimates there are the range's end (clamped), not
    misses (a realtex frame had 1.4 % of its pixels empty for this)."""
    p = plane_pair(480, 256, 7.3, seed=5, noise=1.0)
    with FilterBankMatcher(sgm_max_cells=1_000_000) as m:
        r = m.match_full(p.left, p.right, 7, 61)
    assert "upsample" in r.stage_ms
    d = r.disparity[p.valid]
    assert np.isfinite(d).all()
    assert d.min() >= 7.0 and d.max() <= 61.0
    assert np.mean(np.abs(d - 7.3) <= 1.0) > 0.97


def test_the_kernels_see_nans() -> None:
    """The kernels' fast-math options keep NaN and inf semantics: with numba's full
    fast math LLVM folds np.isfinite / np.isnan to constants and a missing estimate is
    read as a number (garbage indices, out-of-bounds reads)."""
    import numba

    from capture_client.stereo.sgm_kernels import JIT_OPTIONS
    opts = {**JIT_OPTIONS, "cache": False}

    @numba.njit(**opts)
    def missing(a: np.ndarray) -> int:   # pragma: no cover - compiled
        n = 0
        for i in range(a.size):
            if not np.isfinite(a[i]) or np.isnan(a[i]):
                n += 1
        return n

    assert missing(np.array([1.0, np.nan, np.inf, 2.0, -np.inf], np.float32)) == 3


@pytest.mark.parametrize("dmin,dmax", [(-20, 20), (-3, 40), (5, 9)])
def test_signed_ranges_and_limits(dmin: int, dmax: int) -> None:
    p = plane_pair(128, 64, 7.0, seed=8)
    d = match(p.left, p.right, dmin, dmax)
    fin = d[np.isfinite(d)]
    assert fin.min() >= dmin - 0.5 and fin.max() <= dmax + 0.5
    assert np.nanmedian(np.abs(d - 7.0)[p.valid]) < 0.15


@pytest.mark.parametrize(("size", "time_s", "seed"), [((192, 160), 0.35, 1), ((256, 256), 0.6, 4)])
def test_the_aggregation_is_the_same_upside_down(size: tuple[int, int], time_s: float,
                                                 seed: int) -> None:
    """The eight paths come in opposite pairs, so a pair turned upside down (rows reversed,
    still rectified) gives the same disparity map upside down, at full resolution; a lost
    sweep (the four paths from above alone, or twice) breaks that symmetry."""
    # planted, a lost sweep moved 14-18 % of these pixels by more than half a pixel, and the
    # walker guard's bad-2 only from 4.93 to 5.49 % (inside its 15 % margin)
    from testpairs import walker_pair

    p = walker_pair(*size, time_s, seed=seed)

    def flip(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a[::-1])

    with FilterBankMatcher() as m:
        r = m.match_full(p.left, p.right, p.min_disparity, p.max_disparity, p.silhouette)
        up = m.match_full(flip(p.left), flip(p.right), p.min_disparity, p.max_disparity,
                          flip(p.silhouette))
    assert "upsample" not in r.stage_ms
    d, d_up = r.disparity, up.disparity[::-1]
    assert np.isfinite(d[p.silhouette]).mean() > 0.9
    np.testing.assert_array_equal(np.isnan(d), np.isnan(d_up))
    # measured: at most 1e-6 px apart (float rounding in the subpixel fit)
    assert np.nanmax(np.abs(d - d_up)) < 1e-3


@pytest.mark.parametrize(("shift", "dmin", "dmax"), [(7.0, 7, 61), (61.0, 8, 61)])
def test_half_resolution_finds_a_surface_on_an_odd_range_end(shift: float, dmin: int,
                                                            dmax: int) -> None:
    """A surface exactly on an odd first or last disparity of a range matched at half
    resolution: the halved range must still reach it (rounded outwards), so the estimate
    is the surface, not the next even disparity 1 px off."""
    p = plane_pair(480, 256, shift, seed=5, noise=1.0)
    with FilterBankMatcher(sgm_max_cells=1_000_000) as m:
        r = m.match_full(p.left, p.right, dmin, dmax)
    assert "upsample" in r.stage_ms
    d = r.disparity[p.valid]
    # measured: 99.8-100 % within 0.5 px; the range rounded inwards: none
    assert np.mean(np.abs(d - shift) <= 0.5) > 0.95


def test_a_winner_on_the_range_end_is_never_sure() -> None:
    """A plane at 10 px matched over -5..3: the winners that land on the range's last
    candidate may be minima outside the range, so they are kept with the least confidence
    (0.01), never sure; a matcher that trusted them reported up to 1.0 there."""
    p = plane_pair(128, 64, 10.0, seed=3)
    with FilterBankMatcher() as m:
        r = m.match_full(p.left, p.right, -5, 3)
    d, c = r.disparity[p.valid], r.confidence[p.valid]
    at_end = np.abs(d - 3.0) < 0.5
    assert at_end.sum() > 100                                 # measured: 10 % of the plane
    assert c[at_end].max() <= 0.01
