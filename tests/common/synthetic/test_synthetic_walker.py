"""The synthetic walker: exact geometry, stereo consistency, determinism, hard cases."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.synthetic import PART_NAMES, RENDER_CASES, SceneOptions, WalkerScene
from common.synthetic.texture import SolidNoise, albedo

BOX_CENTRE = np.array([0.0, 1.0, 0.0])
BOX_SIZE = np.array([2.0, 2.0, 2.0])


def orbit_camera(azimuth_deg: float, width: int = 360, height: int = 288,
                 elevation_deg: float = 10.0, distance_m: float = 4.5,
                 fov_deg: float = 45.0) -> PinholeCamera:
    """A camera on a sphere around the box centre, looking at it."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = BOX_CENTRE + distance_m * np.array([np.sin(a) * np.cos(e), np.sin(e),
                                              np.cos(a) * np.cos(e)])
    return PinholeCamera.looking_at(eye, BOX_CENTRE, width, height, fov_deg)


@pytest.fixture(scope="module")
def walker() -> WalkerScene:
    return WalkerScene(BOX_CENTRE, BOX_SIZE, seed=3)


def _warp_error(walker: WalkerScene, left: PinholeCamera, right: PinholeCamera, t: float,
                hard_case: str | None = None) -> tuple[float, float]:
    """Mean |left - right warped by the true correspondence| (grey levels) over the left
    silhouette pixels visible in the right view, and the fraction of pixels compared."""
    lv = walker.render(left, t, noise=False, hard_case=hard_case, anchor_camera=left)
    rv = walker.render(right, t, noise=False, hard_case=hard_case, anchor_camera=left)
    uv, z = right.project(lv.points_m.astype(np.float64))
    mx = np.where(lv.silhouette, uv[..., 0], -10).astype(np.float32)
    my = np.where(lv.silhouette, uv[..., 1], -10).astype(np.float32)
    warped = cv2.remap(rv.color, mx, my, cv2.INTER_LINEAR)
    # visible: the four right pixels the bilinear sample reads all see this surface point
    x0 = np.floor(mx).astype(np.intp)
    y0 = np.floor(my).astype(np.intp)
    ok = lv.silhouette & (x0 >= 0) & (y0 >= 0) & (x0 < right.width - 1) & (y0 < right.height - 1)
    xc, yc = np.clip(x0, 0, right.width - 2), np.clip(y0, 0, right.height - 2)
    for dy in (0, 1):
        for dx in (0, 1):
            ok &= np.abs(rv.depth_m[yc + dy, xc + dx] - z) < 0.02
    grey_l = cv2.cvtColor(lv.color, cv2.COLOR_BGR2GRAY).astype(np.float64)
    grey_w = cv2.cvtColor(warped, cv2.COLOR_BGR2GRAY).astype(np.float64)
    return float(np.abs(grey_l - grey_w)[ok].mean()), float(ok.sum() / lv.silhouette.sum())


def test_stereo_warp_reproduces_left_inside_silhouette(walker):
    """Issue 2 must-show: the right image warped by the true correspondence reproduces the
    left one inside the silhouette (occlusions excluded) within 2 grey levels, pre-noise."""
    for az, t in ((0.0, 0.4), (130.0, 1.7)):
        left = orbit_camera(az, 720, 576)
        right = orbit_camera(az + 6.0, 720, 576)
        err, frac = _warp_error(walker, left, right, t)
        assert err < 2.0, (az, t, err)
        assert frac > 0.85            # the test compares most of the silhouette


def test_specular_case_breaks_view_consistency(walker):
    left, right = orbit_camera(20.0), orbit_camera(26.0)
    err_plain, _ = _warp_error(walker, left, right, 0.9)
    err_spec, _ = _warp_error(walker, left, right, 0.9, hard_case="specular")
    assert err_spec > err_plain + 0.3


def test_view_arrays_and_conventions(walker):
    cam = orbit_camera(45.0)
    v = walker.render(cam, 1.0)
    h, w = cam.height, cam.width
    assert v.color.shape == (h, w, 3) and v.color.dtype == np.uint8
    assert v.depth_m.dtype == np.float32 and v.points_m.shape == (h, w, 3)
    sil = v.silhouette
    assert 0.03 < sil.mean() < 0.5
    assert np.array_equal(sil, np.isfinite(v.depth_m))
    assert np.array_equal(sil, ~np.isnan(v.points_m[..., 0]))
    assert np.array_equal(sil, v.part_id >= 0)
    assert set(np.unique(v.part_id[sil])) <= set(range(len(PART_NAMES)))
    assert np.isposinf(v.depth_m[~sil]).all()
    # background is the blue studio: blue dominates red outside the figure
    bg = v.color[~sil].astype(int)
    assert (bg[:, 0] > bg[:, 2] + 60).mean() > 0.99


def test_points_project_to_pixel_centres_with_off_centre_principal_point(walker):
    """Rendering honours any K: the surface point of pixel (u, v) projects back onto it."""
    K = np.array([[410.0, 0.0, 101.3], [0.0, 395.0, 170.6], [0.0, 0.0, 1.0]])
    base = orbit_camera(-30.0, 240, 200)
    cam = PinholeCamera(K=K, R=base.R, t=base.t, width=240, height=200)
    v = walker.render(cam, 0.3, noise=False)
    ys, xs = np.nonzero(v.silhouette)
    assert len(ys) > 500
    uv, z = cam.project(v.points_m[ys, xs].astype(np.float64))
    np.testing.assert_allclose(uv[:, 0], xs, atol=2e-3)
    np.testing.assert_allclose(uv[:, 1], ys, atol=2e-3)
    np.testing.assert_allclose(z, v.depth_m[ys, xs], rtol=1e-5)


def test_deterministic_and_noise_switch(walker):
    cam = orbit_camera(200.0)
    a = walker.render(cam, 2.0)
    b = walker.render(cam, 2.0)
    assert np.array_equal(a.color, b.color) and np.array_equal(a.depth_m, b.depth_m)
    clean = walker.render(cam, 2.0, noise=False)
    diff = a.color.astype(float) - clean.color.astype(float)
    assert 1.0 < diff.std() < 2.0          # default sigma 1.5 grey levels
    other = WalkerScene(BOX_CENTRE, BOX_SIZE, seed=4).render(cam, 2.0, noise=False)
    assert np.array_equal(other.silhouette, clean.silhouette)   # same motion ...
    assert np.abs(other.color.astype(int) - clean.color.astype(int))[clean.silhouette].mean() > 5


def test_figure_walks_turns_and_stays_in_box(walker):
    lo = BOX_CENTRE - BOX_SIZE / 2
    hi = BOX_CENTRE + BOX_SIZE / 2
    dirs = np.concatenate([np.eye(3), -np.eye(3)])
    roots, headings = [], []
    for t in np.linspace(0.0, 12.0, 25):
        parts = walker.parts(float(t))
        ext = np.array([[p.support(d) for d in dirs] for p in parts]).max(axis=0)
        assert np.all(ext[:3] <= hi + 1e-9) and np.all(-ext[3:] >= lo - 1e-9), t
        assert min(p.lowest_y() for p in parts) == pytest.approx(walker.floor_y_m, abs=1e-9)
        pos, heading = walker.path.placement(float(t))
        roots.append(pos)
        headings.append(heading)
    roots = np.array(roots)
    assert np.ptp(roots[:, 0]) > 0.5 and np.ptp(roots[:, 2]) > 0.5    # it walks around
    assert np.ptp(np.unwrap(headings)) > np.pi                         # and turns
    assert 1.6 < walker.figure_height_m < 2.0


def test_texture_is_attached_to_the_body(walker):
    """A body point keeps its color as the limb moves: texture in part coordinates."""
    p0 = next(p for p in walker.parts(0.0) if p.name == "forearm_l")
    p1 = next(p for p in walker.parts(0.6) if p.name == "forearm_l")
    local = np.array([[0.01, 0.05, 0.02], [-0.02, 0.10, 0.0]])
    w0 = p0.origin_m + local @ p0.frame.T
    w1 = p1.origin_m + local @ p1.frame.T
    assert np.linalg.norm(w0 - w1) > 0.05                               # the arm moved
    np.testing.assert_allclose((w1 - p1.origin_m) @ p1.frame, local, atol=1e-12)


def test_repetitive_texture_is_periodic():
    noise = SolidNoise(0)
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, size=(200, 3))
    a, b = np.array([0.2, 0.3, 0.8]), np.array([0.1, 0.1, 0.3])
    base = albedo(noise, p, a, b, "repetitive", 0.03)
    shifted = albedo(noise, p + [0.06, 0.37, 0.0], a, b, "repetitive", 0.03)
    np.testing.assert_allclose(base, shifted, atol=1e-5)
    assert base.std() > 0.05
    natural = albedo(noise, p, a, b, "natural", 0.03)
    assert np.abs(natural - albedo(noise, p + [0.06, 0.0, 0.0], a, b, "natural", 0.03)).mean() \
        > 0.02


def _highpass_std(view, part):
    """Fine-texture energy inside one body part (away from its outline)."""
    g = cv2.cvtColor(view.color, cv2.COLOR_BGR2GRAY).astype(np.float32)
    hp = g - cv2.GaussianBlur(g, (0, 0), 2.0)
    mask = (view.part_id == PART_NAMES.index(part)).astype(np.uint8)
    inner = cv2.erode(mask, np.ones((7, 7), np.uint8)) > 0
    assert inner.sum() > 150
    return float(hp[inner].std())


def test_render_level_hard_cases(walker):
    cam, other = orbit_camera(30.0), orbit_camera(36.0)
    t = 0.7
    normal = walker.render(cam, t, noise=False)
    views = {c: walker.render(cam, t, hard_case=c, noise=False, anchor_camera=cam)
             for c in RENDER_CASES}

    assert not views["empty"].silhouette.any() and np.isposinf(views["empty"].depth_m).all()
    assert views["all_foreground"].silhouette.all()
    assert walker.render(other, t, hard_case="all_foreground",
                         anchor_camera=cam).silhouette.all()

    sil = views["touching_border"].silhouette
    assert sil[:, 0].sum() > 20 and sil[:, 1:].sum() > 200 and not sil[:, -1].any()

    rod = views["one_pixel_silhouette"].silhouette
    widths = rod.sum(axis=1)
    assert (widths > 0).sum() > 100 and widths.max() <= 2
    assert ((widths == 1).sum() > 0.5 * (widths > 0).sum())

    def limb_area(v):
        limbs = [PART_NAMES.index(n) for n in PART_NAMES if "arm" in n or "shin" in n]
        return np.isin(v.part_id, limbs).sum()
    assert limb_area(views["thin_limbs"]) < 0.45 * limb_area(normal)

    for part in ("torso", "thigh_l"):
        assert _highpass_std(normal, part) > 5.0                   # good stereo texture
        assert _highpass_std(views["textureless"], part) < 0.2 * _highpass_std(normal, part)

    grey = views["grey_black_white_clothes"].color[normal.silhouette].astype(int)
    assert np.array_equal(grey[:, 0], grey[:, 1]) and np.array_equal(grey[:, 1], grey[:, 2])
    assert grey.min() < 30 and grey.max() > 200                         # black and white

    spec = views["specular"].color[normal.silhouette].astype(int).sum(axis=1)
    assert np.sort(spec)[-20:].mean() > np.sort(
        normal.color[normal.silhouette].astype(int).sum(axis=1))[-20:].mean() + 60

    # blue spill: the object's rim turns towards the key color
    rim = normal.silhouette & ~(cv2.erode(normal.silhouette.astype(np.uint8),
                                          np.ones((3, 3), np.uint8)) > 0)
    def blueness(v):
        c = v.color[rim].astype(int)
        return (c[:, 0] - c[:, 2]).mean()
    assert blueness(views["blue_spill"]) > blueness(normal) + 20

    # shadows: more of the floor is darkened
    def dark_floor(v):
        bg = v.color[~normal.silhouette].astype(int)
        return (bg[:, 0] < 120).sum()
    assert dark_floor(views["shadows"]) > 1.5 * dark_floor(normal) + 200
    assert dark_floor(normal) > 100                    # the normal case has a shadow too


def test_bad_options_are_rejected_by_name():
    with pytest.raises(ConfigError, match="noise_sigma"):
        SceneOptions(noise_sigma=-1.0)
    with pytest.raises(ConfigError, match="shadow_strength"):
        SceneOptions(shadow_strength=2.0)
    with pytest.raises(ConfigError, match="box.size_m"):
        WalkerScene(BOX_CENTRE, [2.0, -1.0, 2.0])
    with pytest.raises(ConfigError, match="hard_case"):
        WalkerScene(BOX_CENTRE, BOX_SIZE).render(orbit_camera(0.0), 0.0, hard_case="nope")
    with pytest.raises(ConfigError, match="apply_image_case"):
        WalkerScene(BOX_CENTRE, BOX_SIZE).render(orbit_camera(0.0), 0.0, hard_case="tiny")


@pytest.mark.slow
def test_full_size_render_is_fast(walker):
    """Issue 2: 4 pairs x 2 cameras at 720 x 576 in seconds: one view well under 1 s."""
    cam = orbit_camera(60.0, 720, 576)
    walker.render(cam, 0.0)
    times = []
    for t in (0.5, 1.0, 1.5):
        t0 = time.perf_counter()
        walker.render(cam, t)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 1.0
