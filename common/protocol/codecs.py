"""Payload codecs for one pair-frame: color (JPEG), silhouette (1-bit) and relief depth.

The capture client encodes what it streams with these functions and the render server
decodes with them (off the event loop). Only the silhouette's bounding box (the *crop*)
is coded, and background pixels inside the crop are filled so that JPEG spends ~nothing
on them. Every payload is self-describing: a 10-byte header followed by the body::

    offset size  field
    0      2     magic b"RP"
    2      1     kind: b"C" color, b"M" mask, b"D" depth
    3      1     coder: 0 raw, 1 zstd, 2 lz4, 3 jpeg, 4 rvl (nibble varint, numpy)
    4      1     predictor (depth): 0 none, 1 left, 2 gradient (left + up - upleft)
    5      1     bits per sample: color 8, mask 1, depth 12 or 16
    6      2     width  (uint16, little endian)
    8      2     height (uint16, little endian)

Depth is a relief height map, float32 in [0, 1] (1 = the box face nearest the camera),
NaN where there is no estimate. It is quantised to ``bits`` (0 reserved for invalid,
1 .. 2**bits - 1 for [0, 1]; max error ``0.5 / (2**bits - 2)`` of the box depth), then
predicted, zig-zag mapped, split into low/high byte planes and coded losslessly. The
default (16 bit, gradient predictor, zstd level 1) was chosen by ``relief bench codec``.
Decoders check the declared dimensions against :class:`CodecLimits` and the
decompressed size *before* allocating, and raise :class:`~common.errors.CodecError`
with a message saying what is malformed. A receiver that needs less than the full
resolution (a render server drawing its view smaller) decodes a frame at 1/2, 1/4 or 1/8
of it (``decode_frame(..., reduction=r)``): JPEG's scaled IDCT decodes the color at that
size directly, the silhouette is the majority of each r x r block and the height its
highest valid code (the surface nearest the camera), all on one grid anchored at the
crop (see :class:`DecodedFrame`), so nothing is resampled twice and no crop offset is
rounded. The wire format is the same at every reduction.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import zstandard

from common.errors import CodecError
from common.protocol.rvl import rvl_decode, rvl_encode

HEADER = struct.Struct("<2scBBBHH")
MAGIC = b"RP"

KIND_COLOR, KIND_MASK, KIND_DEPTH = b"C", b"M", b"D"
_KIND_NAMES = {KIND_COLOR: "color", KIND_MASK: "mask", KIND_DEPTH: "depth"}

CODER_RAW, CODER_ZSTD, CODER_LZ4, CODER_JPEG, CODER_RVL = 0, 1, 2, 3, 4
CODER_NAMES = {CODER_RAW: "raw", CODER_ZSTD: "zstd", CODER_LZ4: "lz4", CODER_JPEG: "jpeg",
               CODER_RVL: "rvl"}
_CODER_IDS = {v: k for k, v in CODER_NAMES.items()}

PRED_NONE, PRED_LEFT, PRED_GRAD = 0, 1, 2
PREDICTOR_NAMES = {PRED_NONE: "none", PRED_LEFT: "left", PRED_GRAD: "grad"}
_PRED_IDS = {v: k for k, v in PREDICTOR_NAMES.items()}

Fill = Literal["smear", "mean", "none"]
DepthCoder = Literal["raw", "zstd", "lz4", "rvl"]
Predictor = Literal["none", "left", "grad"]


@dataclass(frozen=True)
class CodecLimits:
    """What a decoder accepts before it allocates anything (anti decompression-bomb)."""

    max_width_px: int = 4096
    max_height_px: int = 4096


DEFAULT_LIMITS = CodecLimits()


@dataclass(frozen=True)
class DepthCodec:
    """How depth is coded. Level only matters to the encoder."""

    bits: int = 16
    predictor: Predictor = "grad"
    coder: DepthCoder = "zstd"
    level: int = 1

    @property
    def name(self) -> str:
        level = str(self.level) if self.coder == "zstd" else ""
        return f"q{self.bits}-{self.predictor}-{self.coder}{level}"


DEFAULT_DEPTH_CODEC = DepthCodec()


@dataclass(frozen=True)
class PayloadInfo:
    """The decoded 10-byte payload header."""

    kind: str          # 'color' | 'mask' | 'depth'
    coder: str
    predictor: str
    bits: int
    width: int
    height: int

    @property
    def codec(self) -> str:
        """Codec id as carried in the wire header, e.g. 'jpeg', 'bits-zstd', 'q16-grad-zstd'."""
        if self.kind == "color":
            return self.coder
        if self.kind == "mask":
            return f"bits-{self.coder}"
        return f"q{self.bits}-{self.predictor}-{self.coder}"


def peek(payload: bytes | bytearray | memoryview, *, expect: bytes | None = None,
         limits: CodecLimits = DEFAULT_LIMITS) -> PayloadInfo:
    """Parse and check a payload header (no body decoding). ``expect`` is a kind byte."""
    if len(payload) < HEADER.size:
        raise CodecError(f"payload is {len(payload)} bytes, shorter than its "
                         f"{HEADER.size}-byte header")
    magic, kind, coder, pred, bits, width, height = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise CodecError(f"payload magic is {magic!r}, expected {MAGIC!r}")
    if kind not in _KIND_NAMES:
        raise CodecError(f"payload kind {kind!r} unknown (expected C, M or D)")
    name = _KIND_NAMES[kind]
    if expect is not None and kind != expect:
        raise CodecError(f"payload is a {name} payload, expected {_KIND_NAMES[expect]}")
    if coder not in CODER_NAMES:
        raise CodecError(f"{name} payload has unknown coder id {coder}")
    if pred not in PREDICTOR_NAMES:
        raise CodecError(f"{name} payload has unknown predictor id {pred}")
    if width > limits.max_width_px or height > limits.max_height_px:
        raise CodecError(f"{name} payload declares {width}x{height} px, limit "
                         f"{limits.max_width_px}x{limits.max_height_px}")
    allowed_bits = {KIND_COLOR: (8,), KIND_MASK: (1,), KIND_DEPTH: (12, 16)}[kind]
    if bits not in allowed_bits:
        raise CodecError(f"{name} payload has {bits} bits per sample, expected "
                         f"{' or '.join(map(str, allowed_bits))}")
    return PayloadInfo(name, CODER_NAMES[coder], PREDICTOR_NAMES[pred], bits, width, height)


def _header(kind: bytes, coder: int, pred: int, bits: int, width: int, height: int) -> bytes:
    if not (0 <= width <= 0xFFFF and 0 <= height <= 0xFFFF):
        raise CodecError(f"image of {width}x{height} px does not fit a uint16 payload header")
    return HEADER.pack(MAGIC, kind, coder, pred, bits, width, height)


# --------------------------------------------------------------------------- lossless byte coders

def _compress(raw: bytes, coder: int, level: int) -> bytes:
    if coder == CODER_RAW:
        return raw
    if coder == CODER_ZSTD:
        return zstandard.ZstdCompressor(level=level, write_content_size=True).compress(raw)
    if coder == CODER_LZ4:
        return _lz4().compress(raw, store_size=False)
    raise CodecError(f"coder {CODER_NAMES.get(coder, coder)} is not a byte coder")


def _decompress(body: memoryview, coder: int, expected: int, what: str) -> bytes:
    """Decompress ``body`` to exactly ``expected`` bytes, never allocating more."""
    if coder == CODER_RAW:
        if len(body) != expected:
            raise CodecError(f"{what}: raw body is {len(body)} bytes, expected {expected}")
        return bytes(body)
    if coder == CODER_ZSTD:
        try:
            declared = zstandard.get_frame_parameters(body).content_size
        except zstandard.ZstdError as exc:
            raise CodecError(f"{what}: zstd frame header unreadable ({exc})") from None
        if declared != expected:
            shown = "unknown" if declared == zstandard.CONTENTSIZE_UNKNOWN else declared
            raise CodecError(f"{what}: zstd frame declares {shown} bytes, expected {expected}")
        dobj = zstandard.ZstdDecompressor().decompressobj()
        try:
            out = dobj.decompress(body)
        except zstandard.ZstdError as exc:
            raise CodecError(f"{what}: zstd data corrupt ({exc})") from None
        if not dobj.eof or len(out) != expected:
            raise CodecError(f"{what}: zstd frame truncated ({len(out)} of {expected} bytes)")
        if dobj.unused_data:
            raise CodecError(f"{what}: {len(dobj.unused_data)} stray bytes after the zstd frame")
        return out
    if coder == CODER_LZ4:
        lz4 = _lz4()
        try:
            # uncompressed_size bounds the output buffer: LZ4 never writes past it
            out = lz4.decompress(body, uncompressed_size=expected)
        except lz4.LZ4BlockError as exc:
            raise CodecError(f"{what}: lz4 data corrupt or larger than {expected} bytes "
                             f"({exc})") from None
        if len(out) != expected:
            raise CodecError(f"{what}: lz4 block gave {len(out)} bytes, expected {expected}")
        return out
    raise CodecError(f"{what}: coder {CODER_NAMES[coder]} not valid here")


def _lz4() -> Any:
    try:
        import lz4.block as lz4_block
    except ModuleNotFoundError:
        raise CodecError("payload uses lz4 but the 'lz4' package is not installed "
                         "(pip install lz4, or encode with zstd)") from None
    return lz4_block


# --------------------------------------------------------------------------------------- color

def fill_background(bgr: npt.NDArray[np.uint8], mask: npt.NDArray[np.bool_],
                    fill: Fill = "smear") -> npt.NDArray[np.uint8]:
    """Replace background pixels so JPEG spends ~nothing on them and does not ring into
    the silhouette edge. 'smear' pushes nearby foreground color outwards (normalised box
    blur at 1/4 resolution), 'mean' uses the mean foreground color, 'none' leaves them."""
    if fill == "none":
        return bgr
    m8 = mask.astype(np.uint8)
    if not m8.any():
        return np.zeros_like(bgr)
    mean = cv2.mean(bgr, mask=m8)[:3]
    if fill == "mean":
        out = np.empty_like(bgr)
        out[:] = np.array(mean, np.float64).round().astype(np.uint8)
    elif fill == "smear":
        h, w = mask.shape
        sw, sh = max(1, w // 4), max(1, h // 4)
        fg = cv2.resize(m8.astype(np.float32), (sw, sh), interpolation=cv2.INTER_AREA)
        col = cv2.resize(bgr.astype(np.float32) * m8[..., None], (sw, sh),
                         interpolation=cv2.INTER_AREA)
        wsum = cv2.blur(fg, (5, 5))
        csum = cv2.blur(col, (5, 5))
        small = np.empty((sh, sw, 3), np.float32)
        small[:] = np.array(mean, np.float32)
        ok = wsum > 1e-3
        small[ok] = csum[ok] / wsum[ok, None]
        out = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        out = np.clip(out, 0, 255).astype(np.uint8)
    else:
        raise CodecError(f"unknown background fill {fill!r} (use 'smear', 'mean' or 'none')")
    cv2.copyTo(bgr, m8, out)
    return out


def encode_color(bgr: npt.NDArray[np.uint8], mask: npt.NDArray[np.bool_] | None = None,
                 quality: int = 90, *, fill: Fill = "smear") -> bytes:
    """JPEG-code a BGR uint8 (H, W, 3) image; ``mask`` (bool, H x W) marks the object and the
    rest is filled (see :func:`fill_background`). 0x0 images give a header-only payload."""
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise CodecError(f"color must be uint8 (H, W, 3), got {bgr.dtype} {bgr.shape}")
    if not 1 <= quality <= 100:
        raise CodecError(f"JPEG quality {quality} outside 1..100")
    height, width = bgr.shape[:2]
    head = _header(KIND_COLOR, CODER_JPEG, PRED_NONE, 8, width, height)
    if width == 0 or height == 0:
        return head
    if mask is not None:
        _check_mask_shape(mask, (height, width))
        bgr = fill_background(bgr, mask, fill)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise CodecError(f"OpenCV could not JPEG-encode a {width}x{height} image")
    return head + buf.tobytes()


def jpeg_size(data: bytes | memoryview) -> tuple[int, int, int]:
    """(width, height, components) from a JPEG's SOF marker, without decoding pixels."""
    mv = memoryview(data)
    if len(mv) < 4 or mv[0] != 0xFF or mv[1] != 0xD8:
        raise CodecError("color body is not a JPEG (no SOI marker)")
    pos = 2
    while pos + 4 <= len(mv):
        if mv[pos] != 0xFF:
            raise CodecError(f"JPEG marker expected at byte {pos}")
        marker = mv[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        seglen = (mv[pos + 2] << 8) | mv[pos + 3]
        if seglen < 2:
            raise CodecError(f"JPEG segment at byte {pos} has length {seglen}")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if pos + 10 > len(mv):
                break
            h = (mv[pos + 5] << 8) | mv[pos + 6]
            w = (mv[pos + 7] << 8) | mv[pos + 8]
            return w, h, mv[pos + 9]
        if marker == 0xDA:
            raise CodecError("JPEG has no frame (SOF) marker before its scan")
        pos += 2 + seglen
    raise CodecError("JPEG truncated before its frame (SOF) marker")


#: OpenCV's flags for JPEG's scaled decode, by reduction factor
_REDUCED_COLOR = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
                  4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
REDUCTIONS = tuple(_REDUCED_COLOR)


def _check_reduction(reduction: int) -> None:
    if reduction not in _REDUCED_COLOR:
        raise CodecError(f"decode reduction {reduction} not supported (use 1, 2, 4 or 8)")


def reduced_size(width: int, height: int, reduction: int) -> tuple[int, int]:
    """(width, height) of a ``width`` x ``height`` image decoded at 1/``reduction``: every
    started block counts (JPEG's scaled decode rounds up the same way)."""
    return -(-width // reduction), -(-height // reduction)


def decode_color(payload: bytes | memoryview, *, limits: CodecLimits = DEFAULT_LIMITS,
                 reduction: int = 1) -> npt.NDArray[np.uint8]:
    """Inverse of :func:`encode_color`: BGR uint8 (H, W, 3); with ``reduction`` 2, 4 or 8
    decoded at that fraction of the size by JPEG's scaled IDCT, (ceil(H / r), ceil(W / r), 3),
    each pixel the mean color of its r x r block (cheaper than decoding whole and resizing)."""
    _check_reduction(reduction)
    info = peek(payload, expect=KIND_COLOR, limits=limits)
    if info.coder != "jpeg":
        raise CodecError(f"color payload coder {info.coder!r} not supported (only jpeg)")
    body = memoryview(payload)[HEADER.size:]
    if info.width == 0 or info.height == 0:
        if len(body):
            raise CodecError(f"empty color payload carries {len(body)} stray bytes")
        return np.zeros((info.height, info.width, 3), np.uint8)
    w, h, comps = jpeg_size(body)
    if (w, h) != (info.width, info.height) or comps != 3:
        raise CodecError(f"JPEG is {w}x{h} with {comps} components, header says "
                         f"{info.width}x{info.height} color")
    img = cv2.imdecode(np.frombuffer(body, np.uint8), _REDUCED_COLOR[reduction])
    rw, rh = reduced_size(w, h, reduction)
    if img is None or img.shape != (rh, rw, 3):
        raise CodecError(f"JPEG of {w}x{h} px is corrupt (OpenCV could not decode it)")
    return img


# ----------------------------------------------------------------------------------------- mask

def _check_mask_shape(mask: npt.NDArray[np.bool_], shape: tuple[int, int]) -> None:
    if mask.shape != shape:
        raise CodecError(f"mask is {mask.shape}, expected {shape} (same as the image)")


def encode_mask(mask: npt.NDArray[np.bool_], *, coder: Literal["zstd", "lz4", "raw"] = "zstd",
                level: int = 3) -> bytes:
    """1-bit silhouette (bool, H x W): packbits row-major, then ``coder``."""
    if mask.ndim != 2:
        raise CodecError(f"mask must be (H, W), got shape {mask.shape}")
    height, width = mask.shape
    cid = _CODER_IDS[coder]
    packed = np.packbits(mask.astype(bool, copy=False), axis=None).tobytes()
    return _header(KIND_MASK, cid, PRED_NONE, 1, width, height) + _compress(packed, cid, level)


def decode_mask(payload: bytes | memoryview, *,
                limits: CodecLimits = DEFAULT_LIMITS) -> npt.NDArray[np.bool_]:
    info = peek(payload, expect=KIND_MASK, limits=limits)
    n = info.width * info.height
    raw = _decompress(memoryview(payload)[HEADER.size:], _CODER_IDS[info.coder], (n + 7) // 8,
                      "mask payload")
    bits = np.unpackbits(np.frombuffer(raw, np.uint8), count=n)
    return bits.reshape(info.height, info.width).astype(bool)


# ---------------------------------------------------------------------------------------- depth

def quantise_height(height01: npt.NDArray[np.floating], bits: int = 16) -> npt.NDArray[np.uint16]:
    """float [0, 1] (non-finite = invalid) -> uint16 codes, 0 = invalid, 1..2**bits-1 valid.
    Values outside [0, 1] are clipped."""
    if bits not in (12, 16):
        raise CodecError(f"depth bits must be 12 or 16, got {bits}")
    steps = float((1 << bits) - 2)
    h = np.asarray(height01, dtype=np.float32)
    valid = np.isfinite(h)
    q = np.clip(np.where(valid, h, 0.0), 0.0, 1.0) * steps + 1.0
    out = np.rint(q).astype(np.uint16)
    out[~valid] = 0
    return out


def dequantise_height(codes: npt.NDArray[np.uint16], bits: int = 16) -> npt.NDArray[np.float32]:
    steps = float((1 << bits) - 2)
    h = (codes.astype(np.float32) - 1.0) / np.float32(steps)
    h[codes == 0] = np.nan
    return h


def _zigzag(r: npt.NDArray[np.uint16]) -> npt.NDArray[np.uint16]:
    s = r.view(np.int16)
    return ((s << 1) ^ (s >> 15)).view(np.uint16)


def _unzigzag(z: npt.NDArray[np.uint16]) -> npt.NDArray[np.uint16]:
    return (z >> 1) ^ (-(z & 1).view(np.int16)).view(np.uint16)


def _predict(q: npt.NDArray[np.uint16], pred: int) -> npt.NDArray[np.uint16]:
    """Residual of ``q`` (mod 2**16). grad residual = vertical delta of the horizontal delta,
    which equals x - (left + up - upleft) and inverts with two cumulative sums."""
    if pred == PRED_NONE:
        return q
    r = q.copy()
    r[:, 1:] -= q[:, :-1]
    if pred == PRED_GRAD:
        r[1:] -= r[:-1].copy()
    return r


def _unpredict(r: npt.NDArray[np.uint16], pred: int) -> npt.NDArray[np.uint16]:
    if pred == PRED_NONE:
        return r
    if pred == PRED_GRAD:
        r = np.cumsum(r, axis=0, dtype=np.uint16)
    return np.cumsum(r, axis=1, dtype=np.uint16)


def encode_depth(height01: npt.NDArray[np.floating], codec: DepthCodec = DEFAULT_DEPTH_CODEC
                 ) -> bytes:
    """Relief height map (float32 (H, W) in [0, 1], NaN = no estimate) -> payload."""
    if height01.ndim != 2:
        raise CodecError(f"depth must be (H, W), got shape {height01.shape}")
    height, width = height01.shape
    pred = _PRED_IDS[codec.predictor]
    cid = _CODER_IDS[codec.coder]
    if cid == CODER_RVL and pred != PRED_LEFT:
        raise CodecError(f"depth coder rvl predicts from the previous valid code: use "
                         f"predictor 'left', not {codec.predictor!r}")
    q = quantise_height(height01, codec.bits)
    if cid == CODER_RVL:
        return _header(KIND_DEPTH, cid, pred, codec.bits, width, height) + rvl_encode(q)
    r = _predict(q, pred)
    if pred != PRED_NONE:
        r = _zigzag(r)
    head = _header(KIND_DEPTH, cid, pred, codec.bits, width, height)
    # low bytes then high bytes: the high plane of small residuals is almost all zero
    planes = r.view(np.uint8).reshape(-1, 2).T.tobytes()
    return head + _compress(planes, cid, codec.level)


def decode_depth(payload: bytes | memoryview, *,
                 limits: CodecLimits = DEFAULT_LIMITS) -> npt.NDArray[np.float32]:
    """Inverse of :func:`encode_depth`: float32 (H, W), NaN where invalid."""
    codes = decode_depth_codes(payload, limits=limits)
    info = peek(payload, expect=KIND_DEPTH, limits=limits)
    return dequantise_height(codes, info.bits)


def decode_depth_codes(payload: bytes | memoryview, *,
                       limits: CodecLimits = DEFAULT_LIMITS) -> npt.NDArray[np.uint16]:
    """The quantised uint16 codes (0 = invalid) of a depth payload."""
    info = peek(payload, expect=KIND_DEPTH, limits=limits)
    n = info.width * info.height
    cid = _CODER_IDS[info.coder]
    pred = _PRED_IDS[info.predictor]
    body = memoryview(payload)[HEADER.size:]
    if cid == CODER_RVL:
        q = rvl_decode(body, n).reshape(info.height, info.width)
        return _check_bits(q, info.bits)
    if cid in (CODER_RAW, CODER_ZSTD, CODER_LZ4):
        raw = _decompress(body, cid, 2 * n, "depth payload")
        r = np.frombuffer(raw, np.uint8).reshape(2, n).T.copy().view(np.uint16).ravel()
    else:
        raise CodecError(f"depth payload coder {info.coder!r} not valid for depth")
    r = r.reshape(info.height, info.width)
    if pred != PRED_NONE:
        r = _unzigzag(r)
    return _check_bits(_unpredict(r, pred), info.bits)


def _block_samples(a: npt.NDArray[Any], reduction: int) -> list[npt.NDArray[Any]]:
    """The r * r strided views (ceil(h / r), ceil(w / r)) of ``a`` (h, w), one per position in
    the block, ``a`` padded with zeros first (outside a crop is background and invalid depth,
    so the padding is what the frame holds there). Reducing over these views costs a few
    whole-array operations instead of one reduction over non-contiguous axes."""
    h, w = a.shape
    rw, rh = reduced_size(w, h, reduction)
    if (rh * reduction, rw * reduction) != (h, w):
        padded = np.zeros((rh * reduction, rw * reduction), a.dtype)
        padded[:h, :w] = a
        a = padded
    return [a[i::reduction, j::reduction] for i in range(reduction) for j in range(reduction)]


def reduce_mask(mask: npt.NDArray[np.bool_], reduction: int) -> npt.NDArray[np.bool_]:
    """Silhouette (bool, H x W) at 1/``reduction``: a pixel is object where at least half of
    its r x r block is (ceil(H / r), ceil(W / r))."""
    _check_reduction(reduction)
    if reduction == 1:
        return mask
    views = _block_samples(mask.view(np.uint8), reduction)
    count = views[0].copy()
    for v in views[1:]:
        count += v
    return count >= (reduction * reduction + 1) // 2


def reduce_depth_codes(codes: npt.NDArray[np.uint16], reduction: int) -> npt.NDArray[np.uint16]:
    """Depth codes (uint16, H x W, 0 = invalid) at 1/``reduction``: each r x r block's highest
    code, i.e. its valid sample nearest the camera (0 only where none is valid). A block
    across a depth edge takes the nearer surface rather than a height between the two."""
    _check_reduction(reduction)
    if reduction == 1:
        return codes
    views = _block_samples(codes, reduction)
    top = views[0].copy()
    for v in views[1:]:
        np.maximum(top, v, out=top)
    return top


def _check_bits(q: npt.NDArray[np.uint16], bits: int) -> npt.NDArray[np.uint16]:
    top = (1 << bits) - 1
    if bits < 16 and q.size and int(q.max()) > top:
        raise CodecError(f"depth payload holds code {int(q.max())}, above the {bits}-bit "
                         f"maximum {top} (corrupt data)")
    return q


# ---------------------------------------------------------------------------- whole pair-frame

@dataclass(frozen=True)
class EncodedFrame:
    """The three payloads of one pair-frame and the crop (x, y, w, h) they cover."""

    crop: tuple[int, int, int, int]
    color: bytes
    mask: bytes
    depth: bytes


@dataclass(frozen=True)
class DecodedFrame:
    """Full-frame images rebuilt from an :class:`EncodedFrame` (outside the crop: black,
    background, NaN).

    At ``reduction`` r > 1 the images are on a grid of r x r blocks of the frame, anchored
    at the crop: pixel (i, j) covers frame pixels ``origin_px`` + r * (j, i) up to r - 1 more
    on each axis, where ``origin_px`` = (crop x mod r, crop y mod r), and ``crop`` is in
    grid pixels. ``frame_size`` is the full frame's (width, height) either way.
    """

    bgr: npt.NDArray[np.uint8]
    mask: npt.NDArray[np.bool_]
    height01: npt.NDArray[np.float32]
    crop: tuple[int, int, int, int]
    reduction: int = 1
    origin_px: tuple[int, int] = (0, 0)
    full_size: tuple[int, int] | None = None

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the full frame the images come from."""
        if self.full_size is not None:
            return self.full_size
        return int(self.mask.shape[1]), int(self.mask.shape[0])


def silhouette_crop(mask: npt.NDArray[np.bool_]) -> tuple[int, int, int, int]:
    """Bounding box (x, y, w, h) of the true pixels; (0, 0, 0, 0) for an empty mask."""
    if not mask.any():
        return (0, 0, 0, 0)
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    return (int(x), int(y), int(w), int(h))


def encode_frame(bgr: npt.NDArray[np.uint8], mask: npt.NDArray[np.bool_],
                 height01: npt.NDArray[np.floating], *, quality: int = 90,
                 depth_codec: DepthCodec = DEFAULT_DEPTH_CODEC, fill: Fill = "smear"
                 ) -> EncodedFrame:
    """Code only the silhouette's bounding box of a full frame: color (H, W, 3) uint8,
    mask (H, W) bool, height01 (H, W) float32 in [0, 1] with NaN. Depth outside the
    silhouette is sent as invalid."""
    shape = bgr.shape[:2]
    _check_mask_shape(mask, shape)
    if height01.shape != shape:
        raise CodecError(f"depth is {height01.shape}, expected {shape} (same as the image)")
    x, y, w, h = silhouette_crop(mask)
    m = mask[y:y + h, x:x + w]
    d = np.where(m, height01[y:y + h, x:x + w], np.float32(np.nan)).astype(np.float32)
    return EncodedFrame((x, y, w, h), encode_color(bgr[y:y + h, x:x + w], m, quality, fill=fill),
                        encode_mask(m), encode_depth(d, depth_codec))


def decode_frame(frame: EncodedFrame, width: int, height: int, *,
                 limits: CodecLimits = DEFAULT_LIMITS, reduction: int = 1) -> DecodedFrame:
    """Inverse of :func:`encode_frame` into a ``width`` x ``height`` frame; with
    ``reduction`` r (2, 4, 8) at 1/r of it on the grid :class:`DecodedFrame` describes."""
    _check_reduction(reduction)
    if width > limits.max_width_px or height > limits.max_height_px:
        raise CodecError(f"frame of {width}x{height} px exceeds the limit "
                         f"{limits.max_width_px}x{limits.max_height_px}")
    x, y, w, h = frame.crop
    if x < 0 or y < 0 or w < 0 or h < 0 or x + w > width or y + h > height:
        raise CodecError(f"crop {frame.crop} does not fit a {width}x{height} frame")
    mask = decode_mask(frame.mask, limits=limits)
    codes = decode_depth_codes(frame.depth, limits=limits)
    bits = peek(frame.depth, expect=KIND_DEPTH, limits=limits).bits
    for name, img in (("mask", mask), ("depth", codes)):
        if img.shape[:2] != (h, w):
            raise CodecError(f"{name} payload is {img.shape[1]}x{img.shape[0]} px, crop is "
                             f"{w}x{h}")
    r = reduction
    ox, oy = x % r, y % r
    fw, fh = reduced_size(width - ox, height - oy, r)
    cx, cy = x // r, y // r
    cw, ch = reduced_size(w, h, r)
    info = peek(frame.color, expect=KIND_COLOR, limits=limits)
    if (info.width, info.height) != (w, h):
        raise CodecError(f"color payload is {info.width}x{info.height} px, crop is {w}x{h}")
    bgr = np.zeros((fh, fw, 3), np.uint8)
    full_mask = np.zeros((fh, fw), bool)
    depth = np.full((fh, fw), np.nan, np.float32)
    bgr[cy:cy + ch, cx:cx + cw] = decode_color(frame.color, limits=limits, reduction=r)
    full_mask[cy:cy + ch, cx:cx + cw] = reduce_mask(mask, r)
    depth[cy:cy + ch, cx:cx + cw] = dequantise_height(reduce_depth_codes(codes, r), bits)
    return DecodedFrame(bgr, full_mask, depth, (cx, cy, cw, ch), reduction=r,
                        origin_px=(ox, oy), full_size=(width, height))
