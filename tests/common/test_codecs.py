"""Codecs: lossless depth round trips within the quantisation bound, mask and color
fidelity, and malformed / oversized / bomb payloads rejected before allocation."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import CodecError
from common.protocol import codecs
from common.protocol.codecs import DepthCodec

DEPTH_CODECS = [DepthCodec(16, "none", "raw"), DepthCodec(16, "none", "zstd", 3),
                DepthCodec(16, "left", "zstd", 1), DepthCodec(16, "grad", "zstd", 1),
                DepthCodec(12, "grad", "zstd", 1), DepthCodec(16, "grad", "lz4"),
                DepthCodec(16, "left", "rvl"), DepthCodec(12, "left", "rvl")]


def blob(h: int = 60, w: int = 40, seed: int = 0, holes: bool = True):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (0.4 * w)) ** 2 + ((yy - h / 2) / (0.45 * h)) ** 2
    mask = r2 < 1
    height = np.where(mask, 0.2 + 0.7 * np.sqrt(np.clip(1 - r2, 0, 1)), np.nan)
    if holes:
        height[rng.random((h, w)) < 0.02] = np.nan  # holes inside the silhouette
    base = 120 + 60 * np.sin(xx / 5)[..., None] * np.cos(yy / 7)[..., None]
    bgr = np.clip(base + [0, 20, -20], 0, 255).astype(np.uint8)
    return bgr, mask, height.astype(np.float32)


@pytest.mark.parametrize("codec", DEPTH_CODECS, ids=lambda c: c.name)
def test_depth_round_trip_within_quantisation(codec: DepthCodec) -> None:
    _, _, height = blob()
    payload = codecs.encode_depth(height, codec)
    back = codecs.decode_depth(payload)
    assert back.dtype == np.float32 and back.shape == height.shape
    np.testing.assert_array_equal(np.isnan(back), np.isnan(height))
    bound = 0.5 / ((1 << codec.bits) - 2) + 1e-7
    assert np.nanmax(np.abs(back - height)) <= bound
    # lossless on the codes themselves
    np.testing.assert_array_equal(codecs.decode_depth_codes(payload),
                                  codecs.quantise_height(height, codec.bits))
    assert codecs.peek(payload).codec == codec.name.rstrip("0123456789") or \
        codecs.peek(payload).codec == f"q{codec.bits}-{codec.predictor}-{codec.coder}"


@pytest.mark.parametrize("codec", DEPTH_CODECS, ids=lambda c: c.name)
@pytest.mark.parametrize("shape", [(0, 0), (1, 1), (1, 7), (5, 1), (0, 9)])
def test_depth_degenerate_shapes(codec: DepthCodec, shape: tuple[int, int]) -> None:
    for fill in (np.nan, 0.0, 1.0):
        h = np.full(shape, fill, np.float32)
        back = codecs.decode_depth(codecs.encode_depth(h, codec))
        assert back.shape == shape
        np.testing.assert_array_equal(np.isnan(back), np.isnan(h))


def test_quantise_edges_and_non_finite() -> None:
    h = np.array([[0.0, 1.0, np.nan, np.inf, -np.inf, -0.5, 2.0, 0.5]], np.float32)
    q = codecs.quantise_height(h, 16)
    assert q.tolist() == [[1, 65535, 0, 0, 0, 1, 65535, 32768]]
    assert codecs.quantise_height(h, 12).tolist() == [[1, 4095, 0, 0, 0, 1, 4095, 2048]]
    back = codecs.dequantise_height(q, 16)
    assert back[0, 0] == 0.0 and back[0, 1] == 1.0 and np.isnan(back[0, 2:5]).all()


def test_grad_predictor_beats_raw_on_smooth_depth() -> None:
    _, _, height = blob(200, 120, holes=False)  # as after error removal
    raw = len(codecs.encode_depth(height, DepthCodec(16, "none", "zstd", 1)))
    grad = len(codecs.encode_depth(height, DepthCodec(16, "grad", "zstd", 1)))
    assert grad < 0.9 * raw


@pytest.mark.parametrize("coder", ["zstd", "lz4", "raw"])
@pytest.mark.parametrize("shape", [(60, 40), (3, 5), (0, 0), (1, 9)])
def test_mask_round_trip(coder: str, shape: tuple[int, int]) -> None:
    mask = np.random.default_rng(1).random(shape) < 0.5
    back = codecs.decode_mask(codecs.encode_mask(mask, coder=coder))  # type: ignore[arg-type]
    np.testing.assert_array_equal(back, mask)


def psnr_in(mask: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    err = (a.astype(np.float64) - b.astype(np.float64))[mask]
    return float(10 * np.log10(255.0 ** 2 / max(np.mean(err ** 2), 1e-12)))


def test_color_quality_and_background_cost() -> None:
    bgr, mask, _ = blob(240, 160)
    noisy_bg = bgr.copy()
    noisy_bg[~mask] = np.random.default_rng(2).integers(0, 256, (int((~mask).sum()), 3))
    filled = codecs.encode_color(noisy_bg, mask, 90)
    unfilled = codecs.encode_color(noisy_bg, None, 90)
    assert len(filled) < 0.5 * len(unfilled)  # background costs ~nothing once filled
    back = codecs.decode_color(filled)
    assert back.shape == bgr.shape
    assert psnr_in(mask, back, bgr) >= 38.0


def _noisy_background(h: int = 120, w: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """The blob on a background of uniform noise: a fill that does nothing leaves it."""
    bgr, mask, _ = blob(h, w)
    bgr = bgr.copy()
    bgr[~mask] = np.random.default_rng(5).integers(0, 256, (int((~mask).sum()), 3))
    return bgr, mask


@pytest.mark.parametrize("fill", ["smear", "mean", "none"])
def test_fill_keeps_foreground(fill: str) -> None:
    bgr, mask = _noisy_background()
    out = codecs.fill_background(bgr, mask, fill)  # type: ignore[arg-type]
    np.testing.assert_array_equal(out[mask], bgr[mask])
    if fill == "none":
        np.testing.assert_array_equal(out, bgr)
        return
    # the noise is gone: (almost) no background pixel keeps its value, and what is there
    # varies far less than the noise (std ~74) and stays inside the foreground's colors
    kept = np.all(out[~mask] == bgr[~mask], axis=1).mean()
    assert kept < 0.01, kept
    assert out[~mask].std(axis=0).max() < bgr[~mask].std(axis=0).min() / 3
    lo, hi = bgr[mask].min(axis=0), bgr[mask].max(axis=0)
    assert np.all(out[~mask] >= lo) and np.all(out[~mask] <= hi)


def test_fill_mean_is_the_foreground_mean() -> None:
    bgr, mask = _noisy_background()
    out = codecs.fill_background(bgr, mask, "mean")
    mean = bgr[mask].astype(np.float64).mean(axis=0)
    assert np.abs(out[~mask].astype(np.float64) - mean).max() <= 0.5 + 1e-9


def test_fill_smear_carries_the_nearby_foreground_color_outwards() -> None:
    """Left half red, right half green object: the background just outside each half takes
    that half's color (so JPEG does not ring a foreign color into the edge)."""
    h, w = 64, 96
    bgr = np.random.default_rng(6).integers(0, 256, (h, w, 3)).astype(np.uint8)
    mask = np.zeros((h, w), bool)
    mask[16:48, 16:80] = True
    bgr[16:48, 16:48] = (0, 0, 200)
    bgr[16:48, 48:80] = (0, 200, 0)
    out = codecs.fill_background(bgr, mask, "smear").astype(int)
    left, right = out[20:44, 12:16], out[20:44, 80:84]   # 1-4 px outside each side
    assert (left[..., 2] > 150).all() and (left[..., 1] < 50).all()
    assert (right[..., 1] > 150).all() and (right[..., 2] < 50).all()


def test_color_empty_and_bad_inputs() -> None:
    empty = codecs.encode_color(np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool))
    assert len(empty) == codecs.HEADER.size
    assert codecs.decode_color(empty).shape == (0, 0, 3)
    with pytest.raises(CodecError, match=r"color must be uint8 \(H, W, 3\), got float32"):
        codecs.encode_color(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(CodecError, match=r"mask is \(3, 3\), expected \(4, 4\)"):
        codecs.encode_color(np.zeros((4, 4, 3), np.uint8), np.zeros((3, 3), bool))
    with pytest.raises(CodecError, match="quality 0 outside 1..100"):
        codecs.encode_color(np.zeros((4, 4, 3), np.uint8), quality=0)


def test_frame_round_trip_and_crop() -> None:
    bgr, mask, height = blob(48, 64)
    enc = codecs.encode_frame(bgr, mask, height, quality=95)
    assert enc.crop == codecs.silhouette_crop(mask)
    x, y, w, h = enc.crop
    assert mask[y:y + h, x:x + w].sum() == mask.sum()
    dec = codecs.decode_frame(enc, 64, 48)
    np.testing.assert_array_equal(dec.mask, mask)
    np.testing.assert_array_equal(np.isnan(dec.height01), np.isnan(height))
    assert psnr_in(mask, dec.bgr, bgr) > 38
    with pytest.raises(CodecError, match=r"crop .* does not fit a 10x10 frame"):
        codecs.decode_frame(enc, 10, 10)


# ----------------------------------------------------------------------------- malformed input

def _depth_payload(codec: DepthCodec = codecs.DEFAULT_DEPTH_CODEC) -> bytes:
    return codecs.encode_depth(blob()[2], codec)


def test_header_errors() -> None:
    good = _depth_payload()
    with pytest.raises(CodecError, match="payload is 4 bytes, shorter than its 10-byte header"):
        codecs.decode_depth(good[:4])
    with pytest.raises(CodecError, match=r"payload magic is b'XX', expected b'RP'"):
        codecs.decode_depth(b"XX" + good[2:])
    with pytest.raises(CodecError, match="payload is a depth payload, expected color"):
        codecs.decode_color(good)
    with pytest.raises(CodecError, match="depth payload has 13 bits per sample"):
        codecs.decode_depth(good[:5] + b"\x0d" + good[6:])
    with pytest.raises(CodecError, match="unknown coder id 9"):
        codecs.decode_depth(good[:3] + b"\x09" + good[4:])


def test_declared_dims_over_limit_rejected_before_allocation() -> None:
    head = codecs.HEADER.pack(b"RP", b"D", codecs.CODER_ZSTD, codecs.PRED_GRAD, 16, 60000, 60000)
    with pytest.raises(CodecError, match=r"depth payload declares 60000x60000 px, limit 4096x4096"):
        codecs.decode_depth(head + b"\0" * 16)
    small = codecs.CodecLimits(max_width_px=32, max_height_px=32)
    with pytest.raises(CodecError, match="declares 40x60 px, limit 32x32"):
        codecs.decode_depth(_depth_payload(), limits=small)


def test_zstd_bomb_rejected() -> None:
    head = codecs.HEADER.pack(b"RP", b"D", codecs.CODER_ZSTD, codecs.PRED_NONE, 16, 10, 10)
    bomb = zstandard.ZstdCompressor(level=19).compress(b"\0" * 50_000_000)
    with pytest.raises(CodecError, match="zstd frame declares 50000000 bytes, expected 200"):
        codecs.decode_depth(head + bomb)
    nosize = zstandard.ZstdCompressor(write_content_size=False).compress(b"\0" * 200)
    with pytest.raises(CodecError, match="zstd frame declares unknown bytes, expected 200"):
        codecs.decode_depth(head + nosize)
    good = zstandard.ZstdCompressor().compress(b"\0" * 200)
    with pytest.raises(CodecError, match="3 stray bytes after the zstd frame"):
        codecs.decode_depth(head + good + b"abc")
    with pytest.raises(CodecError, match="zstd"):
        codecs.decode_depth(head + good[:-4])


def test_lz4_oversize_rejected() -> None:
    lz4_block = pytest.importorskip("lz4.block")
    head = codecs.HEADER.pack(b"RP", b"M", codecs.CODER_LZ4, codecs.PRED_NONE, 1, 8, 8)
    big = lz4_block.compress(b"\xff" * 100_000, store_size=False)
    with pytest.raises(CodecError, match="lz4 data corrupt or larger than 8 bytes"):
        codecs.decode_mask(head + big)


def test_jpeg_dims_must_match_header() -> None:
    bgr = np.zeros((16, 24, 3), np.uint8)
    payload = codecs.encode_color(bgr)
    assert codecs.jpeg_size(payload[codecs.HEADER.size:]) == (24, 16, 3)
    lying = codecs.HEADER.pack(b"RP", b"C", codecs.CODER_JPEG, 0, 8, 24, 17) + \
        payload[codecs.HEADER.size:]
    with pytest.raises(CodecError, match="JPEG is 24x16 with 3 components, header says 24x17"):
        codecs.decode_color(lying)
    grey = cv2.imencode(".jpg", np.zeros((16, 24), np.uint8))[1].tobytes()
    with pytest.raises(CodecError, match="1 components"):
        codecs.decode_color(payload[:codecs.HEADER.size] + grey)
    with pytest.raises(CodecError, match="not a JPEG"):
        codecs.decode_color(payload[:codecs.HEADER.size] + b"GIF89a")


def test_rvl_corruption_rejected() -> None:
    payload = bytearray(_depth_payload(DepthCodec(16, "left", "rvl")))
    body = codecs.HEADER.size
    count, nsym = struct.unpack_from("<II", payload, body)
    bad_count = payload.copy()
    struct.pack_into("<I", bad_count, body, count + 1)
    with pytest.raises(CodecError, match="RVL stream holds 2401 samples, expected 2400"):
        codecs.decode_depth(bytes(bad_count))
    bad_sym = payload.copy()
    struct.pack_into("<I", bad_sym, body + 4, 10**9)
    with pytest.raises(CodecError, match="RVL declares 1000000000 symbols"):
        codecs.decode_depth(bytes(bad_sym))
    with pytest.raises(CodecError, match="RVL"):
        codecs.decode_depth(bytes(payload[:len(payload) // 2]))
    with pytest.raises(CodecError, match="predictor 'left'"):
        codecs.encode_depth(blob()[2], DepthCodec(16, "grad", "rvl"))


def test_rvl_run_longer_than_its_values_rejected() -> None:
    """A run pair that claims more valid samples than the stream holds values (symbols
    below 8 take one nibble each: zeros 0, valid 4, then only the values 1, 1)."""
    from common.protocol.rvl import rvl_decode
    body = struct.pack("<II", 4, 4) + bytes([0 | 4 << 4, 1 | 1 << 4])
    with pytest.raises(CodecError, match="RVL runs overrun"):
        rvl_decode(body, 4)
    ok = struct.pack("<II", 4, 6) + bytes([0 | 4 << 4, 2 | 2 << 4, 1 | 4 << 4])
    assert rvl_decode(ok, 4).tolist() == [1, 2, 1, 3]   # zigzag deltas +1, +1, -1, +2


def test_reduction_keeps_the_nearer_surface_and_half_covered_blocks() -> None:
    """At 1/2: each 2x2 block of depth codes keeps its highest valid code (the nearer
    surface across a depth edge, never a blend and never the invalid 0), and a block is
    object where at least half of it is."""
    codes = np.array([[0, 0, 900, 100],
                      [0, 0, 100, 100],
                      [5, 0, 300, 0],
                      [0, 7, 0, 0]], np.uint16)
    assert codecs.reduce_depth_codes(codes, 2).tolist() == [[0, 900], [7, 300]]
    mask = np.array([[1, 0, 1, 1],
                     [1, 0, 0, 0],
                     [0, 0, 1, 1],
                     [0, 1, 1, 1]], bool)
    # blocks: 2 of 4, 2 of 4, 1 of 4, 4 of 4
    assert codecs.reduce_mask(mask, 2).tolist() == [[True, True], [False, True]]


def test_12_bit_code_above_range_rejected() -> None:
    h = np.full((4, 4), 0.5, np.float32)
    p = bytearray(codecs.encode_depth(h, DepthCodec(16, "none", "raw")))
    p[5] = 12  # claim 12 bits: codes 32768 are out of range
    with pytest.raises(CodecError, match="above the 12-bit maximum 4095"):
        codecs.decode_depth(bytes(p))


_PAYLOADS = [codecs.encode_color(blob()[0], blob()[1]), codecs.encode_mask(blob()[1]),
             codecs.encode_mask(blob()[1], coder="raw")] + \
    [_depth_payload(c) for c in DEPTH_CODECS]
_DECODERS = {b"C": codecs.decode_color, b"M": codecs.decode_mask, b"D": codecs.decode_depth}


@settings(max_examples=300, deadline=None)
@given(idx=st.integers(0, len(_PAYLOADS) - 1), data=st.data())
def test_fuzz_decoders_only_raise_codec_error(idx: int, data: st.DataObject) -> None:
    payload = bytearray(_PAYLOADS[idx])
    decoder = _DECODERS[bytes(payload[2:3])]
    for _ in range(data.draw(st.integers(1, 4))):
        action = data.draw(st.sampled_from(["flip", "cut", "append", "byte"]))
        if action == "flip" and payload:
            pos = data.draw(st.integers(0, len(payload) - 1))
            payload[pos] ^= 1 << data.draw(st.integers(0, 7))
        elif action == "byte" and payload:
            pos = data.draw(st.integers(0, min(len(payload), 40) - 1))
            payload[pos] = data.draw(st.integers(0, 255))
        elif action == "cut":
            payload = payload[:data.draw(st.integers(0, len(payload)))]
        else:
            payload += data.draw(st.binary(min_size=1, max_size=8))
    try:
        out = decoder(bytes(payload))
    except CodecError:
        return
    assert out.shape[0] <= 4096 and out.shape[1] <= 4096


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=200), st.sampled_from([b"C", b"M", b"D"]))
def test_fuzz_random_bodies(body: bytes, kind: bytes) -> None:
    head = codecs.HEADER.pack(b"RP", kind, 1 if kind != b"C" else 3, 0,
                              {b"C": 8, b"M": 1, b"D": 16}[kind], 7, 5)
    try:
        _DECODERS[kind](head + body)
    except CodecError:
        pass


def test_codec_bench_writes_contract_records(tmp_path) -> None:
    import json

    from common.app import codec_bench

    out = tmp_path / "codec.json"
    assert codec_bench.main(["--quick", "--sizes", "96x80", "--repeats", "1", "--frames", "1",
                             "--json", str(out), "--no-progress", "--gt-only"]) == 0
    report = json.loads(out.read_text())
    assert {"commit", "machine", "versions", "results"} <= set(report)
    rows = report["results"]
    assert len(rows) == len(codec_bench.depth_variants(True)) + 4
    for r in rows:
        for key in ("width", "height", "bytes_color", "bytes_depth", "bytes_total", "encode_ms",
                    "decode_ms", "depth_max_err_px", "color_psnr_db"):
            assert key in r, key
        assert (r["width"], r["height"]) == (96, 80)
        assert r["bytes_total"] > r["bytes_color"] + r["bytes_depth"]
        bits = 16 if r["codec_depth"].startswith("q16") else 12
        assert r["depth_max_err_px"] <= 30.0 * (0.5 / ((1 << bits) - 2)) + 1e-5
