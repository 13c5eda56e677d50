"""Calibration from a synthetic ChArUco / chessboard seen by two known verged cameras."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_client.calibrate import (
    BoardSpec,
    CalibrationConfig,
    StereoCalibration,
    calibrate_stereo,
    main,
)
from common.camera import PinholeCamera
from common.errors import CalibrationError, ConfigError

W, H = 640, 480
DIST_M = 0.7
HALF_VERGENCE_DEG = 3.0  # the thesis rig: two cameras ~6 degrees apart
PX_PER_SQUARE = 60


def _rig() -> tuple[PinholeCamera, PinholeCamera]:
    a = np.radians(HALF_VERGENCE_DEG)
    target = np.zeros(3)
    left = PinholeCamera.looking_at(np.array([-DIST_M * np.sin(a), 0, DIST_M * np.cos(a)]),
                                    target, W, H, fov_deg=50)
    right = PinholeCamera.looking_at(np.array([DIST_M * np.sin(a), 0, DIST_M * np.cos(a)]),
                                     target, W, H, fov_deg=50)
    return left, right


def _rotation(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.radians([rx_deg, ry_deg, rz_deg]).reshape(3, 1))
    return R


def _render(board: BoardSpec, board_img: np.ndarray, cam: PinholeCamera, Rb: np.ndarray,
            tb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Perspective image of the planar board (pose Rb, tb in the world) in camera ``cam``."""
    s = board.square_m / PX_PER_SQUARE
    S = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1]])  # board px -> board metres
    Rc = cam.R @ Rb
    tc = cam.R @ tb + cam.t
    H_plane = cam.K @ np.column_stack([Rc[:, 0], Rc[:, 1], tc])
    img = cv2.warpPerspective(board_img, H_plane @ S, (W, H), flags=cv2.INTER_LINEAR,
                              borderValue=150)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    noisy = img.astype(np.float32) + rng.normal(0, 1.5, img.shape)
    return cv2.cvtColor(np.clip(noisy, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def _views(board: BoardSpec, n: int, seed: int = 0) -> tuple[list, list]:
    rng = np.random.default_rng(seed)
    left_cam, right_cam = _rig()
    board_img = board.render(PX_PER_SQUARE)
    width_m, height_m = board.squares_x * board.square_m, board.squares_y * board.square_m
    lefts, rights = [], []
    for _ in range(n):
        # the board faces the cameras (its z towards +world z), tilted up to ~35 degrees
        Rb = _rotation(180 + rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-15, 15))
        centre = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04),
                           rng.uniform(-0.1, 0.1)])
        tb = centre - Rb @ np.array([width_m / 2, height_m / 2, 0])
        lefts.append(_render(board, board_img, left_cam, Rb, tb, rng))
        rights.append(_render(board, board_img, right_cam, Rb, tb, rng))
    return lefts, rights


@pytest.fixture(scope="module")
def charuco_views() -> tuple[list, list]:
    return _views(BoardSpec(), 12)


def test_charuco_recovers_focal_baseline_and_vergence(charuco_views) -> None:
    lefts, rights = charuco_views
    calib = calibrate_stereo(lefts, rights, CalibrationConfig(board=BoardSpec()))
    left_cam, right_cam = _rig()
    true_baseline = float(np.linalg.norm(left_cam.centre_m - right_cam.centre_m))
    assert calib.views == 12 and calib.rms_px < 0.5
    assert calib.K1[0, 0] == pytest.approx(left_cam.focal_px, rel=0.01)
    assert calib.K2[1, 1] == pytest.approx(right_cam.focal_px, rel=0.01)
    assert calib.K1[0, 2] == pytest.approx((W - 1) / 2, abs=4)
    assert calib.baseline_m == pytest.approx(true_baseline, rel=0.02)
    R_true = right_cam.R @ left_cam.R.T
    angle_err = np.degrees(np.linalg.norm(cv2.Rodrigues(calib.R @ R_true.T)[0]))
    assert angle_err < 0.2
    assert calib.vergence_deg == pytest.approx(2 * HALF_VERGENCE_DEG, abs=0.2)
    # the right camera sits to the +x side of the left one
    assert calib.T[0] < 0  # Xr = R Xl + T: the left centre is at +x in right coordinates
    # rectification (flags=0 keeps convergence): rows agree for a board point seen by both
    assert calib.P1.shape == (3, 4) and calib.Q.shape == (4, 4)
    assert np.allclose(calib.R1 @ calib.R1.T, np.eye(3), atol=1e-9)
    board = BoardSpec()
    lv, rv = board.detect(lefts[0]), board.detect(rights[0])
    _, il, ir = np.intersect1d(lv.ids, rv.ids, return_indices=True)
    yl = cv2.undistortPoints(lv.image_px[il].reshape(-1, 1, 2), calib.K1, calib.dist1,
                             R=calib.R1, P=calib.P1).reshape(-1, 2)
    yr = cv2.undistortPoints(rv.image_px[ir].reshape(-1, 1, 2), calib.K2, calib.dist2,
                             R=calib.R2, P=calib.P2).reshape(-1, 2)
    assert np.abs(yl[:, 1] - yr[:, 1]).max() < 0.5  # epipolar lines are rows


def test_calibration_file_round_trip_and_id(tmp_path: Path, charuco_views) -> None:
    lefts, rights = charuco_views
    calib = calibrate_stereo(lefts, rights)
    path = tmp_path / "front.json"
    calib.save(path)
    data = json.loads(path.read_text())
    for key in ("K1", "dist1", "K2", "dist2", "R", "T", "image_size", "rms_px", "R1", "R2",
                "P1", "P2", "Q", "id"):
        assert key in data
    again = StereoCalibration.load(path)
    assert again.id == calib.id and len(calib.id) == 16
    assert np.allclose(again.P2, calib.P2) and again.image_size == (W, H)
    left, right = again.cameras()
    assert np.allclose(right.centre_m, -calib.R.T @ calib.T)
    data["T"][0] += 0.01  # a hand edit changes the content but not the id
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="id no longer matches"):
        StereoCalibration.load(path)


def test_mismatched_pairs_are_refused_for_high_rms(charuco_views) -> None:
    lefts, rights = charuco_views
    shuffled = rights[1:] + rights[:1]  # right images not taken with their left partners
    with pytest.raises(CalibrationError, match="reprojection error too high"):
        calibrate_stereo(lefts, shuffled)


def test_blank_images_are_refused_naming_the_views() -> None:
    blank = [np.full((H, W, 3), 128, np.uint8)] * 3
    with pytest.raises(CalibrationError, match=r"found by both cameras in only 0 of 3 pairs.*"
                                               r"pair 0 \(left\) \(right\)"):
        calibrate_stereo(blank, blank)


def test_too_few_views_are_refused(charuco_views) -> None:
    lefts, rights = charuco_views
    with pytest.raises(CalibrationError, match="only 4 of 4 pairs \\(need 8\\)"):
        calibrate_stereo(lefts[:4], rights[:4])


def test_chessboard_and_cli(tmp_path: Path) -> None:
    board = BoardSpec(kind="chessboard", squares_x=8, squares_y=6, square_m=0.03)
    lefts, rights = _views(board, 8, seed=3)
    for i, (li, ri) in enumerate(zip(lefts, rights, strict=True)):
        cv2.imwrite(str(tmp_path / f"left_{i:02d}.png"), li)
        cv2.imwrite(str(tmp_path / f"right_{i:02d}.png"), ri)
    out = tmp_path / "calib.json"
    rc = main(["--left", str(tmp_path / "left_*.png"), "--right", str(tmp_path / "right_*.png"),
               "--out", str(out), "--board", "chessboard", "--squares", "8x6",
               "--square-mm", "30"])
    assert rc == 0
    calib = StereoCalibration.load(out)
    left_cam, right_cam = _rig()
    assert calib.baseline_m == pytest.approx(
        float(np.linalg.norm(left_cam.centre_m - right_cam.centre_m)), rel=0.03)
    assert calib.K1[0, 0] == pytest.approx(left_cam.focal_px, rel=0.015)
