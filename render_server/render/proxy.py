"""Tight proxy geometry for the relief renderer: the convex region that can hold the object.

Every view ray the renderer marches costs a texel fetch per face and step, so it pays to
march only where the object can be. A camera whose image contains the whole box sees the
object inside its silhouette's bounding box (the wire's *crop*), so the object lies inside
that crop's frustum, and no object point is higher (nearer that face) than the highest
relief height the face stores. Intersecting these half-spaces with the box gives a convex
polytope, usually a small fraction of the box on screen; the renderer draws its back faces
as the proxy and starts each ray at its bounding box. Everything here is conservative: a
constraint is only used where the shader's own inside test implies it, so the image is the
one the whole box would give, minus the empty rays. ``TightProxy`` keeps the current
polytope for the renderer and rebuilds it only when the shown faces or the marched set
change.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from numpy.typing import NDArray

from render_server.render.face import FaceTexture
from render_server.render.projection import height_plane

#: a half-space n . X <= d as a row (nx, ny, nz, d)
Planes = NDArray[np.float64]

#: nearest-texel lookup: pixel i covers u in [i - 0.5, i + 0.5); one more pixel for safety
CROP_MARGIN_PX = 1.5
#: relief heights are normalised to [0, 1] across the box; slack for float rounding
HEIGHT_MARGIN = 2e-3


@dataclass(frozen=True)
class FaceBounds:
    """What bounds one face's object: its silhouette's bounding box and highest relief.

    crop: (x, y, w, h) px of the silhouette's bounding box, None when the silhouette is
    empty. height_max: the largest stored height01 in it (1.0 when some depth is unknown:
    such texels leave the face's whole depth range open).
    """

    crop: tuple[int, int, int, int] | None
    height_max: float


def face_bounds(texel_heights: NDArray[np.float32], origin: tuple[int, int] = (0, 0)
                ) -> FaceBounds:
    """Bounds of a height texture region (``texel_heights`` as FaceTexture packs it:
    -1 outside the silhouette, 2 unknown); ``origin`` = (x, y) of the region's corner."""
    sil = texel_heights > -0.5
    rows = np.flatnonzero(sil.any(axis=1))
    if len(rows) == 0:
        return FaceBounds(crop=None, height_max=0.0)
    cols = np.flatnonzero(sil.any(axis=0))
    vals = texel_heights[sil]
    hmax = 1.0 if bool(np.any(vals > 1.5)) else float(vals.max())
    x0, y0 = origin
    return FaceBounds(crop=(x0 + int(cols[0]), y0 + int(rows[0]), int(cols[-1] - cols[0] + 1),
                            int(rows[-1] - rows[0] + 1)), height_max=hmax)


def box_planes(box_min: NDArray[np.floating], box_max: NDArray[np.floating]) -> Planes:
    """The six half-spaces of an axis-aligned box."""
    rows = []
    for a in range(3):
        n = np.zeros(3)
        n[a] = 1.0
        rows.append([*n, float(box_max[a])])
        rows.append([*(-n), -float(box_min[a])])
    return np.array(rows, np.float64)


def box_corners(box_min: NDArray[np.floating], box_max: NDArray[np.floating]
                ) -> NDArray[np.float64]:
    lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                     for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def face_planes(projection: NDArray[np.floating], size_px: tuple[int, int],
                bounds: FaceBounds, height_normal: NDArray[np.floating], height_offset: float,
                corners_m: NDArray[np.floating], use_height: bool) -> Planes | None:
    """Half-spaces a face imposes on the object inside the box with ``corners_m``.

    ``projection``: the face's 3x4 world -> texel matrix (FaceTexture.texel_projection),
    ``size_px``: its texture's (width, height).

    A crop edge is used only where the box does not reach past the image border beyond it
    (points outside the image are not constrained by this camera); the height slab
    (own height dot(X, hn) + hb <= height_max) only when the box is wholly in the image and
    ``use_height`` (the shader tests this face's heights). Returns None when the face
    proves the object empty (an empty silhouette of a camera that sees the whole box).
    """
    P = np.asarray(projection, np.float64)
    M, m = P[:, :3], P[:, 3]
    p = corners_m @ M.T + m
    if np.any(p[:, 2] <= 1e-9):
        return np.zeros((0, 4))
    uv = p[:, :2] / p[:, 2:3]
    lo_img = np.array([-0.5, -0.5])
    hi_img = np.array([size_px[0] - 0.5, size_px[1] - 0.5])
    inside_lo = uv.min(axis=0) >= lo_img
    inside_hi = uv.max(axis=0) <= hi_img
    whole = bool(np.all(inside_lo) and np.all(inside_hi))
    if bounds.crop is None:
        return None if whole else np.zeros((0, 4))
    x, y, w, h = bounds.crop
    lo = np.array([x, y], np.float64) - CROP_MARGIN_PX
    hi = np.array([x + w - 1, y + h - 1], np.float64) + CROP_MARGIN_PX
    rows = []
    for a in range(2):
        # u_a >= lo_a  <=>  (lo_a M_2 - M_a) . X <= m_a - lo_a m_2   (in front of the camera)
        if inside_lo[a]:
            rows.append([*(lo[a] * M[2] - M[a]), m[a] - lo[a] * m[2]])
        if inside_hi[a]:
            rows.append([*(M[a] - hi[a] * M[2]), hi[a] * m[2] - m[a]])
    if whole and use_height and bounds.height_max < 1.0:
        rows.append([*np.asarray(height_normal, np.float64),
                     bounds.height_max + HEIGHT_MARGIN - height_offset])
    return np.array(rows, np.float64).reshape(-1, 4)


def polytope_vertices(planes: Planes, eps: float = 1e-7) -> NDArray[np.float64]:
    """Vertices of the bounded convex polytope {X : n . X <= d for every row}; (0, 3) if
    empty. Brute force over plane triples (a few dozen planes: ~1 ms)."""
    k = len(planes)
    if k < 4:
        return np.zeros((0, 3))
    idx = np.array(list(combinations(range(k), 3)))
    A = planes[idx, :3]
    b = planes[idx, 3]
    det = np.linalg.det(A)
    ok = np.abs(det) > 1e-12
    if not np.any(ok):
        return np.zeros((0, 3))
    X = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    scale = 1.0 + np.abs(planes[:, 3]).max()
    feasible = np.all(X @ planes[:, :3].T <= planes[:, 3] + eps * scale, axis=1)
    X = X[feasible]
    if len(X) == 0:
        return X
    _, keep = np.unique(np.round(X / 1e-6).astype(np.int64), axis=0, return_index=True)
    return X[np.sort(keep)]


def polytope_vertices_qhull(planes: Planes, interior: NDArray[np.floating]
                            ) -> NDArray[np.float64] | None:
    """The same vertices through Qhull (scipy's HalfspaceIntersection): ~0.3 ms instead of
    ~5 ms for the ~30 planes of a 5-face proxy. Needs a point strictly inside the polytope
    (the previous frame's centre usually is); None when there is none or Qhull refuses, so
    the caller falls back to the brute force."""
    try:
        from scipy.spatial import (
            HalfspaceIntersection,
            QhullError,  # type: ignore[attr-defined]
        )
    except ImportError:  # pragma: no cover - scipy is a dependency
        return None
    x = np.asarray(interior, np.float64).reshape(3)
    slack = planes[:, 3] - planes[:, :3] @ x
    if not np.all(slack > 1e-9 * (1.0 + np.abs(planes[:, 3]).max())):
        return None
    try:
        hs = HalfspaceIntersection(np.c_[planes[:, :3], -planes[:, 3]], x)
    except (QhullError, ValueError):
        return None
    X = np.asarray(hs.intersections, np.float64)
    X = X[np.all(np.isfinite(X), axis=1)]
    _, keep = np.unique(np.round(X / 1e-6).astype(np.int64), axis=0, return_index=True)
    return X[np.sort(keep)]


def polytope_triangles(planes: Planes, eps: float = 1e-6,
                       interior: NDArray[np.floating] | None = None
                       ) -> tuple[NDArray[np.float32], Planes]:
    """The polytope's boundary as (T, 3, 3) float32 triangles, counter-clockwise seen from
    outside (the winding the renderer culls by), and the planes that carry a face (the
    others are redundant); no triangles when the polytope is empty or flat. ``interior``:
    a point believed inside, which lets Qhull find the vertices quickly."""
    none = (np.zeros((0, 3, 3), np.float32), np.zeros((0, 4)))
    V = polytope_vertices_qhull(planes, interior) if interior is not None else None
    if V is None:
        V = polytope_vertices(planes)
    if len(V) < 4:
        return none
    extent = float(np.ptp(V, axis=0).max())
    if extent <= 1e-9:
        return none
    tris = []
    used = []
    dist = V @ planes[:, :3].T - planes[:, 3]
    seen: set[tuple[int, ...]] = set()
    for j in range(len(planes)):
        n = planes[j, :3]
        on = np.flatnonzero(np.abs(dist[:, j]) <= eps * (1.0 + np.abs(planes[j, 3])) + 1e-9)
        key = tuple(on.tolist())
        if len(on) < 3 or key in seen:  # coincident planes share a face: draw it once
            continue
        seen.add(key)
        used.append(j)
        P = V[on]
        c = P.mean(axis=0)
        nn = n / np.linalg.norm(n)
        u = P[0] - c
        if np.linalg.norm(u) < 1e-12:
            u = P[1] - c
        u /= np.linalg.norm(u)
        v = np.cross(nn, u)
        ang = np.arctan2((P - c) @ v, (P - c) @ u)
        ring = P[np.argsort(ang)]     # counter-clockwise about the outward normal
        for i in range(1, len(ring) - 1):
            tris.append([ring[0], ring[i], ring[i + 1]])
    return np.array(tris, np.float32).reshape(-1, 3, 3), planes[used]


class TightProxy:
    """The tight proxy of the faces on show inside the box ``box_min``-``box_max`` (m).

    ``refresh`` rebuilds it when the shown faces (by identity) or the marched set changed
    since the last call; the polytope's centre seeds the next build's Qhull, since the next
    frame's proxy is nearly the same body. ``box_planes`` is the whole box, the reference
    proxy.
    """

    #: slack around the polytope's bounding box, where the shader starts its rays (m)
    BOUNDS_PAD_M = 1e-4

    def __init__(self, box_min: NDArray[np.float64], box_max: NDArray[np.float64]) -> None:
        self.box_min = box_min
        self.box_max = box_max
        self.box_planes = box_planes(box_min, box_max)
        self._corners = box_corners(box_min, box_max)
        #: the current polytope: triangle count, the planes carrying its faces, its bounds
        self.n_triangles = 0
        self.planes: Planes = np.zeros((0, 4))
        self.lo = box_min
        self.hi = box_max
        self._key: tuple[object, ...] | None = None
        self._centre: NDArray[np.float64] | None = None

    def triangles(self, shown: Sequence[tuple[FaceTexture, FaceBounds | None]],
                  active: Sequence[int], carve_inactive: bool, box_centre_m: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float32], Planes]:
        """(T, 3, 3) world triangles of the tight proxy for the ``shown`` (face, bounds)
        with the ``active`` ones marched (outward CCW; empty when the faces prove there is
        no object) and its (P, 4) face planes n . X <= d. A face that is not marched cuts
        the box only with ``carve_inactive``; ``box_centre_m`` is the box the faces' relief
        heights are measured in."""
        planes = [self.box_planes]
        for i, (f, bounds) in enumerate(shown):
            marched = i in active
            if bounds is None or not (marched or carve_inactive):
                continue
            hn, hb = height_plane(f.normal, f.half_extent_m, box_centre_m)
            rows = face_planes(f.texel_projection, (f.camera.width, f.camera.height), bounds,
                               hn, hb, self._corners, use_height=marched)
            if rows is None:
                return np.zeros((0, 3, 3), np.float32), np.zeros((0, 4))
            planes.append(rows)
        tris, used = polytope_triangles(np.concatenate(planes, axis=0), interior=self._centre)
        self._centre = tris.reshape(-1, 3).mean(axis=0) if len(tris) else None
        return tris, used

    def refresh(self, shown: Sequence[tuple[FaceTexture, FaceBounds | None]],
                active: Sequence[int], carve_inactive: bool, box_centre_m: NDArray[np.float64]
                ) -> NDArray[np.float32] | None:
        """The new triangles when the proxy had to be rebuilt and is not empty, else None
        (unchanged, or empty: ``n_triangles`` is 0 then)."""
        key = (tuple(id(f) for f, _ in shown), tuple(active))
        if key == self._key:
            return None
        self._key = key
        tris, self.planes = self.triangles(shown, active, carve_inactive, box_centre_m)
        self.n_triangles = len(tris)
        if len(tris) == 0:
            return None
        flat = tris.reshape(-1, 3).astype(np.float64)
        self.lo = np.maximum(flat.min(axis=0) - self.BOUNDS_PAD_M, self.box_min)
        self.hi = np.minimum(flat.max(axis=0) + self.BOUNDS_PAD_M, self.box_max)
        return tris

    def invalidate(self) -> None:
        """Rebuild at the next ``refresh`` (a face's texture or bounds changed)."""
        self._key = None

    def forget(self) -> None:
        """Start over: no current polytope and no Qhull seed (the faces were forgotten)."""
        self._key = None
        self._centre = None
