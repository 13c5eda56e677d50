"""The benches' picture scores (``common.bench.quality``): PSNR and SSIM over the object
region (the true silhouette and the rendered coverage), and over its rectangle."""

from __future__ import annotations

import numpy as np
import pytest

from common.bench.quality import object_region, psnr_db, view_quality
from common.errors import ConfigError


def test_view_quality_is_over_the_region_and_its_rectangle() -> None:
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    region = np.zeros((64, 80), bool)
    region[20:40, 30:50] = True
    q = view_quality(gt, gt, region)
    assert (q.psnr_db, q.psnr_bbox_db, q.region_px) == (99.0, 99.0, 400)
    assert q.ssim == pytest.approx(1.0)
    noisy = np.clip(gt.astype(int) + rng.normal(0, 8, gt.shape), 0, 255).astype(np.uint8)
    q = view_quality(noisy, gt, region)
    assert 28.0 < q.psnr_db < 31.5          # sigma 8 noise: 20 log10(255 / 8) = 30.1 dB
    assert 0.9 < q.ssim < 0.999
    # errors outside the region: none in the object figure; in the rectangle's, those
    # within 8 px of the region
    off = gt.copy()
    off[:5, :5] = 0                          # far away: neither
    off[15:18, 30:50] = 0                    # in the rectangle's margin, outside the region
    q = view_quality(off, gt, region)
    assert q.psnr_db == 99.0 and q.ssim > 0.9
    assert q.psnr_bbox_db < 30.0
    assert np.isnan(view_quality(gt, gt, np.zeros((64, 80), bool)).psnr_db)
    with pytest.raises(ConfigError, match="same size"):
        view_quality(gt, gt, region[:10])


def test_object_region_is_the_union_of_silhouette_and_coverage() -> None:
    sil = np.zeros((6, 8), bool)
    sil[1:4, 1:4] = True
    depth = np.full((6, 8), np.inf)
    depth[2:5, 2:6] = 3.0
    region = object_region(sil, depth)
    assert np.array_equal(region, sil | np.isfinite(depth))
    assert region.sum() == 9 + 12 - 4
    with pytest.raises(ConfigError, match="rendered depth"):
        object_region(sil, depth[:3])


def test_psnr_is_over_the_values_given_at_peak_255() -> None:
    a = np.zeros((4, 4, 3), np.uint8)
    b = a.copy()
    assert psnr_db(a, b) == 99.0                      # equal: the cap, not infinity
    b[0, 0, 0] = 255                                  # one of 48 values off by the peak
    assert psnr_db(a, b) == pytest.approx(10 * np.log10(48))
    assert psnr_db(a.astype(np.float32), b.astype(np.int16)) == psnr_db(a, b)
