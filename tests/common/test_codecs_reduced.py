"""Reduced-resolution decode of a pair-frame (``decode_frame(..., reduction=r)``): the same
wire payloads, the images at 1/r on a grid anchored at the crop, every value checked
against the full decode of the same frame."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.errors import CodecError
from common.protocol import codecs


def _frame(seed: int = 3, crop: tuple[int, int, int, int] = (13, 7, 41, 29),
           size: tuple[int, int] = (80, 60)
           ) -> tuple[codecs.EncodedFrame, np.ndarray, np.ndarray, np.ndarray]:
    """A frame whose silhouette fills ``crop`` except for a notch, a height ramp and smooth
    color (JPEG keeps it within a few levels)."""
    rng = np.random.default_rng(seed)
    w, h = size
    x, y, cw, ch = crop
    mask = np.zeros((h, w), bool)
    mask[y:y + ch, x:x + cw] = True
    mask[y + 3:y + 9, x + 4:x + 11] = False
    yy, xx = np.mgrid[0:h, 0:w]
    height = (0.2 + 0.6 * xx / w + 0.1 * yy / h).astype(np.float32)
    height[y + 12:y + 14, x + 20:x + 23] = np.nan   # unknown depth inside the silhouette
    bgr = np.stack([60 + 2 * xx, 90 + yy, 120 + xx + yy], -1).clip(0, 255).astype(np.uint8)
    bgr = cv2.add(bgr, rng.integers(0, 3, bgr.shape, dtype=np.uint8))
    return codecs.encode_frame(bgr, mask, height, quality=95), bgr, mask, height


@pytest.mark.parametrize("reduction", [2, 4, 8])
@pytest.mark.parametrize("w,h", [(41, 29), (40, 32), (1, 1), (9, 7)])
def test_reduced_size_is_what_jpeg_decodes(reduction: int, w: int, h: int) -> None:
    img = np.full((h, w, 3), 128, np.uint8)
    payload = codecs.encode_color(img)
    out = codecs.decode_color(payload, reduction=reduction)
    assert out.shape[:2][::-1] == codecs.reduced_size(w, h, reduction)


def test_reduction_one_is_the_full_decode() -> None:
    enc, _, mask, _ = _frame()
    full = codecs.decode_frame(enc, 80, 60)
    one = codecs.decode_frame(enc, 80, 60, reduction=1)
    assert full.reduction == 1 and full.origin_px == (0, 0) and full.frame_size == (80, 60)
    np.testing.assert_array_equal(one.bgr, full.bgr)
    np.testing.assert_array_equal(one.mask, mask)
    np.testing.assert_array_equal(np.isnan(one.height01), np.isnan(full.height01))


@pytest.mark.parametrize("reduction", [2, 4])
@pytest.mark.parametrize("crop", [(13, 7, 41, 29), (12, 8, 40, 28), (0, 0, 80, 60)])
def test_reduced_frame_is_the_block_reduction_of_the_full_one(
        reduction: int, crop: tuple[int, int, int, int]) -> None:
    """Every grid pixel against the r x r block of the full decode it covers, the grid
    anchored at the crop (origin = crop mod r): silhouette = the block's majority, height =
    its highest valid value, color = its mean (JPEG's scaled IDCT; within a few levels)."""
    enc, _, _, _ = _frame(crop=crop)
    full = codecs.decode_frame(enc, 80, 60)
    red = codecs.decode_frame(enc, 80, 60, reduction=reduction)
    r = reduction
    x, y, _, _ = crop
    ox, oy = x % r, y % r
    assert red.reduction == r and red.origin_px == (ox, oy) and red.frame_size == (80, 60)
    fw, fh = codecs.reduced_size(80 - ox, 60 - oy, r)
    assert red.mask.shape == (fh, fw) and red.bgr.shape == (fh, fw, 3)
    cx, cy, cw, ch = red.crop
    assert (cx * r + ox, cy * r + oy) == (x, y)
    assert (cw, ch) == codecs.reduced_size(crop[2], crop[3], r)
    # the full decode re-gridded by hand: blocks start at the origin, padding is background
    pad_h, pad_w = fh * r, fw * r
    m = np.zeros((pad_h, pad_w), bool)
    hgt = np.full((pad_h, pad_w), np.nan, np.float32)
    col = np.zeros((pad_h, pad_w, 3), np.float64)
    m[:60 - oy, :80 - ox] = full.mask[oy:, ox:]
    hgt[:60 - oy, :80 - ox] = full.height01[oy:, ox:]
    col[:60 - oy, :80 - ox] = full.bgr[oy:, ox:]
    blocks = m.reshape(fh, r, fw, r)
    want_mask = blocks.sum(axis=(1, 3)) >= (r * r + 1) // 2
    np.testing.assert_array_equal(red.mask, want_mask)
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):   # all-NaN blocks
        want_h = np.nanmax(hgt.reshape(fh, r, fw, r), axis=(1, 3))
    np.testing.assert_array_equal(np.isnan(red.height01), np.isnan(want_h))
    ok = np.isfinite(want_h)
    np.testing.assert_allclose(red.height01[ok], want_h[ok], atol=1e-4)
    # color inside the crop, away from its last partial block row and column
    inner = (slice(cy, cy + ch - 1), slice(cx, cx + cw - 1))
    want_c = col.reshape(fh, r, fw, r, 3).mean(axis=(1, 3))
    err = np.abs(red.bgr[inner].astype(float) - want_c[inner])
    assert err.mean() < 2.0 and err.max() < 12.0


def test_block_rules_on_a_hand_made_block() -> None:
    mask = np.array([[1, 1, 1, 0], [0, 0, 0, 0]], bool)   # 2 of 4, then 1 of 4
    np.testing.assert_array_equal(codecs.reduce_mask(mask, 2), [[True, False]])
    codes = np.array([[0, 5, 0, 0], [7, 3, 0, 0]], np.uint16)
    np.testing.assert_array_equal(codecs.reduce_depth_codes(codes, 2), [[7, 0]])


def test_an_unknown_reduction_is_refused() -> None:
    enc, _, _, _ = _frame()
    with pytest.raises(CodecError, match="decode reduction 3 not supported"):
        codecs.decode_frame(enc, 80, 60, reduction=3)
    with pytest.raises(CodecError, match="decode reduction 16 not supported"):
        codecs.decode_color(enc.color, reduction=16)
