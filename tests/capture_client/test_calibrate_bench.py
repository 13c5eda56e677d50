"""The calibration bench's camera: rectified pixels of one calibration, rays of the truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from common.app.calibration_bench import board_scene_text, seen_through
from common.camera import PinholeCamera
from common.geometry import StereoRig, simple_rig_cameras
from common.scene import load_scene

ROOT = Path(__file__).resolve().parents[2]


def _points(rng: np.random.Generator) -> np.ndarray:
    return np.array([0.0, 1.0, 0.0]) + rng.uniform(-0.5, 0.5, (200, 3))


def test_seen_through_the_true_calibration_is_its_rectified_camera() -> None:
    scene = load_scene(ROOT / "common" / "scenes" / "four_pairs.toml")
    pair = scene.pair("right")
    assert pair.rig is not None
    left, right = simple_rig_cameras(pair.rig, scene.box, 720, 576)
    rig = StereoRig(face="right", box=scene.box, left=left, right=right, calibration_id="t")
    X = _points(np.random.default_rng(0))
    uv_a, _ = seen_through(rig, left).project(X)
    uv_b, _ = rig.rect_left.project(X)
    assert np.abs(uv_a - uv_b).max() < 1e-6


def test_seen_through_a_wrong_calibration_puts_true_pixels_where_it_rectifies_them() -> None:
    scene = load_scene(ROOT / "common" / "scenes" / "four_pairs.toml")
    pair = scene.pair("front")
    assert pair.rig is not None
    true_left, right = simple_rig_cameras(pair.rig, scene.box, 720, 576)
    K = true_left.K.copy()
    K[0, 2] += 3.0    # this calibration's principal point is 3 px off, its focal 1 % off
    K[0, 0] *= 1.01
    R, _ = cv2.Rodrigues(np.array([0.002, -0.001, 0.0]))
    believed = PinholeCamera(K=K, R=R @ true_left.R, t=R @ true_left.t, width=720, height=576)
    rig = StereoRig(face="front", box=scene.box, left=believed, right=right,
                    calibration_id="w")
    X = _points(np.random.default_rng(1))
    # what the product does with the true camera's pixel of X: rectify it with its maps
    R1, _, P1, _, _ = rig._rectification
    uv_true, _ = true_left.project(X)
    expected = cv2.undistortPoints(uv_true.reshape(-1, 1, 2), believed.K, believed.dist, R=R1,
                                   P=P1).reshape(-1, 2)
    got, _ = seen_through(rig, true_left).project(X)
    assert np.abs(got - expected).max() < 1e-6
    assert np.abs(got - rig.rect_left.project(X)[0]).max() > 1.0  # and it is not the belief


def test_board_scene_text_switches_every_synthetic_camera_to_the_board() -> None:
    text = (ROOT / "common" / "scenes" / "five_pairs.toml").read_text()
    out = board_scene_text(text)
    assert out.count("?board=charuco\"") == 10 and "synthetic://top/right?board=charuco" in out
