"""Every face carves: two faces, front and right, draw two legs from a view that only the
right face looks at, and the gap between the legs stays empty.

The right camera sees the legs one behind the other: its relief alone is one slab through
both legs and the gap. The front camera sees the gap (its silhouette has a hole there) but
faces away from the view, 135 deg round from it; only its carving removes the slab between
the legs. The truth is a numpy ray-cast of the two boxes; both faces are made from it too
(exact depth); the face cameras stand 10 m off, so the two-face volume is the legs
themselves within a fraction of a pixel and the renderer must agree with the truth's
coverage, depth and color.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.scene import BoxConfig
from render_server.render import ReliefRenderer, face_from_depth, offscreen_target, orbit_camera

pytestmark = pytest.mark.gl

BOX = BoxConfig(centre_m=(0.0, 0.0, 0.0), size_m=(1.0, 1.0, 1.0))
N = 96
BG_BGR = (255, 0, 0)
#: (min corner, max corner, BGR) of each leg: 18 cm wide, 12 cm deep, 24 cm apart
LEGS = (((-0.30, -0.40, -0.06), (-0.12, 0.40, 0.06), (40, 40, 220)),
        ((0.12, -0.40, -0.06), (0.30, 0.40, 0.06), (40, 200, 40)))


def _cast(cam: PinholeCamera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(hit mask, camera z (m, NaN = miss), BGR uint8) of the legs seen by ``cam``."""
    o = cam.centre_m
    d = cam.pixel_rays().reshape(-1, 3)
    best = np.full(len(d), np.inf)
    color = np.zeros((len(d), 3))
    for lo, hi, bgr in LEGS:
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (np.array(lo) - o) / d, (np.array(hi) - o) / d
        t_in = np.minimum(ta, tb).max(axis=1)
        t_out = np.maximum(ta, tb).min(axis=1)
        hit = (t_in < t_out) & (t_in > 0) & (t_in < best)
        best[hit] = t_in[hit]
        color[hit] = bgr
    hit = np.isfinite(best)
    X = o + np.where(hit, best, 1.0)[:, None] * d
    z = np.where(hit, cam.to_camera(X)[:, 2], np.nan)
    return hit.reshape(N, N), z.reshape(N, N), color.reshape(N, N, 3).astype(np.uint8)


def _face(name: str, azimuth_deg: float):  # type: ignore[no-untyped-def]
    cam = orbit_camera(BOX, azimuth_deg, 0.0, 10.0, N, N, 9.0)
    hit, z, bgr = _cast(cam)
    return face_from_depth(cam, bgr, hit, z, name, BOX)


def test_a_face_behind_the_view_carves_the_gap_between_the_legs(gl_ctx) -> None:  # type: ignore[no-untyped-def]
    view = orbit_camera(BOX, 135.0, 0.0, 3.2, N, N, 32.0)
    faces = [_face("front", 0.0), _face("right", 90.0)]
    r = ReliefRenderer(gl_ctx, N, N, BOX, background=BG_BGR)
    fbo = offscreen_target(gl_ctx, N, N)
    try:
        fbo.use()
        r.set_faces(faces)
        assert r.facing_faces(view) == [1]          # the front face only carves here
        r.render(view)
        z_got = r.read_depth_m()
        got = r.read_rgb()[..., ::-1]
    finally:
        r.release()
        fbo.release()
    truth, z_true, bgr_true = _cast(view)
    drawn = np.isfinite(z_got)
    # what the right face alone would draw: the slab through both legs and the gap
    assert truth.sum() > 600
    # measured: 16 phantom pixels (the rims of the far leg) of 980, 4 missed; with the
    # front face not marched, 198 phantom (the slab between the legs)
    phantom = drawn & ~truth
    assert phantom.sum() <= 0.03 * truth.sum(), phantom.sum()
    assert (drawn != truth).sum() <= 0.03 * truth.sum()
    both = drawn & truth
    dz = np.abs(z_got[both] - z_true[both])
    # measured: median 6.4 mm, p90 18 mm (a texel of the face images is 16 mm), none off
    # by 5 cm; not carving, 17 % of these pixels are
    assert np.median(dz) < 0.0075 and np.percentile(dz, 90) < 0.021
    assert np.mean(dz > 0.05) < 0.01
    # through the gap the far leg shows, in its own color (not the near leg's)
    far = both & (bgr_true[..., 2] == 220)
    assert far.sum() > 50
    # measured: 446 pixels, median error 0 (not carving: 160, the near leg's color)
    assert np.median(np.abs(got[far].astype(int) - bgr_true[far].astype(int))) <= 8
