"""Numerical stability end to end: every hard case of DESIGN.md through the real pieces.

synthetic walker (raw, unrectified camera images with the case) -> PairProcessor (rectify,
matte, stereo, post-process, relief, encode) -> wire serialize / parse / decode ->
FaceTexture -> ReliefRenderer in an EGL context. Checked at each hand-over: the height
map is finite in [0, 1] or NaN (the explicit "no estimate") and puts each point where the
rig's right camera sees it at the true disparity, the texel arrays the GPU gets
hold no NaN / inf (only heights in [0, 1] and the two markers), the rendered image is
finite, and a re-run gives the same bytes.
"""

from __future__ import annotations

from functools import lru_cache

import moderngl
import numpy as np
import pytest

from capture_client.pipeline import PairProcessor, PipelineConfig
from common.geometry import StereoRig
from common.protocol import wire
from common.scene import FACE_NORMALS, SceneConfig, default_scene_path, load_scene
from common.synthetic import HARD_CASES, IMAGE_CASES, apply_image_case
from common.synthetic.groundtruth import walker_for
from common.synthetic.hardcases import TINY_SIZE_PX
from render_server.render import (
    HEIGHT_EMPTY,
    HEIGHT_UNKNOWN,
    FaceTexture,
    ReliefRenderer,
    offscreen_target,
    orbit_camera,
)

SIZE = (96, 80)


@lru_cache(maxsize=1)
def _scene() -> SceneConfig:
    return load_scene(default_scene_path())


def _raw_pair(case: str) -> tuple[StereoRig, np.ndarray, np.ndarray]:
    """The front pair's raw camera images at t = 0.4 s with ``case`` applied."""
    scene = _scene()
    size = SIZE if case != "tiny" else (TINY_SIZE_PX[1], TINY_SIZE_PX[0])
    rig = StereoRig.from_pair(scene.pair("front"), scene, size=SIZE)
    walker = walker_for(scene)
    render_case = None if case in IMAGE_CASES else case
    lv = walker.render(rig.left, 0.4, hard_case=render_case, anchor_camera=rig.left)
    rv = walker.render(rig.right, 0.4, hard_case=render_case, anchor_camera=rig.left)
    left, right = lv.color, rv.color
    if case in IMAGE_CASES:
        left, right = apply_image_case(left, right, case, np.random.default_rng(7))
    if case == "tiny":
        rig = StereoRig.from_pair(scene.pair("front"), scene, size=size)
    return rig, np.asarray(left), np.asarray(right)


def _through_pipeline(case: str) -> tuple[StereoRig, wire.FramePacket]:
    rig, left, right = _raw_pair(case)
    if left.dtype != np.uint8:
        # a float camera (nan_inf): the capture layer hands the pipeline 8-bit BGR; NaN
        # pixels become 0, +-inf saturate — the documented conversion of a float source
        left, right = (np.nan_to_num(np.asarray(a, np.float32), nan=0.0, posinf=255.0,
                                     neginf=0.0).clip(0, 255).astype(np.uint8)
                       for a in (left, right))
    proc = PairProcessor(rig, PipelineConfig(preset="fast"))
    try:
        out = proc.process(left, right, trigger_index=1, capture_ns=1)
    finally:
        proc.close()
    return rig, out.packet


#: median / p90 |disparity error| (px) the relief height may map back to, per case (default
#: the first); measured with the fast preset at 96x80: median 0.06-0.29 px, p90 0.10-0.80,
#: touching_border 0.74 / 1.18 (biased -0.74 px; the matcher alone on the same frames,
#: rectified, is not biased); guards + 15-25 %
_HEIGHT_DISPARITY_PX = {"default": (0.35, 0.95), "touching_border": (0.85, 1.36)}


def _check_height_against_the_rig(case: str, rig: StereoRig, height01: np.ndarray) -> None:
    """The relief height is a place on each rectified left ray (the box's depth range along
    the face normal, 0 = back, 1 = front): that point, seen by the rectified right camera,
    must lie on the same row at the true disparity. Pixels whose true point lies outside the
    box (a relief height cannot hold it: all_foreground's wall) are left out."""
    if case in ("empty", "constant", "tiny"):
        return                                   # no object, no signal, no truth at size
    from common.synthetic.groundtruth import stereo_sample
    scene = _scene()
    truth = stereo_sample(scene, "front", 0.4, size=SIZE, hard_case=case, noise=False)
    inside = (truth.height01 > 0.001) & (truth.height01 < 0.999)
    ok = np.isfinite(height01) & np.isfinite(truth.disparity_gt) & inside
    if case == "all_foreground":
        assert ok.sum() < 50                     # the wall behind the box
        return
    assert ok.sum() > 40, case
    left, right = rig.rect_left, rig.rect_right
    n = np.asarray(FACE_NORMALS["front"], np.float64)
    e = float(np.abs(n) @ np.asarray(scene.box.half_m))
    rays = left.pixel_rays()[ok]
    # ((X - c) . n + e) / (2 e) = h along X = C + t ray
    t = ((2 * e * height01[ok] - e) - (left.centre_m - np.asarray(scene.box.centre_m)) @ n) \
        / (rays @ n)
    uv, _ = right.project(left.centre_m + t[:, None] * rays)
    v, u = np.nonzero(ok)
    assert np.abs(uv[:, 1] - v).max() < 0.01, case            # rectified: the same row
    err = np.abs(u - uv[:, 0] - truth.disparity_gt[ok])
    med, p90 = _HEIGHT_DISPARITY_PX.get(case, _HEIGHT_DISPARITY_PX["default"])
    assert np.median(err) <= med and np.percentile(err, 90) <= p90, \
        (case, float(np.median(err)), float(np.percentile(err, 90)))


@pytest.mark.gl
@pytest.mark.parametrize("case", HARD_CASES)
def test_hard_case_end_to_end_finite(case: str, gl_ctx: moderngl.Context) -> None:
    rig, pkt = _through_pipeline(case)
    parsed = wire.parse(pkt.serialize())
    assert isinstance(parsed, wire.FramePacket)
    img = parsed.decode()
    h = img.height01
    ok = np.isfinite(h)
    assert not np.isinf(h).any()
    assert ok.sum() == 0 or (h[ok].min() >= 0.0 and h[ok].max() <= 1.0)
    assert not (ok & ~img.mask).any(), "depth outside the silhouette"
    _check_height_against_the_rig(case, rig, h)
    if case == "empty":
        assert parsed.crop == (0, 0, 0, 0) and not img.mask.any()
    else:
        assert img.mask.any(), f"{case}: the object vanished"
    face = FaceTexture(camera=rig.rect_left, color=img.bgr, alpha=img.mask, height01=h,
                       face="front", box=_scene().box, crop=img.crop)
    texels = face.texel_heights()
    assert np.isfinite(texels).all()
    assert np.isin(texels[(texels < 0) | (texels > 1)], [HEIGHT_EMPTY, HEIGHT_UNKNOWN]).all()
    assert (texels[~img.mask] == HEIGHT_EMPTY).all()           # explicit "not object"
    assert (texels[img.mask & ~ok] == HEIGHT_UNKNOWN).all()    # explicit "no estimate"
    assert face.texel_color().dtype == np.uint8
    renderer = ReliefRenderer(gl_ctx, 64, 48, _scene().box)
    fbo = offscreen_target(gl_ctx, 64, 48)
    try:
        fbo.use()
        renderer.set_faces([face])
        view = orbit_camera(_scene().box, 20.0, 10.0, 4.0, 64, 48, 45.0)
        renderer.render(view)
        first = renderer.read_rgb(fbo)
        renderer.render(view)
        again = renderer.read_rgb(fbo)
        depth = renderer.read_depth_m(fbo)
    finally:
        renderer.release()
        fbo.release()
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8
    assert np.array_equal(first, again)                         # same result on re-run
    assert not np.isnan(depth).any()                            # inf = nothing drawn


@pytest.mark.parametrize("case", ["empty", "nan_inf", "constant", "tiny"])
def test_hard_case_pipeline_is_deterministic(case: str) -> None:
    _, a = _through_pipeline(case)
    _, b = _through_pipeline(case)
    assert a.crop == b.crop and a.mask == b.mask and a.depth == b.depth
