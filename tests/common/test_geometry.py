"""Rig geometry: exact round trips, rectified rows, and the box's disparity range."""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.geometry import StereoRig, box_corners, scene_rigs
from common.scene import SceneConfig, load_scene


def _box_points(scene: SceneConfig, n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c, h = np.asarray(scene.box.centre_m), np.asarray(scene.box.half_m)
    return c + (rng.random((n, 3)) * 2 - 1) * h


def test_pixel_to_world_round_trip(four_pair_scene: SceneConfig) -> None:
    rig = scene_rigs(four_pair_scene)[1]
    for cam in (rig.left, rig.right, rig.rect_left, rig.rect_right):
        X = _box_points(four_pair_scene)
        uv, z = cam.project(X)
        back = cam.backproject(uv, z)
        np.testing.assert_allclose(back, X, rtol=1e-6, atol=1e-9)


def test_disparity_depth_round_trip(four_pair_scene: SceneConfig) -> None:
    rig = scene_rigs(four_pair_scene)[0]
    z = np.linspace(2.0, 6.0, 101)
    d = rig.depth_to_disparity(z)
    np.testing.assert_allclose(rig.disparity_to_depth(d), z, rtol=1e-6)
    np.testing.assert_allclose(rig.depth_to_disparity(rig.disparity_to_depth(d)), d, rtol=1e-6)
    # at or beyond infinity there is no depth: explicit NaN, not garbage
    assert np.isnan(rig.disparity_to_depth(rig.disparity_offset_px - 1.0))


@pytest.mark.parametrize("scene_name", ["four_pairs", "five_pairs"])
def test_rectified_rows_and_disparity(scene_name: str) -> None:
    from common.scene import default_scene_path
    scene = load_scene(default_scene_path().with_name(f"{scene_name}.toml"))
    for rig in scene_rigs(scene):
        X = _box_points(scene)
        ul, zl = rig.rect_left.project(X)
        ur, _ = rig.rect_right.project(X)
        assert np.abs(ul[:, 1] - ur[:, 1]).max() < 0.05, rig.face
        np.testing.assert_allclose(ul[:, 0] - ur[:, 0], rig.depth_to_disparity(zl), atol=1e-6)


def test_box_range_contains_every_box_point(four_pair_scene: SceneConfig) -> None:
    for rig in scene_rigs(four_pair_scene):
        lo, hi = rig.disparity_range_px()
        X = _box_points(four_pair_scene, 20000)
        ul, _ = rig.rect_left.project(X)
        ur, _ = rig.rect_right.project(X)
        d = ul[:, 0] - ur[:, 0]
        assert lo <= d.min() and d.max() <= hi
        # the range is tight: model only what the scene needs (not 0..64)
        assert hi - lo < 48
        # a verged rig straddles zero: negative disparities must be kept
        assert lo < 0


def test_rectification_maps_agree_with_cameras(four_pair_scene: SceneConfig) -> None:
    """A dot seen by the raw camera lands where the rectified camera projects it."""
    rig = StereoRig.from_pair(four_pair_scene.pairs[0], four_pair_scene, size=(256, 256))
    X = np.asarray(four_pair_scene.box.centre_m) + np.array([0.1, 0.2, 0.05])
    uv_raw, _ = rig.left.project(X)
    img = np.zeros((256, 256), np.uint8)
    img[int(round(uv_raw[1])), int(round(uv_raw[0]))] = 255
    import cv2
    img = cv2.GaussianBlur(img.astype(np.float32), (9, 9), 1.5)
    rect, _ = rig.rectify(img, img)
    ys, xs = np.nonzero(rect > rect.max() * 0.5)
    uv_rect, _ = rig.rect_left.project(X)  # the dot was placed within 0.5 px of uv_raw
    assert abs(xs.mean() - uv_rect[0]) < 1.0 and abs(ys.mean() - uv_rect[1]) < 1.0


def test_height_round_trip(four_pair_scene: SceneConfig) -> None:
    rig = scene_rigs(four_pair_scene)[2]   # back face: normal -z
    X = _box_points(four_pair_scene, 500)
    h = rig.points_to_height(X)
    assert h.min() >= 0 and h.max() <= 1
    # the nearer to the back camera, the higher
    order = np.argsort(X[:, 2])
    assert h[order[0]] > h[order[-1]]
    uv, z = rig.rect_left.project(X)
    hmap = np.full((rig.left.height, rig.left.width), np.nan, np.float32)
    xi, yi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    # exact pixel centres: re-project the points through the pixel centres to test the inverse
    Xc = rig.rect_left.backproject(np.stack([xi, yi], -1).astype(float), z)
    hmap[yi, xi] = rig.points_to_height(Xc)
    zmap = rig.height_to_depth(hmap)
    np.testing.assert_allclose(zmap[yi, xi], z, rtol=1e-5)


def test_top_pair_is_well_defined() -> None:
    from common.scene import default_scene_path
    scene = load_scene(default_scene_path().with_name("five_pairs.toml"))
    top = scene_rigs(scene)[-1]
    assert top.face == "top"
    corners = box_corners(scene.box)
    _, z = top.rect_left.project(corners)
    assert np.all(z > 0)
    assert top.baseline_m == pytest.approx(2 * 3.5 * np.sin(np.radians(3.0)), rel=1e-6)


def test_camera_dict_round_trip() -> None:
    cam = PinholeCamera.looking_at(np.array([1.0, 2, 3]), np.zeros(3), 64, 48, 60)
    back = PinholeCamera.from_dict(cam.to_dict())
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.R, cam.R)
