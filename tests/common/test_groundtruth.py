"""Stereo ground truth from the rectified cameras: consistent images, range and occlusion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.scene import SceneConfig
from common.synthetic.groundtruth import stereo_sample


@pytest.mark.parametrize("pair", ["front", "right"])
def test_warp_by_true_disparity_reproduces_left(four_pair_scene: SceneConfig, pair: str) -> None:
    s = stereo_sample(four_pair_scene, pair, 0.4, size=(360, 288), noise=False)
    h, w = s.silhouette.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x = np.where(s.valid, xs - np.nan_to_num(s.disparity_gt), -1).astype(np.float32)
    warped = cv2.remap(s.right, map_x, ys, cv2.INTER_LINEAR)
    # texture edges and bilinear resampling: compare away from the silhouette's rim
    core = cv2.erode(s.valid.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    err = np.abs(warped.astype(np.float64) - s.left.astype(np.float64))[core]
    assert core.sum() > 2000
    assert err.mean() < 2.0


def test_true_disparity_inside_box_range(four_pair_scene: SceneConfig) -> None:
    for pair in ("front", "back"):
        for t in (0.0, 0.9, 1.7):
            s = stereo_sample(four_pair_scene, pair, t, size=(256, 256))
            d = s.disparity_gt[s.silhouette]
            assert d.size > 100
            assert s.min_disparity <= d.min() and d.max() <= s.max_disparity
            assert np.all(np.isfinite(s.height01[s.silhouette]))
            assert np.isnan(s.disparity_gt[~s.silhouette]).all()


def test_occlusion_is_a_small_part_of_the_object(four_pair_scene: SceneConfig) -> None:
    s = stereo_sample(four_pair_scene, "front", 0.5, size=(360, 288))
    frac = s.occluded.sum() / s.silhouette.sum()
    assert 0.0 < frac < 0.15


def test_image_hard_case_applies_after_render(four_pair_scene: SceneConfig) -> None:
    clean = stereo_sample(four_pair_scene, "front", 0.2, size=(128, 128))
    mismatch = stereo_sample(four_pair_scene, "front", 0.2, size=(128, 128),
                             hard_case="brightness_contrast_mismatch")
    np.testing.assert_array_equal(clean.disparity_gt, mismatch.disparity_gt)
    assert not np.array_equal(clean.right, mismatch.right)
    again = stereo_sample(four_pair_scene, "front", 0.2, size=(128, 128),
                          hard_case="brightness_contrast_mismatch")
    np.testing.assert_array_equal(again.right, mismatch.right)
