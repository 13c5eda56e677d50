"""Stereo ground truth: the synthetic scene rendered through a pair's rectified cameras.

Rendering straight from the rectified cameras makes every figure exact: the rectified
images, the true disparity of each left pixel (its surface point projected into the right
camera), which object pixels the right camera cannot see (occlusion), and the depth. This
is what the stereo benchmark, the stereo regression tests and the renderer's
estimated-depth comparison score against. Image-level hard cases (noise, mismatched
cameras, a badly mounted rig ...) are applied after the exact render.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from common.geometry import StereoRig
from common.scene import SceneConfig
from common.synthetic import IMAGE_CASES, WalkerScene, apply_image_case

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

    @property
    def valid(self) -> NDArray[np.bool_]:
        """Pixels a matcher is scored on: object, visible in both views, finite truth."""
        return self.silhouette & ~self.occluded & np.isfinite(self.disparity_gt)


@lru_cache(maxsize=8)
def _walker(centre: tuple[float, float, float], size: tuple[float, float, float],
            seed: int) -> WalkerScene:
    return WalkerScene(np.asarray(centre), np.asarray(size), seed=seed)


def walker_for(scene: SceneConfig, seed: int | None = None) -> WalkerScene:
    """The (cached) synthetic walker of a scene's box."""
    return _walker(tuple(scene.box.centre_m), tuple(scene.box.size_m),
                   scene.seed if seed is None else seed)


def stereo_sample(scene: SceneConfig, pair_name: str, time_s: float, *,
                  size: tuple[int, int] | None = None, hard_case: str | None = None,
                  seed: int = 0, noise: bool = True) -> StereoSample:
    """Render pair ``pair_name`` of ``scene`` at ``time_s`` with exact stereo ground truth.

    ``size`` (W, H) rescales the cameras; ``hard_case`` is any name of
    ``common.synthetic.HARD_CASES`` (render-level ones go to the renderer, image-level ones
    are applied to the rendered pair with a generator seeded from ``seed`` and the time).
    """
    rig = StereoRig.from_pair(scene.pair(pair_name), scene, size=size)
    walker = walker_for(scene, seed)
    render_case = None if hard_case in IMAGE_CASES else hard_case
    # camera-relative cases (touching_border, ...) place the figure for the left camera;
    # both views must see that same figure
    lv = walker.render(rig.rect_left, time_s, hard_case=render_case, noise=noise,
                       anchor_camera=rig.rect_left)
    rv = walker.render(rig.rect_right, time_s, hard_case=render_case, noise=noise,
                       anchor_camera=rig.rect_left)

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

    left, right = lv.colour, rv.colour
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
                        hard_case=hard_case)
