"""The relief renderer against a numpy ray-cast of a known height field (step + ramp).

The reference marches each view ray densely (800 samples, then 30 bisections) through the
same projective relief volume the renderer defines, evaluating the analytic height field
of the face camera's pixels; the renderer's adaptive linear + binary search must agree in
coverage, color and depth within the tolerances below.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.scene import BoxConfig
from render_server.render import (
    FaceTexture,
    ReliefRenderer,
    face_from_depth,
    offscreen_target,
    orbit_camera,
)

pytestmark = pytest.mark.gl

BOX = BoxConfig(centre_m=(0.0, 0.0, 0.0), size_m=(1.0, 1.0, 1.0))
N = 64
BG_BGR = (255, 0, 0)


def analytic_height(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Step at the image's centre column; left half a vertical ramp 0.3 -> 0.7."""
    return np.where(u < N / 2, 0.3 + 0.4 * v / N, 0.8)


def analytic_silhouette(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (np.abs(u - (N - 1) / 2) < 18) & (np.abs(v - (N - 1) / 2) < 18)


def analytic_color(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """BGR as a linear function of the face pixel (bilinear filtering reproduces it)."""
    return np.stack([4.0 * u, 4.0 * v, np.full_like(u, 180.0)], axis=-1)


def face_camera() -> PinholeCamera:
    return PinholeCamera.looking_at(np.array([0.0, 0.0, 3.0]), np.zeros(3), N, N, 30.0)


def make_face() -> FaceTexture:
    u, v = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float))
    return FaceTexture(camera=face_camera(), color=analytic_color(u, v).astype(np.uint8),
                       alpha=analytic_silhouette(u, v),
                       height01=analytic_height(u, v).astype(np.float32), face="front", box=BOX)


def reference_render(view: PinholeCamera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(covered mask, BGR float color, camera z) by brute-force numpy ray-casting."""
    cam = face_camera()
    o = view.centre_m
    d = view.pixel_rays().reshape(-1, 3)
    lo_b, hi_b = np.array(BOX.centre_m) - 0.5, np.array(BOX.centre_m) + 0.5
    with np.errstate(divide="ignore"):
        ta, tb = (lo_b - o) / d, (hi_b - o) / d
    t_in = np.maximum(np.minimum(ta, tb).max(axis=1), 0.0)
    t_out = np.maximum(ta, tb).min(axis=1)
    hit_box = t_in < t_out

    def inside(t: np.ndarray) -> np.ndarray:
        X = o + t[..., None] * d
        uv, z = cam.project(X)
        pu, pv = np.floor(uv[..., 0] + 0.5), np.floor(uv[..., 1] + 0.5)
        in_img = (z > 0) & (pu >= 0) & (pv >= 0) & (pu < N) & (pv < N)
        own = X[..., 2] + 0.5            # front face: h = (z - c + e) / (2 e) with e = 0.5
        sil = analytic_silhouette(pu, pv)
        return in_img & sil & (own <= analytic_height(pu, pv))

    ts = t_in[None, :] + (t_out - t_in)[None, :] * np.linspace(0, 1, 801)[:, None]
    ins = inside(ts) & hit_box[None, :]
    covered = ins.any(axis=0)
    k = np.argmax(ins, axis=0)
    hi = ts[k, np.arange(len(k))]
    lo = ts[np.maximum(k - 1, 0), np.arange(len(k))]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        m = inside(mid)
        hi = np.where(m, mid, hi)
        lo = np.where(m, lo, mid)
    X = o + hi[:, None] * d
    uv, _ = cam.project(X)
    color = analytic_color(uv[:, 0], uv[:, 1])
    z = view.to_camera(X)[:, 2]
    return (covered.reshape(N, N), color.reshape(N, N, 3), z.reshape(N, N))


@pytest.fixture(scope="module")
def renderer(gl_ctx):  # type: ignore[no-untyped-def]
    r = ReliefRenderer(gl_ctx, N, N, BOX, background=BG_BGR)
    fbo = offscreen_target(gl_ctx, N, N)
    fbo.use()
    r.set_faces([make_face()])
    yield r
    r.release()
    fbo.release()


@pytest.mark.parametrize(("azimuth_deg", "elevation_deg"),
                         [(0.0, 0.0), (25.0, 0.0), (-30.0, 10.0), (10.0, -35.0)])
def test_step_and_ramp_match_numpy_raycast(renderer: ReliefRenderer, azimuth_deg: float,
                                           elevation_deg: float) -> None:
    view = orbit_camera(BOX, azimuth_deg, elevation_deg, 3.2, N, N, 32.0)
    renderer.render(view)
    got = renderer.read_rgb()[..., ::-1].astype(float)
    z_got = renderer.read_depth_m()
    covered, color, z_ref = reference_render(view)
    got_cov = np.isfinite(z_got)
    # coverage: the two disagree only along silhouette / step edges
    assert covered.sum() > 400
    assert np.mean(got_cov != covered) < 0.03
    both = got_cov & covered
    err = np.abs(got[both] - color[both]).max(axis=1)
    assert np.median(err) <= 2.0
    assert np.mean(err > 24) < 0.04
    dz = np.abs(z_got[both] - z_ref[both])
    assert np.median(dz) < 0.004
    assert np.mean(dz > 0.05) < 0.04
    # the background replaces everything that is not the object
    bg = ~got_cov
    assert np.all(got[bg] == np.array(BG_BGR, float))


def test_head_on_view_reproduces_the_face_image(renderer: ReliefRenderer) -> None:
    renderer.render(face_camera())
    got = renderer.read_rgb()[..., ::-1]
    face = make_face()
    sil = face.alpha
    assert np.array_equal(np.isfinite(renderer.read_depth_m()), sil)
    assert np.abs(got[sil].astype(int) - face.color[sil].astype(int)).max() <= 1
    z = renderer.read_depth_m()
    # ramp / step heights -> depth 3 - (h - 0.5)
    u, v = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float))
    want = face_camera().to_camera(
        face_camera().backproject(np.stack([u, v], -1), np.ones((N, N))))[..., 2]
    assert want.shape == (N, N)
    plane_z = 3.0 - (analytic_height(u, v) - 0.5)
    # depth along the optical axis of points on the plane z_world = h - 0.5
    rays = face_camera().pixel_rays()
    t = (analytic_height(u, v) - 0.5 - 3.0) / rays[..., 2]
    z_true = t * (rays @ (face_camera().R[2]))
    assert np.allclose(z[sil], z_true[sil], atol=2e-3), np.abs(z[sil] - z_true[sil]).max()
    assert np.all(plane_z[sil] > 2.0)


def test_update_face_swaps_on_next_render(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    r = ReliefRenderer(gl_ctx, N, N, BOX, background=(0, 0, 0))
    fbo = offscreen_target(gl_ctx, N, N)
    fbo.use()
    a = make_face()
    r.set_faces([a])
    r.render(face_camera())
    first = r.read_rgb().copy()
    b = FaceTexture(camera=a.camera, color=np.full_like(a.color, 77), alpha=a.alpha,
                    height01=a.height01, face="front", box=BOX)
    r.update_face(b)
    # the frame being shown is untouched until the next render swaps the new texture in
    assert np.array_equal(r.read_rgb(), first)
    r.render(face_camera())
    assert np.all(r.read_rgb()[a.alpha] == 77)
    assert r.uploads == 2
    r.release()
    fbo.release()


def test_floor_and_depth_occlusion(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    from render_server.render import ReliefConfig
    cfg = ReliefConfig(floor_bgr=(0, 200, 0))
    r = ReliefRenderer(gl_ctx, N, N, BOX, background=(0, 0, 0), config=cfg)
    fbo = offscreen_target(gl_ctx, N, N)
    fbo.use()
    r.set_faces([make_face()])
    view = orbit_camera(BOX, 0.0, 30.0, 3.2, N, N, 40.0)
    r.render(view)
    img = r.read_rgb()
    z = r.read_depth_m()
    floor = (img[..., 1] >= 150) & (img[..., 0] == 0)
    assert floor.sum() > 200
    # the object (drawn after the floor) wins where it is nearer
    obj = np.isfinite(z) & ~floor
    assert obj.sum() > 300
    r.release()
    fbo.release()


def test_face_from_depth_and_bad_inputs() -> None:
    cam = face_camera()
    depth = np.full((N, N), 2.9)
    depth[:, :5] = np.nan
    sil = np.ones((N, N), bool)
    f = face_from_depth(cam, np.zeros((N, N, 3), np.uint8), sil, depth, "front", BOX)
    t = f.texel_heights()
    assert np.all(t[:, :5] == 2.0)   # unknown depth inside the silhouette
    assert 0.55 < float(t[N // 2, N // 2]) < 0.62
    with pytest.raises(ConfigError, match="height01 has shape"):
        FaceTexture(cam, np.zeros((N, N, 3), np.uint8), sil, np.zeros((N, 3), np.float32),
                    "front", BOX)
    with pytest.raises(ConfigError, match="unknown face"):
        FaceTexture(cam, np.zeros((N, N, 3), np.uint8), sil, np.zeros((N, N), np.float32),
                    "side", BOX)


def _object_energy(r: ReliefRenderer, view: PinholeCamera) -> float:
    """How much the drawn object changes the image: the sum over pixels of |image - bg|."""
    r.render(view)
    img = r.read_rgb()[..., ::-1].astype(float)
    return float(np.abs(img - np.array(BG_BGR, float)).max(axis=-1).sum())


def test_a_face_seen_at_grazing_angles_fades_out(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    """The lone face seen 84 deg off its camera (inside the fade's range, 65-85 deg) puts
    almost nothing on screen: no texture stretched along its rays. The blend of before
    drew the whole smear there (its energy was 105 % of the 30 deg view's)."""
    renderer = ReliefRenderer(gl_ctx, N, N, BOX, background=BG_BGR)
    fbo = offscreen_target(gl_ctx, N, N)
    fbo.use()
    renderer.set_faces([make_face()])
    near = _object_energy(renderer, orbit_camera(BOX, 30.0, 0.0, 3.2, N, N, 32.0))
    assert near > 1000 * 150                   # the object is there, at full strength
    grazing = _object_energy(renderer, orbit_camera(BOX, 84.0, 0.0, 3.2, N, N, 32.0))
    assert grazing < 0.05 * near
    # and it fades in as the view turns towards the camera, not all at once
    mid = _object_energy(renderer, orbit_camera(BOX, 75.0, 0.0, 3.2, N, N, 32.0))
    assert 0.1 * near < mid < 0.8 * near
    assert _object_energy(renderer, orbit_camera(BOX, 87.0, 0.0, 3.2, N, N, 32.0)) < 0.01 * near
    renderer.release()
    fbo.release()


def test_fade_angles_are_checked() -> None:
    from render_server.render import ReliefConfig
    with pytest.raises(ConfigError, match="fade angles"):
        ReliefConfig(fade_full_deg=80.0, fade_zero_deg=70.0)
