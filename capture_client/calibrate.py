"""Stereo calibration of one camera pair: ``relief calibrate`` and the calibration file.

Before a pair can be rectified (pipeline stage 3) its two cameras need intrinsics,
distortion and the left -> right extrinsics. This module detects a ChArUco board (OpenCV 5
``cv2.aruco.CharucoDetector``) or a plain chessboard in image pairs of both cameras,
calibrates each camera (``cv2.calibrateCamera``), then the pair (``cv2.stereoCalibrate``
with the intrinsics fixed) and the rectification (``cv2.stereoRectify`` with flags=0, i.e.
the verged rig's convergence is kept and disparities may be negative; ``alpha``
configurable). The result is a JSON file (left/right K, dist, R, T, image size, rms
reprojection errors, R1 R2 P1 P2 Q and an ``id`` = content hash) that the scene references
and every streamed frame names. A bad calibration is refused with a CalibrationError that
says why: board not found, too few views, reprojection error above the threshold.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import CalibrationError, ConfigError

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
CALIBRATION_FORMAT = "relief-stereo-calibration/1"


@dataclass(frozen=True)
class BoardSpec:
    """The printed target. squares_x/y: squares along x / y; square_m / marker_m: printed
    sizes in metres (marker only for ChArUco); dictionary: an OpenCV ArUco dictionary name.
    A chessboard's inner-corner grid is (squares_x - 1) x (squares_y - 1)."""

    kind: str = "charuco"
    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.kind not in ("charuco", "chessboard"):
            raise ConfigError(f"board kind must be 'charuco' or 'chessboard', got '{self.kind}'",
                              key="calibration.board")
        if self.squares_x < 3 or self.squares_y < 3:
            raise ConfigError("a board needs at least 3 x 3 squares", key="calibration.board")
        if self.square_m <= 0 or (self.kind == "charuco" and
                                  not 0 < self.marker_m < self.square_m):
            raise ConfigError("need 0 < marker_m < square_m", key="calibration.board")
        if self.kind == "charuco" and not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(f"unknown ArUco dictionary '{self.dictionary}'",
                              key="calibration.board", hint="e.g. DICT_5X5_100, DICT_4X4_50")

    @property
    def pattern_m(self) -> tuple[float, float]:
        """Printed pattern's (width, height) in metres, margin excluded."""
        return (self.squares_x * self.square_m, self.squares_y * self.square_m)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "squares_x": self.squares_x, "squares_y": self.squares_y,
                "square_m": self.square_m, "marker_m": self.marker_m,
                "dictionary": self.dictionary}

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m,
                                      self.marker_m, dictionary)

    def render(self, px_per_square: int = 100) -> NDArray[np.uint8]:
        """The board as a grey image, exactly px_per_square pixels per square, no margin.

        Board pixel centre (u, v) is board point ((u + 0.5) s, (v + 0.5) s, 0), s = square_m /
        px_per_square (the convention of ``detect``'s object points)."""
        size = (self.squares_x * px_per_square, self.squares_y * px_per_square)
        if self.kind == "charuco":
            return self.charuco_board().generateImage(size, marginSize=0)
        yy, xx = np.mgrid[0:size[1], 0:size[0]] // px_per_square
        return np.where((xx + yy) % 2 == 0, 0, 255).astype(np.uint8)

    def print_image(self, px_per_square: int = 100) -> tuple[NDArray[np.uint8], int]:
        """The board as printed: ``render`` inside a white margin of half a square; returns
        the image and the margin (px)."""
        margin = px_per_square // 2
        return cv2.copyMakeBorder(self.render(px_per_square), margin, margin, margin, margin,
                                  cv2.BORDER_CONSTANT, value=255), margin

    def detect(self, image: NDArray[np.uint8]) -> BoardView | None:
        """Board corners in one image (grey or BGR), or None if the board is not found."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.kind == "charuco":
            board = self.charuco_board()
            corners, ids, _markers, _marker_ids = cv2.aruco.CharucoDetector(board) \
                .detectBoard(grey)
            if ids is None or len(ids) < 4:
                return None
            ids = ids.reshape(-1).astype(np.int32)
            obj = board.getChessboardCorners()[ids].astype(np.float32)
            return BoardView(ids=ids, object_m=obj,
                             image_px=corners.reshape(-1, 2).astype(np.float32))
        pattern = (self.squares_x - 1, self.squares_y - 1)
        found, corners = cv2.findChessboardCornersSB(grey, pattern,
                                                     flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        gx, gy = np.meshgrid(np.arange(1, pattern[0] + 1), np.arange(1, pattern[1] + 1))
        obj = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) * self.square_m
        return BoardView(ids=np.arange(gx.size, dtype=np.int32), object_m=obj.astype(np.float32),
                         image_px=corners.reshape(-1, 2).astype(np.float32))


#: the studio's board: 8 x 6 squares of 120 mm (0.96 x 0.72 m, an A0 print on a stiff
#: panel), 4 x 4 markers of 80 mm so they stay readable at 3.5 m and 45 degrees and leave
#: the corners a clear white border
STUDIO_BOARD = BoardSpec(squares_x=8, squares_y=6, square_m=0.12, marker_m=0.08,
                         dictionary="DICT_4X4_50")


@dataclass(frozen=True)
class BoardView:
    """Detected corners of one image: ids (N,), board points (N, 3) m, pixels (N, 2)."""

    ids: NDArray[np.int32]
    object_m: NDArray[np.float32]
    image_px: NDArray[np.float32]


@dataclass(frozen=True)
class CalibrationConfig:
    """alpha: stereoRectify free scaling (0 = only valid pixels, 1 = all pixels, -1 = OpenCV's
    default). max_rms_px: refuse above this reprojection error. min_views: image pairs with
    the board seen by both cameras. min_corners: common corners for a view to count."""

    board: BoardSpec = field(default_factory=BoardSpec)
    alpha: float = 0.0
    max_rms_px: float = 1.0
    min_views: int = 8
    min_corners: int = 8
    fix_k3: bool = True
    #: no tangential distortion (p1 = p2 = 0): a well-centred lens has next to none, and
    #: estimating it from few views moves the principal point (so the camera's pointing)
    zero_tangent: bool = False


@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated, rectifiable pair. R, T map left-camera to right-camera coordinates
    (Xr = R Xl + T, metres); R1 R2 P1 P2 Q are stereoRectify's; image_size is (width, height)."""

    image_size: tuple[int, int]
    K1: F64
    dist1: F64
    K2: F64
    dist2: F64
    R: F64
    T: F64
    E: F64
    F: F64
    R1: F64
    R2: F64
    P1: F64
    P2: F64
    Q: F64
    rms_px: float
    rms_left_px: float
    rms_right_px: float
    views: int
    alpha: float
    board: dict[str, Any]
    id: str = ""
    #: the left camera's pose in the studio frame (X_l = R X_w + t); identity when the pair
    #: was calibrated on its own (``relief calibrate studio`` writes it)
    world_R: F64 = field(default_factory=lambda: np.eye(3))
    world_t: F64 = field(default_factory=lambda: np.zeros(3))

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def vergence_deg(self) -> float:
        """Angle between the two optical axes."""
        return float(np.degrees(np.arccos(np.clip(self.R[2, 2], -1.0, 1.0))))

    def cameras(self) -> tuple[PinholeCamera, PinholeCamera]:
        """The two cameras in the studio frame (``world_from_left``; the left camera's own
        frame when the pair was calibrated on its own)."""
        w, h = self.image_size
        Rw, tw = np.asarray(self.world_R, float), np.asarray(self.world_t, float).reshape(3)
        left = PinholeCamera(K=self.K1, R=Rw, t=tw, width=w, height=h,
                             dist=self.dist1.reshape(-1))
        right = PinholeCamera(K=self.K2, R=self.R @ Rw, t=self.R @ tw + self.T.reshape(3),
                              width=w, height=h, dist=self.dist2.reshape(-1))
        return left, right

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"format": CALIBRATION_FORMAT, "id": self.id,
                             "image_size": list(self.image_size)}
        for name in ("K1", "dist1", "K2", "dist2", "R", "T", "E", "F", "R1", "R2", "P1", "P2",
                     "Q"):
            d[name] = np.asarray(getattr(self, name), dtype=np.float64).tolist()
        d.update(rms_px=self.rms_px, rms_left_px=self.rms_left_px,
                 rms_right_px=self.rms_right_px, views=self.views, alpha=self.alpha,
                 board=self.board, baseline_m=self.baseline_m)
        # the per-camera blocks and the studio pose are what common.geometry.load_calibration
        # (every client and the server) reads
        d["left"] = {"K": d["K1"], "dist": d["dist1"]}
        d["right"] = {"K": d["K2"], "dist": d["dist2"]}
        d["world_from_left"] = {"R": np.asarray(self.world_R, float).tolist(),
                                "t": np.asarray(self.world_t, float).reshape(3).tolist()}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, file: str | None = None) -> StereoCalibration:
        if d.get("format") != CALIBRATION_FORMAT:
            raise ConfigError(f"not a relief calibration file (format {d.get('format')!r}, "
                              f"expected {CALIBRATION_FORMAT!r})", file=file)
        try:
            arrays = {n: np.asarray(d[n], dtype=np.float64) for n in
                      ("K1", "dist1", "K2", "dist2", "R", "T", "E", "F", "R1", "R2", "P1", "P2",
                       "Q")}
            pose = d.get("world_from_left", {"R": np.eye(3).tolist(), "t": [0.0, 0.0, 0.0]})
            arrays["world_R"] = np.asarray(pose["R"], dtype=np.float64).reshape(3, 3)
            arrays["world_t"] = np.asarray(pose["t"], dtype=np.float64).reshape(3)
            calib = cls(image_size=(int(d["image_size"][0]), int(d["image_size"][1])),
                        rms_px=float(d["rms_px"]), rms_left_px=float(d["rms_left_px"]),
                        rms_right_px=float(d["rms_right_px"]), views=int(d["views"]),
                        alpha=float(d["alpha"]), board=dict(d["board"]), id=str(d["id"]),
                        **arrays)
        except KeyError as exc:
            raise ConfigError("calibration file lacks a field", file=file,
                              key=str(exc.args[0])) from None
        if calib.id != calibration_id(calib):
            raise ConfigError("calibration file was edited (its id no longer matches its "
                              "content); recalibrate or restore it", file=file, key="id")
        return calib

    def save(self, path: str | os.PathLike[str]) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> StereoCalibration:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"cannot read calibration: {exc}", file=str(path)) from None
        return cls.from_dict(data, file=str(path))


def calibration_id(calib: StereoCalibration) -> str:
    """A short content hash: the same numbers give the same id on every machine."""
    d = calib.to_dict()
    for derived in ("id", "baseline_m", "left", "right"):
        d.pop(derived)
    pose = d["world_from_left"]
    if np.allclose(pose["R"], np.eye(3), atol=0) and not np.any(pose["t"]):
        d.pop("world_from_left")  # a pair calibrated on its own keeps the id it always had
    canonical = json.dumps(_rounded(d), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def _rounded(value: Any) -> Any:
    if isinstance(value, float):
        return float(f"{value:.9g}")
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def calibrate_stereo(left_images: Sequence[NDArray[np.uint8]],
                     right_images: Sequence[NDArray[np.uint8]],
                     config: CalibrationConfig | None = None, *,
                     names: Sequence[str] | None = None) -> StereoCalibration:
    """Calibrate a pair from image pairs (left_images[i] and right_images[i] at one instant).

    Raises CalibrationError when the board is found in too few pairs, images differ in size,
    or the reprojection error exceeds ``config.max_rms_px``.
    """
    cfg = config or CalibrationConfig()
    if len(left_images) != len(right_images):
        raise CalibrationError(f"{len(left_images)} left images but {len(right_images)} right "
                               f"images: calibration needs simultaneous pairs")
    if not left_images:
        raise CalibrationError("no calibration images given")
    labels = list(names) if names is not None else [f"pair {i}" for i in range(len(left_images))]
    sizes = {(im.shape[1], im.shape[0]) for im in [*left_images, *right_images]}
    if len(sizes) != 1:
        raise CalibrationError(f"calibration images differ in size: {sorted(sizes)}; both "
                               f"cameras must capture at the streaming resolution")
    size = sizes.pop()

    views: list[tuple[BoardView | None, BoardView | None]] = []
    for li, ri in zip(left_images, right_images, strict=True):
        views.append((cfg.board.detect(li), cfg.board.detect(ri)))
    return calibrate_views(views, size, cfg, names=labels, total=len(left_images))


def stereo_common(lv: BoardView, rv: BoardView) -> tuple[NDArray[np.float32], NDArray[np.float32],
                                                          NDArray[np.float32]]:
    """(board points, left pixels, right pixels) of the corners both views hold."""
    _common, il, ir = np.intersect1d(lv.ids, rv.ids, return_indices=True)
    return lv.object_m[il], lv.image_px[il], rv.image_px[ir]


def calibrate_views(views: Sequence[tuple[BoardView | None, BoardView | None]],
                    size: tuple[int, int], config: CalibrationConfig | None = None, *,
                    names: Sequence[str] | None = None, total: int | None = None,
                    pair: str | None = None) -> StereoCalibration:
    """Calibrate a pair from board detections: ``views[i]`` is (left, right) of one instant,
    None where a camera did not find the board; ``size`` (width, height) of both cameras.

    Each camera's intrinsics come from every view it found the board in, the pair's
    extrinsics from the views both did. ``pair`` names the pair in the errors. Raises
    CalibrationError for too few views or a reprojection error above ``config.max_rms_px``.
    """
    cfg = config or CalibrationConfig()
    labels = list(names) if names is not None else [f"pair {i}" for i in range(len(views))]
    who = f"pair '{pair}': " if pair else ""
    left_views: list[BoardView] = []
    right_views: list[BoardView] = []
    stereo: list[tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]] = []
    missing: list[str] = []
    for label, (lv, rv) in zip(labels, views, strict=True):
        if lv is not None and len(lv.ids) >= cfg.min_corners:
            left_views.append(lv)
        if rv is not None and len(rv.ids) >= cfg.min_corners:
            right_views.append(rv)
        if lv is None or rv is None:
            missing.append(label + (" (left)" if lv is None else "")
                           + (" (right)" if rv is None else ""))
            continue
        obj, pl, pr = stereo_common(lv, rv)
        if len(obj) < cfg.min_corners:
            missing.append(f"{label} (only {len(obj)} corners seen by both)")
            continue
        stereo.append((obj, pl, pr))
    if len(stereo) < cfg.min_views:
        shown = ", ".join(missing[:6]) + (" ..." if len(missing) > 6 else "")
        raise CalibrationError(
            f"{who}the {cfg.board.kind} board ({cfg.board.squares_x}x{cfg.board.squares_y} "
            f"squares) was found by both cameras in only {len(stereo)} of "
            f"{total if total is not None else len(views)} pairs (need {cfg.min_views}); not "
            f"found in: {shown or 'none'}. Check the board settings match the printed board, "
            f"and capture more views filling the frame at varied tilts")

    flags = (cv2.CALIB_FIX_K3 if cfg.fix_k3 else 0) | \
        (cv2.CALIB_ZERO_TANGENT_DIST if cfg.zero_tangent else 0)
    rms_l, K1, D1 = _calibrate_one(left_views, size, flags, who)
    rms_r, K2, D2 = _calibrate_one(right_views, size, flags, who)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    rms, K1, D1, K2, D2, R, T, E, F = cv2.stereoCalibrate(
        [s[0] for s in stereo], [s[1] for s in stereo], [s[2] for s in stereo],
        K1, D1, K2, D2, size, flags=cv2.CALIB_FIX_INTRINSIC, criteria=criteria)
    worst = max(rms, rms_l, rms_r)
    if not np.isfinite(worst) or worst > cfg.max_rms_px:
        raise CalibrationError(
            f"{who}reprojection error too high: stereo {rms:.3f} px, left {rms_l:.3f} px, "
            f"right {rms_r:.3f} px (limit {cfg.max_rms_px} px). Usual causes: left/right "
            f"images not captured at the same instant or not paired in order, a moving board, "
            f"wrong square size, a board that is not flat, or blurred views")
    R1, R2, P1, P2, Q, _roi1, _roi2 = cv2.stereoRectify(K1, D1, K2, D2, size, R, T, flags=0,
                                                        alpha=cfg.alpha)
    calib = StereoCalibration(
        image_size=size, K1=K1, dist1=D1.reshape(-1), K2=K2, dist2=D2.reshape(-1), R=R,
        T=T.reshape(3), E=E, F=F, R1=R1, R2=R2, P1=P1, P2=P2, Q=Q, rms_px=float(rms),
        rms_left_px=float(rms_l), rms_right_px=float(rms_r), views=len(stereo),
        alpha=cfg.alpha, board=cfg.board.to_dict())
    calib = _with_id(calib)
    log.info("%scalibrated: %d views, rms %.3f px, baseline %.4f m, vergence %.2f deg, id %s",
             who, calib.views, calib.rms_px, calib.baseline_m, calib.vergence_deg, calib.id)
    return calib


def _with_id(calib: StereoCalibration) -> StereoCalibration:
    return replace(calib, id=calibration_id(calib))


def with_world_pose(calib: StereoCalibration, R: F64, t: F64) -> StereoCalibration:
    """The calibration with its left camera's studio pose set (X_l = R X_w + t) and the id
    recomputed."""
    return _with_id(replace(calib, world_R=np.asarray(R, float).reshape(3, 3),
                            world_t=np.asarray(t, float).reshape(3)))


def _calibrate_one(views: list[BoardView], size: tuple[int, int],
                   flags: int, who: str = "") -> tuple[float, F64, F64]:
    if len(views) < 3:
        raise CalibrationError(f"{who}the board was found in only {len(views)} images of one "
                               f"camera; need at least 3 for its intrinsics")
    rms, K, D, _r, _t = cv2.calibrateCamera([v.object_m for v in views],
                                            [v.image_px for v in views], size, None, None,
                                            flags=flags)
    return float(rms), K, D


# -- CLI ------------------------------------------------------------------------------------

def _expand(pattern: str) -> list[str]:
    p = Path(pattern)
    if p.is_dir():
        files = [str(f) for f in sorted(p.iterdir())
                 if f.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")]
    else:
        files = sorted(glob.glob(pattern))
    if not files:
        raise ConfigError(f"no images match '{pattern}'", hint="a folder or a glob such as "
                          "'captures/left_*.png'")
    return files


def _read(path: str) -> NDArray[np.uint8]:
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise ConfigError("OpenCV cannot read this image", file=path)
    return image


def add_board_arguments(parser: argparse.ArgumentParser, default: BoardSpec) -> None:
    """The printed board's flags (``--board --squares --square-mm --marker-mm
    --dictionary``), defaulting to ``default``."""
    parser.add_argument("--board", choices=["charuco", "chessboard"], default=default.kind)
    parser.add_argument("--squares", default=f"{default.squares_x}x{default.squares_y}",
                        help="squares along x and y, e.g. 7x5")
    parser.add_argument("--square-mm", type=float, default=default.square_m * 1000,
                        help="printed square size")
    parser.add_argument("--marker-mm", type=float, default=default.marker_m * 1000,
                        help="ChArUco marker size")
    parser.add_argument("--dictionary", default=default.dictionary,
                        help="ChArUco ArUco dictionary")


def board_from_args(args: argparse.Namespace) -> BoardSpec:
    """The BoardSpec the board flags name."""
    try:
        sx, sy = (int(v) for v in args.squares.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--squares must look like 7x5, got '{args.squares}'") from None
    return BoardSpec(kind=args.board, squares_x=sx, squares_y=sy,
                     square_m=args.square_mm / 1000, marker_m=args.marker_mm / 1000,
                     dictionary=args.dictionary)


def main(argv: Sequence[str]) -> int:
    argv = list(argv)
    parser = argparse.ArgumentParser(
        prog="relief calibrate",
        description="Stereo calibration of a camera pair from ChArUco / chessboard image pairs "
                    "(left and right images are paired in sorted order). 'relief calibrate "
                    "studio --scene S --out-dir D' calibrates every pair of a studio from its "
                    "own cameras and puts them in one studio frame.")
    parser.add_argument("--left", required=True, help="folder or glob of left-camera images")
    parser.add_argument("--right", required=True, help="folder or glob of right-camera images")
    parser.add_argument("--out", required=True, help="calibration JSON to write")
    add_board_arguments(parser, BoardSpec())
    parser.add_argument("--alpha", type=float, default=0.0,
                        help="rectification scaling: 0 valid pixels only, 1 keep all")
    parser.add_argument("--max-rms-px", type=float, default=1.0,
                        help="refuse a calibration above this reprojection error")
    parser.add_argument("--min-views", type=int, default=8)
    args = parser.parse_args(argv)
    board = board_from_args(args)
    left_files, right_files = _expand(args.left), _expand(args.right)
    if len(left_files) != len(right_files):
        raise CalibrationError(f"{len(left_files)} left images but {len(right_files)} right "
                               f"images; each left image needs its right partner")
    config = CalibrationConfig(board=board, alpha=args.alpha, max_rms_px=args.max_rms_px,
                               min_views=args.min_views)
    calib = calibrate_stereo([_read(f) for f in left_files], [_read(f) for f in right_files],
                             config, names=[Path(f).name for f in left_files])
    calib.save(args.out)
    print(f"wrote {args.out}: id {calib.id}, {calib.views} views, rms {calib.rms_px:.3f} px "
          f"(left {calib.rms_left_px:.3f}, right {calib.rms_right_px:.3f}), baseline "
          f"{calib.baseline_m * 1000:.1f} mm, vergence {calib.vergence_deg:.2f} deg")
    return 0
