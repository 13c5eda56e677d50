"""RVL-style variable-length nibble coding of 16-bit depth codes (Wilson 2017): the
faster, larger alternative the depth codec may choose (``q16-left-rvl``); ``relief bench
codec`` measures it beside the predictor + zstd coder."""

from __future__ import annotations

import struct

import numpy as np
import numpy.typing as npt

from common.errors import CodecError

__all__ = ["rvl_decode", "rvl_encode"]


def rvl_encode(codes: npt.NDArray[np.uint16]) -> bytes:
    """RVL (Wilson 2017), vectorised in numpy: the flat code stream as alternating
    (zero-run length, valid-run length, zig-zag deltas of the valid codes to the previous
    valid code), every symbol a nibble varint (3 data bits + a continuation bit)."""
    q = codes.astype(np.int64).ravel()
    valid = q != 0
    if q.size:
        change = np.flatnonzero(np.diff(valid.astype(np.int8))) + 1
        starts = np.concatenate(([0], change))
        lengths = np.diff(np.concatenate((starts, [q.size])))
        if valid[0]:
            lengths = np.concatenate(([0], lengths))
    else:
        lengths = np.zeros(0, np.int64)
    if lengths.size % 2:
        lengths = np.concatenate((lengths, [0]))
    pairs = lengths.reshape(-1, 2)
    vals = q[valid]
    delta = np.diff(vals, prepend=0)
    zz = np.where(delta >= 0, 2 * delta, -2 * delta - 1)
    n_pairs = pairs.shape[0]
    symbols = np.empty(2 * n_pairs + zz.size, np.int64)
    pair_pos = 2 * np.arange(n_pairs) + np.concatenate(([0], np.cumsum(pairs[:-1, 1])))
    is_val = np.ones(symbols.size, bool)
    is_val[pair_pos] = False
    is_val[pair_pos + 1] = False
    symbols[pair_pos] = pairs[:, 0]
    symbols[pair_pos + 1] = pairs[:, 1]
    symbols[is_val] = zz
    return struct.pack("<II", q.size, symbols.size) + _nibbles_encode(symbols)


def _nibbles_encode(s: npt.NDArray[np.int64]) -> bytes:
    nbits = np.zeros(s.shape, np.int64)
    pos = s > 0
    nbits[pos] = np.floor(np.log2(s[pos])).astype(np.int64) + 1
    nnib = np.maximum(1, (nbits + 2) // 3)
    total = int(nnib.sum())
    owner = np.repeat(np.arange(s.size), nnib)
    first = np.cumsum(nnib) - nnib
    k = np.arange(total) - np.repeat(first, nnib)
    nib = ((s[owner] >> (3 * k)) & 7).astype(np.uint8)
    nib |= np.where(k < nnib[owner] - 1, 8, 0).astype(np.uint8)
    if total % 2:
        nib = np.concatenate((nib, np.zeros(1, np.uint8)))
    return (nib[0::2] | (nib[1::2] << 4)).astype(np.uint8).tobytes()


def rvl_decode(body: memoryview | bytes, expected: int) -> npt.NDArray[np.uint16]:
    """Inverse of :func:`rvl_encode`; every count is checked before it is used."""
    if len(body) < 8:
        raise CodecError("depth payload: RVL body shorter than its 8-byte count header")
    count, nsym = struct.unpack_from("<II", body)
    if count != expected:
        raise CodecError(f"depth payload: RVL stream holds {count} samples, expected {expected}")
    packed = np.frombuffer(body, np.uint8, offset=8)
    # a symbol takes at least one nibble; there are at most 2 symbols per sample (+2)
    if nsym > 2 * packed.size or nsym > 2 * expected + 2:
        raise CodecError(f"depth payload: RVL declares {nsym} symbols, more than its "
                         f"{len(packed)} bytes or {expected} samples can hold")
    nib = np.empty(packed.size * 2, np.uint8)
    nib[0::2] = packed & 15
    nib[1::2] = packed >> 4
    ends = np.flatnonzero((nib & 8) == 0)
    if ends.size < nsym:
        raise CodecError(f"depth payload: RVL stream truncated ({ends.size} of {nsym} symbols)")
    out = np.zeros(expected, np.uint16)
    if nsym == 0:
        if expected:
            raise CodecError(f"depth payload: RVL runs cover 0 of {expected} samples")
        return out
    ends = ends[:nsym]
    used = int(ends[-1]) + 1
    starts = np.concatenate(([0], ends[:-1] + 1))
    k = np.arange(used) - np.repeat(starts, ends - starts + 1)
    if int(k.max()) > 6:
        raise CodecError("depth payload: RVL symbol longer than 21 bits (corrupt data)")
    symbols = np.add.reduceat((nib[:used] & 7).astype(np.int64) << (3 * k), starts)
    # walk the run pairs (one per valid run: about one per image row); values go in bulk
    is_val = np.ones(nsym, bool)
    positions = np.empty(0, np.int64)
    runs: list[npt.NDArray[np.int64]] = []
    i = pos = 0
    while i < nsym:
        if i + 1 >= nsym:
            raise CodecError("depth payload: RVL run pair cut in half")
        zeros, valid = int(symbols[i]), int(symbols[i + 1])
        is_val[i:i + 2] = False
        pos += zeros
        if pos + valid > expected or i + 2 + valid > nsym:
            raise CodecError(f"depth payload: RVL runs overrun the {expected}-sample image")
        runs.append(np.arange(pos, pos + valid))
        pos += valid
        i += 2 + valid
    if pos != expected:
        raise CodecError(f"depth payload: RVL runs cover {pos} of {expected} samples")
    if runs:
        positions = np.concatenate(runs)
    zz = symbols[is_val]
    codes = np.cumsum(np.where(zz & 1, -((zz + 1) >> 1), zz >> 1))
    if codes.size and (int(codes.min()) < 1 or int(codes.max()) > 0xFFFF):
        raise CodecError("depth payload: RVL code out of range 1..65535 (corrupt data)")
    out[positions] = codes
    return out
