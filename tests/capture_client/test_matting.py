"""Blue-screen matting against the synthetic ground-truth silhouettes, and its edge cases."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from capture_client.matting import (
    DEFAULT_KEY_BGR,
    BlueScreenMatte,
    MatteConfig,
    key_from_frame,
    matte_frame,
)
from common.camera import PinholeCamera
from common.errors import ConfigError
from common.synthetic import WalkerScene

BOX_CENTRE = np.array([0.0, 1.0, 0.0])


def _camera(azimuth_deg: float, elevation_deg: float = 10.0, width: int = 360,
            height: int = 288) -> PinholeCamera:
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = BOX_CENTRE + 4.0 * np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    return PinholeCamera.looking_at(eye, BOX_CENTRE, width, height, 48.0)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.fixture(scope="module")
def walker() -> WalkerScene:
    return WalkerScene(BOX_CENTRE, [1.4, 2.0, 1.4], seed=1)


@pytest.fixture(scope="module")
def matte(walker) -> BlueScreenMatte:
    m = BlueScreenMatte()
    m.fit(walker.render(_camera(0.0), 0.0).color)       # 'auto': the first frame's median
    return m


@pytest.mark.parametrize(("azimuth", "elevation", "t"),
                         [(0, 10, 0.3), (90, 10, 1.1), (180, 5, 2.0), (270, 25, 2.9),
                          (30, 80, 0.7)])
def test_iou_on_normal_frames(walker, matte, azimuth, elevation, t):
    v = walker.render(_camera(azimuth, elevation), t)
    r = matte.apply(v.color)
    assert _iou(r.silhouette, v.silhouette) >= 0.98
    # the object frame is the frame on the object and zero elsewhere
    assert not r.object_bgr[~r.silhouette].any()
    assert np.array_equal(r.alpha > 0, r.silhouette) and r.alpha.dtype == np.uint8
    inner = cv2.erode(r.silhouette.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert np.array_equal(r.object_bgr[inner], v.color[inner])


@pytest.mark.parametrize("case", ["grey_black_white_clothes", "shadows", "thin_limbs",
                                  "touching_border", "textureless", "specular"])
def test_iou_on_hard_render_cases(walker, matte, case):
    cam = _camera(40.0)
    v = walker.render(cam, 0.8, hard_case=case)
    assert _iou(matte.apply(v.color).silhouette, v.silhouette) >= 0.98


def test_empty_and_all_foreground_frames(walker, matte):
    cam = _camera(120.0)
    empty = matte.apply(walker.render(cam, 0.5, hard_case="empty").color)
    assert not empty.silhouette.any() and not empty.object_bgr.any() and not empty.alpha.any()
    full_frame = walker.render(cam, 0.5, hard_case="all_foreground").color
    full = matte.apply(full_frame)
    assert full.silhouette.all()
    np.testing.assert_array_equal(full.object_bgr, full_frame)
    # degenerate sizes never crash
    assert matte.apply(np.zeros((0, 5, 3), np.uint8)).silhouette.shape == (0, 5)
    assert not matte.apply(np.full((1, 1, 3), 200, np.uint8)).silhouette.any()   # a speck
    tiny = matte_frame(np.full((1, 1, 3), 200, np.uint8), (185, 80, 25),
                       MatteConfig(speck_area_px=0))
    assert tiny.silhouette.all()


def test_one_pixel_silhouette_survives_cleanup(walker, matte):
    cam = _camera(0.0)
    v = walker.render(cam, 0.2, hard_case="one_pixel_silhouette")
    r = matte.apply(v.color)
    assert v.silhouette.sum() > 100
    assert _iou(r.silhouette, v.silhouette) >= 0.9


def test_blue_spill_is_keyed_sanely_and_despilled(walker, matte):
    cam = _camera(60.0)
    v = walker.render(cam, 1.3, hard_case="blue_spill")
    r = matte.apply(v.color)
    # rim pixels up to half key color: the chromaticity check takes most of them back
    assert _iou(r.silhouette, v.silhouette) >= 0.97
    assert not (r.silhouette & ~v.silhouette).sum() > 0.01 * v.silhouette.sum()
    rim = r.silhouette & ~(cv2.erode(r.silhouette.astype(np.uint8), np.ones((5, 5), np.uint8))
                           > 0)
    before = v.color[rim].astype(int)
    after = r.object_bgr[rim].astype(int)
    assert (after[:, 0] <= np.maximum(after[:, 1], after[:, 2])).all()   # no blue excess
    assert (before[:, 0] - before[:, 2]).mean() > (after[:, 0] - after[:, 2]).mean() + 5


def test_grey_pixels_are_never_background_by_hue():
    key = (185, 80, 25)
    frame = np.zeros((60, 60, 3), np.uint8)
    frame[:] = key
    frame[20:40, 10:20] = 128              # grey: hue undefined (OpenCV reports 0)
    frame[20:40, 20:30] = (40, 38, 36)     # nearly black, faint blue hue
    frame[20:40, 30:40] = (250, 250, 252)  # white
    frame[20:40, 40:50] = (110, 50, 15)    # key in shadow: background
    r = matte_frame(frame, key)
    assert r.silhouette[20:40, 10:40].all()
    assert not r.silhouette[20:40, 40:50].any()
    assert r.silhouette.sum() == 20 * 30


def test_specks_removed_and_holes_filled():
    key = (185, 80, 25)
    frame = np.full((80, 80, 3), key, np.uint8)
    frame[10:60, 10:60] = (30, 90, 200)
    frame[30:34, 30:34] = key              # 16 px hole inside the object: filled
    frame[70:72, 70:72] = (30, 90, 200)    # 4 px speck on the screen: removed
    frame[0:3, 20:23] = key                # background touching the border stays
    r = matte_frame(frame, key, MatteConfig(speck_area_px=10, hole_area_px=40))
    assert r.silhouette[10:60, 10:60].all()
    assert not r.silhouette[70:72, 70:72].any()
    assert r.silhouette.sum() == 50 * 50


def test_auto_key_ignores_rectification_margins_and_falls_back():
    frame = np.full((100, 120, 3), (180, 70, 20), np.uint8)
    frame[:, :15] = 0                      # black margin of a rectified frame
    frame[40:80, 50:70] = (20, 120, 220)
    assert key_from_frame(frame) == (180, 70, 20)
    grey = np.full((50, 50, 3), 128, np.uint8)
    assert key_from_frame(grey) == DEFAULT_KEY_BGR
    m = BlueScreenMatte(MatteConfig(key=(180, 70, 20)))
    assert m.fit(grey) == (180, 70, 20)      # explicit keys are not refitted


def test_class_matches_pure_function_and_autofits_on_first_apply(walker):
    frame = walker.render(_camera(200.0), 1.0).color
    m = BlueScreenMatte()
    r = m.apply(frame)                        # fits on this first frame
    assert m.key_bgr == key_from_frame(frame)
    r2 = matte_frame(frame, m.key_bgr)
    np.testing.assert_array_equal(r.silhouette, r2.silhouette)
    np.testing.assert_array_equal(r.object_bgr, r2.object_bgr)


def test_bad_config_and_inputs():
    with pytest.raises(ConfigError, match="'key'"):
        MatteConfig(key=(300, 0, 0))
    with pytest.raises(ConfigError, match="hue_band_deg"):
        MatteConfig(hue_band_deg=0.0)
    with pytest.raises(ConfigError, match="speck_area_px"):
        MatteConfig(speck_area_px=-1)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        matte_frame(np.zeros((10, 10), np.uint8), (185, 80, 25))
    with pytest.raises(ValueError, match="uint8"):
        matte_frame(np.zeros((10, 10, 3), np.float32), (185, 80, 25))


def test_the_scene_background_table_is_the_matte_config(tmp_path):
    from common.scene import load_scene
    scene = tmp_path / "s.toml"
    scene.write_text(
        '[background]\nkey = [170, 60, 10]\nhue_band_deg = 30\nmin_saturation = 70\n'
        'min_value = 35\ndespill_px = 3\n[pairs.front]\nleft = "synthetic://front/left"\n'
        'right = "synthetic://front/right"\n')
    cfg = load_scene(scene).background.matte
    assert cfg == MatteConfig(key=(170, 60, 10), hue_band_deg=30.0, min_saturation=70,
                              min_value=35, despill_px=3)
    scene.write_text(scene.read_text().replace("hue_band_deg = 30", "hue_band_deg = 0"))
    with pytest.raises(ConfigError, match=r"s\.toml: key 'background\.hue_band_deg'"):
        load_scene(scene)


def test_fast_at_full_size(walker, matte):
    frame = walker.render(_camera(0.0, width=720, height=576), 0.4).color
    matte.apply(frame)
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        matte.apply(frame)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.04          # a few ms normally; loose for a shared machine


def test_pixels_outside_the_valid_area_are_never_foreground():
    key = (185, 80, 25)
    frame = np.full((90, 120, 3), key, np.uint8)
    frame[20:70, 50:70] = (30, 90, 200)       # the person
    frame[:, :12] = 0                         # rectification wedge: black, not blue
    frame[:3, :] = 0
    valid = np.ones((90, 120), bool)
    valid[:, :12] = False
    valid[:3, :] = False
    plain = matte_frame(frame, key)
    assert plain.silhouette[:, :12].all()     # what the key alone says (the bug)
    r = matte_frame(frame, key, valid=valid)
    assert cv2.boundingRect(r.silhouette.astype(np.uint8)) == (50, 20, 20, 50)
    assert not r.object_bgr[~valid].any() and not r.alpha[~valid].any()
    m = BlueScreenMatte(MatteConfig(key=key), valid=valid)
    np.testing.assert_array_equal(m.apply(frame).silhouette, r.silhouette)
    with pytest.raises(ValueError, match="valid mask"):
        m.apply(np.full((40, 40, 3), key, np.uint8))
    with pytest.raises(ValueError, match="valid mask"):
        matte_frame(frame, key, valid=valid[:10])


def test_edge_pixels_follow_coverage_not_the_key_band():
    """An anti-aliased disc on the screen: edge pixels that the object covers less than half
    are screen. The key alone (and its spill-rim grow) made the matte ~1 px too wide all
    round; by coverage it is within a fraction of a pixel of the true disc."""
    h, w, r = 160, 200, 40.0
    ss = 8                                                  # supersampling of the edge
    yy, xx = np.mgrid[0:h * ss, 0:w * ss]
    inside = ((xx + 0.5) / ss - 100.0) ** 2 + ((yy + 0.5) / ss - 80.0) ** 2 <= r * r
    cover = cv2.resize(inside.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    key = np.array([185, 80, 25], np.float32)
    obj = np.array([90, 150, 200], np.float32)               # skin-like, far from the key
    frame = (cover[..., None] * obj + (1 - cover[..., None]) * key).astype(np.uint8)
    truth = cover >= 0.5
    perimeter = 2 * np.pi * r
    keyed = matte_frame(frame, (185, 80, 25), MatteConfig(edge_coverage=False)).silhouette
    covered = matte_frame(frame, (185, 80, 25), MatteConfig()).silhouette
    assert (keyed & ~truth).sum() > 0.3 * perimeter          # the old matte's outer ring
    assert (covered ^ truth).sum() < 0.5 * (keyed ^ truth).sum()
    assert (covered ^ truth).sum() < 0.15 * perimeter
    assert covered[80, 100] and not covered[80, 100 + 45]
