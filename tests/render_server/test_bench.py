"""``relief bench render`` pieces: the quality metric and the faces it renders."""

from __future__ import annotations

import numpy as np
import pytest

from common.scene import load_scene
from render_server.bench import SCENES, ground_truth_faces, view_quality


def test_view_quality_psnr_and_ssim() -> None:
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    region = np.zeros((64, 80), bool)
    region[20:40, 30:50] = True
    assert view_quality(gt, gt, region) == (99.0, pytest.approx(1.0))
    noisy = np.clip(gt.astype(int) + rng.normal(0, 8, gt.shape), 0, 255).astype(np.uint8)
    psnr, ssim = view_quality(noisy, gt, region)
    assert 28.0 < psnr < 31.5          # sigma 8 noise: 20 log10(255 / 8) = 30.1 dB
    assert 0.9 < ssim < 0.999
    # only the region's bounding rectangle (+ 8 px) counts
    far = gt.copy()
    far[:5, :5] = 0
    assert view_quality(far, gt, region)[0] == 99.0
    assert np.isnan(view_quality(gt, gt, np.zeros((64, 80), bool))[0])


def test_ground_truth_faces_carry_their_crop() -> None:
    scene = load_scene(SCENES / "four_pairs.toml")
    faces = ground_truth_faces(scene, (96, 80), 0.5)
    assert [f.face for f in faces] == [p.face for p in scene.pairs]
    for f in faces:
        assert f.crop is not None
        x, y, w, h = f.crop
        sil = np.asarray(f.alpha) != 0
        assert sil.sum() > 0 and sil[y:y + h, x:x + w].sum() == sil.sum()
        assert not sil[:, :x].any() and not sil[:y].any()
