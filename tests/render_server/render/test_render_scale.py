"""``ReliefConfig.render_scale``: drawing at a fraction of the output size, then upscaling.

The scaled render must be the full-resolution one, a little blurred: same coverage up to the
silhouette edges, colors close inside, depth (upscaled nearest) close, and the output is
always the renderer's full size in the caller's framebuffer.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.errors import ConfigError
from render_server.render import ReliefConfig, ReliefRenderer, offscreen_target, orbit_camera
from render_server.render.projection import scaled_camera
from tests.render_server.render.test_relief import BG_BGR, BOX, face_camera, make_face

W, H = 96, 80


def test_scaled_camera_maps_pixel_centres() -> None:
    cam = orbit_camera(BOX, 20.0, 10.0, 3.0, W, H, 40.0)
    small = scaled_camera(cam, W // 2, H // 2)
    X = np.array([[0.1, -0.2, 0.3], [-0.4, 0.2, 0.1]])
    uv, z = cam.project(X)
    uv_s, z_s = small.project(X)
    # pixel i covers [i - 0.5, i + 0.5): the image edges -0.5 and W - 0.5 map onto each other
    assert np.allclose(uv_s, (uv + 0.5) * 0.5 - 0.5)
    assert np.allclose(z_s, z)
    assert (small.width, small.height) == (W // 2, H // 2)


@pytest.mark.parametrize("scale", [0.1, 0.5, 1.0])
def test_render_scale_accepts_fractions(scale: float) -> None:
    assert ReliefConfig(render_scale=scale).render_scale == scale


@pytest.mark.parametrize("scale", [0.0, 0.05, 1.5])
def test_render_scale_rejects_out_of_range(scale: float) -> None:
    with pytest.raises(ConfigError, match="render_scale"):
        ReliefConfig(render_scale=scale)


@pytest.mark.gl
@pytest.mark.parametrize("scale", [0.75, 0.5])
def test_scaled_render_is_the_full_one_blurred(gl_ctx, scale: float) -> None:  # type: ignore[no-untyped-def]  # noqa: E501
    fbo = offscreen_target(gl_ctx, W, H)
    view = orbit_camera(BOX, 20.0, 10.0, 3.2, W, H, 36.0)
    out = {}
    for s in (1.0, scale):
        r = ReliefRenderer(gl_ctx, W, H, BOX, background=BG_BGR,
                           config=ReliefConfig(render_scale=s))
        r.set_faces([make_face()])
        fbo.use()
        r.render(view)
        out[s] = (r.read_rgb().astype(float), r.read_depth_m())
        assert r.internal_size == (round(W * s), round(H * s))
        r.release()
    fbo.release()
    (full, z_full), (small, z_small) = out[1.0], out[scale]
    cov_full, cov_small = np.isfinite(z_full), np.isfinite(z_small)
    assert cov_full.sum() > 1000
    assert np.mean(cov_full != cov_small) < 0.03
    both = cov_full & cov_small
    err = np.abs(full[both] - small[both]).max(axis=1)
    assert np.median(err) <= 6.0
    mse = np.mean((full - small) ** 2)
    assert 10 * np.log10(255.0 ** 2 / mse) > 25.0
    assert np.median(np.abs(z_full[both] - z_small[both])) < 0.01
    # background stays exactly the background color away from the object
    near = cv2.dilate((cov_full | cov_small).astype(np.uint8), np.ones((5, 5), np.uint8))
    far = near == 0
    assert far.sum() > 2000
    assert np.all(small[far][:, ::-1] == np.array(BG_BGR, float)), \
        np.unique(small[far].reshape(-1, 3), axis=0)[:5]


@pytest.mark.gl
def test_scaled_render_keeps_the_bound_framebuffer(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    r = ReliefRenderer(gl_ctx, W, H, BOX, background=(0, 0, 0),
                       config=ReliefConfig(render_scale=0.5))
    fbo = offscreen_target(gl_ctx, W, H)
    fbo.use()
    r.set_faces([make_face()])
    r.render(orbit_camera(BOX, 0.0, 0.0, 3.2, W, H, 36.0))
    assert gl_ctx.fbo is fbo
    assert np.isfinite(r.read_depth_m(fbo)).sum() > 500
    assert r.read_rgb(fbo).max() > 100
    r.release()
    fbo.release()
    assert face_camera().width == 64
