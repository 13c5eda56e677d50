"""Image-level hard cases: each damages a rendered pair as documented, deterministically."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError
from common.synthetic import HARD_CASES, IMAGE_CASES, RENDER_CASES, apply_image_case


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(5)
    left = rng.integers(30, 200, size=(40, 50, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    return left, right


def test_case_lists():
    assert set(HARD_CASES) == set(RENDER_CASES) | set(IMAGE_CASES)
    assert not set(RENDER_CASES) & set(IMAGE_CASES)
    assert len(HARD_CASES) == 19


@pytest.mark.parametrize("case", IMAGE_CASES)
def test_every_case_is_deterministic_and_leaves_inputs(pair, case):
    left, right = pair
    before = left.copy(), right.copy()
    a = apply_image_case(left, right, case, np.random.default_rng(1))
    b = apply_image_case(left, right, case, np.random.default_rng(1))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(left, before[0])
    np.testing.assert_array_equal(right, before[1])
    assert a[0].shape == a[1].shape


def test_case_effects(pair):
    left, right = pair
    rng = np.random.default_rng(0)
    ln, rn = apply_image_case(left, right, "sensor_noise", rng)
    d = ln.astype(float) - left
    assert 6.0 < np.median(np.abs(d)) * 1.4826 < 10.0 and ln.dtype == np.uint8
    assert not np.array_equal(ln - left, rn - right)          # independent per camera

    lb, rb = apply_image_case(left, right, "brightness_contrast_mismatch", rng)
    assert rb.astype(float).std() > 1.15 * lb.astype(float).std()

    for rows in (1, 2):
        lv, rv = apply_image_case(left, right, f"vertical_misalignment_{rows}px", rng)
        np.testing.assert_array_equal(lv, left)
        np.testing.assert_array_equal(rv[rows:], right[:-rows])

    ls, rs = apply_image_case(left, right, "saturated", rng)
    assert (ls == 255).mean() > 0.3 and (rs == 255).mean() > 0.3

    lc, rc = apply_image_case(left, right, "constant", rng)
    assert (lc == 128).all() and (rc == 128).all()

    lf, rf = apply_image_case(left, right, "nan_inf", rng)
    assert lf.dtype == np.float32
    for img in (lf, rf):
        assert 0.005 < np.isnan(img[..., 0]).mean() < 0.02
        assert np.isposinf(img).any() and np.isneginf(img).any()
        fin = np.isfinite(img)
        assert np.array_equal(img[fin], left[fin] if img is lf else right[fin])

    lt, rt = apply_image_case(left, right, "tiny", rng)
    assert lt.shape[:2] == (7, 9) and lt.shape[0] < 11 and lt.shape[1] < 11
    np.testing.assert_array_equal(lt, left[16:23, 20:29])


def test_wrong_case_names_say_where_they_belong(pair):
    with pytest.raises(ConfigError, match="render-level"):
        apply_image_case(*pair, "specular", np.random.default_rng(0))
    with pytest.raises(ConfigError, match="hard_case"):
        apply_image_case(*pair, "bogus", np.random.default_rng(0))
