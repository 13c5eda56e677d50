"""The surface at each depth edge of a half-resolution match, decided at full resolution.

Stage 5 of the client pipeline, after the half-resolution path of the semi-global matcher
(sgm.py: a whole frame with a wide range is matched on images reduced once). Reduced, a
depth edge is blurred over a reduced pixel or more, and the aggregation and the occlusion
fill there favour one surface: a band of 4-16 full-resolution pixels along each edge takes
the wrong one (realtex tuning pairs: most of the 0.9-point gap in bad-2 between the half-
and the full-resolution match lies 0-16 px from a depth edge, at errors of 10-45 px).

This step goes back to the full-resolution images there. Near a depth edge of the reduced
map (its largest and smallest disparity over a 5x5 reduced neighbourhood more than
``jump_px`` apart, ``JUMP_PX`` by default) each full-resolution pixel compares three
candidates: its own upsampled estimate and the two surfaces met nearby (that
neighbourhood's largest and smallest disparity). Each is scored by a window (7x7 full-
resolution pixels by default) of truncated grey
differences between the left image and the right image sampled at the candidate (linear
along the row), each window pixel weighted by how close its grey is to the centre pixel's
(adaptive support weights, Yoon & Kweon 2006; here 1 / (1 + (dI / 10)^2)), so the part of
the window on the other surface hardly counts. The lowest cost wins. The right image is
first brought to the left's gain and offset (global moments over the ROI: without this
the cameras' exposure difference decides instead of the surface, and the tuning pairs
gain nothing). Pixels whose window leaves the image keep their estimate, as do pixels away
from edges.

One numba kernel does the work over the edge pixels only (about 7 % of a frame), split
over the matcher's threads; a pixel that already carries one of the two surfaces (most do:
the upsampling keeps the nearest estimate at an edge) scores two candidates, not three.
4-6 ms a 720x576 frame on this 2-core host. A window without texture (``MIN_TEXTURE``:
the blue screen around a person in a whole frame) keeps its estimate: every candidate
scores alike there. Realtex tuning pairs, bad-2 of the default
``match()``: 2.35 -> 1.67 % (a 7x7 window: 1.66 % at 4 ms more; full resolution
throughout, ``preset="precise"``: 1.49 % at 5x the time). The default window is 7x7 since
the texture floor paid for it: walker whole frames of the tuning split 4.93 -> 4.81 %,
realtex 1.30 -> 1.28 %, at 2-3 ms more.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.bands import BandRunner, split_even
from capture_client.stereo.inputs import gain_offset
from capture_client.stereo.sgm_kernels import JIT_OPTIONS

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]

#: grey difference at which a window pixel's support weight falls to 1/2
SUPPORT_GREY = 10.0
#: a grey difference counts at most this much (occluded or specular window pixels)
TRUNCATE_GREY = 20.0
#: side of the reduced neighbourhood whose extremes are the two surfaces met nearby
NEIGHBOURHOOD_PX = 5
#: a reduced pixel is near a depth edge when its neighbourhood's disparities span more
#: than this (full-resolution px): walker whole frames of the tuning split 4.86 % at 1.5,
#: 4.62 % at 1.0 (2 ms more), realtex tuning pairs 1.29 % either way
JUMP_PX = 1.0
#: least mean squared horizontal gradient (grey levels per px, squared) over a pixel's
#: window for its surface to be decided: on a plain patch every candidate scores alike
#: and the choice is the sensor noise's (white noise of 1.5 grey levels, the walker's
#: cameras, alone gives 0.42). On the blue screen beside the person the reduced map's
#: noise made 40-50 % of a whole walker frame 'edges'. Walker whole frames of the tuning
#: split: 67 ms a match without the floor, 40 ms with it, bad-2 4.55 and 4.56 %; realtex
#: tuning pairs 1.30 and 1.28 % (a floor of 1.0: 37 ms, 4.62 %)
MIN_TEXTURE = 0.5


def decide_edge_layers(left: F32, right: F32, disp: F32, reduced: F32, dmin: float,
                       dmax: float, roi: tuple[int, int, int, int],
                       mask: BoolArray | None = None, *, window_px: int = 5,
                       jump_px: float = JUMP_PX, run: BandRunner | None = None,
                       threads: int = 1, min_texture: float = MIN_TEXTURE) -> int:
    """Re-decide, in place, the pixels of ``disp`` near the depth edges of ``reduced``.

    left, right: (H, W) float32 grey of the rectified pair; disp: (H, W) float32 full-
    resolution disparity (NaN = none), upsampled from ``reduced``: (ceil(H/2), ceil(W/2))
    float32, the half-resolution disparity already in full-resolution units. Only finite
    pixels of ``disp`` inside ``roi`` (y0, y1, x0, x1) change, and only to a value in
    [dmin, dmax], and only where the window has texture (``min_texture``, see
    :data:`MIN_TEXTURE`; 0 = everywhere); ``mask`` (H, W) limits the gain/offset
    statistics. ``run`` splits the
    edge pixels over ``threads`` workers (inline without it). Returns the number of reduced
    edge pixels of which at least one full-resolution pixel took another surface.
    """
    if window_px < 3 or window_px % 2 == 0:
        raise ValueError(f"window_px must be odd and >= 3, got {window_px}")
    y0, y1, x0, x1 = roi
    if y1 <= y0 or x1 <= x0:
        return 0
    fin = np.isfinite(reduced)
    k = np.ones((NEIGHBOURHOOD_PX, NEIGHBOURHOOD_PX), np.uint8)
    big = np.float32(1e6)
    lo = cv2.erode(np.where(fin, reduced, big), k)
    hi = cv2.dilate(np.where(fin, reduced, -big), k)
    band = (hi - lo > jump_px) & (lo < big) & (hi > -big)
    band[:y0 // 2] = False
    band[(y1 + 1) // 2:] = False
    band[:, :x0 // 2] = False
    band[:, (x1 + 1) // 2:] = False
    if min_texture > 0:
        band &= _window_texture(left, roi, window_px, band.shape) >= min_texture
    ys, xs = np.nonzero(band)
    if ys.size == 0:
        return 0
    gain, offset = _roi_gain_offset(left, right, roi, mask)
    np.clip(lo, dmin, dmax, out=lo)
    np.clip(hi, dmin, dmax, out=hi)
    ys32, xs32 = ys.astype(np.int32), xs.astype(np.int32)
    changed = np.zeros(ys.size, np.uint8)

    def part(ka: int, kb: int) -> None:
        _decide(left, right, disp, lo, hi, ys32, xs32, (y0, y1, x0, x1), window_px // 2,
                np.float32(SUPPORT_GREY),
                np.float32(gain), np.float32(offset), np.float32(TRUNCATE_GREY), ka, kb,
                changed)

    bands = split_even(0, ys.size, threads, 256)
    if run is None or len(bands) == 1:
        for ka, kb in bands:
            part(ka, kb)
    else:
        run(part, bands)
    return int(changed.sum())


def _window_texture(left: F32, roi: tuple[int, int, int, int], window_px: int,
                    shape: tuple[int, int]) -> F32:
    """Mean squared horizontal gradient (Sobel, grey levels per px) over each full-
    resolution pixel's ``window_px`` window, averaged over the 2x2 pixels of each reduced
    pixel: (H2, W2) = ``shape``, 0 outside ``roi`` and its window's margin."""
    y0, y1, x0, x1 = roi
    a, b = max(0, y0 - window_px) & ~1, min(left.shape[0], y1 + window_px)
    c, d = max(0, x0 - window_px) & ~1, min(left.shape[1], x1 + window_px)
    gx = cv2.Sobel(left[a:b, c:d], cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    en = cv2.blur(gx * gx, (window_px, window_px))
    red = cv2.resize(en, ((d - c + 1) // 2, (b - a + 1) // 2), interpolation=cv2.INTER_AREA)
    out = np.zeros(shape, np.float32)
    h2, w2 = min(shape[0] - a // 2, red.shape[0]), min(shape[1] - c // 2, red.shape[1])
    out[a // 2:a // 2 + h2, c // 2:c // 2 + w2] = red[:h2, :w2]
    return out


def _roi_gain_offset(left: F32, right: F32, roi: tuple[int, int, int, int],
                     mask: BoolArray | None) -> tuple[float, float]:
    """Gain and offset that bring the right image's grey to the left's: the ratio of their
    spreads and the difference of their means over the ROI (every 4th pixel; inside the
    mask where there is one)."""
    y0, y1, x0, x1 = roi
    sub = (slice(y0, y1, 4), slice(x0, x1, 4))
    a, b = left[sub], right[sub]
    if mask is not None:
        m = mask[sub]
        a, b = a[m], b[m]
    if a.size < 16:
        return 1.0, 0.0
    return gain_offset(a, b)


@numba.njit(**JIT_OPTIONS)
def _decide(left: F32, right: F32, disp: F32, lo: F32, hi: F32, ys: NDArray[np.int32],
            xs: NDArray[np.int32], roi: tuple[int, int, int, int], rad: int, support: np.float32,
            gain: np.float32, offset: np.float32, cap: np.float32, ka: int, kb: int,
            changed: NDArray[np.uint8]) -> None:  # pragma: no cover - compiled
    """For the reduced edge pixels ka:kb (ys[k], xs[k]), their 2x2 full-resolution pixels
    choose between their own estimate and lo / hi there; changed[k] = 1 where one did."""
    h, w = left.shape
    y0, y1, x0, x1 = roi
    inv_support = np.float32(1.0) / support
    for k in range(ka, kb):
        a, b = ys[k], xs[k]
        for sub in range(4):
            y = 2 * a + (sub >> 1)
            x = 2 * b + (sub & 1)
            if y < y0 or y >= y1 or x < x0 or x >= x1:
                continue
            d0 = disp[y, x]
            if not np.isfinite(d0):
                continue
            c1, c2 = lo[a, b], hi[a, b]
            n0, n1, n2 = int(np.floor(d0)), int(np.floor(c1)), int(np.floor(c2))
            f0, f1, f2 = d0 - n0, c1 - n1, c2 - n2
            # every tap in the image: x - rad - n - 1 >= 0 and x + rad - n < w for each n
            n_hi = max(n0, max(n1, n2)) + 1
            n_lo = min(n0, min(n1, n2))
            if y - rad < 0 or y + rad >= h or x - rad < 0 or x + rad >= w or \
                    x - rad - n_hi < 0 or x + rad - n_lo >= w:
                continue
            g = left[y, x]
            # most edge pixels already carry one of the two surfaces (the upsampling keeps
            # the nearest estimate at an edge): then their own cost is that surface's
            own = d0 != c1 and d0 != c2
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            for dy in range(-rad, rad + 1):
                row_l = left[y + dy]
                row_r = right[y + dy]
                for dx in range(-rad, rad + 1):
                    xx = x + dx
                    v = row_l[xx]
                    t = (v - g) * inv_support
                    q = np.float32(1.0) / (np.float32(1.0) + t * t)
                    # the right image at xx - c: between columns xx - n (weight 1 - f) and
                    # xx - n - 1 (weight f)
                    r1 = row_r[xx - n1] + f1 * (row_r[xx - n1 - 1] - row_r[xx - n1])
                    r2 = row_r[xx - n2] + f2 * (row_r[xx - n2 - 1] - row_r[xx - n2])
                    s1 += q * min(abs(v - (gain * r1 + offset)), cap)
                    s2 += q * min(abs(v - (gain * r2 + offset)), cap)
                    if own:
                        r0 = row_r[xx - n0] + f0 * (row_r[xx - n0 - 1] - row_r[xx - n0])
                        s0 += q * min(abs(v - (gain * r0 + offset)), cap)
            if not own:
                s0 = s1 if d0 == c1 else s2
            if s1 < s0 and s1 <= s2:
                disp[y, x] = c1
                changed[k] = 1
            elif s2 < s0 and s2 < s1:
                disp[y, x] = c2
                changed[k] = 1


def warm_up() -> None:
    """Compile (or load from the cache) the kernel on a tiny step, for stereo.warm_up."""
    rng = np.random.default_rng(0)
    left = rng.uniform(0, 255, (32, 64)).astype(np.float32)
    right = np.roll(left, -2, axis=1)
    disp = np.full((32, 64), 2.0, np.float32)
    disp[:, 32:] = 6.0
    decide_edge_layers(left, right, disp, np.ascontiguousarray(disp[::2, ::2]), 0.0, 8.0,
                       (0, 32, 0, 64))
