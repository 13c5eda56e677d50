"""Coarse-to-fine path (pyramid.py): a general pair (no mask, wide range) is matched
accurately at full and half resolution, the auto switch picks it only without a mask, and
the result does not depend on the thread split."""

from __future__ import annotations

import numpy as np
import pytest
from testpairs import plane_pair

from capture_client.stereo import FilterBankMatcher, make_config
from capture_client.stereo.pyramid import dense_wta, reduce_features


@pytest.fixture(scope="module")
def general_pair():  # type: ignore[no-untyped-def]
    return plane_pair(320, 256, 24.0, slant=20.0, seed=3, noise=1.5)


@pytest.mark.parametrize("fine_level", [0, 1])
def test_general_pair_coarse_to_fine(general_pair, fine_level: int) -> None:  # type: ignore[no-untyped-def]
    p = general_pair
    with FilterBankMatcher("window", coarse_to_fine="on", fine_level=fine_level) as m:
        r = m.match_full(p.left, p.right, 0, 64)
    assert "coarse" in r.stage_ms
    err = np.abs(r.disparity - p.disparity_gt)[p.valid]
    bad2 = np.mean(np.nan_to_num(err, nan=99.0) > 2.0)
    assert bad2 < 0.01
    assert np.nanmedian(err) < (0.15 if fine_level == 0 else 0.3)
    fin = r.disparity[np.isfinite(r.disparity)]
    assert fin.min() >= -0.5 and fin.max() <= 64.5
    assert np.all(r.confidence[np.isnan(r.disparity)] == 0.0)


def test_auto_switch_only_without_mask_and_wide_range() -> None:
    m = FilterBankMatcher("window")
    assert m.config.coarse_to_fine == "auto"
    assert m._use_coarse_to_fine(576, 720, 65, masked=False)
    assert not m._use_coarse_to_fine(576, 720, 65, masked=True)
    assert not m._use_coarse_to_fine(576, 720, 20, masked=False)
    assert not FilterBankMatcher("thesis")._use_coarse_to_fine(576, 720, 65, masked=False)
    with pytest.raises(ValueError, match="fine_level"):
        make_config("window", fine_level=3)
    with pytest.raises(ValueError, match="coarse_window_px"):
        make_config("window", coarse_window_px=4)


def test_threads_and_reruns_identical(general_pair) -> None:  # type: ignore[no-untyped-def]
    p = general_pair
    outs = []
    for threads in (1, 2, 3):
        with FilterBankMatcher("fast", coarse_to_fine="on", fine_level=0,
                               threads=threads) as m:
            outs += [m.match(p.left, p.right, 0, 64) for _ in range(2)]
    for o in outs[1:]:
        np.testing.assert_array_equal(o, outs[0])


def test_mask_crops_the_coarse_to_fine_output(general_pair) -> None:  # type: ignore[no-untyped-def]
    p = general_pair
    mask = np.zeros(p.left.shape[:2], bool)
    mask[40:200, 60:300] = True
    d = FilterBankMatcher("window", coarse_to_fine="on").match(p.left, p.right, 0, 64, mask)
    assert np.all(np.isnan(d[~mask]))
    assert np.isfinite(d[mask & p.valid]).mean() > 0.9


def test_dense_wta_finds_a_known_integer_shift() -> None:
    rng = np.random.default_rng(1)
    fl = rng.integers(0, 255, (3, 40, 80), dtype=np.uint8)
    fr = np.roll(fl, -5, axis=2)           # x_right = x_left - 5
    d, lr_ok = dense_wta(fl, fr, 0, 12, 5, 1)
    inner = d[:, 10:70]
    assert np.all(np.rint(inner) == 5.0) and np.abs(inner - 5.0).max() < 0.25
    assert lr_ok[:, 10:70].all()
    assert reduce_features(fl, 2).shape == (3, 10, 20)
