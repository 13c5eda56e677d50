"""Studio calibration end to end: synthetic board sources, ``relief calibrate studio`` as a
process, the recovered poses against the synthetic studio's true cameras."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_client.calibrate import (
    STUDIO_BOARD,
    BoardSpec,
    BoardView,
    StereoCalibration,
    with_world_pose,
)
from capture_client.calibration.capture import CaptureConfig, StudioCollector, load_views
from capture_client.calibration.views import PairView
from capture_client.sources import SourceUri
from capture_client.sources.synthetic_board import board_walk
from common.errors import ConfigError
from common.geometry import StereoRig, load_calibration
from common.scene import load_scene
from common.studio_frame import (
    nominal_cameras,
    origin_board_pose,
    origin_diagonal,
    placement_order,
)
from common.synthetic.board import render_board_view, studio_truth

ROOT = Path(__file__).resolve().parents[2]
#: a short walk: 6 still frames at the origin, 12 poses per pair, 10 between the two pairs
WALK = "board=charuco&per_pair=12&per_link=10&origin_frames=6"


def _scene(tmp_path: Path, right_extra: str = "", faces: tuple[str, ...] = ("front", "right"),
           width: int = 720, height: int = 576, walk: str = WALK) -> Path:
    angles = {"front": 0, "right": 90, "back": 180, "left": 270}
    lines = ['name = "studio_test"', "seed = 3", "[box]", "centre_m = [0.0, 1.0, 0.0]",
             "size_m = [1.2, 2.0, 1.2]", "[frames]", f"width = {width}",
             f"height = {height}", "fps = 25", "[trigger]", 'mode = "software"']
    for face in faces:
        extra = right_extra if face == "right" else ""
        lines += [f"[pairs.{face}]", f'left = "synthetic://{face}/left?{walk}{extra}"',
                  f'right = "synthetic://{face}/right?{walk}{extra}"',
                  f"rig = {{ distance_m = 3.5, azimuth_deg = {angles[face]}, elevation_deg = 0,"
                  f" verge_deg = 6, fov_deg = 50 }}"]
    path = tmp_path / "scene.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(scene: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "common.app.cli", "calibrate", "studio",
                           "--scene", str(scene), "--out-dir", str(out), "--views", "10",
                           "--links", "6", "--origin-frames", "6", *extra],
                          capture_output=True, text=True, cwd=ROOT, timeout=300, check=False)


def _truth(scene_path: Path) -> dict[str, tuple]:
    scene = load_scene(scene_path)
    return {p.face: (board_walk(scene, p.face, "left", SourceUri.parse(p.left)).camera,
                     board_walk(scene, p.face, "right", SourceUri.parse(p.right)).camera)
            for p in scene.pairs}


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1))))


@pytest.mark.slow
def test_studio_recovers_the_true_poses_and_writes_loadable_files(tmp_path: Path) -> None:
    scene_path = _scene(tmp_path)
    out = tmp_path / "calib"
    t0 = time.perf_counter()
    done = _run(scene_path, out)
    took = time.perf_counter() - t0
    assert done.returncode == 0, done.stderr[-2000:]
    assert "origin ok" in done.stderr and "coverage" in done.stderr  # progress was shown
    report = json.loads((out / "report.json").read_text())
    truth = _truth(scene_path)
    scene = load_scene(scene_path)
    nominal = nominal_cameras(scene)
    for face in ("front", "right"):
        entry = report["pairs"][face]
        assert entry["views"] >= 5 and entry["rms_px"] < 0.15
        # the file is what every client and the server load: compare it with the truth
        left, right, cid = load_calibration(out / f"{face}.json", 720, 576)
        assert cid == entry["calibration_id"]
        true_l, true_r = truth[face]
        err_mm = np.linalg.norm(left.centre_m - true_l.centre_m) * 1e3
        assert err_mm < 4.0, (face, err_mm)
        assert _angle_deg(left.R, true_l.R) < 0.08
        assert np.linalg.norm(right.centre_m - true_r.centre_m) * 1e3 < 4.0
        # and the answer is not the scene file's rig: that is centimetres off
        assert np.linalg.norm(nominal[face][0].centre_m - true_l.centre_m) * 1e3 > 10
        assert entry["truth"]["position_error_mm"] == pytest.approx(err_mm, abs=0.01)
        rig = StereoRig(face=face, box=scene.box, left=left, right=right, calibration_id=cid)
        assert rig.rect_left.K[0, 0] > 0  # rectifiable
    assert report["cross_pair_points"] > 100
    assert report["cross_pair_mm_p95"] < 2.0
    assert took < 60


@pytest.mark.slow
def test_a_blurred_pair_is_refused_naming_it(tmp_path: Path) -> None:
    # the right pair's cameras are badly out of focus: they cannot find the board
    scene_path = _scene(tmp_path, right_extra="&defocus_px=4",
                        walk="board=charuco&per_pair=6&per_link=4&origin_frames=6")
    out = tmp_path / "calib"
    done = _run(scene_path, out)
    assert done.returncode == 2
    lines = [ln for ln in done.stderr.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1, done.stderr[-1500:]
    assert "pair 'right'" in lines[0] and "usable board views" in lines[0]
    assert "hold the board nearer the right pair" in lines[0]
    assert not (out / "front.json").exists()


def test_a_walker_source_is_refused_with_the_uri_to_write(tmp_path: Path) -> None:
    path = tmp_path / "walker.toml"
    text = _scene(tmp_path).read_text().replace(f"?{WALK}", "")
    path.write_text(text)
    done = _run(path, tmp_path / "calib")
    assert done.returncode == 2
    assert "pairs.front.left" in done.stderr and "?board=charuco" in done.stderr


def test_origin_placement_defines_the_studio_frame() -> None:
    scene = load_scene(ROOT / "common" / "scenes" / "four_pairs.toml")
    faces = [p.face for p in scene.pairs]
    assert origin_diagonal(faces) == ("front", "right")
    assert placement_order(faces) == (("front", "right"), ("right", "back"), ("back", "left"),
                                      ("left", "front"))
    pose = origin_board_pose(("front", "right"), scene.box, STUDIO_BOARD.pattern_m)
    assert np.allclose(pose.centre_m(STUDIO_BOARD.pattern_m), scene.box.centre_m)
    assert np.allclose(pose.normal, np.array([1.0, 0.0, 1.0]) / np.sqrt(2))
    assert np.allclose(-pose.R[:, 1], [0, 1, 0])  # the print's top edge is up (world y)
    assert np.isclose(np.linalg.det(pose.R), 1.0)
    turned = origin_board_pose(("right", "back"), scene.box, STUDIO_BOARD.pattern_m)
    assert np.allclose(turned.normal, np.array([1.0, 0.0, -1.0]) / np.sqrt(2))  # a quarter turn
    assert np.allclose(turned.centre_m(STUDIO_BOARD.pattern_m), scene.box.centre_m)
    assert origin_diagonal(["back", "left"]) == ("back", "left")
    assert placement_order(["back", "left"]) == (("back", "left"), ("left", "front"),
                                                 ("right", "back"))
    assert origin_diagonal(["left"]) == ("back", "left")  # the first diagonal it is on


def test_rendered_board_corners_are_where_the_true_camera_puts_them() -> None:
    scene = load_scene(ROOT / "common" / "scenes" / "four_pairs.toml")
    faces = [p.face for p in scene.pairs]
    truth = studio_truth(nominal_cameras(scene), seed=1)
    pose = origin_board_pose(origin_diagonal(faces), scene.box, STUDIO_BOARD.pattern_m)
    image, margin = STUDIO_BOARD.print_image(60)
    corners = STUDIO_BOARD.charuco_board().getChessboardCorners().astype(np.float64)
    for cam in truth["front"]:
        frame = render_board_view(cam, image, STUDIO_BOARD.pattern_m, margin, pose, seed=1,
                                  frame_key=0)
        view = STUDIO_BOARD.detect(frame)
        assert view is not None and len(view.ids) >= 15
        uv, _ = cam.project(corners[view.ids] @ pose.R.T + pose.t)
        err = np.linalg.norm(view.image_px - uv, axis=1)
        assert float(np.sqrt(np.mean(err ** 2))) < 0.15  # measured 0.05-0.09 px
    # the back pair sees the print from behind: blue screen only
    back = render_board_view(truth["back"][0], image, STUDIO_BOARD.pattern_m, margin, pose,
                             seed=1, frame_key=0)
    assert STUDIO_BOARD.detect(back) is None


def test_calibration_file_with_a_studio_pose_round_trips(tmp_path: Path) -> None:
    K = np.array([[800.0, 0, 359.5], [0, 800.0, 287.5], [0, 0, 1]])
    R_lr, _ = cv2.Rodrigues(np.array([0.0, -0.1, 0.0]))
    base = StereoCalibration(
        image_size=(720, 576), K1=K, dist1=np.zeros(5), K2=K, dist2=np.zeros(5), R=R_lr,
        T=np.array([-0.36, 0.0, 0.02]), E=np.eye(3), F=np.eye(3), R1=np.eye(3), R2=np.eye(3),
        P1=np.eye(3, 4), P2=np.eye(3, 4), Q=np.eye(4), rms_px=0.1, rms_left_px=0.1,
        rms_right_px=0.1, views=10, alpha=0.0, board=STUDIO_BOARD.to_dict())
    R_w, _ = cv2.Rodrigues(np.array([0.1, 0.5, -0.05]))
    t_w = np.array([0.2, -1.0, 3.4])
    calib = with_world_pose(base, R_w, t_w)
    calib.save(tmp_path / "front.json")
    assert StereoCalibration.load(tmp_path / "front.json").id == calib.id
    left, right, cid = load_calibration(tmp_path / "front.json", 720, 576)
    mine_l, mine_r = calib.cameras()
    assert cid == calib.id
    assert np.allclose(left.R, R_w) and np.allclose(left.t, t_w)
    assert np.allclose(right.centre_m, mine_r.centre_m) and np.allclose(right.R, mine_r.R)


def _view(index: int, shift: float = 0.0) -> PairView:
    ids = np.arange(20, dtype=np.int32)
    obj = np.stack([ids % 5 * 0.1, ids // 5 * 0.1, np.zeros(20)], 1).astype(np.float32)
    px = (np.stack([ids % 5 * 40.0 + 100 + shift, ids // 5 * 40.0 + 100], 1)
          .astype(np.float32))
    bv = BoardView(ids=ids, object_m=obj, image_px=px)
    return PairView(index=index, left=bv, right=bv)


def test_collector_finds_the_origin_placements_and_the_shared_views() -> None:
    K = np.array([[700.0, 0, 360], [0, 700.0, 288], [0, 0, 1]])
    faces = ("front", "right", "back")
    c = StudioCollector(faces, (720, 576), {f: K for f in faces},
                        CaptureConfig(views=3, links=2, origin_frames=3))
    # the board moves, stands still for 3 frames before front and right (the first
    # placement), turns, stands still before right and back (the second), then is walked
    script = [(0, {"front": 0.0}), (1, {"front": 5.0}), (2, {"front": 9.0, "right": 1.0}),
              (3, {"front": 9.1, "right": 1.0}), (4, {"front": 9.0, "right": 1.1}),
              (5, {"right": 20.0, "back": 2.0}), (6, {"right": 20.0, "back": 2.1}),
              (7, {"right": 20.1, "back": 2.0}), (8, {"front": 30.0, "back": 2.0}),
              (9, {"right": 0.0, "back": 3.0}), (10, {"right": 50.0, "back": 60.0})]
    for index, seen in script:
        for face, shift in seen.items():
            c.add(face, _view(index, shift))
    for face in faces:
        c.end(face)
    views = c.result()
    assert [run.diagonal for run in views.origin] == [("front", "right"), ("right", "back")]
    assert [v.index for v in views.origin[0].views["front"]] == [2, 3, 4]
    assert [v.index for v in views.origin[0].views["right"]] == [2, 3, 4]
    assert [v.index for v in views.origin[1].views["back"]] == [5, 6, 7]
    # still runs are the origin, not shared views (they would count one pose three times)
    assert [link.index for link in views.links] == [8, 9, 10]
    assert views.edge_counts() == {("front", "back"): 1, ("right", "back"): 2}
    assert views.frames == 11


@pytest.mark.slow
def test_each_pair_captured_on_its_own_pc_then_calibrated_from_the_files(tmp_path: Path) -> None:
    scene_path = _scene(tmp_path, walk="board=charuco&per_pair=9&per_link=8&origin_frames=6")
    out = tmp_path / "calib"
    # both client PCs capture at once, each its own pair's cameras
    procs = [subprocess.Popen([sys.executable, "-m", "common.app.cli", "calibrate", "studio",
                               "--scene", str(scene_path), "--out-dir", str(out), "--pair",
                               face, "--origin-frames", "6"], cwd=ROOT, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for face in ("front", "right")]
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-1500:]
        assert "views.json" in stdout
    saved = json.loads((out / "front.views.json").read_text())
    assert saved["pair"] == "front" and len(saved["views"]) > 20
    done = _run(scene_path, out, "--from-views", "--views", "8")
    assert done.returncode == 0, done.stderr[-1500:]
    report = json.loads((out / "report.json").read_text())
    truth = _truth(scene_path)
    for face in ("front", "right"):
        left, _right, _cid = load_calibration(out / f"{face}.json", 720, 576)
        assert np.linalg.norm(left.centre_m - truth[face][0].centre_m) * 1e3 < 4.0
        assert _angle_deg(left.R, truth[face][0].R) < 0.08
    assert report["cross_pair_mm_p95"] < 2.0
    # a views file from another board is refused naming it
    other = BoardSpec(squares_x=8, squares_y=6, square_m=0.1, marker_m=0.07,
                      dictionary="DICT_4X4_50")
    with pytest.raises(ConfigError, match="front.views.json.*another board"):
        load_views(out / "front.views.json", other)


@pytest.mark.slow
def test_a_recorded_walk_in_image_files_calibrates_like_the_cameras(tmp_path: Path) -> None:
    # the walk recorded as one frame-locked image sequence per camera (a take on disk):
    # the same path as real cameras (file sources, pairing by frame index)
    synth = _scene(tmp_path, walk="board=charuco&per_pair=8&per_link=6&origin_frames=4")
    scene = load_scene(synth)
    lines = synth.read_text().splitlines()
    for pair in scene.pairs:
        for side, uri in (("left", pair.left), ("right", pair.right)):
            walk = board_walk(scene, pair.face, side, SourceUri.parse(uri))
            folder = tmp_path / "take" / pair.face
            folder.mkdir(parents=True, exist_ok=True)
            for i in range(len(walk.poses)):
                cv2.imwrite(str(folder / f"{side}_{i:04d}.bmp"),  # lossless, fast to write
                            walk.frame(i, 0 if side == "left" else 1))
            lines = [ln.replace(f'"{uri}"', f'"file://{folder}/{side}_%04d.bmp?trigger=index"')
                     for ln in lines]
    files = tmp_path / "files.toml"
    files.write_text("\n".join(lines) + "\n")
    out = tmp_path / "calib"
    done = _run(files, out, "--views", "6", "--origin-frames", "4")
    assert done.returncode == 0, done.stderr[-1500:]
    truth = _truth(synth)
    for face in ("front", "right"):
        left, _right, _cid = load_calibration(out / f"{face}.json", 720, 576)
        assert np.linalg.norm(left.centre_m - truth[face][0].centre_m) * 1e3 < 4.0
        assert _angle_deg(left.R, truth[face][0].R) < 0.08
    assert json.loads((out / "report.json").read_text())["cross_pair_mm_p95"] < 2.0
