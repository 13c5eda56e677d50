"""The hard cases of DESIGN.md, by name, and the image-level ones applied to a rendered pair.

Render-level cases change what the synthetic scene renders (``WalkerScene.render(...,
hard_case=NAME)``); image-level cases degrade an already rendered stereo pair the way a
camera or a badly mounted rig would (``apply_image_case``). Both sets are deterministic:
image-level damage draws only from the generator passed in. Disparity 0 / range limits
are properties of a rig and are produced by the rig geometry, not here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError

#: cases the renderer produces (WalkerScene.render(..., hard_case=...))
RENDER_CASES: tuple[str, ...] = (
    "textureless", "repetitive", "specular", "thin_limbs", "touching_border", "empty",
    "all_foreground", "one_pixel_silhouette", "grey_black_white_clothes", "blue_spill",
    "shadows",
)
#: cases applied to a rendered pair (apply_image_case)
IMAGE_CASES: tuple[str, ...] = (
    "sensor_noise", "brightness_contrast_mismatch", "vertical_misalignment_1px",
    "vertical_misalignment_2px", "saturated", "constant", "nan_inf", "tiny",
)
HARD_CASES: tuple[str, ...] = RENDER_CASES + IMAGE_CASES

#: side of the ``tiny`` crop (px): smaller than the 11 x 11 filter on both axes
TINY_SIZE_PX = (7, 9)  # (H, W)


def check_case(case: str | None, allowed: tuple[str, ...], what: str) -> None:
    """Raise ConfigError naming the valid cases when ``case`` is not one of ``allowed``."""
    if case is not None and case not in allowed:
        other = ("an image-level case: use apply_image_case()" if case in IMAGE_CASES else
                 "a render-level case: pass it to WalkerScene.render()"
                 if case in RENDER_CASES else "unknown")
        raise ConfigError(f"{what} got hard case '{case}' ({other})", key="hard_case",
                          hint="one of " + ", ".join(allowed))


def _as_u8(img: NDArray[np.floating]) -> NDArray[np.uint8]:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _shift_down(img: NDArray[np.generic], rows: int) -> NDArray[np.generic]:
    """Image content moved down by ``rows`` (top rows repeat the first row)."""
    out = np.empty_like(img)
    out[rows:] = img[:-rows]
    out[:rows] = img[:1]
    return out


def apply_image_case(left: NDArray[np.generic], right: NDArray[np.generic], case: str,
                     rng: np.random.Generator) -> tuple[NDArray[np.generic], NDArray[np.generic]]:
    """The rendered pair (H, W[, 3]) uint8 degraded by image-level hard case ``case``.

    sensor_noise: Gaussian noise sigma 8 plus 0.2 % salt-and-pepper, independent per image.
    brightness_contrast_mismatch: right = 1.25 * right - 20 (clipped), left = 0.9 * left + 10.
    vertical_misalignment_1px / _2px: right image content moved down by 1 / 2 rows.
    saturated: both images x 2.5 (clipped at 255: large flat white areas).
    constant: both images a constant grey 128 (no texture anywhere).
    nan_inf: float32 copies with 1 % NaN, 0.5 % +inf and 0.5 % -inf pixels per image.
    tiny: the same 7 x 9 crop (centre of the image) of both, smaller than an 11 x 11 filter.
    The inputs are never modified.
    """
    check_case(case, IMAGE_CASES, "apply_image_case()")
    if left.shape != right.shape:
        raise ValueError(f"left {left.shape} and right {right.shape} differ in shape")
    lf = left.astype(np.float32)
    rf = right.astype(np.float32)
    if case == "sensor_noise":
        out = []
        for img in (lf, rf):
            noisy = img + rng.normal(0.0, 8.0, size=img.shape).astype(np.float32)
            spots = rng.random(img.shape[:2]) < 0.002
            noisy[spots] = rng.choice([0.0, 255.0], size=int(spots.sum()))[:, None] \
                if img.ndim == 3 else rng.choice([0.0, 255.0], size=int(spots.sum()))
            out.append(_as_u8(noisy))
        return out[0], out[1]
    if case == "brightness_contrast_mismatch":
        return _as_u8(0.9 * lf + 10.0), _as_u8(1.25 * rf - 20.0)
    if case in ("vertical_misalignment_1px", "vertical_misalignment_2px"):
        rows = 1 if case.endswith("1px") else 2
        return left.copy(), _shift_down(right, rows)
    if case == "saturated":
        return _as_u8(2.5 * lf), _as_u8(2.5 * rf)
    if case == "constant":
        return np.full_like(left, 128), np.full_like(right, 128)
    if case == "nan_inf":
        out_f = []
        for img in (lf, rf):
            r = rng.random(img.shape[:2])
            img = img.copy()
            img[r < 0.01] = np.nan
            img[(r >= 0.01) & (r < 0.015)] = np.inf
            img[(r >= 0.015) & (r < 0.02)] = -np.inf
            out_f.append(img)
        return out_f[0], out_f[1]
    # tiny
    th, tw = TINY_SIZE_PX
    h, w = left.shape[:2]
    y0, x0 = max(0, (h - th) // 2), max(0, (w - tw) // 2)
    return left[y0:y0 + th, x0:x0 + tw].copy(), right[y0:y0 + th, x0:x0 + tw].copy()
