"""Analytic ray intersections for the synthetic ground-truth renderer.

The synthetic scene is a union of capsules and ellipsoids; the renderer casts one ray per
pixel centre (only inside each primitive's projected bounding rectangle) and keeps the
nearest hit, so depth, surface points and silhouettes are exact rather than rasterised.
Every function here is vectorised over rays: origins ``o`` are (3,) or (N, 3), directions
``d`` (N, 3) or (3,) and need not be unit length; the result is the ray parameter ``t``
(N,) of the first hit with ``t > t_min`` (the hit point is ``o + t d``), ``+inf`` on a miss.
Origins are assumed outside the solid (a ray starting inside reports no hit).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def _dot(a: F64, b: F64) -> F64:
    return np.einsum("...i,...i->...", a, b)


def ray_sphere(o: F64, d: F64, centre_m: F64, radius_m: float, t_min: float = 1e-9) -> F64:
    """First hit of rays with a sphere; (N,) ray parameters, ``inf`` on a miss."""
    oc = o - centre_m
    a = _dot(d, d)
    b = _dot(d, oc)
    c = _dot(oc, oc) - radius_m * radius_m
    h = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(h)) / a
    hit = (h >= 0) & (t > t_min)
    return np.where(hit, t, np.inf)


def ray_capsule(o: F64, d: F64, a_m: F64, b_m: F64, radius_m: float,
                t_min: float = 1e-9) -> F64:
    """First hit of rays with the capsule of radius ``radius_m`` around segment a-b.

    A capsule is the union of a finite cylinder and two end spheres; for a ray from outside
    the first hit of a union is the nearest of the parts' first hits, and the cylinder's
    flat ends lie inside the spheres, so only its side is tested.
    """
    ba = b_m - a_m
    oa = o - a_m
    baba = float(ba @ ba)
    if baba < 1e-18:
        return ray_sphere(o, d, a_m, radius_m, t_min)
    bard = d @ ba
    baoa = oa @ ba
    rdrd = _dot(d, d)
    rdoa = _dot(d, oa)
    oaoa = _dot(oa, oa)
    qa = baba * rdrd - bard * bard
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa * baoa - radius_m * radius_m * baba
    h = qb * qb - qa * qc
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-qb - np.sqrt(h)) / qa
        y = baoa + t * bard
        side = (h >= 0) & (qa > 1e-18 * baba) & (t > t_min) & (y >= 0) & (y <= baba)
    t_side = np.where(side, t, np.inf)
    t_a = ray_sphere(o, d, a_m, radius_m, t_min)
    t_b = ray_sphere(o, d, b_m, radius_m, t_min)
    return np.minimum(t_side, np.minimum(t_a, t_b))


def ray_ellipsoid(o: F64, d: F64, centre_m: F64, axes: F64, radii_m: F64,
                  t_min: float = 1e-9) -> F64:
    """First hit of rays with an ellipsoid.

    ``axes`` (3, 3) holds the ellipsoid's local axes as columns (world <- local rotation),
    ``radii_m`` (3,) its semi-axes along them. The ray is mapped to the unit sphere's
    frame, where the ray parameter is unchanged.
    """
    o_l = ((o - centre_m) @ axes) / radii_m
    d_l = (d @ axes) / radii_m
    return ray_sphere(o_l, d_l, np.zeros(3), 1.0, t_min)


def capsule_normal(p_m: F64, a_m: F64, b_m: F64) -> F64:
    """Outward unit normals (N, 3) of a capsule at surface points ``p_m`` (N, 3)."""
    ba = b_m - a_m
    baba = float(ba @ ba)
    s = np.clip(((p_m - a_m) @ ba) / baba, 0.0, 1.0) if baba > 1e-18 else np.zeros(len(p_m))
    n = p_m - (a_m + s[:, None] * ba)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def ellipsoid_normal(p_m: F64, centre_m: F64, axes: F64, radii_m: F64) -> F64:
    """Outward unit normals (N, 3) of an ellipsoid at surface points ``p_m`` (N, 3)."""
    n_local = ((p_m - centre_m) @ axes) / (radii_m * radii_m)
    n = n_local @ axes.T
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
