"""The rig's vertical misalignment, measured from a match and cancelled before the next.

Stage 5 of the client pipeline, around the matcher. Rectification puts corresponding
points on the same row; a badly mounted rig, or one knocked after calibration, leaves the
right image's content a row or two above or below the left's, and every descriptor is then
compared with the wrong row (walker hard case, 2 px: bad-2 9.9 % against 0.8 % aligned).

The match itself says by how much: with its disparity, the right image is sampled at each
sure pixel's partner on the rows ``s`` above and below (s = -3..3), brought to the left's
gain and offset, and the mean truncated grey difference to the left pixel is lowest at the
true offset (aligned tuning looks and pairs: |s| <= 0.06 px). The minimum is located to a
fraction of a row with an equiangular fit. The matcher (matcher.py) keeps the offset for
the stream and shifts the right image by it (whole rows by slicing, the fraction by a
blend of two rows) before it matches; it measures again on the first frame and every 8th
(about 1 ms at 720x576 or 256x256: 4000 sample points), and when a frame's residual offset
reaches half a row it adds it and matches that frame again, so a misaligned pair converges
in two or three passes and the frames after it cost one pass. Before a stream's first
match the mean grey of each row of the two images gives a first estimate (a disparity
moves content along the rows, hardly between them; tuning pairs and walker frames moved
0.7-2.5 rows: within 0.2 of a row), so a misaligned pair is mostly matched once: realtex
tuning pairs 0.7-1.5 rows off took 1.9-2.3x SGBM_3WAY's time with three passes, 1.0-1.15x
with the profiles, at the same bad-2. Rows the shift brings in from beyond the image are
marked invalid.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.inputs import gain_offset

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]

#: rows searched above and below
SEARCH_ROWS = 3
#: a grey difference counts at most this much (occlusions, highlights)
TRUNCATE_GREY = 30.0
#: least number of sure pixels for an estimate, and about how many are read
MIN_SAMPLES = 200
SAMPLES = 4000


def estimate_row_offset(left: F32, right: F32, disparity: F32, confidence: F32,
                        roi: tuple[int, int, int, int], *, samples: int = SAMPLES,
                        min_confidence: float = 0.05) -> float | None:
    """Rows by which the right image's content lies below the left's (float; None when too
    few sure pixels), from a match: ``disparity`` / ``confidence`` (H, W) of the grey pair
    ``left`` / ``right`` (H, W) float32, on a grid of about ``samples`` points in ``roi``."""
    y0, y1, x0, x1 = roi
    h, w = left.shape
    y0, y1 = max(y0, SEARCH_ROWS), min(y1, h - SEARCH_ROWS)
    if y1 <= y0 or x1 <= x0:
        return None
    stride = max(1, int(math.sqrt((y1 - y0) * (x1 - x0) / max(1, samples))))
    d = disparity[y0:y1:stride, x0:x1:stride]
    c = confidence[y0:y1:stride, x0:x1:stride]
    ys, xs = np.nonzero(np.isfinite(d) & (c > min_confidence))
    if ys.size < MIN_SAMPLES:
        return None
    ys = ys * stride + y0
    xs = xs * stride + x0
    xr = xs - disparity[ys, xs]
    xa = np.floor(xr).astype(np.intp)
    ok = (xa >= 0) & (xa + 1 < w)
    if int(ok.sum()) < MIN_SAMPLES:
        return None
    ys, xs, xa = ys[ok], xs[ok], xa[ok]
    f = (xr[ok] - xa).astype(np.float32)
    lv = left[ys, xs]
    flat = right.reshape(-1)
    base = ys * w + xa
    res = np.empty(2 * SEARCH_ROWS + 1)
    for i, s in enumerate(range(-SEARCH_ROWS, SEARCH_ROWS + 1)):
        a = np.take(flat, base + s * w)
        r = a + f * (np.take(flat, base + s * w + 1) - a)
        gain, off = gain_offset(lv, r)
        res[i] = float(np.mean(np.minimum(np.abs(lv - (gain * r + off)), TRUNCATE_GREY)))
    k, sub = _lowest(res)
    return float(k - SEARCH_ROWS + sub)


def _lowest(res: NDArray[np.float64]) -> tuple[int, float]:
    """Where the residuals over consecutive offsets are lowest: the index of the least one
    and the fraction an equiangular fit through it and its two neighbours adds."""
    k = int(np.argmin(res))
    sub = 0.0
    if 0 < k < res.size - 1:
        a0, b0, c0 = res[k - 1], res[k], res[k + 1]
        slope = max(a0 - b0, c0 - b0)
        sub = 0.5 * (a0 - c0) / slope if slope > 0 else 0.0
    return k, sub


#: rows the row-profile estimate searches above and below
PROFILE_ROWS = 6
#: rows of the running mean taken off each row profile (brightness that drifts down the image)
PROFILE_DETREND_ROWS = 17
#: the profile estimate counts when its residual is at most this share of the median residual
#: over the searched offsets (tuning pairs and walker frames: 0.02-0.21)
PROFILE_CLEAR = 0.35


def profile_row_offset(left: F32, right: F32, roi: tuple[int, int, int, int]
                       ) -> float | None:
    """Rows by which the right image's content lies below the left's, before any match: the
    mean grey of each row over the middle three quarters of ``roi``'s columns (a disparity
    moves content along the rows, hardly between them), detrended, in the two images, and
    the offset that lines the two profiles up (least squared difference over +-PROFILE_ROWS,
    equiangular fit). None when the ROI is too short or the best offset is not clearly
    better than the others (a profile without structure)."""
    y0, y1, x0, x1 = roi
    w = x1 - x0
    a, b = x0 + w // 8, x1 - w // 8
    margin = PROFILE_ROWS + PROFILE_DETREND_ROWS // 2
    if y1 - y0 < 4 * margin or b - a < 16:
        return None
    k = np.ones(PROFILE_DETREND_ROWS) / PROFILE_DETREND_ROWS

    def profile(img: F32) -> NDArray[np.float64]:
        p = img[y0:y1, a:b].mean(axis=1, dtype=np.float64)
        return p - np.convolve(p, k, mode="same")

    pl, pr = profile(left)[margin:-margin], profile(right)
    n = pl.size
    res = np.array([np.mean((pl - pr[margin + s:margin + s + n]) ** 2)
                    for s in range(-PROFILE_ROWS, PROFILE_ROWS + 1)])
    med = float(np.median(res))
    if med <= 0 or float(res.min()) > PROFILE_CLEAR * med:
        return None
    i, sub = _lowest(res)
    return float(i - PROFILE_ROWS + sub)


def shift_rows(image: F32, rows: float, invalid: BoolArray | None = None
               ) -> tuple[F32, BoolArray | None]:
    """``image`` (H, W) float32 moved up by ``rows`` (out[y] = image[y + rows], linear
    between two rows), and the invalid mask moved with it plus the rows brought in from
    beyond the image; ``(image, invalid)`` unchanged when ``rows`` is 0."""
    if rows == 0.0:
        return image, invalid
    h, w = image.shape
    k = math.floor(rows)
    f = np.float32(rows - k)
    src = np.clip(np.arange(h) + k, 0, h - 1)
    src1 = np.clip(src + 1, 0, h - 1)
    out = image[src]
    if f > 0:
        out = (out * (np.float32(1.0) - f) + image[src1] * f).astype(np.float32)
    bad = np.zeros((h, w), bool) if invalid is None else invalid[src] | (
        invalid[src1] if f > 0 else False)
    outside = (np.arange(h) + k < 0) | (np.arange(h) + k + (1 if f > 0 else 0) > h - 1)
    bad[outside] = True
    return np.ascontiguousarray(out, dtype=np.float32), bad
