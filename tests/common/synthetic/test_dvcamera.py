"""The DV-PAL camera model: exact fields 20 ms apart, 4:2:0 chroma, DV's rate, gain mismatch."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture_client.sources.synthetic import SyntheticCycle, SyntheticCycleConfig
from common.errors import ConfigError
from common.geometry import StereoRig
from common.scene import SceneConfig, parse_scene
from common.synthetic.dvcamera import (
    DV_PAL,
    DV_PAL_PROGRESSIVE,
    FIRST_FIELD_PARITY,
    capture,
    chroma_subsample,
    chroma_upsample,
    dv_codec,
    field_camera,
    pair_responses,
)
from common.synthetic.groundtruth import camera_frames, stereo_sample, walker_for

LOOK = "polo_chinos"


@pytest.fixture(scope="module")
def rig(four_pair_scene: SceneConfig) -> StereoRig:
    return StereoRig.from_pair(four_pair_scene.pair("front"), four_pair_scene, size=(360, 288))


def test_field_cameras_see_exactly_the_frame_rows(four_pair_scene: SceneConfig, rig) -> None:
    walker = walker_for(four_pair_scene, 1, LOOK)
    cam = rig.left
    full, view = walker.render_radiance(cam, 0.7)
    for parity in (0, 1):
        fc = field_camera(cam, parity)
        assert fc.height == len(range(parity, cam.height, 2))
        field, fview = walker.render_radiance(fc, 0.7)
        np.testing.assert_allclose(field, full[parity::2], atol=0.02)
        np.testing.assert_array_equal(fview.silhouette, view.silhouette[parity::2])
        np.testing.assert_allclose(fview.depth_m[fview.silhouette],
                                   view.depth_m[parity::2][fview.silhouette], rtol=1e-5)


def test_fields_are_twenty_ms_apart(four_pair_scene: SceneConfig, rig) -> None:
    """The first field (rows 1, 3 ...) is the scene at t, the other rows at t + 20 ms:
    where the moving figure differs between the two instants, each field matches its own
    instant's progressive frame."""
    walker = walker_for(four_pair_scene, 1, LOOK)
    resp = pair_responses(1, "front", DV_PAL)[0]

    def radiance(c, t):
        return walker.render_radiance(c, t, color=False)[0]
    t = 0.9
    inter, _ = capture(radiance, rig.left, t, DV_PAL, resp, None)
    at_t, _ = capture(radiance, rig.left, t, DV_PAL_PROGRESSIVE, resp, None)
    later, _ = capture(radiance, rig.left, t + 0.02, DV_PAL_PROGRESSIVE, resp, None)
    assert DV_PAL.field_dt_s == pytest.approx(0.02) and FIRST_FIELD_PARITY == 1
    a, b, c = (x.astype(float).sum(axis=2) for x in (inter, at_t, later))
    moving = np.abs(b - c) > 60                  # the figure moved here within 20 ms
    for parity, own, other in ((1, b, c), (0, c, b)):
        m = moving[parity::2]
        assert m.sum() > 40                      # the walker moves several px in 20 ms
        err_own = np.abs(a[parity::2] - own[parity::2])[m].mean()
        err_other = np.abs(a[parity::2] - other[parity::2])[m].mean()
        assert err_own < 0.5 * err_other, (parity, err_own, err_other)
    # a moving figure combs: neighbouring rows disagree far more than in a progressive frame
    comb_i = np.abs(np.diff(a, axis=0)).mean()
    comb_p = np.abs(np.diff(b, axis=0)).mean()
    assert comb_i > 1.1 * comb_p


def test_chroma_is_420_per_field() -> None:
    h, w = 64, 80
    # luma and chroma both alternate every column: 4:2:0 keeps the first, not the second
    ycrcb = np.full((h, w, 3), 128, np.uint8)
    ycrcb[:, ::2, 0] = 100
    ycrcb[:, 1::2, 0] = 156
    ycrcb[:, ::2, 1] = 100
    ycrcb[:, 1::2, 1] = 156
    y, cr, cb = chroma_subsample(ycrcb, interlaced=True)
    assert y.shape == (h, w) and cr.shape == (h // 2, w // 2) and cb.shape == (h // 2, w // 2)
    back = chroma_upsample(y, cr, cb, interlaced=True).astype(int)
    assert np.abs(np.diff(back[..., 0], axis=1)).mean() > 50         # luma detail kept
    assert np.abs(np.diff(back[..., 1], axis=1)).mean() < 3          # chroma detail gone
    # interlaced chroma never mixes fields: one field red, the other green stays so
    fields = np.zeros((h, w, 3), np.uint8)
    fields[0::2] = (0, 0, 220)
    fields[1::2] = (0, 220, 0)
    yc = cv2.cvtColor(fields, cv2.COLOR_BGR2YCrCb)
    out = cv2.cvtColor(chroma_upsample(*chroma_subsample(yc, interlaced=True), interlaced=True),
                       cv2.COLOR_YCrCb2BGR).astype(int)
    np.testing.assert_allclose(out[0::2].mean(axis=(0, 1)), (0, 0, 220), atol=6)
    np.testing.assert_allclose(out[1::2].mean(axis=(0, 1)), (0, 220, 0), atol=6)
    mixed = cv2.cvtColor(chroma_upsample(*chroma_subsample(yc, interlaced=False),
                                         interlaced=False), cv2.COLOR_YCrCb2BGR).astype(int)
    assert np.abs(mixed[0::2].mean(axis=(0, 1)) - (0, 0, 220)).max() > 40
    # odd sizes are padded and cropped back
    odd = np.full((37, 41, 3), 90, np.uint8)
    assert chroma_upsample(*chroma_subsample(odd, True), True).shape == odd.shape


def test_dct_compression_fits_dv_rate(four_pair_scene: SceneConfig) -> None:
    left, _ = camera_frames(four_pair_scene, "front", 0.5, size=(720, 576), look=LOOK,
                            camera="ideal", seed=1)
    noisy = np.clip(left.astype(float) + np.random.default_rng(0).normal(0, 2.5, left.shape),
                    0, 255).astype(np.uint8)
    out, stats = dv_codec(noisy, DV_PAL)
    assert stats.budget_bytes == 125_000
    assert stats.bytes <= stats.budget_bytes
    raw_420 = 720 * 576 * 1.5
    assert raw_420 / stats.bytes > 4.5               # about DV's 5:1
    assert stats.quality < 98                        # the rate, not the quality cap, decided
    mse = np.mean((out.astype(float) - noisy.astype(float)) ** 2)
    psnr = 10 * np.log10(255 ** 2 / mse)
    assert 30.0 < psnr < 50.0
    assert DV_PAL.frame_budget_bytes(360, 288) == 125_000 // 4


def test_gain_and_white_balance_differ_between_the_cameras(four_pair_scene: SceneConfig) -> None:
    left_r, right_r = pair_responses(1001, "front", DV_PAL)
    gl, gr = np.array(left_r.gain_bgr), np.array(right_r.gain_bgr)
    ratio = gr[1] / gl[1]                                   # green carries the exposure
    assert 0.5 * DV_PAL.gain_spread - 1e-9 <= abs(ratio - 1) <= 1.1 * DV_PAL.gain_spread
    assert np.abs((gr / gr[1]) - (gl / gl[1])).max() > 0.003          # white balance too
    assert pair_responses(1001, "front", DV_PAL) == (left_r, right_r)
    assert pair_responses(1001, "back", DV_PAL) != (left_r, right_r)
    # and it shows in the images: right / left at true correspondences follows the gains
    s = stereo_sample(four_pair_scene, "front", 0.4, size=(360, 288), look=LOOK, seed=1001,
                      noise=False)
    assert s.camera == "dv" and s.field_dt_s == pytest.approx(0.02)
    h, w = s.silhouette.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x = np.where(s.valid, xs - np.nan_to_num(s.disparity_gt), -1).astype(np.float32)
    warped = cv2.remap(s.right, map_x, ys, cv2.INTER_LINEAR).astype(float)
    core = cv2.erode(s.valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    lum_l = s.left.astype(float)[core][:, 1]
    lum_r = warped[core][:, 1]
    ok = (lum_l > 30) & (lum_l < 220)
    measured = np.median(lum_r[ok]) / np.median(lum_l[ok])
    assert measured == pytest.approx(ratio, abs=0.02)
    assert abs(measured - 1.0) > 0.015


def test_dv_frames_are_deterministic_and_noise_is_switchable(four_pair_scene: SceneConfig) -> None:
    a = stereo_sample(four_pair_scene, "front", 0.2, size=(256, 208), look=LOOK, seed=4)
    b = stereo_sample(four_pair_scene, "front", 0.2, size=(256, 208), look=LOOK, seed=4)
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.right, b.right)
    quiet = stereo_sample(four_pair_scene, "front", 0.2, size=(256, 208), look=LOOK, seed=4,
                          noise=False)
    diff = a.left.astype(float) - quiet.left.astype(float)
    assert 0.8 < diff[~a.silhouette].std() < 4.0            # shot + read noise, compressed
    # defocus: a (progressive, noise-free) DV frame has less fine detail than the exact one
    ideal = stereo_sample(four_pair_scene, "front", 0.2, size=(256, 208), look=LOOK, seed=4,
                          noise=False, camera="ideal")
    prog = stereo_sample(four_pair_scene, "front", 0.2, size=(256, 208), look=LOOK, seed=4,
                         noise=False, camera="dv_progressive")
    inner = cv2.erode(a.silhouette.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)

    def detail(img):
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
        return np.abs(g - cv2.GaussianBlur(g, (0, 0), 2.0))[inner].mean()
    assert detail(prog.left) < 0.85 * detail(ideal.left)
    # progressive DV keeps one instant per frame; the truth is the same either way
    assert prog.field_dt_s == 0.0 and prog.camera == "dv_progressive"
    np.testing.assert_array_equal(prog.disparity_gt, a.disparity_gt)


def _scene_with(four_pair_scene: SceneConfig, left: str, right: str) -> SceneConfig:
    from dataclasses import replace
    pair = replace(four_pair_scene.pair("front"), left=left, right=right)
    return replace(four_pair_scene, pairs=(pair,))


def test_live_synthetic_camera_delivers_the_look(four_pair_scene: SceneConfig) -> None:
    scene = _scene_with(four_pair_scene, f"synthetic://front/left?look={LOOK}&camera=dv",
                        f"synthetic://front/right?look={LOOK}&camera=dv")
    cycle = SyntheticCycle(scene, "front", SyntheticCycleConfig(frames=2, width=160,
                                                                height=128))
    assert cycle.look == LOOK and cycle.camera == "dv"
    left, right = cycle.frames()
    assert left.shape == (2, 128, 160, 3)
    l1, r1 = camera_frames(scene, "front", 1 / scene.frames.fps, size=(160, 128), look=LOOK,
                           camera="dv")
    np.testing.assert_array_equal(left[1], l1)
    np.testing.assert_array_equal(right[1], r1)
    # a look without a camera gets the DV camera; the pair's two URIs must agree
    assert SyntheticCycle(_scene_with(four_pair_scene, f"synthetic://front/left?look={LOOK}",
                                      f"synthetic://front/right?look={LOOK}"), "front",
                          SyntheticCycleConfig(frames=1)).camera == "dv"
    with pytest.raises(ConfigError, match="pairs.front"):
        SyntheticCycle(_scene_with(four_pair_scene, f"synthetic://front/left?look={LOOK}",
                                   "synthetic://front/right"), "front", SyntheticCycleConfig())
    with pytest.raises(ConfigError, match="did you mean 'polo_chinos'"):
        SyntheticCycle(_scene_with(four_pair_scene, "synthetic://front/left?look=polo_chino",
                                   "synthetic://front/right?look=polo_chino"), "front",
                       SyntheticCycleConfig())


def test_scene_toml_with_look_uris_loads(four_pair_scene: SceneConfig) -> None:
    """A scene file selects the look through its source URIs; nothing else changes."""
    data = {"pairs": {"front": {"left": f"synthetic://front/left?look={LOOK}&camera=dv",
                                "right": f"synthetic://front/right?look={LOOK}&camera=dv",
                                "rig": {"distance_m": 3.5}}}}
    scene = parse_scene(data)
    cycle = SyntheticCycle(scene, "front", SyntheticCycleConfig(frames=1, width=64, height=48))
    assert (cycle.look, cycle.camera) == (LOOK, "dv")


@pytest.mark.slow
def test_dv_file_feeds_the_dv_source_decoder_and_its_deinterlace(
        four_pair_scene: SceneConfig, tmp_path) -> None:
    """Synthetic DV frames written as a real DV-PAL stream decode through the DV source's
    own decoder command; its ``deinterlace`` option takes the comb out."""
    import shutil
    import subprocess

    from capture_client.sources.dv1394 import decoder_command
    from common.synthetic.dvcamera import write_dv_file
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        pytest.skip("ffmpeg is not installed")
    frames = [camera_frames(four_pair_scene, "front", 0.9 + i / 25, size=(720, 576),
                            look=LOOK, seed=1)[0] for i in range(2)]
    path = write_dv_file(frames, tmp_path / "walk.dv")
    assert path.stat().st_size == 2 * 144_000                    # DV-PAL frames
    decoded = {}
    for deint in (False, True):
        raw = subprocess.run(decoder_command(ffmpeg, deinterlace=deint), input=path.read_bytes(),
                             capture_output=True, check=True).stdout
        decoded[deint] = np.frombuffer(raw, np.uint8).reshape(-1, 576, 720, 3)
    plain = decoded[False][1].astype(float)
    psnr = 10 * np.log10(255 ** 2 / np.mean((plain - frames[1]) ** 2))
    assert psnr > 30.0

    def comb(img):
        g = img.astype(float).sum(axis=2)
        # rows that disagree with both neighbours the same way: interlace combing
        return np.mean(np.abs(2 * g[1:-1] - g[:-2] - g[2:]))
    assert comb(decoded[True][1]) < 0.8 * comb(plain)
