"""Analytic ray intersections against brute-force marching along the ray."""

from __future__ import annotations

import numpy as np
import pytest

from common.synthetic.figure import rot_x, rot_y
from common.synthetic.raycast import (
    capsule_normal,
    ellipsoid_normal,
    ray_capsule,
    ray_ellipsoid,
    ray_sphere,
)


def _march(inside, o, d, t_max=10.0, n=20001):
    """First t on a fine grid where ``inside`` holds (brute-force reference)."""
    ts = np.linspace(0, t_max, n)
    out = np.full(len(d), np.inf)
    for i in range(len(d)):
        p = o + ts[:, None] * d[i]
        hit = np.nonzero(inside(p))[0]
        if len(hit):
            out[i] = ts[hit[0]]
    return out, ts[1] - ts[0]


def _rays(rng, n=300):
    o = np.array([0.1, -0.2, -4.0])
    target = rng.uniform(-1.0, 1.0, size=(n, 3)) * [0.8, 1.2, 0.5]
    d = target - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.5, 2.0, (n, 1))


def test_capsule_matches_marching():
    rng = np.random.default_rng(1)
    a, b, r = np.array([-0.3, -0.6, 0.1]), np.array([0.2, 0.7, -0.2]), 0.25
    o, d = _rays(rng)

    def inside(p):
        ba = b - a
        s = np.clip((p - a) @ ba / (ba @ ba), 0, 1)
        return np.linalg.norm(p - (a + s[:, None] * ba), axis=1) <= r

    t = ray_capsule(o, d, a, b, r)
    ref, step = _march(inside, o, d)
    hits = np.isfinite(ref)
    assert 50 < hits.sum() < len(d) - 50          # both hits and misses are exercised
    assert np.array_equal(np.isfinite(t), hits) or np.sum(np.isfinite(t) != hits) <= 2
    both = hits & np.isfinite(t)
    # the grid step is in t units; speeds differ per ray
    assert np.all(np.abs(t[both] - ref[both]) <= step * 1.01)


def test_ellipsoid_matches_marching_and_sphere():
    rng = np.random.default_rng(2)
    axes = rot_y(0.7) @ rot_x(-0.4)
    c, radii = np.array([0.05, 0.1, 0.0]), np.array([0.6, 0.9, 0.3])
    o, d = _rays(rng)

    def inside(p):
        q = ((p - c) @ axes) / radii
        return (q * q).sum(axis=1) <= 1.0

    t = ray_ellipsoid(o, d, c, axes, radii)
    ref, step = _march(inside, o, d)
    hits = np.isfinite(ref)
    assert 50 < hits.sum() < len(d) - 50
    both = hits & np.isfinite(t)
    assert np.sum(np.isfinite(t) != hits) <= 2
    assert np.all(np.abs(t[both] - ref[both]) <= step * 1.01)
    # an ellipsoid with equal radii is a sphere
    np.testing.assert_allclose(ray_ellipsoid(o, d, c, axes, np.full(3, 0.5)),
                               ray_sphere(o, d, c, 0.5), rtol=1e-12)


def test_miss_behind_and_degenerate():
    o = np.zeros(3)
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    # sphere in front along +z only
    t = ray_sphere(o, d, np.array([0.0, 0.0, 5.0]), 1.0)
    assert np.isinf(t[0]) and t[1] == pytest.approx(4.0) and np.isinf(t[2])
    # zero-length capsule is a sphere; a ray along a capsule's axis hits the near cap
    t = ray_capsule(o, d, np.array([0, 0, 5.0]), np.array([0, 0, 5.0]), 1.0)
    assert t[1] == pytest.approx(4.0)
    t = ray_capsule(o, d, np.array([0, 0, 5.0]), np.array([0, 0, 8.0]), 0.5)
    assert t[1] == pytest.approx(4.5) and np.isinf(t[0])


def test_normals_are_unit_and_outward():
    a, b = np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    p = np.array([[0.3, 0.5, 0.0], [0.0, 1.3, 0.0], [0.0, -0.3, 0.0]])
    np.testing.assert_allclose(capsule_normal(p, a, b), [[1, 0, 0], [0, 1, 0], [0, -1, 0]])
    axes, radii = np.eye(3), np.array([2.0, 1.0, 1.0])
    n = ellipsoid_normal(np.array([[2.0, 0, 0], [0, 1.0, 0]]), np.zeros(3), axes, radii)
    np.testing.assert_allclose(n, [[1, 0, 0], [0, 1, 0]])
