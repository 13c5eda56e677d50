"""The renderer's camera math without GL (projection.py), and a face from a decoded frame.

The clip matrix is checked against the camera's own projection (pixels and depth), the
scaled camera against normalised image positions, the height plane against the rig's
height formula; ``face_from_decoded`` takes a frame through the real wire encode / decode.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.errors import ConfigError
from common.protocol import wire
from common.scene import BoxConfig
from render_server.render import face_from_decoded, height_of_points
from render_server.render.face import HEIGHT_EMPTY, HEIGHT_UNKNOWN, RELIEF_FACE_NORMALS
from render_server.render.projection import (
    depth_buffer_to_z,
    facing_faces,
    gl_projection,
    height_plane,
    orbit_camera,
    scaled_camera,
)

BOX = BoxConfig(centre_m=(0.1, 0.9, -0.2), size_m=(1.0, 1.8, 1.2))
RNG = np.random.default_rng(7)


def _points(n: int = 200) -> np.ndarray:
    c, half = np.asarray(BOX.centre_m), np.asarray(BOX.size_m) / 2
    return c + RNG.uniform(-1, 1, (n, 3)) * half


def test_gl_projection_reproduces_the_cameras_pixels_and_depth() -> None:
    cam = orbit_camera(BOX, 35.0, 15.0, 3.0, 96, 64, 50.0)
    cam = PinholeCamera(K=cam.K + np.array([[0, 0.7, 3.2], [0, 0, -2.1], [0, 0, 0]]),
                        R=cam.R, t=cam.t, width=96, height=64)   # skew, off-centre
    X = _points()
    uv, z = cam.project(X)
    near, far = 0.05, 100.0
    clip = np.c_[X, np.ones(len(X))] @ gl_projection(cam, near, far).T
    ndc = clip[:, :3] / clip[:, 3:4]
    u = (ndc[:, 0] + 1) * cam.width / 2 - 0.5
    v = (1 - ndc[:, 1]) * cam.height / 2 - 0.5     # row 0 at the top after read_rgb's flip
    np.testing.assert_allclose(np.c_[u, v], uv, atol=1e-9)
    np.testing.assert_allclose(depth_buffer_to_z((ndc[:, 2] + 1) / 2, near, far), z,
                               rtol=1e-9)
    assert depth_buffer_to_z(np.array([1.0]), near, far)[0] == np.inf


def test_scaled_camera_keeps_normalised_image_positions() -> None:
    cam = orbit_camera(BOX, -60.0, 25.0, 2.5, 720, 576, 45.0)
    small = scaled_camera(cam, 360, 230)
    X = _points()
    uv, _ = cam.project(X)
    uv_s, _ = small.project(X)
    np.testing.assert_allclose((uv_s + 0.5) / [360, 230], (uv + 0.5) / [720, 576], atol=1e-12)
    np.testing.assert_array_equal(small.centre_m, cam.centre_m)


def test_facing_faces_by_angle_to_the_viewer() -> None:
    c = np.asarray(BOX.centre_m)
    cams = [c + d for d in ([0, 0, 3.0], [3.0, 0, 0], [0, 0, -3.0], [2.0, 0, 2.0])]
    view = c + np.array([0.0, 0.5, 4.0])
    assert facing_faces(view, cams, c, 0.05) == [0, 3]
    assert facing_faces(view, cams, c, -0.5) == [0, 1, 3]    # 90 deg off: cosine ~0


@pytest.mark.parametrize("face", list(RELIEF_FACE_NORMALS))
def test_height_plane_is_the_relief_height(face: str) -> None:
    n = np.asarray(RELIEF_FACE_NORMALS[face], np.float64)
    e = float(np.abs(n) @ np.asarray(BOX.size_m)) / 2
    hn, hb = height_plane(n, e, np.asarray(BOX.centre_m, np.float64))
    X = _points()
    np.testing.assert_allclose(X @ hn + hb, height_of_points(X, BOX, face), atol=1e-6)
    on_face = np.asarray(BOX.centre_m) + e * n
    assert on_face @ hn + hb == pytest.approx(1.0)
    assert (on_face - 2 * e * n) @ hn + hb == pytest.approx(0.0)


def test_face_from_decoded_frame_through_the_wire() -> None:
    w, h = 64, 48
    cam = orbit_camera(BOX, 0.0, 0.0, 3.0, w, h, 40.0)
    bgr = RNG.integers(0, 255, (h, w, 3), dtype=np.uint8)
    mask = np.zeros((h, w), bool)
    mask[10:30, 20:44] = True
    height = np.where(mask, 0.6, np.nan).astype(np.float32)
    height[12, 25] = np.nan                              # no depth inside the silhouette
    pkt = wire.FramePacket.from_images(pair="front", trigger_index=3, capture_ns=1, send_ns=2,
                                       calibration_id="c", bgr=bgr, mask=mask, height01=height)
    msg = wire.parse(pkt.serialize())
    assert isinstance(msg, wire.FramePacket)
    img = msg.decode()
    face = face_from_decoded(cam, img, msg.pair, BOX)
    assert face.crop == img.crop == (20, 10, 24, 20)
    assert face.face == "front" and face.camera is cam and face.box is BOX
    assert face.height01.dtype == np.float32
    np.testing.assert_array_equal(face.alpha, mask)
    texels = face.texel_heights()
    assert (texels[~mask] == HEIGHT_EMPTY).all()
    assert texels[12, 25] == HEIGHT_UNKNOWN
    assert np.abs(texels[mask & np.isfinite(height)] - 0.6).max() < 0.01
    with pytest.raises(ConfigError, match="color has shape"):
        face_from_decoded(scaled_camera(cam, 32, 24), img, "front", BOX)
