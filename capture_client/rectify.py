"""Stage 3 of the client chain: rectification of a raw pair on the rig's precomputed maps.

The verged pair's maps (``common.geometry.StereoRig.maps``) put corresponding points on one
row. :class:`WindowRectifier` remaps only the windows the chain reads: the left frame over
the object region's box (where the matte may find the object), the right one, once the
silhouette is known, over its rows and the columns its disparities reach; the rest stays
black. :func:`rectified_valid_mask` / :func:`object_region` (built once per calibration) say
where a rectified frame holds camera data at all: the black wedges along a verged pair's
rectified borders are never foreground. :func:`check_camera_frame` refuses a camera frame the
calibration does not fit with one clear error.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError
from common.geometry import StereoRig

#: a rectangle as OpenCV gives it: (x, y, width, height) px
Box = tuple[int, int, int, int]


def silhouette_box(mask: NDArray[np.bool_]) -> Box:
    """(x, y, w, h) of the (H, W) bool ``mask``'s set pixels (w = h = 0 when none): the one
    region of interest the chain computes after the matte and carries to its later stages."""
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(mask).view(np.uint8))
    return int(x), int(y), int(w), int(h)


def rectified_valid_mask(rig: StereoRig, erode_px: int = 1) -> NDArray[np.bool_]:
    """(H, W) bool: the rectified left pixels that hold camera data, from the rig's maps.

    A ones image remapped with the same maps (bilinear, constant 0 outside) is below one
    wherever a pixel takes any of its value from outside the camera image: the black wedges
    along the borders of a verged pair's rectified frame, and the darkened pixel or so along
    their edge. ``erode_px`` more pixels go for margin. The frame's own edge is not eroded.
    """
    (l1, l2), _ = rig.maps
    ones = np.full((rig.left.height, rig.left.width), 255, np.uint8)
    covered = cv2.remap(ones, l1, l2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=0)
    valid = np.where(covered == 255, 255, 0).astype(np.uint8)
    if erode_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * erode_px + 1, 2 * erode_px + 1))
        valid = cv2.erode(valid, k, borderType=cv2.BORDER_CONSTANT, borderValue=255)
    return valid > 0


def object_region(rig: StereoRig, border_erode_px: int = 1,
                  box_margin_px: int | None = None) -> NDArray[np.bool_]:
    """(H, W) bool: where the object can be in the rectified left image — the pixels that
    hold camera data (:func:`rectified_valid_mask`, ``border_erode_px`` more off its
    wedges), inside the box's projection (+ ``box_margin_px``) unless that is None. Nothing
    outside it is ever foreground."""
    region = rectified_valid_mask(rig, border_erode_px)
    if box_margin_px is not None:
        x, y, w, h = rig.box_roi_px(box_margin_px)
        inside = np.zeros_like(region)
        inside[y:y + h, x:x + w] = True
        region &= inside
    return region


@dataclass(frozen=True)
class Window:
    """A rectangle of the rectified frame: rows y0:y1, columns x0:x1."""

    y0: int
    y1: int
    x0: int
    x1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y1), slice(self.x0, self.x1)

    @property
    def empty(self) -> bool:
        return self.y1 <= self.y0 or self.x1 <= self.x0


def check_camera_frame(rig: StereoRig, side: str, img: NDArray[np.uint8]) -> None:
    """A clear error for a camera frame the pair's calibration does not fit: not BGR
    (H, W, 3), or another size than the rig's."""
    want = (rig.left.height, rig.left.width)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ConfigError(f"the {side} camera delivers frames of shape {img.shape}, the chain "
                          "needs BGR (H, W, 3)", key=f"pairs.{rig.face}")
    if img.shape[:2] != want:
        raise ConfigError(
            f"the {side} camera delivers {img.shape[1]}x{img.shape[0]} frames, the pair is "
            f"calibrated for {want[1]}x{want[0]}", key=f"pairs.{rig.face}",
            hint="set the scene's frames.width/height (or --size) to the camera's size, or "
                 "calibrate at this size")


class WindowRectifier:
    """Rectifies a raw pair on the rig's precomputed maps, only where the chain reads.

    The maps are per output pixel, so remapping a window of them gives that window of the
    rectified frame exactly. The left frame is rectified over the object region's bounding
    box (where the matte may find the object) plus ``context_px``; the right one, once the
    silhouette is known, over the silhouette's rows and the columns its disparities reach
    (x_right = x_left - d for d in [dmin, dmax]), plus ``context_px`` for the matcher's
    filters. The rest of both frames is black. The frames returned are this object's
    buffers, overwritten by the next call (one rectifier per worker).
    """

    def __init__(self, rig: StereoRig, region: NDArray[np.bool_], dmin: int, dmax: int,
                 context_px: int) -> None:
        self.rig = rig
        self.dmin, self.dmax = dmin, dmax
        self.context_px = context_px
        h, w = rig.left.height, rig.left.width
        self.full = Window(0, h, 0, w)
        x, y, bw, bh = cv2.boundingRect(region.astype(np.uint8))
        self.left_window = self._grown(Window(y, y + bh, x, x + bw), 0, 0)
        (l1, l2), (r1, r2) = rig.maps
        win = self.left_window.slices
        self._left_maps = (np.ascontiguousarray(l1[win]), np.ascontiguousarray(l2[win]))
        self._right_maps = (r1, r2)
        self._left = np.zeros((h, w, 3), np.uint8)
        self._right = np.zeros((h, w, 3), np.uint8)
        self._right_written = Window(0, 0, 0, 0)

    def _grown(self, win: Window, left_px: int, right_px: int) -> Window:
        """``win`` widened by ``left_px`` / ``right_px`` columns and the context, clipped."""
        if self.context_px <= 0:
            return self.full
        c, f = self.context_px, self.full
        return Window(max(0, win.y0 - c), min(f.y1, win.y1 + c),
                      max(0, win.x0 - left_px - c), min(f.x1, win.x1 + right_px + c))

    def left(self, raw: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The rectified left frame (H, W, 3) uint8 over the object region's window."""
        check_camera_frame(self.rig, "left", raw)
        win = self.left_window
        if not win.empty:
            self._left[win.slices] = cv2.remap(raw, *self._left_maps, cv2.INTER_LINEAR)
        return self._left

    def right_window(self, box: Box) -> Window:
        """The right frame's window the matcher reads for a silhouette with bounding box
        ``box`` (:func:`silhouette_box`; empty if it is)."""
        x, y, bw, bh = box
        if bw == 0 or bh == 0:
            return Window(0, 0, 0, 0)
        return self._grown(Window(y, y + bh, x, x + bw), self.dmax, -self.dmin)

    def right(self, raw: NDArray[np.uint8], box: Box) -> NDArray[np.uint8]:
        """The rectified right frame (H, W, 3) uint8 over the window of the silhouette whose
        bounding box is ``box``."""
        check_camera_frame(self.rig, "right", raw)
        win = self.right_window(box)
        if win.empty:
            return self._right
        old = self._right_written
        if not old.empty and win != old:   # what the last frame wrote is not this frame's
            self._right[old.slices] = 0
        r1, r2 = self._right_maps
        ys, xs = win.slices
        self._right[ys, xs] = cv2.remap(raw, r1[ys, xs], r2[ys, xs], cv2.INTER_LINEAR)
        self._right_written = win
        return self._right
