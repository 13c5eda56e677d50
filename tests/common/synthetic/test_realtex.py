"""Realtex pairs: exact ground truth (both views sample one texture function), occlusion
mask, determinism, sizes, and tuning/evaluation splits that share no photograph or seed."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from common.errors import ConfigError
from common.synthetic import realtex
from common.synthetic.realtex import (
    EVAL_PHOTOS,
    EVAL_SEEDS,
    TUNE_PHOTOS,
    TUNE_SEEDS,
    RealtexPair,
    realtex_pair,
    realtex_pairs,
)

SIZE = (320, 240)


@pytest.fixture(scope="module")
def ideal() -> RealtexPair:
    return realtex_pair("chelsea", EVAL_SEEDS[0], SIZE, ideal=True)


@pytest.fixture(scope="module")
def camera() -> RealtexPair:
    return realtex_pair("chelsea", EVAL_SEEDS[0], SIZE)


def _cubic_rows(img: np.ndarray, col: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Keys cubic (a = -0.5) along rows, written out here independently of the module."""
    i = np.floor(col).astype(int)
    t = (col - i)[:, None]
    taps = [((-0.5 * t + 1.0) * t - 0.5) * t, (1.5 * t - 2.5) * t * t + 1.0,
            ((-1.5 * t + 2.0) * t + 0.5) * t, (0.5 * t - 0.5) * t * t]
    img = img.astype(np.float64)
    out = sum(w * img[rows, np.clip(i + k, 0, img.shape[1] - 1)]
              for k, w in zip((-1, 0, 1, 2), taps, strict=True))
    return np.clip(out, 0, 255)


def _right_from_left_error(p: RealtexPair, a_shift: float = 0.0) -> np.ndarray:
    """|right(x_r) - left texture at the plane's preimage u(x_r)| over right pixels whose
    preimage's 4 cubic taps in the left view all see the same layer."""
    h, w = p.disparity_gt.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    errs = []
    for k, (a, b, c) in enumerate(p.planes):
        u = (xx + a + a_shift + c * yy) / (1.0 - b)
        sel = (p.layer_right == k) & (u >= 1) & (u <= w - 3)
        i = np.floor(np.where(sel, u, 0)).astype(int)
        for t in (-1, 0, 1, 2):
            sel &= p.layer_left[yy.astype(int), np.clip(i + t, 0, w - 1)] == k
        if sel.any():
            est = _cubic_rows(p.left, u[sel], yy[sel].astype(int))
            errs.append(np.abs(est - p.right[sel]).max(axis=1))
    return np.concatenate(errs)


def test_right_view_is_the_left_texture_at_the_exact_preimage(ideal: RealtexPair) -> None:
    err = _right_from_left_error(ideal)
    assert err.size > 0.5 * ideal.left.shape[0] * ideal.left.shape[1]
    # both views are roundings of one texture function: only 8-bit rounding separates them
    assert err.max() <= 1.2
    # and the same check fails on a quarter-pixel error in the planes
    assert (_right_from_left_error(ideal, a_shift=0.25) > 1.2).mean() > 0.3


def test_left_equals_right_at_the_true_disparity(ideal: RealtexPair) -> None:
    h, w = ideal.disparity_gt.shape
    yy, xx = np.mgrid[0:h, 0:w]

    def err(shift_px: float) -> np.ndarray:
        xr = xx - ideal.disparity_gt.astype(np.float64) + shift_px
        ok = ideal.valid & (xr >= 1) & (xr <= w - 3)
        i = np.floor(np.where(ok, xr, 0)).astype(int)
        for t in (-1, 0, 1, 2):       # the interpolation footprint stays on the same layer
            ok &= ideal.layer_right[yy, np.clip(i + t, 0, w - 1)] == ideal.layer_left
        est = _cubic_rows(ideal.right, xr[ok], yy[ok])
        return np.abs(est - ideal.left[ok]).max(axis=1)

    e0 = err(0.0)
    assert e0.size > 0.8 * ideal.valid.sum()
    assert np.median(e0) < 1.0 and np.mean(e0) < 2.0
    # a disparity off by half a pixel is visibly worse: the truth is subpixel-exact
    assert np.median(err(0.5)) > 2 * np.median(e0)


def test_occlusion_mask_is_where_the_right_view_sees_another_layer(ideal: RealtexPair) -> None:
    h, w = ideal.disparity_gt.shape
    yy, xx = np.mgrid[0:h, 0:w]
    xr = np.rint(xx - ideal.disparity_gt).astype(int)
    inside = (xr >= 0) & (xr < w)
    seen = ideal.layer_right[yy, np.clip(xr, 0, w - 1)]
    same = inside & (seen == ideal.layer_left)
    vis = ideal.valid
    # nearest-pixel rounding differs from the exact partner only along layer edges
    assert same[vis].mean() > 0.995
    assert (~same[ideal.occluded]).mean() > 0.9
    assert 0.005 < ideal.occluded.mean() < 0.3
    assert ideal.occluded[:, :ideal.min_disparity].all()     # partner left of the image


def test_fields_range_and_layers(camera: RealtexPair) -> None:
    p = camera
    h, w = SIZE[1], SIZE[0]
    assert p.name == "realtex_chelsea" and p.photos[0] == "chelsea"
    assert p.left.shape == p.right.shape == (h, w, 3) and p.left.dtype == np.uint8
    assert p.disparity_gt.dtype == np.float32 and np.isfinite(p.disparity_gt).all()
    assert p.occluded.dtype == np.bool_
    assert p.min_disparity == np.floor(p.disparity_gt.min())
    assert p.max_disparity == np.ceil(p.disparity_gt.max())
    assert p.max_disparity - p.min_disparity > 10 * w / 720       # foreground far from bg
    assert 3 <= len(p.planes) <= 5 and len(p.photos) == len(p.planes)   # bg + 2-4 shapes
    assert "cloth" in p.photos
    # several layers are seen, with their own disparities
    assert len(np.unique(p.layer_left)) >= 3
    np.testing.assert_array_equal(p.valid, ~p.occluded)


def test_cloth_region_is_weakly_textured(ideal: RealtexPair) -> None:
    import cv2
    k = ideal.photos.index("cloth")
    grey = cv2.cvtColor(ideal.left, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gx = np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3))
    inner = cv2.erode((ideal.layer_left == k).astype(np.uint8), np.ones((7, 7))) > 0
    photo_inner = cv2.erode((ideal.layer_left == 0).astype(np.uint8), np.ones((7, 7))) > 0
    if inner.sum() < 50:
        pytest.skip("cloth layer hidden at this seed")
    assert np.median(gx[inner]) < 0.5 * np.median(gx[photo_inner])


def test_camera_effects_noise_gain_jpeg(ideal: RealtexPair, camera: RealtexPair) -> None:
    np.testing.assert_array_equal(ideal.disparity_gt, camera.disparity_gt)
    dl = camera.left.astype(np.float64) - ideal.left
    assert 1.0 < dl.std() < 6.0                                # noise + JPEG on the left
    # the right camera has its own gain: the mean ratio moves, the left's does not
    rl = camera.left.mean() / ideal.left.mean()
    rr = camera.right.mean() / ideal.right.mean()
    assert abs(rl - 1.0) < 0.01 and abs(rr - 1.0) > 0.005


def test_deterministic_per_seed() -> None:
    a = realtex_pair("astronaut", TUNE_SEEDS[1], (160, 128))
    b = realtex_pair("astronaut", TUNE_SEEDS[1], (160, 128))
    c = realtex_pair("astronaut", TUNE_SEEDS[2], (160, 128))
    for f in ("left", "right", "disparity_gt", "occluded", "layer_right"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert not np.array_equal(a.left, c.left)


def test_any_size_scales_the_disparities() -> None:
    small = realtex_pair("coffee", EVAL_SEEDS[1], (180, 144), ideal=True)
    big = realtex_pair("coffee", EVAL_SEEDS[1], (360, 288), ideal=True)
    assert small.left.shape == (144, 180, 3) and big.left.shape == (288, 360, 3)
    assert big.max_disparity == pytest.approx(2 * small.max_disparity, abs=2)


def test_splits_share_no_photograph_and_no_seed() -> None:
    assert not set(TUNE_PHOTOS) & set(EVAL_PHOTOS)
    assert not set(TUNE_SEEDS) & set(EVAL_SEEDS)
    # by content too: no image of one split is an image of the other (``cat`` is chelsea)
    digest = {n: hashlib.sha1(realtex.load_photo(n).tobytes()).hexdigest()
              for n in TUNE_PHOTOS + EVAL_PHOTOS}
    assert len(set(digest.values())) == len(digest)
    tune = realtex_pairs("tune", (96, 80))
    ev = realtex_pairs("eval", (96, 80))
    used_t = {p for pr in tune for p in pr.photos} - {"cloth"}
    used_e = {p for pr in ev for p in pr.photos} - {"cloth"}
    assert used_t <= set(TUNE_PHOTOS) and used_e <= set(EVAL_PHOTOS)
    assert [p.name for p in ev] == [f"realtex_{n}" for n in EVAL_PHOTOS[:len(EVAL_SEEDS)]]
    assert {p.seed for p in tune} == set(TUNE_SEEDS)
    assert len(realtex_pairs("eval", (96, 80), n=2)) == 2


def test_bad_requests_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="split"):
        realtex_pairs("test")
    with pytest.raises(ConfigError, match="eval"):
        realtex_pair("astronaut", 1, split="eval")
    with pytest.raises(ConfigError, match="photograph"):
        realtex.load_photo("stereo_motorcycle")
    with pytest.raises(ConfigError, match="too small"):
        realtex_pair("chelsea", 1, (16, 16))
