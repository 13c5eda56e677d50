"""common.points: relief height -> world points, against the synthetic scene's exact points."""

from __future__ import annotations

import numpy as np
import pytest

from common.app.launch import write_run_scene
from common.camera import PinholeCamera
from common.errors import ConfigError
from common.geometry import StereoRig
from common.points import depth_image_mm, lift_heights, pair_points
from common.scene import FACE_NORMALS
from common.synthetic.groundtruth import walker_for


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return write_run_scene(tmp_path_factory.mktemp("s") / "scene.toml", pairs=5, fps=25,
                           size=(160, 128), server_port=5597, trigger_port=5596)


@pytest.mark.parametrize("face", ["front", "right", "top"])
def test_lifted_heights_are_the_surface_points(scene, face: str) -> None:  # type: ignore[no-untyped-def]
    rig = StereoRig.from_pair(scene.pair(face), scene)
    view = walker_for(scene).render(rig.rect_left, 0.2)
    sil = np.asarray(view.silhouette, bool)
    truth = np.asarray(view.points_m, np.float64)
    height = rig.points_to_height(truth)
    pp = pair_points(rig.rect_left, np.asarray(view.color), sil, height, scene.box, face)
    assert len(pp) == int((sil & np.isfinite(height)).sum()) > 100
    xs, ys = pp.pixels[:, 0], pp.pixels[:, 1]
    err = np.linalg.norm(pp.points_m - truth[ys, xs], axis=1)
    assert err.max() < 1e-4          # float32 points of the exact surface
    # colors are RGB of the frame's BGR pixels
    assert np.array_equal(pp.colors_rgb, np.asarray(view.color)[ys, xs][:, ::-1])
    # the depth is the rig's own height -> depth (a second, full-frame formula)
    z = rig.height_to_depth(np.where(sil, height, np.nan))[ys, xs]
    assert np.abs(pp.depth_m - z).max() < 1e-5
    mm = depth_image_mm(pp, rig.rect_left.width, rig.rect_left.height)
    assert mm.dtype == np.uint16 and int((mm > 0).sum()) == len(pp)
    assert np.abs(mm[ys, xs] / 1000.0 - z).max() <= 0.0005 + 1e-9


def test_step_thins_the_cloud_and_nan_heights_are_left_out(scene) -> None:  # type: ignore[no-untyped-def]
    rig = StereoRig.from_pair(scene.pair("front"), scene)
    h, w = rig.rect_left.height, rig.rect_left.width
    height = np.full((h, w), 0.5, np.float32)
    height[:, : w // 2] = np.nan
    mask = np.ones((h, w), bool)
    full = pair_points(rig.rect_left, np.zeros((h, w, 3), np.uint8), mask, height, scene.box,
                       "front")
    assert len(full) == h * (w - w // 2)
    thin = pair_points(rig.rect_left, np.zeros((h, w, 3), np.uint8), mask, height, scene.box,
                       "front", step=2)
    assert len(thin) == ((h + 1) // 2) * len(range(w // 2 + (w // 2) % 2, w, 2))
    # h = 0.5 is the plane through the box centre, normal to the face
    assert np.allclose(full.points_m[:, 2], scene.box.centre_m[2], atol=1e-5)


def test_lift_of_a_ray_parallel_to_the_face_is_nan(scene) -> None:  # type: ignore[no-untyped-def]
    cam = PinholeCamera.looking_at(np.array([0.0, 1.0, 3.5]), np.array([0.0, 1.0, 0.0]), 160,
                                   128, 50.0)
    # this camera's principal ray runs along -z: it never meets the plane x = 0.6
    pts, z = lift_heights(cam, np.array([cam.K[0, 2]]), np.array([cam.K[1, 2]]),
                          np.array([1.0]), scene.box, (1.0, 0.0, 0.0))
    assert np.isnan(z).all() and np.isnan(pts).all()
    pts, z = lift_heights(cam, np.array([10.0]), np.array([10.0]), np.array([np.nan]),
                          scene.box, FACE_NORMALS["front"])
    assert np.isnan(z).all() and np.isnan(pts).all()


def test_shapes_are_checked(scene) -> None:  # type: ignore[no-untyped-def]
    rig = StereoRig.from_pair(scene.pair("front"), scene)
    with pytest.raises(ConfigError, match="height01 is 8x8 px"):
        pair_points(rig.rect_left, np.zeros((128, 160, 3), np.uint8), np.ones((128, 160), bool),
                    np.zeros((8, 8), np.float32), scene.box, "front")
    with pytest.raises(ConfigError, match="unknown face"):
        pair_points(rig.rect_left, np.zeros((128, 160, 3), np.uint8), np.ones((128, 160), bool),
                    np.zeros((128, 160), np.float32), scene.box, "side")
