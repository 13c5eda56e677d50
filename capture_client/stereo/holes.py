"""Hole filling of a disparity map from its valid neighbours: the one step that both the
matcher (invalid inputs, the semi-global path's unmatched pixels) and the post-processing
stage use, so neither imports the other for it.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import StereoInputError

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]


def as_disparity(disparity: NDArray[Any]) -> F32:
    d = np.asarray(disparity)
    if d.ndim != 2:
        raise StereoInputError(f"disparity must be (H, W), got shape {d.shape}",
                               field="disparity", hint="give one disparity map per call")
    out = d.astype(np.float32, copy=True)
    out[~np.isfinite(out)] = np.nan
    return out


def as_silhouette(mask: NDArray[Any] | None, shape: tuple[int, ...]) -> BoolArray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != shape:
        raise StereoInputError(f"silhouette shape {m.shape} does not match the disparity "
                               f"{shape}", field="silhouette",
                               hint="give the mask the disparity was matched with")
    return m.astype(bool, copy=False)


def fill_holes(disparity: F32, silhouette: BoolArray | None = None, max_iters: int = 24) -> F32:
    """Fill invalid pixels inside the silhouette from valid neighbours: each iteration gives
    every hole pixel touching valid ones the mean of its valid 3x3 neighbours. Values never
    come from outside the silhouette. Without a silhouette only enclosed holes are filled
    (invalid regions that do not touch the image border: the unmatched strip beside the
    border of a general pair is no hole, and filling it was most of the 19 ms this step took
    on a maskless 720x576 frame). Only the hole pixels are visited (their 3x3 sums gathered,
    or box-filtered over their bounding box when they are many)."""
    out = as_disparity(disparity)
    if out.size == 0:
        return out
    sil = as_silhouette(silhouette, out.shape)
    if sil is not None:
        out[~sil] = np.nan
    return fill_holes_known(out, np.isfinite(out), sil, max_iters)


def _enclosed(holes: BoolArray) -> BoolArray:
    """The connected (8-neighbour) regions of ``holes`` that do not touch the image border."""
    hh, ww = holes.shape
    n, labels, stats, _ = cv2.connectedComponentsWithStats(holes.view(np.uint8), connectivity=8)
    x, y, w, h = (stats[:, i] for i in range(4))
    inner = (x > 0) & (y > 0) & (x + w < ww) & (y + h < hh)
    inner[0] = False
    return inner[labels]


def fill_holes_known(out: F32, known: BoolArray, sil: BoolArray | None, max_iters: int) -> F32:
    """:func:`fill_holes` on a clean map (NaN outside ``sil`` and wherever not ``known``),
    in place; ``known`` its valid pixels."""
    if sil is not None:
        known = known & sil
    target = ~known if sil is None else (sil & ~known)
    if not target.any() or not known.any():
        return out
    if sil is None:
        target = _enclosed(target)
        if not target.any():
            return out
    hh, ww = out.shape
    # every hole pixel needs its 3x3 neighbours in the flat arrays: pad by 1 px of zeros
    # only when a hole touches the edge (the post-processor's crop has a margin)
    pad = bool(target[0].any() or target[-1].any() or target[:, 0].any()
               or target[:, -1].any())
    p = 1 if pad else 0
    pw = ww + 2 * p
    vals = np.zeros((hh + 2 * p, pw), np.float32)
    wts = np.zeros((hh + 2 * p, pw), np.float32)
    inner = (slice(p, p + hh), slice(p, p + ww))
    np.copyto(vals[inner], out, where=known)
    wts[inner] = known
    flat_v, flat_w = vals.ravel(), wts.ravel()
    ys, xs = np.nonzero(target)
    idx = (ys + p) * pw + (xs + p)
    filled_all: list[NDArray[np.intp]] = []
    # a hole pixel's own value and weight are 0: its 8 neighbours are its whole 3x3 sum
    offsets = np.array([dy * pw + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])
    # few holes (the usual dense map): their neighbour sums gathered directly; many (a
    # sparse map): box sums over the holes' bounding box. Holes only shrink, so the choice
    # made on the first box holds.
    box = (int(ys.min()), int(ys.max()) + 3, int(xs.min()), int(xs.max()) + 3)
    gather = idx.size * 8 < (box[1] - box[0]) * (box[3] - box[2])
    for _ in range(max_iters):
        if idx.size == 0:
            break
        if gather:
            nb = idx[:, None] + offsets
            num = flat_v.take(nb).sum(axis=1)
            den = flat_w.take(nb).sum(axis=1)
        else:
            rows = idx // pw
            cols = idx - rows * pw
            y0, y1 = max(0, int(rows.min()) - 1), int(rows.max()) + 2
            x0, x1 = max(0, int(cols.min()) - 1), int(cols.max()) + 2
            box_v = cv2.boxFilter(vals[y0:y1, x0:x1], -1, (3, 3), normalize=False,
                                  borderType=cv2.BORDER_CONSTANT)
            box_w = cv2.boxFilter(wts[y0:y1, x0:x1], -1, (3, 3), normalize=False,
                                  borderType=cv2.BORDER_CONSTANT)
            num, den = box_v[rows - y0, cols - x0], box_w[rows - y0, cols - x0]
        grow = den > 0.5
        if not grow.any():
            break
        filled = idx[grow]
        flat_v[filled] = num[grow] / den[grow]
        flat_w[filled] = 1.0
        filled_all.append(filled)
        idx = idx[~grow]
    if filled_all:
        done = np.concatenate(filled_all)
        r, c = np.divmod(done, pw)
        out[r - p, c - p] = flat_v[done]
    return out
