"""Input images of the stereo core: checked, converted to grey float32, non-finite filled.

``match()`` accepts grey or color uint8 / uint16 / float images on the 0-255 scale; the
matchers work on grey float32. A non-finite float pixel has no measurement: it is filled
from its finite neighbours (so it spoils only itself, not every filter window around it)
and reported in a mask, so the matcher can mark it invalid. Only the region a match reads
is converted (a silhouette's box is a fifth of a 720x576 frame). ``gain_offset`` brings one
camera's grey samples to the other's level (the two cameras' exposures differ).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.holes import fill_holes
from common.errors import StereoInputError

F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]


def to_grey(img: NDArray[Any], name: str) -> tuple[F32, BoolArray | None]:
    """Grey float32 (H, W) on the 0-255 scale and the mask of non-finite input pixels (or None).

    Accepts (H, W), (H, W, 1), (H, W, 3) BGR, (H, W, 4) BGRA; uint8 / uint16 / float inputs.
    """
    a = np.asarray(img)
    check_image(a, name)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    bad: BoolArray | None = None
    if np.issubdtype(a.dtype, np.floating):
        finite = np.isfinite(a)
        if not finite.all():
            bad = ~finite if a.ndim == 2 else ~finite.all(axis=2)
            a = np.where(finite, a, 0.0)
        f = np.clip(a, -1e6, 1e6).astype(np.float32)
    else:
        f = a.astype(np.float32)
    if f.ndim == 3:
        f = cv2.cvtColor(f, cv2.COLOR_BGR2GRAY if f.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if bad is not None:
        f = _fill_nonfinite(f, bad)
    return np.ascontiguousarray(f), bad


def check_image(a: NDArray[Any], name: str) -> None:
    """The checks of :func:`to_grey`, without converting (shape and dtype)."""
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise StereoInputError(f"{name} image must be (H, W), (H, W, 1), (H, W, 3) or "
                               f"(H, W, 4); got shape {a.shape}", field=name,
                               hint="give a grey, BGR or BGRA image")
    if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.integer)
                                   or np.issubdtype(a.dtype, np.floating)):
        raise StereoInputError(f"{name} image must be an integer or float array, got "
                               f"{a.dtype}", field=name,
                               hint="give uint8 / uint16 / float pixels on the 0-255 scale")


def grey_region(a: NDArray[Any], name: str, region: tuple[int, int, int, int]
                 ) -> tuple[F32, BoolArray | None]:
    """:func:`to_grey` of ``a[y0:y1, x0:x1]`` placed in a zero (H, W) frame (the matcher
    never reads outside the region), and its non-finite mask in the same frame."""
    y0, y1, x0, x1 = region
    h, w = a.shape[:2]
    if (y0, y1, x0, x1) == (0, h, 0, w):
        return to_grey(a, name)
    crop, bad_c = to_grey(a[y0:y1, x0:x1], name)
    grey = np.zeros((h, w), np.float32)
    grey[y0:y1, x0:x1] = crop
    bad = None
    if bad_c is not None:
        bad = np.zeros((h, w), bool)
        bad[y0:y1, x0:x1] = bad_c
    return grey, bad


def gain_offset(left: F32, right: F32) -> tuple[float, float]:
    """Gain and offset that bring grey samples ``right`` to ``left``'s level: the ratio of
    their spreads and the difference of their means (a spread ratio, not a regression, whose
    slope the residual misalignment pulls below 1); gain 1 where either has no spread."""
    sa, sb = float(np.std(left)), float(np.std(right))
    gain = sa / sb if sa > 1e-3 and sb > 1e-3 else 1.0
    return gain, float(np.mean(left)) - gain * float(np.mean(right))


def _fill_nonfinite(f: F32, bad: BoolArray) -> F32:
    """Give non-finite pixels the mean of their finite neighbours (growing inward, the
    post-processor's hole filling over the whole image), so one bad pixel spoils only itself
    rather than every filter window around it; 0 where nothing finite is within 64 px."""
    out = np.where(bad, np.float32(np.nan), f).astype(np.float32)
    out = fill_holes(out, np.ones(bad.shape, bool), max_iters=64)
    out[np.isnan(out)] = 0.0
    return out
