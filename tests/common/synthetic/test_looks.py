"""Named studio looks: each renders, is seeded, keeps stereo truth exact, and is what it says."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from common.errors import ConfigError
from common.scene import SceneConfig
from common.synthetic import PART_NAMES, SceneOptions, WalkerScene
from common.synthetic.groundtruth import stereo_sample, walker_for
from common.synthetic.looks import (
    EVAL_LOOKS,
    EVAL_SEEDS,
    LOOKS,
    TUNING_LOOKS,
    TUNING_SEEDS,
    look_options,
)
from common.synthetic.walker import options_replace

SIZE = (256, 208)


def _warp_error(s) -> tuple[float, float]:
    """Mean and 95th percentile |left - right warped by the true disparity| (grey levels,
    all channels) inside the non-occluded object, away from its rim."""
    h, w = s.silhouette.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x = np.where(s.valid, xs - np.nan_to_num(s.disparity_gt), -1).astype(np.float32)
    warped = cv2.remap(s.right, map_x, ys, cv2.INTER_LINEAR)
    core = cv2.erode(s.valid.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert core.sum() > 1500
    err = np.abs(warped.astype(np.float64) - s.left.astype(np.float64))[core]
    return float(err.mean()), float(np.percentile(err, 95))


def test_split_is_disjoint_and_covers_every_look() -> None:
    assert not set(TUNING_LOOKS) & set(EVAL_LOOKS)
    assert set(TUNING_LOOKS) | set(EVAL_LOOKS) == set(LOOKS)
    assert len(EVAL_LOOKS) >= 3 and len(TUNING_LOOKS) >= 3
    assert not set(TUNING_SEEDS) & set(EVAL_SEEDS)
    assert len(set(EVAL_SEEDS)) == len(EVAL_SEEDS) >= 3
    assert 0 in TUNING_SEEDS                 # the scene files' seed is a tuning seed
    for name in LOOKS:
        assert re.fullmatch(r"[a-z][a-z0-9_]{1,23}", name), name
    assert "camouflage" in TUNING_LOOKS
    assert look_options("camouflage") == SceneOptions()

    def kinds(names: tuple[str, ...]) -> set[str]:
        out: set[str] = set()
        for n in names:
            o = look_options(n)
            out |= {o.shirt_style or "", o.trousers_style or "", o.skin_style or ""}
            out |= {"soft"} if o.light_wrap > 0 else {"specular"}
            out |= {"hair"} if o.hair != "none" else set()
        return out
    # evaluation looks are new people, not a new kind of thing to match
    must = {"plain", "denim", "skin", "hair", "soft", "specular"}
    assert must <= kinds(TUNING_LOOKS) and must <= kinds(EVAL_LOOKS)
    assert kinds(TUNING_LOOKS) & {"stripes", "pinstripe", "check"}
    assert kinds(EVAL_LOOKS) & {"stripes", "pinstripe", "check"}


@pytest.mark.parametrize("look", list(LOOKS))
def test_look_renders_deterministically_and_the_seed_picks_colors(
        four_pair_scene: SceneConfig, look: str) -> None:
    a = stereo_sample(four_pair_scene, "front", 0.5, size=SIZE, look=look, seed=1)
    b = stereo_sample(four_pair_scene, "front", 0.5, size=SIZE, look=look, seed=1)
    assert a.camera == "dv" and a.look == look
    assert a.left.shape == (SIZE[1], SIZE[0], 3) and a.left.dtype == np.uint8
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.right, b.right)
    other = stereo_sample(four_pair_scene, "front", 0.5, size=SIZE, look=look, seed=2,
                          camera="ideal", noise=False)
    mine = stereo_sample(four_pair_scene, "front", 0.5, size=SIZE, look=look, seed=1,
                         camera="ideal", noise=False)
    np.testing.assert_array_equal(other.silhouette, mine.silhouette)      # same walk ...
    diff = np.abs(other.left.astype(int) - mine.left.astype(int))[mine.silhouette]
    assert diff.mean() > 3.0                                               # ... other clothes


@pytest.mark.parametrize("look", list(LOOKS))
def test_look_keeps_stereo_ground_truth_exact(four_pair_scene: SceneConfig, look: str) -> None:
    """A textured surface point has the same color in both noise-free ideal views at the
    true disparity (highlights on skin are the only view-dependent light)."""
    s = stereo_sample(four_pair_scene, "front", 0.4, size=(360, 288), look=look, seed=3,
                      camera="ideal", noise=False)
    mean, p95 = _warp_error(s)
    assert mean < 1.6, (look, mean)
    assert p95 < 6.0, (look, p95)


@pytest.mark.parametrize("look", list(LOOKS))
def test_look_figure_stays_out_of_the_key_band(four_pair_scene: SceneConfig,
                                               look: str) -> None:
    """Clothes and spill never turn the figure into screen: under 1 % of its pixels fall
    in the default key band (hue within 20 deg of the screen's, saturation >= 60)."""
    for seed in (0, 1001):
        s = stereo_sample(four_pair_scene, "front", 0.6, size=(360, 288), look=look,
                          seed=seed, camera="ideal", noise=False)
        hsv = cv2.cvtColor(s.left, cv2.COLOR_BGR2HSV).astype(int)
        bg = hsv[~s.silhouette]
        key_hue = np.median(bg[:, 0]) * 2
        obj = hsv[s.silhouette]
        keyed = (np.abs(obj[:, 0] * 2 - key_hue) < 20) & (obj[:, 1] >= 60) & (obj[:, 2] >= 30)
        assert keyed.mean() < 0.01, (look, seed, keyed.mean())


def _grad_energy(view, part: str) -> tuple[float, float]:
    """Mean |d/dx| and |d/dy| of the grey image inside one body part (away from its rim)."""
    g = cv2.cvtColor(view.color, cv2.COLOR_BGR2GRAY).astype(np.float32)
    mask = (view.part_id == PART_NAMES.index(part)).astype(np.uint8)
    inner = cv2.erode(mask, np.ones((7, 7), np.uint8)) > 0
    assert inner.sum() > 300
    gx = np.abs(cv2.Sobel(g, cv2.CV_32F, 1, 0))[inner].mean()
    gy = np.abs(cv2.Sobel(g, cv2.CV_32F, 0, 1))[inner].mean()
    return float(gx), float(gy)


@pytest.fixture(scope="module")
def studio_camera(four_pair_scene: SceneConfig):
    from common.geometry import StereoRig
    return StereoRig.from_pair(four_pair_scene.pair("front"), four_pair_scene,
                               size=(720, 576)).rect_left


def test_garments_are_what_the_looks_say(four_pair_scene: SceneConfig, studio_camera) -> None:
    t = 0.4
    views = {name: walker_for(four_pair_scene, 2, name).render(studio_camera, t, noise=False)
             for name in ("camouflage", "breton_stripes", "pinstripe_suit", "tank_top",
                          "check_shorts", "tee_jeans")}
    # horizontal stripes change down the body, pinstripes across it
    gx, gy = _grad_energy(views["breton_stripes"], "torso")
    assert gy > 3.0 * gx
    gx, gy = _grad_energy(views["pinstripe_suit"], "torso")
    assert gx > 2.0 * gy
    # a plain tee is far weaker texture than the camouflage (the realistic hard part)
    assert sum(_grad_energy(views["tee_jeans"], "torso")) < \
        0.6 * sum(_grad_energy(views["camouflage"], "torso"))

    def chroma(view, part):
        """Mean chromaticity (B, G, R) / sum: the color, whatever the light on it."""
        c = view.color[view.part_id == PART_NAMES.index(part)].astype(float).mean(axis=0)
        return c / c.sum()
    # bare arms and bare shins wear the skin of the forearms
    top, camo, shorts = views["tank_top"], views["camouflage"], views["check_shorts"]
    assert np.abs(chroma(top, "upper_arm_l") - chroma(top, "forearm_l")).max() < 0.02
    assert np.abs(chroma(camo, "upper_arm_l") - chroma(camo, "forearm_l")).max() > 0.04
    assert np.abs(chroma(shorts, "shin_l") - chroma(shorts, "forearm_l")).max() < 0.02
    assert np.abs(chroma(shorts, "thigh_l") - chroma(shorts, "forearm_l")).max() > 0.04


def test_hair_covers_the_crown_not_the_face(four_pair_scene: SceneConfig) -> None:
    """Seen from behind, the head is hair; seen from the front, the face is skin."""
    walker = walker_for(four_pair_scene, 2, "tee_jeans")
    head = next(p for p in walker.parts(0.0) if p.name == "head")
    heading = head.axes[:, 2]                                     # where the face looks
    from common.camera import PinholeCamera
    looks = {}
    for side, sign in (("front", 1.0), ("back", -1.0)):
        eye = head.centre_m + sign * 1.2 * heading
        cam = PinholeCamera.looking_at(eye, head.centre_m, 160, 160, 30.0)
        v = walker.render(cam, 0.0, noise=False)
        looks[side] = v.color[v.part_id == PART_NAMES.index("head")].astype(float)
    hair = walker._garments[("hair", "hair")][0] * 255
    skin = walker._garments[("skin", "skin")][0] * 255
    def near(px, ref):
        return float(np.mean(np.abs(px / np.maximum(px.sum(1, keepdims=True), 1)
                                    - ref / ref.sum()).sum(axis=1) < 0.12))
    assert near(looks["back"], hair) > 0.6
    assert near(looks["front"], skin) > 0.5


def test_screen_is_uneven_and_wrinkled_but_keeps_its_hue(studio_camera) -> None:
    box_c, box_s = np.array([0.0, 1.0, 0.0]), np.array([1.2, 2.0, 1.2])
    smooth = WalkerScene(box_c, box_s, seed=5).render(studio_camera, 0.0, hard_case="empty",
                                                      noise=False)
    uneven = WalkerScene(box_c, box_s, seed=5, options=look_options("polo_chinos")).render(
        studio_camera, 0.0, hard_case="empty", noise=False)
    wall = slice(0, 200)                                  # rows of screen above the floor
    def stats(v):
        hsv = cv2.cvtColor(v.color[wall], cv2.COLOR_BGR2HSV).astype(float)
        g = hsv[..., 2]
        wrinkle = np.abs(cv2.Sobel(g, cv2.CV_64F, 1, 0, ksize=3)).mean()
        return hsv[..., 0] * 2, g.std(), wrinkle
    hue_s, spread_s, wr_s = stats(smooth)
    hue_u, spread_u, wr_u = stats(uneven)
    assert spread_u > 2.0 * spread_s and wr_u > 3.0 * wr_s
    assert np.mean(np.abs(hue_u - np.median(hue_s)) < 10) > 0.99


def test_screen_spill_tints_the_figure(four_pair_scene: SceneConfig, studio_camera) -> None:
    base = look_options("tee_jeans")
    box_c, box_s = np.asarray(four_pair_scene.box.centre_m), np.asarray(four_pair_scene.box.size_m)
    v0 = WalkerScene(box_c, box_s, seed=2, options=options_replace(base, screen_spill=0.0)) \
        .render(studio_camera, 0.4, noise=False)
    v1 = WalkerScene(box_c, box_s, seed=2, options=options_replace(base, screen_spill=0.15)) \
        .render(studio_camera, 0.4, noise=False)
    np.testing.assert_array_equal(v0.silhouette, v1.silhouette)
    c0 = v0.color[v0.silhouette].astype(float)
    c1 = v1.color[v1.silhouette].astype(float)
    assert (c1[:, 0] - c1[:, 2]).mean() > (c0[:, 0] - c0[:, 2]).mean() + 1.5


def test_unknown_look_and_camera_are_named(four_pair_scene: SceneConfig) -> None:
    with pytest.raises(ConfigError, match="tee_jeans"):
        stereo_sample(four_pair_scene, "front", 0.0, size=(64, 64), look="tee_jean")
    with pytest.raises(ConfigError, match="dv_progressive"):
        stereo_sample(four_pair_scene, "front", 0.0, size=(64, 64), look="tee_jeans",
                      camera="vhs")
    with pytest.raises(ConfigError, match="shirt_style"):
        SceneOptions(shirt_style="tweed")
    with pytest.raises(ConfigError, match="sleeves"):
        SceneOptions(sleeves="three_quarter")


def test_no_look_is_the_original_render(four_pair_scene: SceneConfig) -> None:
    """Callers that name no look get the ideal camera and the camouflage options."""
    a = stereo_sample(four_pair_scene, "front", 0.3, size=(128, 128))
    b = stereo_sample(four_pair_scene, "front", 0.3, size=(128, 128), camera="ideal")
    assert a.camera == "ideal" and a.look is None and a.field_dt_s == 0.0
    np.testing.assert_array_equal(a.left, b.left)
    c = stereo_sample(four_pair_scene, "front", 0.3, size=(128, 128), look="camouflage",
                      camera="ideal")
    np.testing.assert_array_equal(a.left, c.left)
    np.testing.assert_array_equal(a.disparity_gt, c.disparity_gt)
