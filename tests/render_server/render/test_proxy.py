"""The tight proxy: polytope geometry (no GL) and the renderer's image with it (GL).

The proxy must be conservative: the image drawn through the tight polytope equals the one
drawn through the whole box except where the linear search samples fall differently.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from common.camera import PinholeCamera
from render_server.render import (
    FaceTexture,
    ReliefConfig,
    ReliefRenderer,
    offscreen_target,
    orbit_camera,
    orthographic_face,
)
from render_server.render.proxy import (
    FaceBounds,
    box_corners,
    box_planes,
    face_bounds,
    face_planes,
    polytope_triangles,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_relief import BOX, N, make_face  # noqa: E402


def _volume(tris: np.ndarray) -> float:
    """Signed volume by the divergence theorem (positive for outward CCW triangles)."""
    a, b, c = tris[:, 0].astype(float), tris[:, 1].astype(float), tris[:, 2].astype(float)
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_box_polytope_is_the_box_wound_outward() -> None:
    lo, hi = np.array([-1.0, 0.0, -0.5]), np.array([1.0, 2.0, 0.5])
    tris, planes = polytope_triangles(box_planes(lo, hi))
    assert len(planes) == 6
    assert len(tris) == 12
    assert _volume(tris) == pytest.approx(4.0, rel=1e-5)
    centre = (lo + hi) / 2
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    assert np.all(np.einsum("ij,ij->i", n, tris.mean(axis=1) - centre) > 0)


def test_cut_polytope_and_empty_polytope() -> None:
    planes = box_planes(np.zeros(3), np.ones(3))
    cut = np.vstack([planes, [1.0, 1.0, 1.0, 1.0]])     # the corner tetrahedron x+y+z <= 1
    tris, used = polytope_triangles(cut)
    assert _volume(tris) == pytest.approx(1 / 6, rel=1e-5)
    assert len(used) == 4                                # three box faces + the cut
    empty = np.vstack([planes, [1.0, 0.0, 0.0, -0.1]])  # x <= -0.1: nothing left
    assert len(polytope_triangles(empty)[0]) == 0


def test_qhull_vertices_match_the_brute_force() -> None:
    from render_server.render.proxy import polytope_vertices, polytope_vertices_qhull
    rng = np.random.default_rng(3)
    planes = box_planes(np.zeros(3), np.ones(3))
    for _ in range(20):   # random cuts through the cube, as crop frusta make them
        n = rng.normal(size=(6, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        d = n @ np.full(3, 0.5) + rng.uniform(0.05, 0.4, size=6)
        P = np.vstack([planes, np.c_[n, d]])
        brute = polytope_vertices(P)
        fast = polytope_vertices_qhull(P, np.full(3, 0.5))
        assert fast is not None
        key = lambda v: np.unique(np.round(v, 6), axis=0)   # noqa: E731
        np.testing.assert_allclose(key(fast), key(brute), atol=1e-6)
        tri_fast, _ = polytope_triangles(P, interior=np.full(3, 0.5))
        tri_brute, _ = polytope_triangles(P)
        assert _volume(tri_fast) == pytest.approx(_volume(tri_brute), rel=1e-6)
    # a seed outside the polytope is refused (the caller then uses the brute force)
    assert polytope_vertices_qhull(planes, np.array([2.0, 0.5, 0.5])) is None


def test_face_bounds_of_a_height_texture() -> None:
    t = np.full((10, 12), -1.0, np.float32)
    t[2:5, 3:9] = 0.4
    t[4, 8] = 0.7
    assert face_bounds(t, (100, 50)) == FaceBounds(crop=(103, 52, 6, 3),
                                                   height_max=pytest.approx(0.7))
    t[3, 4] = 2.0   # unknown depth: the face's whole depth range stays open
    assert face_bounds(t).height_max == 1.0
    assert face_bounds(np.full((4, 4), -1.0, np.float32)).crop is None


def test_face_planes_hold_every_object_point() -> None:
    face = make_face()
    cam = face.camera
    lo, hi = np.array(BOX.centre_m) - 0.5, np.array(BOX.centre_m) + 0.5
    corners = box_corners(lo, hi)
    wide = PinholeCamera.looking_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), N, N, 26.0)
    f = dataclasses.replace(face, camera=wide)
    e = f.half_extent_m
    hn = f.normal / (2 * e)
    hb = (e - float(np.asarray(BOX.centre_m) @ f.normal)) / (2 * e)
    rows = face_planes(f.texel_projection, (N, N), face_bounds(f.texel_heights()), hn, hb,
                       corners, use_height=True)
    assert rows is not None and len(rows) == 5          # four crop edges + the height slab
    # points behind the stored surface in the silhouette satisfy them all
    rng = np.random.default_rng(0)
    X = rng.uniform(lo, hi, size=(4000, 3))
    uv, _ = wide.project(X)
    px = np.floor(uv + 0.5).astype(int)
    ok = np.all((px >= 0) & (px < N), axis=1)
    X, px = X[ok], px[ok]
    tex = f.texel_heights()[px[:, 1], px[:, 0]]
    inside = (tex > -0.5) & (X @ hn + hb <= tex)
    assert inside.sum() > 50
    assert np.all(X[inside] @ rows[:, :3].T <= rows[:, 3] + 1e-9)
    # an empty silhouette of a camera that sees the whole box: no object at all
    empty = FaceBounds(crop=None, height_max=0.0)
    assert face_planes(f.texel_projection, (N, N), empty, hn, hb, corners, True) is None
    # a camera that does not see the whole box: its crop edges and heights are not trusted
    tele = dataclasses.replace(face, camera=PinholeCamera.looking_at(
        np.array([0.0, 0.0, 3.0]), np.zeros(3), N, N, 14.0))
    narrow = face_planes(tele.texel_projection, (N, N), face_bounds(tele.texel_heights()),
                         hn, hb, corners, use_height=True)
    assert narrow is not None and len(narrow) == 0
    assert cam.width == N


@pytest.mark.gl
@pytest.mark.parametrize(("azimuth_deg", "elevation_deg"), [(0.0, 0.0), (35.0, 15.0)])
def test_tight_proxy_draws_what_the_box_draws(gl_ctx, azimuth_deg: float,  # type: ignore[no-untyped-def]  # noqa: E501
                                              elevation_deg: float) -> None:
    wide = PinholeCamera.looking_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), N, N, 26.0)
    face = dataclasses.replace(make_face(), camera=wide)
    fbo = offscreen_target(gl_ctx, N, N)
    fbo.use()
    view = orbit_camera(BOX, azimuth_deg, elevation_deg, 3.2, N, N, 32.0)
    out = {}
    for proxy in ("box", "tight"):
        r = ReliefRenderer(gl_ctx, N, N, BOX, background=(0, 0, 0),
                           config=ReliefConfig(proxy=proxy))
        r.set_faces([face])
        r.render(view)
        out[proxy] = (r.read_rgb().astype(int), np.isfinite(r.read_depth_m()))
        if proxy == "tight":
            tris, planes = r.proxy_triangles(r.active_faces(view))
            assert len(planes) >= 6 and _volume(tris) < 0.7   # well inside the 1 m^3 box
        r.release()
    cov_box, cov_tight = out["box"][1], out["tight"][1]
    assert cov_box.sum() > 300
    assert np.mean(cov_box != cov_tight) < 0.01
    both = cov_box & cov_tight
    assert np.median(np.abs(out["box"][0][both] - out["tight"][0][both]).max(axis=1)) <= 1
    fbo.release()


@pytest.mark.gl
def test_empty_silhouette_draws_only_the_background(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    wide = PinholeCamera.looking_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), N, N, 26.0)
    f = make_face()
    face = FaceTexture(camera=wide, color=f.color, alpha=np.zeros((N, N), bool),
                       height01=f.height01, face="front", box=BOX)
    fbo = offscreen_target(gl_ctx, N, N)
    fbo.use()
    r = ReliefRenderer(gl_ctx, N, N, BOX, background=(0, 0, 255))
    r.set_faces([face])
    r.render(orbit_camera(BOX, 10.0, 5.0, 3.2, N, N, 32.0))
    assert np.all(r.read_rgb() == np.array([255, 0, 0]))
    assert not np.isfinite(r.read_depth_m()).any()
    r.release()
    fbo.release()


@pytest.mark.gl
def test_orthographic_face_renders_like_the_perspective_one(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    wide = PinholeCamera.looking_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), N, N, 26.0)
    persp = dataclasses.replace(make_face(), camera=wide)
    ortho = orthographic_face(persp)
    assert ortho.projection is not None and np.allclose(ortho.projection[2], [0, 0, 0, 1])
    fbo = offscreen_target(gl_ctx, N, N)
    fbo.use()
    view = orbit_camera(BOX, 20.0, 10.0, 3.2, N, N, 32.0)
    got = {}
    for name, face in (("persp", persp), ("ortho", ortho)):
        r = ReliefRenderer(gl_ctx, N, N, BOX, background=(0, 0, 0))
        r.set_faces([face])
        r.render(view)
        got[name] = r.read_depth_m()
        r.release()
    a, b = np.isfinite(got["persp"]), np.isfinite(got["ortho"])
    assert a.sum() > 200
    assert np.mean(a != b) < 0.06            # resampling moves the outline by ~a texel
    both = a & b
    assert np.median(np.abs(got["persp"][both] - got["ortho"][both])) < 0.02
    fbo.release()
