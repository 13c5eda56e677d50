"""Interlaced frames (capture_client/stereo/interlace.py and the half-resolution path of
sgm.py): the comb of two fields taken apart is told from texture, the mode setting is
checked by name, and an interlaced whole walker frame is matched with its own penalties --
bit for bit as with interlace="on", with fewer bad pixels than with "off" -- while a
progressive one is matched exactly as with "off"."""

from __future__ import annotations

import numpy as np
import pytest
from testpairs import texture

from capture_client.stereo import FilterBankMatcher, make_config
from capture_client.stereo.interlace import COMB_RATIO, comb_ratio, is_interlaced
from common.errors import StereoInputError


def _combed(img: np.ndarray, shift_px: int) -> np.ndarray:
    """The odd field moved along the rows: what a pan or a walking figure gives."""
    out = img.copy()
    out[1::2] = np.roll(img[1::2], shift_px, axis=1)
    return out


@pytest.mark.parametrize("blur_px", [0.8, 1.5, 3.0])
def test_texture_is_not_a_comb_and_a_comb_is(blur_px: float) -> None:
    tex = texture(240, 320, seed=2, blur_px=blur_px)
    assert 0.5 < comb_ratio(tex) < 1.6
    assert not is_interlaced(tex)
    assert comb_ratio(_combed(tex, 4)) > 1.5 * COMB_RATIO
    assert is_interlaced(_combed(tex, 4))


def test_plain_or_tiny_images_and_the_roi() -> None:
    assert comb_ratio(np.full((50, 60), 90.0, np.float32)) == 1.0
    assert comb_ratio(np.zeros((2, 40), np.float32)) == 1.0
    tex = texture(200, 200, seed=3)
    half = tex.copy()
    half[:, 100:] = _combed(tex, 5)[:, 100:]
    assert comb_ratio(half, (0, 200, 0, 100)) < 1.6
    assert comb_ratio(half, (0, 200, 100, 200)) > COMB_RATIO


def test_the_mode_is_taken_as_given() -> None:
    tex = texture(64, 64, seed=1)
    assert is_interlaced(tex, "on") and not is_interlaced(_combed(tex, 4), "off")


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(StereoInputError, match="interlace"):
        make_config("default", interlace="maybe")
    with pytest.raises(StereoInputError, match="sgm_interlaced_p1"):
        make_config("default", sgm_interlaced_p1=50.0, sgm_interlaced_p2=30.0)


def _walker_frames(camera: str) -> list:
    from capture_client.stereo.bench.datasets import _scene_path, look_frames, whole_frames
    from common.scene import load_scene
    scene = load_scene(_scene_path(None))
    return whole_frames(look_frames(scene, (720, 576), 2, "tee_jeans", (0, 1), camera))


def _match(frames: list, interlace: str) -> tuple[list[np.ndarray], float]:
    out, bad, n = [], 0, 0
    with FilterBankMatcher(make_config("default", interlace=interlace)) as m:
        for f in frames:
            d = m.match(f.left, f.right, f.dmin, f.dmax)
            out.append(d)
            bad += int(((np.abs(np.nan_to_num(d - f.gt, nan=99.0)) > 2) & f.valid).sum())
            n += int(f.valid.sum())
    return out, 100.0 * bad / n


def test_an_interlaced_whole_frame_gets_its_own_penalties() -> None:
    """Two DV (interlaced) whole frames of a tuning look at 720x576, wide range: matched at
    half resolution. Measured bad-2 on the person 7.4 % ("auto") against 10.0 % ("off"),
    0.74x; the guard is 0.85x (deterministic: the same frames and matcher every run)."""
    frames = _walker_frames("dv")
    auto, bad_auto = _match(frames, "auto")
    on, _ = _match(frames, "on")
    off, bad_off = _match(frames, "off")
    for a, b in zip(auto, on, strict=True):
        np.testing.assert_array_equal(a, b)
    assert bad_auto < 0.85 * bad_off, (bad_auto, bad_off)


def test_a_progressive_whole_frame_is_matched_as_before() -> None:
    frames = _walker_frames("ideal")
    auto, _ = _match(frames[:1], "auto")
    off, _ = _match(frames[:1], "off")
    np.testing.assert_array_equal(auto[0], off[0])
