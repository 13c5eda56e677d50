"""Blue-screen matting of the reference (left) camera: silhouette and object-only frame.

Stage 4 of the per-pair pipeline. A pixel is background when its HSV color lies in a
band around the key color (thesis: the median of the first frame +/- a band): hue within
``hue_band_deg`` of the key's hue, saturation and value above fractions of the key's.
Hue is meaningless for grey, black and white pixels (max == min), so a pixel below an
absolute saturation or value floor is *never* background, whatever its hue says; shadows
on the blue floor are darker but keep the key's hue and saturation, so the value band
reaches down to ``value_min_frac`` of the key. The raw key is cleaned by connected
components (specks below ``speck_area_px`` removed, enclosed holes below ``hole_area_px``
filled; both keep one-pixel-wide limbs, which an opening would erase), optionally by
morphology. Blue spill: keyed-out pixels touching the object whose chromaticity is off the
key's (a shadow keeps it) are taken back, and the key color spilled onto the object's rim
is removed in a thin band along the silhouette edge. Objects smaller than
``speck_area_px`` count as specks. Empty frames give an all-false silhouette and an all-zero
object frame; all-foreground frames give an all-true silhouette and the frame itself.
Pixels a rectified frame takes from outside the camera image (the black wedges along its
borders) are never foreground: ``valid`` (built once from the rectification maps, see
``capture_client.pipeline.rectified_valid_mask``) is ANDed into the key before anything
else, so those wedges neither join the silhouette nor stretch its rectangle over the frame.
Everything is OpenCV inRange / connected-component work on the object's rectangle: a few
ms at 720 x 576.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.scene import MatteConfig

log = logging.getLogger(__name__)

U8 = NDArray[np.uint8]

#: key used when 'auto' finds no saturated color in the first frame (a chroma blue)
DEFAULT_KEY_BGR: tuple[int, int, int] = (185, 80, 25)


@dataclass(frozen=True)
class MatteResult:
    """silhouette: (H, W) bool object pixels; object_bgr: (H, W, 3) uint8, background zeroed
    and the edge despilled; alpha: (H, W) uint8, 255 on the object, 0 elsewhere."""

    silhouette: NDArray[np.bool_]
    object_bgr: U8
    alpha: U8


def _check_frame(frame: NDArray[Any]) -> U8:
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
        shape = getattr(frame, "shape", None)
        raise ValueError(f"matting needs a BGR frame of shape (H, W, 3), got {shape}")
    if frame.dtype != np.uint8:
        raise ValueError(f"matting needs a uint8 frame, got {frame.dtype}")
    return np.ascontiguousarray(frame)


def _valid_u8(valid: NDArray[Any] | None, shape: tuple[int, ...] | None = None) -> U8 | None:
    """A bool ``valid`` mask as 0/255 uint8 (None stays None), checked against ``shape``."""
    if valid is None:
        return None
    v = np.asarray(valid)
    if v.ndim != 2 or (shape is not None and v.shape != shape):
        raise ValueError(f"matting: the valid mask must be (H, W) like the frame "
                         f"{shape}, got {v.shape}")
    return np.where(v.astype(bool, copy=False), 255, 0).astype(np.uint8)


DEFAULT_MATTE = MatteConfig()


def key_from_frame(frame: U8, config: MatteConfig = DEFAULT_MATTE) -> tuple[int, int, int]:
    """The 'auto' key: per-channel median of the saturated, not-dark pixels of the frame's
    border strip (``auto_region='border'``) or whole frame, BGR.

    Unsaturated and dark pixels are left out so the black margins of a rectified frame and
    grey clothes do not pull the median. Falls back from the border to the whole frame, and
    to ``DEFAULT_KEY_BGR`` (with a warning) when the frame has no saturated color at all.
    """
    frame = _check_frame(frame)
    h, w = frame.shape[:2]
    regions: list[U8] = []
    if config.auto_region == "border" and h > 2 and w > 2:
        b = max(1, int(round(config.border_frac * min(h, w))))
        regions.append(np.concatenate([frame[:b].reshape(-1, 3), frame[-b:].reshape(-1, 3),
                                       frame[b:-b, :b].reshape(-1, 3),
                                       frame[b:-b, -b:].reshape(-1, 3)]))
    regions.append(frame.reshape(-1, 3))
    for pixels in regions:
        if not len(pixels):
            continue
        hsv = cv2.cvtColor(pixels.reshape(-1, 1, 3), cv2.COLOR_BGR2HSV).reshape(-1, 3)
        good = (hsv[:, 1] >= max(config.min_saturation, 60)) & (hsv[:, 2] >= max(config.min_value,
                                                                             40))
        if good.sum() >= max(16, 0.05 * len(pixels)):
            med = np.median(pixels[good], axis=0)
            return int(med[0]), int(med[1]), int(med[2])
    log.warning("no saturated background color in the frame for the 'auto' key; using "
                "%s (set the scene's background.key explicitly)", DEFAULT_KEY_BGR)
    return DEFAULT_KEY_BGR


def _hsv_ranges(key_bgr: tuple[int, int, int],
                config: MatteConfig) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """``cv2.inRange`` (low, high) HSV bounds of the background (two when the hue wraps)."""
    key_hsv = cv2.cvtColor(np.array([[key_bgr]], dtype=np.uint8), cv2.COLOR_BGR2HSV)[0, 0]
    kh, ks, kv = int(key_hsv[0]), int(key_hsv[1]), int(key_hsv[2])
    s_lo = int(np.ceil(max(config.min_saturation, config.sat_min_frac * ks)))
    v_lo = int(np.ceil(max(config.min_value, config.value_min_frac * kv)))
    half = int(np.floor(config.hue_band_deg / 2.0 + 1e-9))     # OpenCV hue is degrees / 2
    if 2 * half + 1 >= 180:
        hues = [(0, 179)]
    elif kh - half < 0:
        hues = [(0, kh + half), (180 + kh - half, 179)]
    elif kh + half > 179:
        hues = [(kh - half, 179), (0, kh + half - 180)]
    else:
        hues = [(kh - half, kh + half)]
    return [((lo, s_lo, v_lo), (hi, 255, 255)) for lo, hi in hues]


def _grow_spilled_edge(frame: U8, fg: U8, key_bgr: tuple[int, int, int],
                       min_dist: float) -> U8:
    """``fg`` plus the keyed-out pixels next to it whose chromaticity is off the key's.

    An object rim lit by the screen mixes object and key color and can pass the HSV test;
    a shadow on the screen keeps the key's chromaticity b:g:r (it is only darker), so the
    chromaticity distance tells the two apart where the hue band cannot.
    """
    if min_dist <= 0 or not fg.any():
        return fg
    ring = cv2.subtract(cv2.dilate(fg, np.ones((3, 3), np.uint8)), fg)
    ys, xs = np.nonzero(ring)
    if not len(ys):
        return fg
    px = frame[ys, xs].astype(np.float32) + 1.0
    chroma = px / px.sum(axis=1, keepdims=True)
    key = np.asarray(key_bgr, dtype=np.float32) + 1.0
    dist = np.abs(chroma - key / key.sum()).sum(axis=1)
    grow = dist > min_dist
    out = fg.copy()
    out[ys[grow], xs[grow]] = 255
    return out


def _edge_coverage(frame: U8, fg: U8, key_bgr: tuple[int, int, int], window_px: int = 5
                   ) -> U8:
    """Re-decide the pixels on the silhouette's edge by how much of them the object covers.

    An edge pixel mixes object and screen color. The HSV key calls it foreground as soon
    as it leaves the key's band, so the matte came out about 1 px too wide all round (and
    the spill rim grow made it so everywhere): on the synthetic walker 500-800 extra pixels
    per 720x576 frame, against 10-40 missing. Here each pixel within 1 px of the edge is
    unmixed against the mean colors of the sure object (F) and sure screen (B) pixels in
    its window: coverage alpha = (c - B).(F - B) / |F - B|^2, and it is object when
    alpha >= 0.5, which is where the exact silhouette (the pixel centre) puts it. Where
    the window has no sure object pixel (a limb 1-2 px wide) or object and screen look
    alike, the key's decision stays.
    """
    if not fg.any():
        return fg
    k3 = np.ones((3, 3), np.uint8)
    sure_fg = cv2.erode(fg, k3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    sure_bg = cv2.erode(cv2.bitwise_not(fg), k3, borderType=cv2.BORDER_CONSTANT,
                        borderValue=255)
    band = cv2.subtract(cv2.dilate(fg, k3), sure_fg)
    ys, xs = np.nonzero(band)
    if not len(ys):
        return fg
    win = (window_px, window_px)
    f32 = frame.astype(np.float32)
    wf = (sure_fg > 0).astype(np.float32)
    wb = (sure_bg > 0).astype(np.float32)
    nf = cv2.boxFilter(wf, -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)[ys, xs]
    nb = cv2.boxFilter(wb, -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)[ys, xs]
    sf = cv2.boxFilter(f32 * wf[..., None], -1, win, normalize=False,
                       borderType=cv2.BORDER_CONSTANT)[ys, xs]
    sb = cv2.boxFilter(f32 * wb[..., None], -1, win, normalize=False,
                       borderType=cv2.BORDER_CONSTANT)[ys, xs]
    key = np.asarray(key_bgr, np.float32)
    fmean = sf / np.maximum(nf, 1.0)[:, None]
    bmean = np.where((nb > 0)[:, None], sb / np.maximum(nb, 1.0)[:, None], key)
    diff = fmean - bmean
    norm2 = np.einsum("ij,ij->i", diff, diff)
    alpha = np.einsum("ij,ij->i", f32[ys, xs] - bmean, diff) / np.maximum(norm2, 1.0)
    decide = (nf > 0) & (norm2 >= 20.0 ** 2)
    out = fg.copy()
    out[ys[decide], xs[decide]] = np.where(alpha[decide] >= 0.5, 255, 0).astype(np.uint8)
    return out


def _remove_small(mask: U8, min_area: int, *, keep_border: bool, connectivity: int) -> U8:
    """``mask`` without its components smaller than ``min_area`` (except, if
    ``keep_border``, those touching the image border). Labels, then areas by counting
    (OpenCV's per-component statistics cost four times the labelling itself)."""
    if min_area <= 1 or not mask.any():
        return mask
    n, labels = cv2.connectedComponents(mask, connectivity=connectivity)
    if n <= 1:
        return mask
    keep = np.bincount(labels.ravel(), minlength=n) >= min_area
    if keep_border:
        keep[labels[0]] = True
        keep[labels[-1]] = True
        keep[labels[:, 0]] = True
        keep[labels[:, -1]] = True
    keep[0] = False
    if keep[1:].all():
        return mask
    return np.where(keep, np.uint8(255), np.uint8(0))[labels]


def _despill(frame: U8, fg: U8, key_bgr: tuple[int, int, int], width_px: int) -> U8:
    """Frame with the key's dominant channel limited to the other two's max on the rim
    (the ``width_px`` outermost object pixels), where the screen's light spills."""
    key = np.asarray(key_bgr, dtype=np.int32)
    c = int(np.argmax(key))
    others = [i for i in range(3) if i != c]
    if width_px <= 0 or key[c] - key[others].max() < 20:
        return frame
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * width_px + 1, 2 * width_px + 1))
    inner = cv2.erode(fg, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=255)
    rim = cv2.subtract(fg, inner)
    chans = list(cv2.split(frame))
    limited = cv2.min(chans[c], cv2.max(chans[others[0]], chans[others[1]]))
    chans[c] = cv2.copyTo(limited, rim, chans[c].copy())
    return cv2.merge(chans)


def matte_frame(frame: U8, key_bgr: tuple[int, int, int],
                config: MatteConfig = DEFAULT_MATTE, *,
                valid: NDArray[Any] | None = None) -> MatteResult:
    """Key ``frame`` (H, W, 3) uint8 BGR against ``key_bgr``: silhouette, object, alpha.

    ``valid``: (H, W) bool pixels that hold camera data; everything outside it is
    background (the rectification's border wedges)."""
    frame = _check_frame(frame)
    return _matte(frame, key_bgr, config, _valid_u8(valid, frame.shape[:2]))


def _matte(frame: U8, key_bgr: tuple[int, int, int], config: MatteConfig,
           valid8: U8 | None) -> MatteResult:
    """:func:`matte_frame` on a checked frame, ``valid8`` a 0/255 mask of its shape or None.

    Only the valid area's rectangle is keyed: outside it nothing can be foreground."""
    h, w = frame.shape[:2]
    alpha = np.zeros((h, w), dtype=np.uint8)
    object_bgr = np.zeros_like(frame)
    empty = MatteResult(silhouette=np.zeros((h, w), dtype=bool), object_bgr=object_bgr,
                        alpha=alpha)
    if h == 0 or w == 0:
        return MatteResult(silhouette=empty.silhouette, object_bgr=frame.copy(), alpha=alpha)
    vx, vy, vw, vh = (0, 0, w, h) if valid8 is None else cv2.boundingRect(valid8)
    if vw == 0 or vh == 0:
        return empty
    area = frame[vy:vy + vh, vx:vx + vw]
    hsv = cv2.cvtColor(area, cv2.COLOR_BGR2HSV)
    ranges = _hsv_ranges(key_bgr, config)
    bg = cv2.inRange(hsv, ranges[0][0], ranges[0][1])
    for lo, hi in ranges[1:]:
        bg = cv2.bitwise_or(bg, cv2.inRange(hsv, lo, hi))
    fg_area = cv2.bitwise_not(bg)
    if valid8 is not None:
        fg_area = cv2.bitwise_and(fg_area, valid8[vy:vy + vh, vx:vx + vw])
    if config.open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (config.open_px, config.open_px))
        fg_area = cv2.morphologyEx(fg_area, cv2.MORPH_OPEN, k)
    if config.close_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (config.close_px, config.close_px))
        fg_area = cv2.morphologyEx(fg_area, cv2.MORPH_CLOSE, k)
    # the rest works on the object's bounding rectangle (+ a margin for the edge steps):
    # everything outside it is background, and a background piece touching the rectangle's
    # edge reaches the outside, so it is not a hole
    x, y, bw, bh = cv2.boundingRect(fg_area)
    if bw == 0 or bh == 0:
        return empty
    x, y = x + vx, y + vy
    x0, y0 = max(0, x - 2), max(0, y - 2)
    x1, y1 = min(w, x + bw + 2), min(h, y + bh + 2)
    roi = frame[y0:y1, x0:x1]
    fg = np.zeros((y1 - y0, x1 - x0), np.uint8)
    # the object's rectangle within the keyed area (the margin may reach outside it)
    ax0, ay0 = max(x0, vx), max(y0, vy)
    ax1, ay1 = min(x1, vx + vw), min(y1, vy + vh)
    fg[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = fg_area[ay0 - vy:ay1 - vy, ax0 - vx:ax1 - vx]
    fg = _grow_spilled_edge(roi, fg, key_bgr, config.edge_chroma_dist)
    if config.edge_coverage:
        fg = _edge_coverage(roi, fg, key_bgr)
    fg = _remove_small(fg, config.speck_area_px, keep_border=False, connectivity=8)
    fg = cv2.bitwise_not(_remove_small(cv2.bitwise_not(fg), config.hole_area_px,
                                       keep_border=True, connectivity=4))
    if valid8 is not None:   # a grown rim or a filled hole never reaches outside either
        fg = cv2.bitwise_and(fg, valid8[y0:y1, x0:x1])
    despilled = _despill(roi, fg, key_bgr, config.despill_px)
    alpha[y0:y1, x0:x1] = fg
    object_bgr[y0:y1, x0:x1] = cv2.bitwise_and(despilled, despilled, mask=fg)
    return MatteResult(silhouette=alpha > 0, object_bgr=object_bgr, alpha=alpha)


class BlueScreenMatte:
    """Stateful wrapper: fits the key once (explicit, or 'auto' from the first frame).

    ``apply`` before ``fit`` fits on the frame it is given (the thesis' "first frame").
    ``valid``: (H, W) bool pixels that hold camera data (the rectified frame's image area),
    fixed for the calibration; outside it nothing is ever foreground.
    """

    def __init__(self, config: MatteConfig | None = None, *,
                 valid: NDArray[np.bool_] | None = None) -> None:
        self.config = config if config is not None else MatteConfig()
        self._valid8 = _valid_u8(valid)
        self.key_bgr: tuple[int, int, int] | None = (
            None if self.config.key == "auto" else tuple(self.config.key))  # type: ignore[assignment]

    def fit(self, first_frame: U8) -> tuple[int, int, int]:
        """Fix the key color (BGR) from ``first_frame`` when the config says 'auto'."""
        if self.config.key == "auto":
            self.key_bgr = key_from_frame(first_frame, self.config)
        else:
            _check_frame(first_frame)
        assert self.key_bgr is not None
        return self.key_bgr

    def apply(self, frame: U8) -> MatteResult:
        """Silhouette, object-only frame and alpha of ``frame`` (H, W, 3) uint8 BGR."""
        if self.key_bgr is None:
            self.fit(frame)
        assert self.key_bgr is not None
        frame = _check_frame(frame)
        if self._valid8 is not None and self._valid8.shape != frame.shape[:2]:
            raise ValueError(f"matting: frame {frame.shape[:2]} differs from the valid mask "
                             f"{self._valid8.shape} this matte was built with")
        return _matte(frame, self.key_bgr, self.config, self._valid8)
