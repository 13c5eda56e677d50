"""Camera math of the relief renderer, pure numpy (no GL): what a view camera means on screen.

The OpenCV-style ``PinholeCamera`` becomes the 4x4 clip matrix the shaders use
(``gl_projection``, pixel-exact), is resampled for an internal render size
(``scaled_camera``), and the depth buffer it leaves turns back into camera z
(``depth_buffer_to_z``). Which faces look at the box from the viewer's side
(``facing_faces``) and each face's relief height as a plane function of world points
(``height_plane``) are the geometry the draw pass and the tight proxy share; ``orbit_camera``
places a view on a sphere around the box.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.scene import BoxConfig


def gl_projection(camera: PinholeCamera, near_m: float, far_m: float) -> NDArray[np.float64]:
    """4x4 world -> clip matrix reproducing ``camera``'s pixels exactly (pixel centres at
    integers, image row 0 at the top of the framebuffer after ``read_rgb``'s flip)."""
    w, h = camera.width, camera.height
    fx, fy, s = camera.K[0, 0], camera.K[1, 1], camera.K[0, 1]
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    a = (far_m + near_m) / (far_m - near_m)
    b = -2.0 * far_m * near_m / (far_m - near_m)
    P = np.array([[2 * fx / w, 2 * s / w, 2 * (cx + 0.5) / w - 1, 0],
                  [0, -2 * fy / h, 1 - 2 * (cy + 0.5) / h, 0],
                  [0, 0, a, b],
                  [0, 0, 1, 0]])
    Rt = np.eye(4)
    Rt[:3, :3] = camera.R
    Rt[:3, 3] = camera.t
    return P @ Rt


def scaled_camera(camera: PinholeCamera, width: int, height: int) -> PinholeCamera:
    """``camera`` with its image resampled to ``width`` x ``height`` px: the same rays through
    the same normalised image positions (pixel centres at integers, so the principal point
    moves by half a pixel's change in size)."""
    sx, sy = width / camera.width, height / camera.height
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return PinholeCamera(K=S @ camera.K, R=camera.R, t=camera.t, width=width, height=height,
                         dist=camera.dist)


def depth_buffer_to_z(depth01: NDArray[np.floating], near_m: float, far_m: float
                      ) -> NDArray[np.float64]:
    """Window depth in [0, 1] -> camera z (m); 1.0 (cleared) -> inf."""
    ndc = 2.0 * np.asarray(depth01, np.float64) - 1.0
    with np.errstate(divide="ignore"):
        z = 2.0 * far_m * near_m / ((far_m + near_m) - ndc * (far_m - near_m))
    return np.where(depth01 >= 1.0, np.inf, z)


def facing_faces(view_centre_m: NDArray[np.floating],
                 face_centres_m: Sequence[NDArray[np.floating]],
                 box_centre_m: NDArray[np.floating], min_facing: float) -> list[int]:
    """Indices of the face cameras (centres in m) that look at the box from the viewer's
    side: the cosine between their direction from the box centre and the viewer's is
    above ``min_facing``."""
    c = np.asarray(box_centre_m, np.float64)
    v = view_centre_m - c
    v /= max(np.linalg.norm(v), 1e-12)
    out = []
    for i, centre in enumerate(face_centres_m):
        d = centre - c
        d /= max(np.linalg.norm(d), 1e-12)
        if float(d @ v) > min_facing:
            out.append(i)
    return out


def height_plane(normal: NDArray[np.float64], half_extent_m: float,
                 box_centre_m: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """(hn, hb) with a world point X's relief height01 = hn . X + hb for the face with
    outward ``normal`` whose box has half size ``half_extent_m`` along it (1 on that face's
    plane, 0 on the opposite one)."""
    e = half_extent_m
    return normal / (2 * e), (e - float(box_centre_m @ normal)) / (2 * e)


def orbit_camera(box: BoxConfig, azimuth_deg: float, elevation_deg: float, distance_m: float,
                 width: int, height: int, fov_deg: float) -> PinholeCamera:
    """A view camera on a sphere around the box centre (azimuth 0 = +z side, 90 = +x)."""
    c = np.asarray(box.centre_m, np.float64)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    eye = c + distance_m * np.array([math.sin(az) * math.cos(el), math.sin(el),
                                     math.cos(az) * math.cos(el)])
    return PinholeCamera.looking_at(eye, c, width, height, fov_deg)
