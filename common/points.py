"""Relief height -> world points: the one conversion every consumer of a pair-frame uses.

A pair streams a relief height map in its rectified left camera's pixels
(``common.protocol.codecs``:
height01 = 1 on the box face nearest the camera, 0 at the far side, NaN unknown). The point
a pixel shows is where that pixel's ray meets the plane at its height, parallel to the face
(n . X = n . c + (2 h - 1) e, with n the face's outward normal, c the box centre and e the
box's half extent along n). :func:`relief_depth_m` gives the camera depth z of that point,
:func:`lift_heights` the world point; :func:`pair_points` turns a whole decoded frame into a
colored cloud (silhouette pixels with a known height only). The exporters (``common.export``),
the live Foxglove view and the renderer's orthographic resampling all call these, so the
geometry of a take is written once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.scene import FACE_NORMALS, BoxConfig

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PairPoints:
    """One pair-frame's points: ``points_m`` (N, 3) float32 world metres, ``colors_rgb``
    (N, 3) uint8, ``pixels`` (N, 2) int32 (x, y) in the camera image and ``depth_m`` (N,)
    float32 camera z, for the silhouette pixels with a known height, in row-major order."""

    face: str
    points_m: NDArray[np.float32]
    colors_rgb: NDArray[np.uint8]
    pixels: NDArray[np.int32]
    depth_m: NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.points_m.shape[0])


def _rays(camera: PinholeCamera, xs: NDArray[np.integer] | NDArray[np.floating],
          ys: NDArray[np.integer] | NDArray[np.floating]) -> F64:
    """World directions (N, 3) of pixel rays, scaled so the camera-z component is 1."""
    pix = np.stack([np.asarray(xs, np.float64), np.asarray(ys, np.float64),
                    np.ones(np.shape(xs))], axis=-1)
    return pix @ np.linalg.inv(camera.K).T @ camera.R


def relief_depth_m(camera: PinholeCamera, xs: NDArray[np.integer] | NDArray[np.floating],
                   ys: NDArray[np.integer] | NDArray[np.floating],
                   height01: NDArray[np.floating], box: BoxConfig,
                   normal: NDArray[np.floating] | tuple[float, float, float]) -> F64:
    """Camera depth z (m, (N,)) of pixels (``xs``, ``ys``: (N,) px) at relief heights
    ``height01`` ((N,), [0, 1]) along the box face with outward ``normal``; NaN where the
    height is NaN or the ray runs parallel to the face."""
    n = np.asarray(normal, np.float64)
    e = float(np.abs(n) @ np.asarray(box.half_m, np.float64))
    plane_d = float(n @ np.asarray(box.centre_m, np.float64)) \
        + (2.0 * np.asarray(height01, np.float64) - 1.0) * e
    denom = _rays(camera, xs, ys) @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (plane_d - float(n @ camera.centre_m)) / denom
    return np.where(np.isfinite(z) & (np.abs(denom) > 1e-9), z, np.nan)


def lift_heights(camera: PinholeCamera, xs: NDArray[np.integer] | NDArray[np.floating],
                 ys: NDArray[np.integer] | NDArray[np.floating],
                 height01: NDArray[np.floating], box: BoxConfig,
                 normal: NDArray[np.floating] | tuple[float, float, float]) -> tuple[F64, F64]:
    """World points (N, 3) and camera depths (N,) of pixels at relief heights (see
    :func:`relief_depth_m`); rows are NaN where the depth is."""
    z = relief_depth_m(camera, xs, ys, height01, box, normal)
    return camera.centre_m + z[:, None] * _rays(camera, xs, ys), z


def pair_points(camera: PinholeCamera, bgr: NDArray[np.uint8], mask: NDArray[np.bool_],
                height01: NDArray[np.floating], box: BoxConfig, face: str, *,
                step: int = 1) -> PairPoints:
    """The colored world points of one decoded pair-frame.

    camera: the pair's rectified left camera (W x H); bgr (H, W, 3) uint8; mask (H, W) bool
    silhouette; height01 (H, W) float in [0, 1], NaN unknown; face: the pair's box face.
    ``step`` > 1 keeps every step-th pixel in x and y (a lighter cloud)."""
    if face not in FACE_NORMALS:
        raise ConfigError(f"unknown face '{face}'", hint=f"use one of {', '.join(FACE_NORMALS)}")
    shape = (camera.height, camera.width)
    for name, arr in (("bgr", bgr), ("mask", mask), ("height01", height01)):
        if tuple(arr.shape[:2]) != shape:
            raise ConfigError(f"pair '{face}': {name} is {arr.shape[1]}x{arr.shape[0]} px, the "
                              f"camera is {camera.width}x{camera.height}")
    h = np.asarray(height01)
    ok = np.asarray(mask, bool) & np.isfinite(h)
    if step > 1:
        keep = np.zeros_like(ok)
        keep[::step, ::step] = True
        ok &= keep
    ys, xs = np.nonzero(ok)
    pts, z = lift_heights(camera, xs, ys, h[ys, xs], box, FACE_NORMALS[face])
    good = np.isfinite(z) & (z > 0)
    xs, ys = xs[good], ys[good]
    return PairPoints(face=face, points_m=pts[good].astype(np.float32),
                      colors_rgb=np.ascontiguousarray(bgr[ys, xs][:, ::-1]),
                      pixels=np.stack([xs, ys], axis=-1).astype(np.int32),
                      depth_m=z[good].astype(np.float32))


def depth_image_mm(points: PairPoints, width: int, height: int) -> NDArray[np.uint16]:
    """(H, W) uint16 camera depth in millimetres (0 = no point), the Kinect / Open3D
    convention (depth_scale 1000) that the mkv and mcap exports and the live view share."""
    out = np.zeros((height, width), np.uint16)
    mm = np.rint(points.depth_m.astype(np.float64) * 1000.0)
    ok = (mm >= 1) & (mm <= 65535)
    out[points.pixels[ok, 1], points.pixels[ok, 0]] = mm[ok].astype(np.uint16)
    return out
