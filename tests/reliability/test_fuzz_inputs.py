"""Bad input: every decoder / loader meets random, truncated, oversized and bit-flipped data
and may only answer with its documented error type (never another exception, never a hang).

Kinds and error types: wire messages -> WireError; codec payloads -> CodecError; recordings
-> RecordingError (or a clean stop at a corrupt tail); scenes and calibrations ->
ConfigError. Decompression bombs are refused from their headers, before any allocation.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.errors import CodecError, ConfigError, RecordingError, WireError
from common.geometry import load_calibration
from common.protocol import codecs, wire
from common.protocol.recording import RecordingReader, RecordingWriter
from common.scene import load_scene, parse_scene

FUZZ = settings(max_examples=120, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _golden_frame() -> list[bytes]:
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 255, (40, 56, 3), dtype=np.uint8)
    mask = np.zeros((40, 56), bool)
    mask[5:35, 10:40] = True
    height = np.where(mask, rng.random((40, 56)), np.nan).astype(np.float32)
    pkt = wire.FramePacket.from_images(pair="front", trigger_index=7, capture_ns=5, send_ns=6,
                                       calibration_id="cal", bgr=bgr, mask=mask,
                                       height01=height)
    return pkt.serialize()


GOLDEN = _golden_frame()
DEPTH_CODECS = [codecs.DepthCodec(bits=b, predictor=p, coder=c)  # type: ignore[arg-type]
                for b in (12, 16) for p, c in (("grad", "zstd"), ("left", "lz4"),
                                               ("none", "raw"), ("left", "rvl"))]
_H = np.where(np.random.default_rng(1).random((20, 24)) > 0.2,
              np.random.default_rng(2).random((20, 24)), np.nan).astype(np.float32)
PAYLOADS = [GOLDEN[1], GOLDEN[2], *(codecs.encode_depth(_H, c) for c in DEPTH_CODECS)]


def _mutate(data: bytes, draw: st.DataObject) -> bytes:
    """Bit flips, byte overwrites, truncation, extension or a spliced-in block."""
    buf = bytearray(data)
    for _ in range(draw.draw(st.integers(1, 4))):
        op = draw.draw(st.sampled_from(["flip", "byte", "cut", "grow", "splice"]))
        if op in ("flip", "byte") and buf:
            pos = draw.draw(st.integers(0, len(buf) - 1))
            if op == "flip":
                buf[pos] ^= 1 << draw.draw(st.integers(0, 7))
            else:
                buf[pos] = draw.draw(st.integers(0, 255))
        elif op == "cut":
            buf = buf[:draw.draw(st.integers(0, len(buf)))]
        elif op == "grow":
            buf += draw.draw(st.binary(min_size=1, max_size=64))
        else:
            pos = draw.draw(st.integers(0, len(buf)))
            buf[pos:pos] = draw.draw(st.binary(min_size=1, max_size=32))
    return bytes(buf)


# ---------------------------------------------------------------------------------- wire

def _parse_only_wire_error(parts: list[bytes]) -> None:
    try:
        msg = wire.parse(parts)
    except WireError:
        return
    if isinstance(msg, wire.FramePacket):
        try:
            msg.decode()
        except WireError:   # CodecError is one
            pass


@FUZZ
@given(data=st.data())
def test_wire_mutated_frames(data: st.DataObject) -> None:
    parts = list(GOLDEN)
    for _ in range(data.draw(st.integers(1, 2))):
        i = data.draw(st.integers(0, 3))
        parts[i] = _mutate(parts[i], data)
    if data.draw(st.booleans()):   # drop or duplicate a part
        i = data.draw(st.integers(0, len(parts) - 1))
        parts = parts[:i] + parts[i + 1:] if data.draw(st.booleans()) else parts + [parts[i]]
    _parse_only_wire_error(parts)


@FUZZ
@given(header=st.dictionaries(st.text(max_size=12), st.recursive(
    st.none() | st.booleans() | st.integers(-2**64, 2**64) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner,
                                                                 max_size=5), max_leaves=20),
    max_size=12), frame_fields=st.booleans())
def test_wire_random_headers(header: dict[str, Any], frame_fields: bool) -> None:
    if frame_fields:   # mostly-valid frame header with random extra / replaced fields
        base = msgpack.unpackb(GOLDEN[0])
        base.update(header)
        header = base
    try:
        head = msgpack.packb(header, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return
    _parse_only_wire_error([head, *GOLDEN[1:]])


def test_wire_oversized_parts_refused_before_unpacking() -> None:
    head = msgpack.unpackb(GOLDEN[0])
    big_header = msgpack.packb({**head, "calibration_id": "x" * 200,
                                "pad": ["y" * 250] * 15})
    assert len(big_header) > wire.MAX_HEADER_BYTES
    cases = [[big_header, *GOLDEN[1:]],
             [GOLDEN[0], GOLDEN[1] + bytes(wire.MAX_PAYLOAD_BYTES), *GOLDEN[2:]],
             [GOLDEN[0]] + [bytes(wire.MAX_PAYLOAD_BYTES - 1)] * 3,
             [GOLDEN[0]] * 9, []]
    for parts in cases:
        t0 = time.perf_counter()
        with pytest.raises(WireError):
            wire.parse(parts)
        assert time.perf_counter() - t0 < 0.5


# -------------------------------------------------------------------------------- codecs

def _decode_only_codec_error(payload: bytes) -> None:
    for fn in (codecs.decode_color, codecs.decode_mask, codecs.decode_depth):
        try:
            out = fn(payload)
        except CodecError:
            continue
        assert out.shape[0] <= codecs.DEFAULT_LIMITS.max_height_px
        if out.dtype == np.float32:   # decoded depth: finite in [0, 1] or NaN (invalid)
            ok = out[np.isfinite(out)]
            assert ok.size == 0 or (ok.min() >= 0.0 and ok.max() <= 1.0)
            assert not np.isinf(out).any()


@FUZZ
@given(idx=st.integers(0, len(PAYLOADS) - 1), data=st.data())
def test_codecs_mutated_payloads(idx: int, data: st.DataObject) -> None:
    _decode_only_codec_error(_mutate(PAYLOADS[idx], data))


@FUZZ
@given(kind=st.sampled_from([b"C", b"M", b"D"]), coder=st.integers(0, 6),
       pred=st.integers(0, 3), bits=st.sampled_from([1, 8, 12, 16, 0, 255]),
       w=st.integers(0, 70000), h=st.integers(0, 70000), body=st.binary(max_size=300))
def test_codecs_random_headers_and_bodies(kind: bytes, coder: int, pred: int, bits: int,
                                          w: int, h: int, body: bytes) -> None:
    head = codecs.HEADER.pack(codecs.MAGIC, kind, coder, pred, bits, min(w, 0xFFFF),
                              min(h, 0xFFFF))
    _decode_only_codec_error(head + body)


def _bomb(kind: bytes, coder: int, bits: int, w: int, h: int, content: int) -> bytes:
    body = zstandard.ZstdCompressor(level=19, write_content_size=True).compress(bytes(content))
    return codecs.HEADER.pack(codecs.MAGIC, kind, coder, codecs.PRED_NONE, bits, w, h) + body


def test_decompression_bombs_refused_before_allocation() -> None:
    # 64 MB of zeros in ~2 kB of zstd, sent as a 64x64 mask / depth: the frame header
    # declares 64 MB, the payload header 512 / 8192 bytes -> refused without inflating
    big = 64 * 1024 * 1024
    bombs = [(_bomb(b"M", codecs.CODER_ZSTD, 1, 64, 64, big), codecs.decode_mask),
             (_bomb(b"D", codecs.CODER_ZSTD, 16, 64, 64, big), codecs.decode_depth)]
    # a payload header claiming more than the limits (65535 x 65535 depth = 8.6 GB)
    head = codecs.HEADER.pack(codecs.MAGIC, b"D", codecs.CODER_ZSTD, 0, 16, 65535, 65535)
    bombs.append((head + bombs[1][0][codecs.HEADER.size:], codecs.decode_depth))
    # an lz4 block that expands past its declared size
    lz4 = pytest.importorskip("lz4.block")
    lz_body = lz4.compress(bytes(1_000_000), store_size=False)
    bombs.append((codecs.HEADER.pack(codecs.MAGIC, b"M", codecs.CODER_LZ4, 0, 1, 64, 64)
                  + lz_body, codecs.decode_mask))
    # a JPEG whose own SOF says 60000 x 60000 inside a 64 x 64 color payload
    jpg = bytearray(GOLDEN[1][codecs.HEADER.size:])
    sof = jpg.find(b"\xff\xc0")
    assert sof > 0
    jpg[sof + 5:sof + 9] = (60000).to_bytes(2, "big") * 2
    bombs.append((codecs.HEADER.pack(codecs.MAGIC, b"C", codecs.CODER_JPEG, 0, 8, 64, 64)
                  + bytes(jpg), codecs.decode_color))
    tracemalloc.start()
    try:
        for payload, fn in bombs:
            t0 = time.perf_counter()
            with pytest.raises(CodecError):
                fn(payload)
            assert time.perf_counter() - t0 < 0.2
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 1024 * 1024, f"peak {peak} bytes while refusing bombs"


# ---------------------------------------------------------------------------- recordings

def _recording_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "r.relrec"
        with RecordingWriter(path, scene="s", pairs=["front"]) as w:
            for i in range(4):
                w.write(GOLDEN, timestamp_ns=1000 + i)
        return path.read_bytes()


RECORDING = _recording_bytes()


def _written_records() -> list[tuple[int, tuple[bytes, ...], int, int]]:
    """(timestamp, parts, offset, end) of each record in RECORDING, read back once."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "r.relrec"
        path.write_bytes(RECORDING)
        with RecordingReader(path) as reader:
            records = list(reader)
    ends = [r.offset for r in records[1:]] + [len(RECORDING)]
    out = [(r.timestamp_ns, r.parts, r.offset, end) for r, end in zip(records, ends, strict=True)]
    assert [(ts, parts) for ts, parts, _, _ in out] == [(1000 + i, tuple(GOLDEN))
                                                       for i in range(4)]
    return out


WRITTEN = _written_records()


def _common_prefix(a: bytes, b: bytes) -> int:
    n = min(len(a), len(b))
    diff = np.flatnonzero(np.frombuffer(a[:n], np.uint8) != np.frombuffer(b[:n], np.uint8))
    return int(diff[0]) if diff.size else n


@FUZZ
@given(data=st.data())
def test_recording_reader_mutated_files(data: st.DataObject) -> None:
    blob = _mutate(RECORDING, data) if data.draw(st.booleans()) else \
        data.draw(st.binary(max_size=400))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bad.relrec"
        path.write_bytes(blob)
        try:
            reader = RecordingReader(path)
        except RecordingError:
            return
        with reader:
            records = list(reader)
        # what comes back is written records, byte for byte and in order; a damaged one is
        # skipped, the reader resyncs at the next (a mutation that keeps a record's CRC is
        # a 2**-32 event)
        written = {ts: parts for ts, parts, _, _ in WRITTEN}
        stamps = [r.timestamp_ns for r in records]
        assert stamps == sorted(set(stamps))
        assert all(written.get(r.timestamp_ns) == r.parts for r in records)
        assert all(isinstance(p, bytes) for r in records for p in r.parts)
        # ... and no intact record is lost: every one the mutation left whole is read
        intact = _common_prefix(blob, RECORDING)
        assert len(records) >= sum(end <= intact for _, _, _, end in WRITTEN)
        if reader.tail_reason is None:   # a clean end: nothing after the last record
            assert reader.tail_bytes == 0


# -------------------------------------------------------------------------- scenes, calibration

VALID_SCENE: dict[str, Any] = {
    "name": "fuzz", "seed": 1,
    "box": {"centre_m": [0.0, 1.0, 0.0], "size_m": [1.2, 2.0, 1.2]},
    "background": {"key": "auto", "plate_bgr": [40, 40, 40]},
    "frames": {"width": 320, "height": 240, "fps": 25},
    "trigger": {"mode": "software", "slop_ms": 10},
    "server": {"address": "tcp://127.0.0.1:5555", "security": "plain"},
    "pairs": {"front": {"left": "synthetic://front/left", "right": "synthetic://front/right",
                        "rig": {"distance_m": 3.5, "verge_deg": 6}}},
}
_JUNK = st.recursive(st.none() | st.booleans() | st.integers(-10**20, 10**20)
                     | st.floats() | st.text(max_size=12),
                     lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


def _replace(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    copy = dict(obj) if isinstance(obj, dict) else list(obj)
    copy[path[0]] = _replace(copy[path[0]], path[1:], value)
    return copy


@FUZZ
@given(data=st.data())
def test_scene_mutations_only_config_error(data: st.DataObject) -> None:
    scene = VALID_SCENE
    for _ in range(data.draw(st.integers(1, 3))):
        paths = _paths(scene)
        if not paths:
            break
        scene = _replace(scene, data.draw(st.sampled_from(paths)), data.draw(_JUNK))
    if data.draw(st.booleans()):
        scene = {**scene, data.draw(st.text(max_size=6)): data.draw(_JUNK)}
    try:
        cfg = parse_scene(scene, file="fuzz.toml")
    except ConfigError:
        return
    assert 1 <= len(cfg.pairs) <= 5


@FUZZ
@given(text=st.text(max_size=300) | st.binary(max_size=300).map(
    lambda b: b.decode("latin-1")))
def test_load_scene_random_text(text: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scene.toml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            load_scene(path)
        except ConfigError:
            pass


VALID_CALIB: dict[str, Any] = {
    "left": {"K": [[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]},
    "right": {"K": [[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]},
    "R": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "T": [-0.35, 0.0, 0.0],
    "image_size": [320, 240],
}


def test_valid_calibration_loads(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text(json.dumps(VALID_CALIB))
    left, right, cid = load_calibration(path, 320, 240)
    assert left.width == 320 and cid


@FUZZ
@given(data=st.data())
def test_calibration_mutations_only_config_error(data: st.DataObject) -> None:
    calib: Any = VALID_CALIB
    if data.draw(st.integers(0, 5)) == 0:
        calib = data.draw(_JUNK)
    else:
        for _ in range(data.draw(st.integers(1, 3))):
            paths = _paths(calib)
            if not paths:
                break
            calib = _replace(calib, data.draw(st.sampled_from(paths)), data.draw(_JUNK))
    text = json.dumps(calib, allow_nan=True)
    if data.draw(st.integers(0, 4)) == 0:
        text = _mutate(text.encode(), data).decode("utf-8", "replace")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib.json"
        path.write_text(text)
        try:
            load_calibration(path, 320, 240)
        except ConfigError:
            pass


# Findings of the fuzzing above (TOML has nan / inf literals, JSON from other tools too),
# fixed in common/scene.py and common/geometry.py: kept as regression tests.

@pytest.mark.parametrize("path", [("box", "size_m", 0), ("box", "centre_m", 1),
                                  ("frames", "fps"), ("pairs", "front", "rig", "distance_m")])
def test_scene_rejects_non_finite_numbers(path: tuple[Any, ...]) -> None:
    with pytest.raises(ConfigError):
        parse_scene(_replace(VALID_SCENE, path, math.nan if path[1] == "centre_m" else math.inf))


@pytest.mark.parametrize("path,value", [(("T", 0), math.nan), (("R", 0, 0), math.inf),
                                        (("left", "K", 0, 0), 0.0)])
def test_calibration_rejects_non_finite_or_singular(tmp_path: Path, path: tuple[Any, ...],
                                                    value: float) -> None:
    calib = VALID_CALIB
    if path[0] == "left":
        calib = _replace(calib, ("left", "K"), [[0.0] * 3] * 3)
    else:
        calib = _replace(calib, path, value)
    file = tmp_path / "c.json"
    file.write_text(json.dumps(calib))
    with pytest.raises(ConfigError):
        load_calibration(file, 320, 240)
