"""Rig geometry: from a pair's calibration to rectified cameras, disparity, depth and relief.

One ``StereoRig`` per camera pair, computed once per calibration: the two physical cameras
(from the thesis' simple verged rig or a calibration file), OpenCV stereoRectify +
initUndistortRectifyMap maps, and the rectified cameras. Rectification keeps the rig's
convergence (flags=0), so the box centre has disparity near 0 and points nearer / farther
than it have opposite signs: disparities are signed, ``x_right = x_left - d``. The matcher
searches only the disparity range the scene's bounding box implies (``disparity_range_px``),
inside the ROI the box projects to. Depth -> relief height normalises the distance along
the face's outward normal to the box's extent (1 = on the face plane, 0 = the far side).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from common.camera import F64, PinholeCamera, look_at
from common.errors import CalibrationError, ConfigError
from common.scene import FACE_NORMALS, BoxConfig, PairConfig, SceneConfig, SimpleRig

F32 = NDArray[np.float32]


def rotation_about(axis: NDArray[np.floating], angle_rad: float) -> F64:
    """World rotation matrix about a unit ``axis`` by ``angle_rad`` (right-hand rule)."""
    R, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64).reshape(3, 1) * angle_rad)
    return R


def box_corners(box: BoxConfig) -> F64:
    """The 8 corners of the box, (8, 3) world metres."""
    c = np.asarray(box.centre_m)
    h = np.asarray(box.half_m)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return c + signs * h


def simple_rig_cameras(rig: SimpleRig, box: BoxConfig, width: int,
                       height: int) -> tuple[PinholeCamera, PinholeCamera]:
    """Left (reference) and right camera of the thesis rig, both looking at the box centre.

    The right camera is the left one rotated by the verge angle about the box centre, around
    the left camera's up axis, towards the left camera's right: dx = r sin(theta),
    dz = r (1 - cos(theta)) in the left camera's frame.
    """
    c = np.asarray(box.centre_m, dtype=np.float64)
    az, el = math.radians(rig.azimuth_deg), math.radians(rig.elevation_deg)
    offset = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
    eye = c + rig.distance_m * offset
    # looking straight down, 'up' in the image is world -z rotated by the azimuth
    up = None
    if abs(rig.elevation_deg) > 89.0:
        up = np.array([-math.sin(az), 0.0, -math.cos(az)])
    R_l, t_l = look_at(eye, c, up)
    f = 0.5 * width / math.tan(math.radians(rig.fov_deg) / 2)
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    left = PinholeCamera(K=K, R=R_l, t=t_l, width=width, height=height)
    cam_up = -R_l[1]
    M = rotation_about(cam_up, math.radians(rig.verge_deg))
    R_r = R_l @ M.T
    t_r = t_l + R_l @ (c - M.T @ c)
    right = PinholeCamera(K=K.copy(), R=R_r, t=t_r, width=width, height=height)
    return left, right


def load_calibration(path: Path, width: int, height: int) -> tuple[PinholeCamera, PinholeCamera,
                                                                   str]:
    """Cameras from a calibration JSON (``relief calibrate`` output) and its id.

    Needed keys: ``left`` and ``right`` with ``K`` and ``dist``, ``R`` and ``T`` (right from
    left: X_r = R X_l + T, metres), ``image_size`` [w, h]; optional ``world_from_left``
    {``R``, ``t``}: the left camera's pose in the studio (X_l = R X + t; default identity).
    """
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError("calibration file not found", file=str(path),
                          hint="run 'relief calibrate' or use a simple 'rig'") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read calibration: {exc}", file=str(path)) from None
    try:
        K_l = np.asarray(data["left"]["K"], float).reshape(3, 3)
        K_r = np.asarray(data["right"]["K"], float).reshape(3, 3)
        d_l = np.asarray(data["left"].get("dist", [0] * 5), float).reshape(-1)
        d_r = np.asarray(data["right"].get("dist", [0] * 5), float).reshape(-1)
        R = np.asarray(data["R"], float).reshape(3, 3)
        T = np.asarray(data["T"], float).reshape(3)
        w, h = (int(v) for v in data["image_size"])
        pose = data.get("world_from_left", {"R": np.eye(3).tolist(), "t": [0, 0, 0]})
        R_w = np.asarray(pose["R"], float).reshape(3, 3)
        t_w = np.asarray(pose["t"], float).reshape(3)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ConfigError(f"calibration is missing or has a malformed field ({exc})",
                          file=str(path), hint="regenerate it with 'relief calibrate'") from None
    for name, arr in (("left.K", K_l), ("right.K", K_r), ("left.dist", d_l),
                      ("right.dist", d_r), ("R", R), ("T", T), ("world_from_left.R", R_w),
                      ("world_from_left.t", t_w)):
        if not np.all(np.isfinite(arr)):
            raise ConfigError("holds NaN or infinity", file=str(path), key=name,
                              hint="regenerate it with 'relief calibrate'")
    for name, K in (("left.K", K_l), ("right.K", K_r)):
        if not (K[0, 0] > 0 and K[1, 1] > 0 and abs(np.linalg.det(K)) > 1e-9):
            raise ConfigError("is not a camera matrix (focal lengths must be positive)",
                              file=str(path), key=name)
    for name, rot in (("R", R), ("world_from_left.R", R_w)):
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4):
            raise ConfigError("is not a rotation matrix", file=str(path), key=name)
    if not float(np.linalg.norm(T)) > 0:
        raise ConfigError("baseline is zero: the two cameras are at the same place",
                          file=str(path), key="T")
    if (w, h) != (width, height):
        raise ConfigError(f"calibration is for {w}x{h} images but the scene's frames are "
                          f"{width}x{height}", file=str(path), key="image_size")
    left = PinholeCamera(K=K_l, R=R_w, t=t_w, width=w, height=h, dist=d_l)
    right = PinholeCamera(K=K_r, R=R @ R_w, t=R @ t_w + T, width=w, height=h, dist=d_r)
    calib_id = str(data.get("id", "")) or _hash_cameras(left, right)
    return left, right, calib_id


def _hash_cameras(left: PinholeCamera, right: PinholeCamera) -> str:
    import hashlib
    blob = json.dumps([left.to_dict(), right.to_dict()], sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def scaled(camera: PinholeCamera, width: int, height: int) -> PinholeCamera:
    """The same camera with its image resampled to width x height (pixel centres preserved)."""
    sx, sy = width / camera.width, height / camera.height
    K = camera.K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return PinholeCamera(K=K, R=camera.R, t=camera.t, width=width, height=height,
                         dist=camera.dist)


@dataclass(frozen=True)
class StereoRig:
    """A calibrated verged pair and everything derived from it once (rectification maps).

    ``left`` / ``right`` are the physical cameras; ``rect_left`` / ``rect_right`` the rectified
    ones (no distortion, same rows). Disparity d = x_left - x_right in rectified pixels.
    """

    face: str
    box: BoxConfig
    left: PinholeCamera
    right: PinholeCamera
    calibration_id: str

    @classmethod
    def from_pair(cls, pair: PairConfig, scene: SceneConfig, *,
                  size: tuple[int, int] | None = None) -> StereoRig:
        """The rig of one scene pair, optionally at another image ``size`` (W, H)."""
        w, h = scene.frames.width, scene.frames.height
        if pair.calibration is not None:
            left, right, cid = load_calibration(pair.calibration, w, h)
        else:
            assert pair.rig is not None
            left, right = simple_rig_cameras(pair.rig, scene.box, w, h)
            cid = "rig-" + _hash_cameras(left, right)
        if size is not None and tuple(size) != (w, h):
            left, right = scaled(left, *size), scaled(right, *size)
            cid += f"@{size[0]}x{size[1]}"
        return cls(face=pair.face, box=scene.box, left=left, right=right, calibration_id=cid)

    # ---------------------------------------------------------------- rectification
    @cached_property
    def _rectification(self) -> tuple[F64, F64, F64, F64, F64]:
        R_rel = self.right.R @ self.left.R.T
        T_rel = self.right.t - R_rel @ self.left.t
        size = (self.left.width, self.left.height)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            self.left.K, self.left.dist, self.right.K, self.right.dist, size, R_rel,
            T_rel.reshape(3, 1),
            flags=0, alpha=-1)
        if not np.all(np.isfinite(P1)) or not np.all(np.isfinite(P2)):
            raise CalibrationError(f"pair '{self.face}': rectification failed (degenerate "
                                   "baseline?)")
        return R1, R2, P1, P2, Q

    @cached_property
    def rect_left(self) -> PinholeCamera:
        R1, _, P1, _, _ = self._rectification
        return PinholeCamera(K=P1[:3, :3].copy(), R=R1 @ self.left.R, t=R1 @ self.left.t,
                             width=self.left.width, height=self.left.height)

    @cached_property
    def rect_right(self) -> PinholeCamera:
        _, R2, _, P2, _ = self._rectification
        return PinholeCamera(K=P2[:3, :3].copy(), R=R2 @ self.right.R, t=R2 @ self.right.t,
                             width=self.right.width, height=self.right.height)

    @cached_property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.rect_right.centre_m - self.rect_left.centre_m))

    @cached_property
    def disparity_offset_px(self) -> float:
        """cx_left - cx_right of the rectified cameras: the disparity at infinite depth."""
        return float(self.rect_left.K[0, 2] - self.rect_right.K[0, 2])

    @cached_property
    def maps(self) -> tuple[tuple[NDArray[np.int16], NDArray[np.uint16]],
                            tuple[NDArray[np.int16], NDArray[np.uint16]]]:
        """Fixed-point remap tables (left, right), computed once per calibration."""
        R1, R2, P1, P2, _ = self._rectification
        size = (self.left.width, self.left.height)
        ml = cv2.initUndistortRectifyMap(self.left.K, self.left.dist, R1, P1, size, cv2.CV_16SC2)
        mr = cv2.initUndistortRectifyMap(self.right.K, self.right.dist, R2, P2, size,
                                         cv2.CV_16SC2)
        return (ml[0], ml[1]), (mr[0], mr[1])

    def rectify(self, left_img: NDArray[np.uint8],
                right_img: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """Rectify a raw frame pair (bilinear remap on the precomputed maps)."""
        (l1, l2), (r1, r2) = self.maps
        return (cv2.remap(left_img, l1, l2, cv2.INTER_LINEAR),
                cv2.remap(right_img, r1, r2, cv2.INTER_LINEAR))

    # ---------------------------------------------------------------- disparity <-> depth
    def disparity_to_depth(self, d_px: NDArray[np.floating] | float) -> NDArray[np.float64]:
        """Rectified-left camera depth z (m) of disparity ``d_px``; NaN at or beyond infinity."""
        d = np.asarray(d_px, dtype=np.float64) - self.disparity_offset_px
        f = self.rect_left.focal_px
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(d > 0, f * self.baseline_m / d, np.nan)
        return z

    def depth_to_disparity(self, z_m: NDArray[np.floating] | float) -> NDArray[np.float64]:
        """Disparity (px) of rectified-left depth ``z_m`` (> 0)."""
        z = np.asarray(z_m, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.rect_left.focal_px * self.baseline_m / z + self.disparity_offset_px

    # ---------------------------------------------------------------- what the scene needs
    def disparity_range_px(self, margin_px: int = 1) -> tuple[int, int]:
        """Inclusive integer disparity range that covers every point inside the box.

        Disparity is monotonic in rectified depth, and depth is linear in the point, so the
        extremes over the (convex) box are at its corners.
        """
        z = self.rect_left.to_camera(box_corners(self.box))[:, 2]
        if np.any(z <= 0):
            raise ConfigError(f"pair '{self.face}': part of the bounding box is behind the "
                              "camera", key=f"pairs.{self.face}",
                              hint="move the rig farther from the box")
        d = self.depth_to_disparity(z)
        return int(math.floor(d.min())) - margin_px, int(math.ceil(d.max())) + margin_px

    def box_roi_px(self, margin_px: int = 2) -> tuple[int, int, int, int]:
        """(x, y, w, h) of the box's projection in the rectified left image, clipped."""
        uv, _ = self.rect_left.project(box_corners(self.box))
        x0 = max(0, int(math.floor(uv[:, 0].min())) - margin_px)
        y0 = max(0, int(math.floor(uv[:, 1].min())) - margin_px)
        x1 = min(self.left.width, int(math.ceil(uv[:, 0].max())) + margin_px + 1)
        y1 = min(self.left.height, int(math.ceil(uv[:, 1].max())) + margin_px + 1)
        return x0, y0, max(0, x1 - x0), max(0, y1 - y0)

    # ---------------------------------------------------------------- relief
    @property
    def face_normal(self) -> F64:
        return np.asarray(FACE_NORMALS[self.face], dtype=np.float64)

    @property
    def face_half_extent_m(self) -> float:
        return float(np.abs(self.face_normal) @ np.asarray(self.box.half_m))

    def points_to_height(self, points_m: NDArray[np.floating]) -> F32:
        """Relief height in [0, 1] of world points (..., 3): 1 on the face plane, 0 at the far
        side of the box; NaN where the point is NaN. Points outside the box are clipped."""
        return points_to_height(points_m, self.box, self.face)

    def disparity_to_height(self, disparity_px: NDArray[np.floating]) -> F32:
        """Relief height map of a rectified-left disparity map (NaN where invalid).

        Only the finite pixels are converted: on a silhouette that is a small part of the
        frame, so this costs a fraction of a full-frame back-projection."""
        d = np.asarray(disparity_px)
        out = np.full(d.shape, np.nan, dtype=np.float32)
        ys, xs = np.nonzero(np.isfinite(d))
        if ys.size == 0:
            return out
        z = self.disparity_to_depth(d[ys, xs])
        uv = np.stack([xs, ys], axis=-1).astype(np.float64)
        out[ys, xs] = self.points_to_height(self.rect_left.backproject(uv, z))
        return out

    def height_to_depth(self, height01: NDArray[np.floating]) -> F64:
        """Rectified-left camera depth (m) of a relief height map in this pair's image."""
        h, w = height01.shape
        cam = self.rect_left
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays_c = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T  # z = 1
        n = self.face_normal
        e = self.face_half_extent_m
        plane_d = float(n @ np.asarray(self.box.centre_m)) + (2 * np.asarray(height01) - 1) * e
        # point = C + z * (R^T ray_c): n.(C + z R^T ray) = plane_d
        n_c = cam.R @ n
        denom = rays_c @ n_c
        with np.errstate(divide="ignore", invalid="ignore"):
            return (plane_d - float(n @ cam.centre_m)) / denom


def points_to_height(points_m: NDArray[np.floating], box: BoxConfig, face: str) -> F32:
    """Relief height in [0, 1] of world points for ``face`` of ``box`` (see StereoRig)."""
    return height_along(points_m, box, FACE_NORMALS[face])


def height_along(points_m: NDArray[np.floating], box: BoxConfig,
                 normal: tuple[float, float, float] | NDArray[np.floating]) -> F32:
    """(dot(X - c, n) + e) / (2 e), clipped to [0, 1], for an axis-aligned outward ``normal``
    of the box with half-extent e along it; NaN points stay NaN."""
    n = np.asarray(normal, dtype=np.float64)
    e = float(np.abs(n) @ np.asarray(box.half_m))
    s = (np.asarray(points_m, dtype=np.float64) - np.asarray(box.centre_m)) @ n
    with np.errstate(invalid="ignore"):
        return np.clip((s + e) / (2 * e), 0.0, 1.0).astype(np.float32)


def scene_rigs(scene: SceneConfig, *, size: tuple[int, int] | None = None) -> list[StereoRig]:
    """Every pair's rig, in scene order."""
    return [StereoRig.from_pair(p, scene, size=size) for p in scene.pairs]
