"""Stereo ground truth: the synthetic scene rendered through a pair's rectified cameras.

Rendering straight from the rectified cameras makes every figure exact: the rectified
images, the true disparity of each left pixel (its surface point projected into the right
camera), which object pixels the right camera cannot see (occlusion), and the depth. This
is what the stereo benchmark, the stereo regression tests and the renderer's
estimated-depth comparison score against. Image-level hard cases (noise, mismatched
cameras, a badly mounted rig ...) are applied after the exact render and the camera.

API::

    stereo_sample(scene, pair, t, *, size=None, hard_case=None, seed=0, noise=True,
                  look=None, camera=None) -> StereoSample
    camera_frames(scene, pair, t, *, size=None, hard_case=None, seed=None, noise=True,
                  look=None, camera=None) -> (left, right) raw physical-camera frames
    walker_for(scene, seed=None, look=None) -> WalkerScene (cached)

``look``: None (the original camouflage options, as before) or a name of
``common.synthetic.looks.LOOKS`` (``TUNING_LOOKS`` / ``EVAL_LOOKS``). ``camera``: a name of
``common.synthetic.dvcamera.CAMERAS`` - ``ideal`` (exact render + the walker's mild
Gaussian noise), ``dv`` (DV-PAL camcorder: interlaced fields 20 ms apart, defocus, noise,
left/right gain and white-balance mismatch, 4:2:0, DCT at 25 Mbit/s) or ``dv_progressive``;
None means ``dv`` when a look is named and ``ideal`` otherwise, so callers that name no
look get exactly what they got before. ``noise=False`` drops the random sensor noise only
(a DV camera still blurs, mismatches and compresses). With an interlaced camera the truth
is that of the first field's instant ``t`` (DV-PAL is bottom field first: rows 1, 3, 5 ...);
rows 0, 2, 4 ... show the figure ``StereoSample.field_dt_s`` later. The camera model is
applied in the rectified images here (the rectifying rotation is a few degrees, so rows
stay fields to a fraction of a pixel); ``camera_frames`` applies it in the physical
cameras, as the live ``synthetic://`` source delivers them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.geometry import StereoRig
from common.scene import SceneConfig
from common.synthetic import IMAGE_CASES, WalkerScene, apply_image_case
from common.synthetic.dvcamera import (
    CameraResponse,
    DvCameraModel,
    camera_model,
    capture,
    frame_rng,
    pair_responses,
)
from common.synthetic.looks import check_look, look_options

#: how much nearer than the visible surface (m) a point must be hidden to count as occluded
OCCLUSION_TOLERANCE_M = 0.01


@dataclass(frozen=True)
class StereoSample:
    """One rectified stereo frame of a pair with exact ground truth (rectified-left coords)."""

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    disparity_gt: NDArray[np.float32]   # px, x_right = x_left - d; NaN outside the object
    silhouette: NDArray[np.bool_]
    occluded: NDArray[np.bool_]         # object pixels the right camera does not see
    depth_mm: NDArray[np.float32]       # rectified-left camera z; NaN outside the object
    height01: NDArray[np.float32]       # relief height of the pair's face; NaN outside
    min_disparity: int
    max_disparity: int
    rig: StereoRig
    time_s: float
    hard_case: str | None
    look: str | None = None
    camera: str = "ideal"
    #: rows of the second field show the scene this much later (0: one instant)
    field_dt_s: float = 0.0

    @property
    def valid(self) -> NDArray[np.bool_]:
        """Pixels a matcher is scored on: object, visible in both views, finite truth."""
        return self.silhouette & ~self.occluded & np.isfinite(self.disparity_gt)


@lru_cache(maxsize=16)
def _walker(centre: tuple[float, float, float], size: tuple[float, float, float],
            seed: int, look: str | None) -> WalkerScene:
    options = look_options(look) if look is not None else None
    return WalkerScene(np.asarray(centre), np.asarray(size), seed=seed, options=options)


def walker_for(scene: SceneConfig, seed: int | None = None,
               look: str | None = None) -> WalkerScene:
    """The (cached) synthetic walker of a scene's box, in look ``look`` (None: the
    original options)."""
    if look is not None:
        check_look(look)
    return _walker(tuple(scene.box.centre_m), tuple(scene.box.size_m),
                   scene.seed if seed is None else seed, look)


def resolve_camera(look: str | None, camera: str | None) -> tuple[str, DvCameraModel | None]:
    """(camera name, its model or None for ideal): None means dv with a look, else ideal."""
    name = camera if camera is not None else ("dv" if look is not None else "ideal")
    return name, camera_model(name)


def _dv_frame(walker: WalkerScene, cam: PinholeCamera, time_s: float, model: DvCameraModel,
              response: CameraResponse, *, hard_case: str | None, anchor: PinholeCamera,
              noise: bool, salt: str, first: NDArray[np.float32] | None = None
              ) -> NDArray[np.uint8]:
    def radiance(c: PinholeCamera, t: float) -> NDArray[np.float32]:
        return walker.render_radiance(c, t, hard_case=hard_case, anchor_camera=anchor,
                                      color=False)[0]
    rng = frame_rng(walker.seed, cam, time_s, salt) if noise else None
    frame, _stats = capture(radiance, cam, time_s, model, response, rng, first=first)
    return frame


def camera_frames(scene: SceneConfig, pair_name: str, time_s: float, *,
                  size: tuple[int, int] | None = None, hard_case: str | None = None,
                  seed: int | None = None, noise: bool = True, look: str | None = None,
                  camera: str | None = None) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """(left, right) frames (H, W, 3) uint8 of the pair's *physical* cameras at ``time_s``,
    as a synthetic camera delivers them (``look`` and ``camera`` as in the module doc;
    ``hard_case``: a render-level case, placed for the left camera). ``seed`` defaults
    to the scene's."""
    rig = StereoRig.from_pair(scene.pair(pair_name), scene, size=size)
    walker = walker_for(scene, seed, look)
    _name, model = resolve_camera(look, camera)
    if model is None:
        return tuple(walker.render(cam, time_s, hard_case=hard_case, noise=noise,  # type: ignore[return-value]
                                   anchor_camera=rig.left).color
                     for cam in (rig.left, rig.right))
    responses = pair_responses(walker.seed, pair_name, model)
    return tuple(_dv_frame(walker, cam, time_s, model, resp, hard_case=hard_case,  # type: ignore[return-value]
                           anchor=rig.left, noise=noise, salt=side)
                 for cam, resp, side in ((rig.left, responses[0], "left"),
                                         (rig.right, responses[1], "right")))


def stereo_sample(scene: SceneConfig, pair_name: str, time_s: float, *,
                  size: tuple[int, int] | None = None, hard_case: str | None = None,
                  seed: int = 0, noise: bool = True, look: str | None = None,
                  camera: str | None = None) -> StereoSample:
    """Render pair ``pair_name`` of ``scene`` at ``time_s`` with exact stereo ground truth.

    ``size`` (W, H) rescales the cameras; ``hard_case`` is any name of
    ``common.synthetic.HARD_CASES`` (render-level ones go to the renderer, image-level ones
    are applied to the rendered pair with a generator seeded from ``seed`` and the time);
    ``look`` / ``camera`` / ``noise``: see the module docstring.
    """
    rig = StereoRig.from_pair(scene.pair(pair_name), scene, size=size)
    walker = walker_for(scene, seed, look)
    cam_name, model = resolve_camera(look, camera)
    render_case = None if hard_case in IMAGE_CASES else hard_case
    # camera-relative cases (touching_border, ...) place the figure for the left camera;
    # both views must see that same figure
    if model is None:
        lv = walker.render(rig.rect_left, time_s, hard_case=render_case, noise=noise,
                           anchor_camera=rig.rect_left)
        rv = walker.render(rig.rect_right, time_s, hard_case=render_case, noise=noise,
                           anchor_camera=rig.rect_left)
        left, right = lv.color, rv.color
    else:
        responses = pair_responses(walker.seed, pair_name, model)
        images = []
        views = []
        for cam, resp, side in ((rig.rect_left, responses[0], "left"),
                                (rig.rect_right, responses[1], "right")):
            radiance, view = walker.render_radiance(cam, time_s, hard_case=render_case,
                                                    anchor_camera=rig.rect_left, color=False)
            views.append(view)
            images.append(_dv_frame(walker, cam, time_s, model, resp, hard_case=render_case,
                                    anchor=rig.rect_left, noise=noise, salt=side,
                                    first=radiance))
        lv, rv = views
        left, right = images

    sil = np.asarray(lv.silhouette, dtype=bool)
    pts = np.asarray(lv.points_m, dtype=np.float64)
    u_l = np.arange(rig.left.width, dtype=np.float64)[None, :]
    uv_r, z_r = rig.rect_right.project(pts)
    disparity = (u_l - uv_r[..., 0]).astype(np.float32)
    disparity[~sil] = np.nan

    # occluded: the right camera's visible surface at the projected spot is nearer
    h, w = sil.shape
    occluded = np.zeros_like(sil)
    with np.errstate(invalid="ignore"):
        xr = np.rint(uv_r[..., 0])
        yr = np.rint(uv_r[..., 1])
        inside = sil & (xr >= 0) & (xr < w) & (yr >= 0) & (yr < h)
    xi = np.where(inside, xr, 0).astype(np.intp)
    yi = np.where(inside, yr, 0).astype(np.intp)
    z_seen = np.asarray(rv.depth_m, dtype=np.float64)[yi, xi]
    occluded[inside] = z_seen[inside] < z_r[inside] - OCCLUSION_TOLERANCE_M
    occluded |= sil & ~inside

    depth_mm = np.where(sil, np.asarray(lv.depth_m, np.float64) * 1e3, np.nan).astype(np.float32)
    height = rig.points_to_height(pts)
    height[~sil] = np.nan

    if hard_case in IMAGE_CASES:
        rng = np.random.default_rng([seed, int(round(time_s * 1000))])
        left, right = apply_image_case(left, right, hard_case, rng)
    if left.shape[:2] != sil.shape:
        # 'tiny' crops both images identically (the centre): crop the truth the same way;
        # disparities are unchanged because both views lose the same columns
        th, tw = left.shape[:2]
        y0, x0 = max(0, (h - th) // 2), max(0, (w - tw) // 2)
        win = (slice(y0, y0 + th), slice(x0, x0 + tw))
        disparity, sil, occluded = disparity[win], sil[win], occluded[win]
        depth_mm, height = depth_mm[win], height[win]
    dmin, dmax = rig.disparity_range_px()
    if np.isfinite(disparity).any():
        # a case that takes the object out of the box (a ball filling the frame in front of
        # the camera) needs the range of where it really is: a matcher given the box's range
        # could not find it, and the case is about a frame full of object, not about range
        dmin = min(dmin, int(np.floor(np.nanmin(disparity))) - 1)
        dmax = max(dmax, int(np.ceil(np.nanmax(disparity))) + 1)
    return StereoSample(left=left, right=right, disparity_gt=disparity, silhouette=sil,
                        occluded=occluded, depth_mm=depth_mm, height01=height,
                        min_disparity=dmin, max_disparity=dmax, rig=rig, time_s=time_s,
                        hard_case=hard_case, look=look, camera=cam_name,
                        field_dt_s=model.field_dt_s if model is not None else 0.0)
