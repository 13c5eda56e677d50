"""Relief textures: what one camera pair hands the renderer for one face of the bounding box.

A ``FaceTexture`` is the rectified left image of a pair (color + silhouette) plus its relief
height map *in that camera's pixels* (perspective, not resampled): height01 = 1 on the face
plane nearest the camera, 0 at the opposite face of the box, NaN where depth is unknown. The
renderer marches every view ray in each camera's frustum (a world point X lies behind the
surface seen by camera f when its own height is below the height stored at its projection),
so no CPU resampling is needed; ``texel_heights`` packs silhouette and unknown depth into the
one float texture the shader reads. ``face_from_decoded`` builds the face of a frame as the
wire decodes it (the server's path), ``face_from_points`` / ``face_from_depth`` one from
ground-truth renders or estimated depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.geometry import height_along
from common.points import lift_heights
from common.scene import FACE_NORMALS, BoxConfig

if TYPE_CHECKING:
    from common.protocol.codecs import DecodedFrame

#: outward normal of every box face the renderer accepts (the scene's five plus the floor side)
RELIEF_FACE_NORMALS: dict[str, tuple[float, float, float]] = {
    **FACE_NORMALS, "bottom": (0.0, -1.0, 0.0)}

#: texel value: outside the silhouette (every point is free space)
HEIGHT_EMPTY = -1.0
#: texel value: inside the silhouette but no depth (the camera does not constrain the point)
HEIGHT_UNKNOWN = 2.0


@dataclass(frozen=True)
class FaceTexture:
    """One face's relief texture.

    camera: rectified left camera of the pair (no distortion), ``width`` x ``height`` px.
    color: (H, W, 3) uint8 BGR. alpha: (H, W) bool or uint8 (nonzero = object).
    height01: (H, W) float32 in [0, 1], NaN invalid (see module docstring).
    face: one of ``RELIEF_FACE_NORMALS``; box: the scene's bounding box.
    """

    camera: PinholeCamera
    color: NDArray[np.uint8]
    alpha: NDArray[np.bool_] | NDArray[np.uint8]
    height01: NDArray[np.float32]
    face: str
    box: BoxConfig
    #: (x, y, w, h) outside which the face is known to be empty (the silhouette's bounding
    #: box, as the wire carries it); None = the whole image. Lets uploads touch only it.
    crop: tuple[int, int, int, int] | None = None
    #: 3x4 world -> texel matrix (homogeneous) when the texture is not in ``camera``'s
    #: pixels: an orthographic height field (``orthographic_face``) has its last row
    #: (0, 0, 0, 1). None = the camera's own projection K [R | t].
    projection: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        h, w = self.camera.height, self.camera.width
        if self.face not in RELIEF_FACE_NORMALS:
            raise ConfigError(f"unknown face '{self.face}'",
                              hint=f"use one of {', '.join(RELIEF_FACE_NORMALS)}")
        checks = (("color", self.color, (h, w, 3), np.uint8),
                  ("alpha", self.alpha, (h, w), None),
                  ("height01", self.height01, (h, w), np.float32))
        for name, arr, shape, dtype in checks:
            if tuple(arr.shape) != shape:
                raise ConfigError(f"face '{self.face}': {name} has shape {tuple(arr.shape)}, "
                                  f"expected {shape} (camera {w}x{h})")
            if dtype is not None and arr.dtype != dtype:
                raise ConfigError(f"face '{self.face}': {name} is {arr.dtype}, expected "
                                  f"{np.dtype(dtype).name}")

    @property
    def texel_projection(self) -> NDArray[np.float64]:
        """3x4 matrix P with texel (u, v) = (P X)[:2] / (P X)[2] for world points X."""
        if self.projection is not None:
            return np.asarray(self.projection, np.float64)
        cam = self.camera
        return cam.K @ np.concatenate([cam.R, cam.t.reshape(3, 1)], axis=1)

    @property
    def normal(self) -> NDArray[np.float64]:
        return np.asarray(RELIEF_FACE_NORMALS[self.face], dtype=np.float64)

    @property
    def half_extent_m(self) -> float:
        """e: half the box size along the face normal (m)."""
        return float(np.abs(self.normal) @ np.asarray(self.box.size_m)) / 2

    @property
    def crop_texels(self) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """(BGRA color, heights) texels of the crop (the whole image without one), computed
        once: the server builds faces on its decode threads, so this CPU work happens there
        and the GL thread only copies the result into the texture. (Not a cached_property:
        before Python 3.12 that takes one lock for all instances and would serialise the
        decode threads.)"""
        cached = self.__dict__.get("_crop_texels")
        if cached is None:
            cached = (self.texel_color(self.crop), self.texel_heights(self.crop))
            object.__setattr__(self, "_crop_texels", cached)
        return cached  # type: ignore[no-any-return]

    def texel_heights(self, region: tuple[int, int, int, int] | None = None
                      ) -> NDArray[np.float32]:
        """Height texture: height01 in the silhouette, ``HEIGHT_UNKNOWN`` where it is NaN
        there, ``HEIGHT_EMPTY`` outside the silhouette (of ``region`` (x, y, w, h) only)."""
        ys, xs = _region_slices(region)
        sil = np.asarray(self.alpha)[ys, xs] != 0
        h = np.asarray(self.height01, dtype=np.float32)[ys, xs]
        out = np.full(h.shape, HEIGHT_EMPTY, np.float32)
        np.copyto(out, h, where=sil)
        np.copyto(out, np.float32(HEIGHT_UNKNOWN), where=sil & ~np.isfinite(h))
        return out

    def texel_color(self, region: tuple[int, int, int, int] | None = None
                     ) -> NDArray[np.uint8]:
        """(H, W, 4) BGRA with the color premultiplied by the silhouette, so bilinear
        filtering never pulls blue screen into the object's edge (of ``region`` only)."""
        ys, xs = _region_slices(region)
        sil8 = (np.asarray(self.alpha)[ys, xs] != 0).view(np.uint8)
        color = np.ascontiguousarray(self.color[ys, xs])
        if color.size == 0:
            return np.zeros(color.shape[:2] + (4,), np.uint8)
        bgra = cv2.cvtColor(color, cv2.COLOR_BGR2BGRA)   # alpha 255 everywhere ...
        out = np.zeros_like(bgra)                          # ... and 0 outside the silhouette
        cv2.copyTo(bgra, sil8, out)
        return out


def _region_slices(region: tuple[int, int, int, int] | None) -> tuple[slice, slice]:
    if region is None:
        return slice(None), slice(None)
    x, y, w, h = region
    return slice(y, y + h), slice(x, x + w)


def union_rect(a: tuple[int, int, int, int] | None, b: tuple[int, int, int, int] | None
               ) -> tuple[int, int, int, int] | None:
    """Smallest (x, y, w, h) covering both; empty rects (w or h 0) are ignored."""
    rects = [r for r in (a, b) if r is not None and r[2] > 0 and r[3] > 0]
    if not rects:
        return None
    x0 = min(r[0] for r in rects)
    y0 = min(r[1] for r in rects)
    x1 = max(r[0] + r[2] for r in rects)
    y1 = max(r[1] + r[3] for r in rects)
    return (x0, y0, x1 - x0, y1 - y0)


def height_of_points(points_m: NDArray[np.floating], box: BoxConfig,
                     face: str) -> NDArray[np.float32]:
    """Relief height (dot(X - c, n) + e) / (2 e) of world points (..., 3); NaN stays NaN.
    The rig geometry's formula, also for the 'bottom' face no camera pair looks at."""
    return height_along(points_m, box, RELIEF_FACE_NORMALS[face])


def face_from_decoded(camera: PinholeCamera, frame: DecodedFrame, face: str, box: BoxConfig
                      ) -> FaceTexture:
    """The face of one pair-frame as the wire decodes it (``FramePacket.decode``): color,
    mask and relief height as they are (height cast to float32, without a copy when it is),
    and the frame's crop, so uploads touch only the silhouette's box. ``camera``: the pair's
    rectified left camera at the frame's size."""
    return FaceTexture(camera=camera, color=frame.bgr, alpha=frame.mask,
                       height01=frame.height01.astype(np.float32, copy=False), face=face,
                       box=box, crop=frame.crop)


def face_from_points(camera: PinholeCamera, color: NDArray[np.uint8],
                     silhouette: NDArray[np.bool_], points_m: NDArray[np.floating],
                     face: str, box: BoxConfig) -> FaceTexture:
    """A face from a render with per-pixel world points (H, W, 3; NaN where empty)."""
    sil = np.asarray(silhouette, dtype=bool)
    h = height_of_points(points_m, box, face)
    h[~sil] = np.nan
    return FaceTexture(camera=camera, color=color, alpha=sil, height01=h, face=face, box=box)


def face_from_depth(camera: PinholeCamera, color: NDArray[np.uint8],
                    silhouette: NDArray[np.bool_], depth_m: NDArray[np.floating],
                    face: str, box: BoxConfig) -> FaceTexture:
    """A face from a camera-z depth map (m, NaN invalid) of ``camera``."""
    hh, ww = depth_m.shape
    u, v = np.meshgrid(np.arange(ww, dtype=np.float64), np.arange(hh, dtype=np.float64))
    pts = camera.backproject(np.stack([u, v], axis=-1), np.asarray(depth_m, np.float64))
    return face_from_points(camera, color, silhouette, pts, face, box)


def orthographic_face(face: FaceTexture) -> FaceTexture:
    """The same relief resampled to an orthographic height field over the box face.

    The classic relief-texture form (Oliveira et al. 2000): texels on a regular grid of the
    face plane (the camera's size, square texels covering the face), height along the face
    normal. Every silhouette pixel is lifted to its 3D point (camera ray meets its height
    plane) and splatted to the nearest texel, the highest (the one the face direction sees)
    winning; one-texel holes left by oblique surfaces are closed from their neighbours.
    The camera stays for view-dependent blending. Costs a few ms per face on the CPU.
    """
    import cv2

    cam, n = face.camera, face.normal
    w, h = cam.width, cam.height
    c = np.asarray(face.box.centre_m, np.float64)
    size = np.asarray(face.box.size_m, np.float64)
    # texel axes: the camera's image axes flattened onto the face plane
    ax_u = cam.R[0] - (cam.R[0] @ n) * n
    ax_u /= np.linalg.norm(ax_u)
    ax_v = np.cross(n, ax_u)
    if ax_v @ cam.R[1] < 0:
        ax_v = -ax_v
    ext_u = float(np.abs(ax_u) @ size)
    ext_v = float(np.abs(ax_v) @ size)
    s = max(ext_u / w, ext_v / h)
    P = np.zeros((3, 4))
    P[0, :3], P[0, 3] = ax_u / s, (w - 1) / 2 - (c @ ax_u) / s
    P[1, :3], P[1, 3] = ax_v / s, (h - 1) / 2 - (c @ ax_v) / s
    P[2, 3] = 1.0

    sil = np.asarray(face.alpha) != 0
    hgt = np.asarray(face.height01, np.float32)
    ok = sil & np.isfinite(hgt)
    ys, xs = np.nonzero(ok)
    hv = hgt[ys, xs].astype(np.float64)
    X, t = lift_heights(cam, xs, ys, hv, face.box, n)   # each pixel's ray meets its height
    uo = np.floor(X @ P[0, :3] + P[0, 3] + 0.5).astype(np.int64)
    vo = np.floor(X @ P[1, :3] + P[1, 3] + 0.5).astype(np.int64)
    keep = np.isfinite(t) & (uo >= 0) & (vo >= 0) & (uo < w) & (vo < h)
    uo, vo, hv, ys, xs = uo[keep], vo[keep], hv[keep], ys[keep], xs[keep]
    order = np.argsort(hv, kind="stable")       # ascending: the highest is written last
    uo, vo, hv, ys, xs = uo[order], vo[order], hv[order], ys[order], xs[order]
    out_h = np.full((h, w), -1.0, np.float32)
    out_c = np.zeros((h, w, 3), np.uint8)
    out_h[vo, uo] = hv
    out_c[vo, uo] = face.color[ys, xs]
    hit = out_h >= 0
    kernel = np.ones((3, 3), np.uint8)
    filled = cv2.morphologyEx(hit.astype(np.uint8), cv2.MORPH_CLOSE, kernel).astype(bool)
    holes = filled & ~hit
    if holes.any():
        out_h[holes] = cv2.dilate(out_h, kernel)[holes]
        grown = cv2.dilate(out_c, kernel)
        out_c[holes] = grown[holes]
    # unknown depth inside the camera's silhouette has no place on the grid: it is dropped
    height01 = np.where(filled, out_h, np.nan).astype(np.float32)
    crop = None
    if filled.any():
        x0, y0, cw, ch = cv2.boundingRect(filled.astype(np.uint8))
        crop = (int(x0), int(y0), int(cw), int(ch))
    return FaceTexture(camera=cam, color=out_c, alpha=filled, height01=height01,
                       face=face.face, box=face.box, crop=crop if crop else (0, 0, 0, 0),
                       projection=P)
