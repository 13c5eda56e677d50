"""``ReliefRenderer.warm_up``: every relief program built before the first frame, and no
trace of the warm-up faces in what is rendered afterwards."""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.scene import BoxConfig
from render_server.render import FaceTexture, ReliefRenderer, offscreen_target, orbit_camera

pytestmark = pytest.mark.gl

BOX = BoxConfig(centre_m=(0.0, 0.0, 0.0), size_m=(1.0, 1.0, 1.0))
W, H = 96, 80
BG_BGR = (30, 60, 90)
EYES = {"front": (0.0, 0.0, 3.0), "right": (3.0, 0.0, 0.0), "back": (0.0, 0.0, -3.0)}


def _camera(face: str) -> PinholeCamera:
    return PinholeCamera.looking_at(np.array(EYES[face]), np.zeros(3), W, H, 30.0)


def placeholder(face: str) -> FaceTexture:
    """What the server warms up with (FaceCache.placeholder_faces): a full silhouette at
    mid height, black."""
    return FaceTexture(camera=_camera(face), color=np.zeros((H, W, 3), np.uint8),
                       alpha=np.ones((H, W), np.uint8),
                       height01=np.full((H, W), 0.5, np.float32), face=face, box=BOX)


def real_face(face: str, seed: int) -> FaceTexture:
    """A rectangle silhouette with a color gradient and a height ramp."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    color = np.stack([2.5 * u, 3.0 * v, np.full_like(u, 60.0 + 40 * seed)], -1)
    alpha = (np.abs(u - W / 2) < 26 + 4 * seed) & (np.abs(v - H / 2) < 24)
    height = (0.35 + 0.4 * u / W).astype(np.float32)
    return FaceTexture(camera=_camera(face), color=color.astype(np.uint8), alpha=alpha,
                       height01=height, face=face, box=BOX)


VIEW = orbit_camera(BOX, 25.0, 10.0, 3.2, W, H, 36.0)   # sees 'front' and 'right'


def _render_sequence(r: ReliefRenderer) -> list[np.ndarray]:
    """Front alone, then front + right (two faces marched): the images read back."""
    out = []
    r.update_face(real_face("front", 0))
    r.render(VIEW)
    out.append(r.read_rgb().copy())
    r.update_face(real_face("right", 1))
    r.update_face(real_face("front", 2))
    r.render(VIEW)
    out.append(r.read_rgb().copy())
    return out


def _assert_same(warm: list[np.ndarray], cold: list[np.ndarray]) -> None:
    for w, c in zip(warm, cold, strict=True):
        diff = np.abs(w.astype(int) - c.astype(int))
        assert diff.max() <= 1, (int(diff.max()), int((diff > 1).sum()))


@pytest.fixture
def cold_images(gl_ctx) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    """The reference: a renderer that was never warmed up."""
    fbo = offscreen_target(gl_ctx, W, H)
    fbo.use()
    r = ReliefRenderer(gl_ctx, W, H, BOX, background=BG_BGR)
    images = _render_sequence(r)
    r.release()
    fbo.release()
    # the reference shows the object, and both faces change it
    assert (images[0] != images[0][0, 0]).any(axis=2).sum() > 800
    assert (np.abs(images[0].astype(int) - images[1]).max(axis=2) > 10).sum() > 200
    return images


def test_warm_up_builds_every_program_and_forgets_its_faces(
        gl_ctx, cold_images: list[np.ndarray]) -> None:  # type: ignore[no-untyped-def]
    fbo = offscreen_target(gl_ctx, W, H)
    fbo.use()
    r = ReliefRenderer(gl_ctx, W, H, BOX, background=BG_BGR)
    faces = [placeholder(f) for f in EYES]
    r.warm_up(faces, VIEW)
    assert r.faces == []
    assert sorted(r._progs) == [1, 2, 3]
    assert gl_ctx.fbo is fbo   # the caller's framebuffer is bound again
    _assert_same(_render_sequence(r), cold_images)
    # no program was built after the warm-up
    assert sorted(r._progs) == [1, 2, 3]
    r.release()
    fbo.release()


def test_warm_up_without_a_bound_framebuffer(
        gl_ctx, cold_images: list[np.ndarray]) -> None:  # type: ignore[no-untyped-def]
    # the state of a fresh context before a headless viewer binds its framebuffer
    saved = gl_ctx.fbo
    gl_ctx.fbo = None
    try:
        r = ReliefRenderer(gl_ctx, W, H, BOX, background=BG_BGR)
        r.warm_up([placeholder("front"), placeholder("right")], VIEW)
    finally:
        gl_ctx.fbo = saved
    assert r.faces == [] and sorted(r._progs) == [1, 2]
    fbo = offscreen_target(gl_ctx, W, H)
    fbo.use()
    _assert_same(_render_sequence(r), cold_images)
    r.release()
    fbo.release()


def test_warm_up_with_a_render_scale(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    """Drawn at half size and upscaled: the warm-up (which draws into the internal frame)
    leaves the same images as a renderer that never warmed up."""
    from render_server.render import ReliefConfig
    cfg = ReliefConfig(render_scale=0.5)
    fbo = offscreen_target(gl_ctx, W, H)
    fbo.use()
    cold = ReliefRenderer(gl_ctx, W, H, BOX, background=BG_BGR, config=cfg)
    cold_images = _render_sequence(cold)
    cold.release()
    warm = ReliefRenderer(gl_ctx, W, H, BOX, background=BG_BGR, config=cfg)
    warm.warm_up([placeholder("front"), placeholder("right")], VIEW)
    assert gl_ctx.fbo is fbo and warm.faces == [] and sorted(warm._progs) == [1, 2]
    _assert_same(_render_sequence(warm), cold_images)
    assert (cold_images[0] != cold_images[0][0, 0]).any(axis=2).sum() > 800
    warm.release()
    fbo.release()
