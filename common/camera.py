"""Pinhole camera model shared by the rig geometry, the synthetic scene and the renderer.

Conventions (OpenCV): world units are metres; world y is *up*; a camera maps a world
point X to camera coordinates ``Xc = R @ X + t`` with x right, y down, z forward (depth);
pixels are ``K @ Xc / Xc.z`` with pixel centres at integer coordinates. ``dist`` is
OpenCV's (k1, k2, p1, p2, k3) and is applied only where stated (``project`` ignores it;
synthetic cameras and rectified cameras have none).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def look_at(eye_m: NDArray[np.floating], target_m: NDArray[np.floating],
            up: NDArray[np.floating] | None = None) -> tuple[F64, F64]:
    """(R, t) of a camera at ``eye_m`` looking at ``target_m``; image y points down the world up.

    Looking straight up or down (forward parallel to up) uses world -z as the image 'up'.
    """
    eye = np.asarray(eye_m, dtype=np.float64)
    fwd = np.asarray(target_m, dtype=np.float64) - eye
    fwd /= np.linalg.norm(fwd)
    up_v = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    if abs(float(np.dot(fwd, up_v))) > 0.999:
        up_v = np.array([0.0, 0.0, -1.0])
    right = np.cross(fwd, up_v)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    t = -R @ eye
    return R, t


@dataclass(frozen=True)
class PinholeCamera:
    """One camera: intrinsics ``K`` (3x3, px), distortion, pose ``R`` (3x3), ``t`` (3, m)."""

    K: F64
    R: F64
    t: F64
    width: int
    height: int
    dist: F64 = field(default_factory=lambda: np.zeros(5))

    @classmethod
    def looking_at(cls, eye_m: NDArray[np.floating], target_m: NDArray[np.floating],
                   width: int, height: int, fov_deg: float) -> PinholeCamera:
        """A distortion-free camera with horizontal field of view ``fov_deg``."""
        f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
        K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
        R, t = look_at(eye_m, target_m)
        return cls(K=K, R=R, t=t, width=width, height=height)

    @property
    def centre_m(self) -> F64:
        """Camera centre in world coordinates (m)."""
        return -self.R.T @ self.t

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    def to_camera(self, X_m: NDArray[np.floating]) -> F64:
        """World points (..., 3) -> camera coordinates (..., 3)."""
        return np.asarray(X_m, dtype=np.float64) @ self.R.T + self.t

    def project(self, X_m: NDArray[np.floating]) -> tuple[F64, F64]:
        """World points (..., 3) -> (pixels (..., 2), depth z (...,) in m); no distortion."""
        Xc = self.to_camera(X_m)
        z = Xc[..., 2]
        uvw = Xc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[..., :2] / uvw[..., 2:3]
        return uv, z

    def backproject(self, uv_px: NDArray[np.floating], z_m: NDArray[np.floating]) -> F64:
        """Pixels (..., 2) at camera depth z (...,) -> world points (..., 3)."""
        uv = np.asarray(uv_px, dtype=np.float64)
        z = np.asarray(z_m, dtype=np.float64)
        ones = np.ones(uv.shape[:-1] + (1,))
        rays = np.concatenate([uv, ones], axis=-1) @ np.linalg.inv(self.K).T
        Xc = rays * z[..., None]
        return (Xc - self.t) @ self.R

    def pixel_rays(self) -> F64:
        """Unit world-space ray directions for every pixel centre, shape (H, W, 3)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        pix = np.stack([u, v, np.ones_like(u)], axis=-1)
        d_cam = pix @ np.linalg.inv(self.K).T
        d_world = d_cam @ self.R
        return d_world / np.linalg.norm(d_world, axis=-1, keepdims=True)

    def to_dict(self) -> dict[str, object]:
        return {"K": self.K.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
                "dist": self.dist.tolist(), "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> PinholeCamera:
        return cls(K=np.asarray(d["K"], dtype=np.float64), R=np.asarray(d["R"], dtype=np.float64),
                   t=np.asarray(d["t"], dtype=np.float64).reshape(3),
                   width=int(d["width"]), height=int(d["height"]),  # type: ignore[call-overload]
                   dist=np.asarray(d.get("dist", np.zeros(5)), dtype=np.float64).reshape(-1))
