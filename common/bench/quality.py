"""How close a picture is to the truth: PSNR and SSIM over the object, for every bench.

A novel view is scored over the object itself (DESIGN.md "Ground truth and measurement"):
the union of the object's true silhouette and the pixels the renderer drew it on
(:func:`object_region`), so both a missed limb and a phantom one count. :func:`view_quality`
gives the PSNR over that region, the mean SSIM (Wang et al. 2004) of the grey images over
it, and the PSNR over its bounding rectangle; :func:`psnr_db` is the one PSNR the render,
calibration, e2e and codec benches share.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import ConfigError


def psnr_db(a: NDArray[np.number], b: NDArray[np.number]) -> float:
    """PSNR (dB, peak 255) of ``a`` against ``b``, arrays of one shape on the 0-255 scale
    (any dtype, compared as float64): 99 where they are equal."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return 99.0 if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def ssim_map(a: NDArray[np.floating], b: NDArray[np.floating]) -> NDArray[np.float64]:
    """Per-pixel SSIM (Wang et al. 2004, Gaussian 11x11, sigma 1.5) of two grey images
    0-255, (H, W) float."""
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    blur = lambda x: cv2.GaussianBlur(x, (11, 11), 1.5)  # noqa: E731
    mu_a, mu_b = blur(a), blur(b)
    saa = blur(a * a) - mu_a ** 2
    sbb = blur(b * b) - mu_b ** 2
    sab = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * sab + c2)
    den = (mu_a ** 2 + mu_b ** 2 + c1) * (saa + sbb + c2)
    return np.asarray(num / den, np.float64)


def object_region(truth_silhouette: NDArray[np.bool_], rendered_depth_m: NDArray[np.floating]
                  ) -> NDArray[np.bool_]:
    """The pixels a novel view is scored on: the union of the object's true silhouette in
    the virtual view and the pixels the renderer drew the object on (finite depth), both
    (H, W). A limb the render misses and a phantom it draws outside the object both count."""
    sil = np.asarray(truth_silhouette, dtype=bool)
    depth = np.asarray(rendered_depth_m)
    if sil.shape != depth.shape:
        raise ConfigError(f"object region: silhouette is {sil.shape}, rendered depth is "
                          f"{depth.shape}; render the view at the truth's size")
    return sil | np.isfinite(depth)


@dataclass(frozen=True)
class ViewQuality:
    """How close a rendered view is to the truth: PSNR (dB) and mean SSIM over the object
    region, PSNR over its bounding rectangle (8 px margin), and the region's size (px)."""

    psnr_db: float
    ssim: float
    psnr_bbox_db: float
    region_px: int


def view_quality(ours_bgr: NDArray[np.uint8], gt_bgr: NDArray[np.uint8],
                 region: NDArray[np.bool_]) -> ViewQuality:
    """Score ``ours_bgr`` against ``gt_bgr`` (both (H, W, 3) uint8) over ``region`` ((H, W)
    bool, ``object_region``): PSNR over the region's pixels (all three channels), SSIM of
    the grey images averaged over the region's pixels (windows may reach outside it), and
    the PSNR over its bounding rectangle. NaN figures for an empty region."""
    if ours_bgr.shape != gt_bgr.shape or gt_bgr.shape[:2] != region.shape:
        raise ConfigError(f"view quality: ours {ours_bgr.shape}, truth {gt_bgr.shape}, "
                          f"region {region.shape} must be the same size")
    ys, xs = np.nonzero(region)
    if len(ys) == 0:
        return ViewQuality(float("nan"), float("nan"), float("nan"), 0)
    a = ours_bgr.astype(np.float64)
    b = gt_bgr.astype(np.float64)
    psnr = psnr_db(a[region], b[region])
    ga = cv2.cvtColor(ours_bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    gb = cv2.cvtColor(gt_bgr, cv2.COLOR_BGR2GRAY).astype(np.float64)
    ssim = float(np.mean(ssim_map(ga, gb)[region]))
    m = 8
    y0, y1 = max(0, ys.min() - m), min(region.shape[0], ys.max() + m + 1)
    x0, x1 = max(0, xs.min() - m), min(region.shape[1], xs.max() + m + 1)
    return ViewQuality(psnr_db=psnr, ssim=ssim,
                       psnr_bbox_db=psnr_db(a[y0:y1, x0:x1], b[y0:y1, x0:x1]),
                       region_px=int(region.sum()))
