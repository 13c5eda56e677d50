"""The full-resolution band pass of a half-resolution match (capture_client.stereo.band_sgm):
each pixel's own band, the paths across bands that start at different disparities, and what
it leaves alone; the matcher option that runs it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture_client.stereo import FilterBankMatcher
from capture_client.stereo.band_sgm import BAND_FILTERS, band_match
from capture_client.stereo.filterbank import SteerableFilterBank


def _inline(fn, bands):  # type: ignore[no-untyped-def]
    return [fn(a, b) for a, b in bands]


def _pair(h: int = 64, w: int = 160, seed: int = 0
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured right image, the left one made from it by a known disparity (4.3 px on
    the left part, 9.6 px on the right part: left(x) = right(x - d)), and that disparity.
    A vertical stripe of each part is plain grey: only the paths can tell its disparity."""
    rng = np.random.default_rng(seed)
    right = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.2)
    right = np.clip((right - right.mean()) * 3 + 128, 0, 255).astype(np.float32)
    d = np.broadcast_to(np.where(np.arange(w)[None, :] < w // 2, 4.3, 9.6),
                        (h, w)).astype(np.float32)
    for x0, dv in ((30, 4.3), (110, 9.6)):            # plain where those stripes come from
        right[:, int(x0 - dv) - 1:int(x0 + 8 - dv) + 2] = 128.0
    mx = (np.arange(w, dtype=np.float32)[None, :] - d).astype(np.float32)
    my = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).astype(np.float32)
    left = cv2.remap(right, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return np.ascontiguousarray(left), right, d


def _describe(img: np.ndarray) -> np.ndarray:
    q, _ = SteerableFilterBank(BAND_FILTERS).features(np.ascontiguousarray(img))
    return np.ascontiguousarray(q.transpose(1, 0, 2))


@pytest.fixture(scope="module")
def pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    left, right, d = _pair()
    return left, right, d, _describe(left), _describe(right)


def test_each_pixel_finds_the_truth_in_its_own_band(pair) -> None:  # type: ignore[no-untyped-def]
    left, _, truth, fl, fr = pair
    h, w = truth.shape
    rng = np.random.default_rng(1)
    # start within 2 px of the truth, a different integer offset at every pixel: the bands
    # start at different disparities along every path
    start = (truth + rng.integers(-2, 3, truth.shape)).astype(np.float32)
    disp = start.copy()
    mask = np.ones((h, w), np.uint8)
    band_match(fl, fr, left, disp, mask, 3, 250, 600, 10.0, 0, 20, _inline, 1)
    inner = (slice(6, h - 6), np.r_[14:w // 2 - 14, w // 2 + 14:w - 14])
    err = np.abs(disp - truth)[inner[0]][:, inner[1]]
    assert np.mean(np.abs(start - truth)[inner[0]][:, inner[1]] < 0.5) < 0.3
    # (the aggregated cost's subpixel fit keeps a quarter pixel or so towards the integers)
    assert np.median(err) < 0.3
    assert np.mean(err < 0.5) > 0.97
    # the plain stripes have no texture of their own: the paths carry the disparity there
    for x0 in (30, 110):
        assert np.median(np.abs(disp[6:-6, x0 + 2:x0 + 6] - truth[6:-6, x0 + 2:x0 + 6])) < 0.3


def test_outside_the_band_or_the_mask_the_estimate_stays(pair) -> None:  # type: ignore[no-untyped-def]
    left, _, truth, fl, fr = pair
    h, w = truth.shape
    # 6 px off: the truth lies beyond a band of radius 3; a pixel moves only inside its
    # band, and where its winner is the band's edge (the truth's side) it keeps its value
    disp = (truth + 6.0).astype(np.float32)
    mask = np.ones((h, w), np.uint8)
    mask[:, :20] = 0
    before = disp.copy()
    band_match(fl, fr, left, disp, mask, 3, 250, 600, 10.0, 0, 20, _inline, 1)
    assert np.array_equal(disp[:, :20], before[:, :20])
    step = np.abs(disp - before)
    assert step.max() <= 4.5      # radius 3, one more candidate up (8 lanes), +0.5 subpixel
    assert np.mean(step[8:-8, 24:w // 2 - 14] == 0) > 0.5
    # the band never leaves [dmin, dmax]: an estimate at the top of the range stays in it
    top = np.full((h, w), 20.0, np.float32)
    band_match(fl, fr, left, top, np.ones((h, w), np.uint8), 3, 250, 600, 10.0, 0, 20,
               _inline, 1)
    assert np.nanmin(top) >= 0 and np.nanmax(top) <= 20


def test_matcher_option_runs_the_band_on_a_whole_frame() -> None:
    left, right, truth = _pair(h=192, w=320, seed=3)
    l8, r8 = (np.clip(a, 0, 255).astype(np.uint8) for a in (left, right))
    kw = dict(sgm_max_cells=100_000, align_rows=False, threads=1)
    with FilterBankMatcher("balanced", **kw) as m:
        plain = m.match_full(l8, r8, 0, 24)
    with FilterBankMatcher("balanced", sgm_reduced_band_px=3, **kw) as m:
        banded = m.match_full(l8, r8, 0, 24)
        again = m.match(l8, r8, 0, 24)
    assert "band" in banded.stage_ms and "band" not in plain.stage_ms
    assert np.array_equal(banded.disparity, again, equal_nan=True)
    inner = (slice(8, -8), np.r_[30:140, 190:300])
    e_plain = np.abs(plain.disparity - truth)[inner[0]][:, inner[1]]
    e_band = np.abs(banded.disparity - truth)[inner[0]][:, inner[1]]
    assert np.isfinite(e_band).all()
    assert np.mean(e_band < 0.5) >= np.mean(e_plain < 0.5)
    assert np.median(e_band) < 0.35 and np.max(e_band) < 0.5


def test_band_radius_is_checked() -> None:
    from common.errors import StereoInputError
    with pytest.raises(StereoInputError, match="sgm_reduced_band_px"):
        FilterBankMatcher("balanced", sgm_reduced_band_px=-1)
