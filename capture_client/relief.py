"""Stage 6 of the client chain: disparity -> the relief height the pair streams.

The relief of a pair's box face is 1 on the face nearest the pair and 0 on the far face
(``common.geometry``); :class:`ReliefMapper` converts a post-processed disparity map to it
in closed form with a per-pixel factor built once per calibration.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from capture_client.rectify import Box, silhouette_box
from common.geometry import StereoRig


class ReliefMapper:
    """Disparity -> relief height of the rig's face, with its per-pixel factor built once.

    The same conversion as ``StereoRig.disparity_to_height`` (back-project at the depth of
    the disparity, height along the face normal, clipped to [0, 1]) in closed form: a
    rectified-left pixel (u, v) at depth z = f B / (d - d_inf) lies at
    C + z R^T K^-1 (u, v, 1), so its height is alpha + beta g(u, v) / (d - d_inf) with g
    linear in (u, v). Computed over the silhouette's box only, in float32.
    """

    def __init__(self, rig: StereoRig) -> None:
        cam = rig.rect_left
        n = rig.face_normal
        e = rig.face_half_extent_m
        grad = np.linalg.inv(cam.K).T @ (cam.R @ n)      # g(u, v) = (u, v, 1) . grad
        a = float((cam.centre_m - np.asarray(rig.box.centre_m)) @ n)
        self.alpha = np.float32((a + e) / (2 * e))
        self.beta = cam.focal_px * rig.baseline_m / (2 * e)
        self.offset = np.float32(rig.disparity_offset_px)
        h, w = rig.left.height, rig.left.width
        u = np.arange(w, dtype=np.float64)[None, :]
        v = np.arange(h, dtype=np.float64)[:, None]
        self._g = ((u * grad[0] + v * grad[1] + grad[2]) * self.beta).astype(np.float32)

    def __call__(self, disparity: NDArray[np.float32], mask: NDArray[np.bool_],
                 box: Box | None = None) -> NDArray[np.float32]:
        """(H, W) float32 height in [0, 1]; NaN outside ``mask``, where the disparity is NaN
        or at/beyond infinity. ``box``: the mask's bounding box (x, y, w, h) where the chain
        already has it (``capture_client.rectify.silhouette_box``)."""
        out = np.full(disparity.shape, np.nan, dtype=np.float32)
        x, y, w, h = silhouette_box(mask) if box is None else box
        if w == 0 or h == 0:
            return out
        win = slice(y, y + h), slice(x, x + w)
        q = disparity[win] - self.offset
        with np.errstate(divide="ignore", invalid="ignore"):
            hgt = self.alpha + self._g[win] / q
        np.clip(hgt, 0.0, 1.0, out=hgt)
        keep = mask[win] & (q > 0)      # NaN compares false: no estimate stays NaN
        out[win] = np.where(keep, hgt, np.float32(np.nan))
        return out
