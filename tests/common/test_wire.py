"""Wire protocol: round trips, golden fixtures, the documented format, and rejection of
truncated, oversized, wrong-version and fuzzed messages with specific errors."""

from __future__ import annotations

import dataclasses
import importlib.util
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.errors import WireError
from common.protocol import wire

FIXTURES = Path(__file__).parent / "fixtures"
_spec = importlib.util.spec_from_file_location("make_wire_fixtures",
                                               FIXTURES / "make_wire_fixtures.py")
assert _spec and _spec.loader
recipe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recipe)


def golden(name: str) -> list[bytes]:
    return recipe.read_parts(FIXTURES / f"{name}.parts")


def header_of(parts: list[bytes]) -> dict:
    return msgpack.unpackb(parts[0], raw=False)


def with_header(parts: list[bytes], **changes: object) -> list[bytes]:
    header = header_of(parts)
    for key, value in changes.items():
        if value is dataclasses.MISSING:
            del header[key]
        else:
            header[key] = value
    return [msgpack.packb(header, use_bin_type=True), *parts[1:]]


# ------------------------------------------------------------------------------ golden fixtures

def test_golden_frame_parses_to_expected_values() -> None:
    msg = wire.parse(golden("frame_v1_0"))
    assert isinstance(msg, wire.FramePacket)
    assert (msg.pair, msg.trigger_index, msg.calibration_id) == ("front", 1234, "cal-front-0001")
    assert (msg.capture_ns, msg.send_ns) == (1_700_000_000_000_000_000, 1_700_000_000_012_000_000)
    assert (msg.width, msg.height) == (64, 48)
    assert msg.crop == (17, 5, 27, 35)
    assert msg.codecs == ("jpeg", "bits-zstd", "q16-grad-zstd")
    bgr, mask, height = recipe.frame_images()
    dec = msg.decode()
    np.testing.assert_array_equal(dec.mask, mask)
    valid = ~np.isnan(height)
    np.testing.assert_array_equal(np.isnan(dec.height01), ~valid)
    assert np.abs(dec.height01[valid] - height[valid]).max() <= 0.5 / 65534 + 1e-7
    err = np.abs(dec.bgr.astype(int) - bgr.astype(int))[mask]
    assert err.mean() < 2.0 and err.max() < 20


@pytest.mark.parametrize("name,expected", [
    ("tick_v1_0", wire.TriggerTick(1234, 1_700_000_000_000_000_000)),
    ("hello_v1_0", wire.ClientHello("left", "client-left", "cal-l", 720, 576, 25.0,
                                    "relief 0.1.0")),
    ("stats_v1_0", wire.ClientStats("top", 1_700_000_000_500_000_000,
                                    {"frames_sent": 250, "dropped": 3, "encode_ms": 4.5})),
])
def test_golden_small_messages(name: str, expected: wire.Message) -> None:
    parts = golden(name)
    assert wire.parse(parts) == expected
    assert expected.serialize() == parts


@pytest.mark.parametrize("name", ["frame_v1_0", "tick_v1_0", "hello_v1_0", "stats_v1_0"])
def test_serialize_reproduces_golden_bytes(name: str) -> None:
    parts = golden(name)
    assert wire.parse(parts).serialize() == parts


def test_golden_header_is_versioned_and_ordered() -> None:
    header = header_of(golden("frame_v1_0"))
    assert list(header)[:3] == ["v", "type", "pair"]
    assert header["v"] == [1, 0] and header["type"] == "frame"


# ----------------------------------------------------------------------- the documented format

def _documented_fields() -> dict[str, tuple[int, list[str]]]:
    doc = wire.__doc__ or ""
    out: dict[str, tuple[int, list[str]]] = {}
    current = None
    for line in doc.splitlines():
        m = re.match(r"^    (\w+) \((\d) parts?\b", line)
        if m:
            current = m.group(1)
            out[current] = (int(m.group(2)), [])
            continue
        m = re.match(r"^        (\w+): ", line)
        if m and current:
            out[current][1].append(m.group(1))
    return out


def test_doc_matches_constants_and_messages() -> None:
    doc = wire.__doc__ or ""
    major, minor = wire.PROTOCOL_VERSION
    assert f"Protocol version {major}.{minor}" in doc
    for name in ("MAX_HEADER_BYTES", "MAX_PAYLOAD_BYTES", "MAX_MESSAGE_BYTES"):
        assert f"``{name}`` = {getattr(wire, name)}" in doc, name
    documented = _documented_fields()
    samples = {"frame": wire.parse(golden("frame_v1_0")), "tick": wire.TriggerTick(1, 2),
               "hello": wire.parse(golden("hello_v1_0")), "stats": wire.ClientStats("top", 1)}
    assert set(documented) == set(wire.MESSAGE_TYPES) == set(samples)
    for kind, msg in samples.items():
        n_parts, fields = documented[kind]
        parts = msg.serialize()
        assert len(parts) == n_parts, kind
        assert list(header_of(parts)) == ["v", "type", *fields], kind


# ------------------------------------------------------------------------------- round trips

def test_frame_round_trip_from_images() -> None:
    rng = np.random.default_rng(3)
    h, w = 96, 128
    yy, xx = np.mgrid[0:h, 0:w]
    mask = ((xx - 60) / 30) ** 2 + ((yy - 50) / 40) ** 2 < 1
    bgr = np.clip(128 + 40 * np.sin(xx / 7.0)[..., None] + rng.normal(0, 2, (h, w, 3)), 0,
                  255).astype(np.uint8)
    height = np.where(mask, 0.2 + 0.5 * xx / w, np.nan).astype(np.float32)
    pkt = wire.FramePacket.from_images(pair="back", trigger_index=9, capture_ns=10, send_ns=11,
                                       calibration_id="c", bgr=bgr, mask=mask, height01=height)
    back = wire.parse(pkt.serialize())
    assert back == pkt
    dec = back.decode()
    np.testing.assert_array_equal(dec.mask, mask)
    assert np.nanmax(np.abs(dec.height01 - height)) < 1e-5


def test_frame_with_empty_silhouette() -> None:
    z = np.zeros((20, 30), bool)
    pkt = wire.FramePacket.from_images(pair="top", trigger_index=0, capture_ns=0, send_ns=0,
                                       calibration_id="", bgr=np.zeros((20, 30, 3), np.uint8),
                                       mask=z, height01=np.full((20, 30), np.nan, np.float32))
    back = wire.parse(pkt.serialize())
    assert back.crop == (0, 0, 0, 0)
    dec = back.decode()
    assert not dec.mask.any() and np.isnan(dec.height01).all() and dec.bgr.shape == (20, 30, 3)


def test_parse_accepts_memoryview_and_bytearray_parts() -> None:
    parts = golden("frame_v1_0")
    assert wire.parse([memoryview(parts[0]), bytearray(parts[1]), *parts[2:]]) == \
        wire.parse(parts)


# ------------------------------------------------------------------------------ rejections

def test_missing_field_named() -> None:
    parts = with_header(golden("frame_v1_0"), trigger_index=dataclasses.MISSING)
    with pytest.raises(WireError, match=r"^frame header missing field 'trigger_index'$"):
        wire.parse(parts)


def test_oversized_payload_named_before_parsing() -> None:
    parts = golden("frame_v1_0")
    parts[3] = b"\0" * (wire.MAX_PAYLOAD_BYTES + 1)
    with pytest.raises(WireError, match=r"^payload 'depth' is 8000001 bytes, limit 8000000$"):
        wire.parse(parts)


def test_oversized_message_and_header() -> None:
    big = b"\0" * wire.MAX_PAYLOAD_BYTES
    with pytest.raises(WireError, match="message is 24000"):
        wire.parse([golden("frame_v1_0")[0], big, big, big])
    with pytest.raises(WireError, match="header is 5000 bytes, limit 4096"):
        wire.parse([b"\x80" * 5000])


def test_major_version_rejected_newer_minor_accepted() -> None:
    parts = golden("tick_v1_0")
    with pytest.raises(WireError, match=r"protocol version 2\.0 not supported.*speaks 1\.0"):
        wire.parse(with_header(parts, v=[2, 0]))
    newer = with_header(parts, v=[1, 7], future_field="x")
    assert wire.parse(newer) == wire.parse(parts)
    with pytest.raises(WireError, match=r"tick header has unknown field 'future_field'"):
        wire.parse(with_header(parts, future_field="x"))
    with pytest.raises(WireError, match=r"header field 'v' is 'one'"):
        wire.parse(with_header(parts, v="one"))
    with pytest.raises(WireError, match=r"header missing field 'v'"):
        wire.parse(with_header(parts, v=dataclasses.MISSING))


@pytest.mark.parametrize("changes,message", [
    ({"trigger_index": "7"}, "frame header field 'trigger_index' is '7', expected an int"),
    ({"trigger_index": True}, "frame header field 'trigger_index' is True, expected an int"),
    ({"capture_ns": -1}, "frame header field 'capture_ns' is -1, expected an int in 0.."),
    ({"pair": "middle"}, "frame header field 'pair' is 'middle', expected one of front, right"),
    ({"width": 5000}, "frame header field 'width' is 5000, expected an int in 1..4096"),
    ({"crop": [60, 0, 27, 35]}, "frame header field 'crop' is [60, 0, 27, 35], which does not "
                                "fit the 64x48 frame"),
    ({"crop": [17, 5, 27]}, "frame header field 'crop' is [17, 5, 27], expected a list of 4 int"),
    ({"codecs": ["jpeg", "bits-zstd", "q12-grad-zstd"]},
     "payload 'depth' is coded 'q16-grad-zstd', header says 'q12-grad-zstd'"),
    ({"type": "video"}, "header field 'type' is 'video', expected one of frame, tick"),
    ({"type": [1]}, "header field 'type' is [1]"),
])
def test_malformed_frame_header(changes: dict, message: str) -> None:
    with pytest.raises(WireError) as info:
        wire.parse(with_header(golden("frame_v1_0"), **changes))
    assert str(info.value).startswith(message), str(info.value)


def test_wrong_part_count_and_payload_mismatch() -> None:
    parts = golden("frame_v1_0")
    with pytest.raises(WireError, match=r"frame message has 3 parts, expected 4 \(header, "):
        wire.parse(parts[:3])
    with pytest.raises(WireError, match=r"payload 'mask': payload is a depth payload"):
        wire.parse([parts[0], parts[1], parts[3], parts[3]])
    with pytest.raises(WireError, match=r"payload 'color': payload is 3 bytes, shorter"):
        wire.parse([parts[0], b"abc", parts[2], parts[3]])
    with pytest.raises(WireError, match=r"message has 0 parts"):
        wire.parse([])
    with pytest.raises(WireError, match=r"single buffer"):
        wire.parse(parts[0])  # type: ignore[arg-type]
    with pytest.raises(WireError, match=r"part 1 is a int, expected bytes"):
        wire.parse([parts[0], 5])  # type: ignore[list-item]


def test_truncated_header_and_trailing_bytes() -> None:
    head = golden("frame_v1_0")[0]
    with pytest.raises(WireError, match="not valid msgpack"):
        wire.parse([head[:-5]])
    with pytest.raises(WireError, match="trailing bytes"):
        wire.parse([head + b"\x00"])
    with pytest.raises(WireError, match="expected a map"):
        wire.parse([msgpack.packb([1, 2])])
    with pytest.raises(WireError, match="not valid msgpack"):
        wire.parse([msgpack.packb({1: 2})])  # non-str key (strict_map_key)
    with pytest.raises(WireError, match="not valid msgpack"):
        wire.parse([msgpack.packb({"v": [1, 0], "x": b"bin"}, use_bin_type=True)])


def test_stats_counters_checked() -> None:
    parts = wire.ClientStats("left", 1, {"a": 1}).serialize()
    with pytest.raises(WireError, match="counter 'a' is nan"):
        wire.parse(with_header(parts, counters={"a": float("nan")}))
    with pytest.raises(WireError, match="expected a map of at most 64 counters"):
        wire.parse(with_header(parts, counters=[1]))


def test_serialize_refuses_what_parse_would_reject() -> None:
    with pytest.raises(WireError, match="field 'pair' is 'nowhere'"):
        wire.ClientHello("nowhere", "c", "k", 10, 10, 25.0).serialize()
    with pytest.raises(WireError, match="field 'fps' is inf"):
        wire.ClientHello("top", "c", "k", 10, 10, float("inf")).serialize()


# ------------------------------------------------------------------------------------ fuzzing

_GOLDEN = {name: golden(name) for name in ("frame_v1_0", "tick_v1_0", "hello_v1_0",
                                            "stats_v1_0")}


def _parse_or_wire_error(parts: list[bytes]) -> None:
    try:
        msg = wire.parse(parts)
    except WireError:
        return
    assert type(msg) in (wire.FramePacket, wire.TriggerTick, wire.ClientHello, wire.ClientStats)
    if isinstance(msg, wire.FramePacket):  # a frame that passed parse must decode or say why
        try:
            msg.decode()
        except WireError:
            pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(_GOLDEN)), data=st.data())
def test_fuzz_bit_flips_and_truncation(name: str, data: st.DataObject) -> None:
    parts = [bytearray(p) for p in _GOLDEN[name]]
    idx = data.draw(st.integers(0, len(parts) - 1))
    if data.draw(st.booleans()) and parts[idx]:
        pos = data.draw(st.integers(0, len(parts[idx]) - 1))
        parts[idx][pos] ^= 1 << data.draw(st.integers(0, 7))
    else:
        parts[idx] = parts[idx][:data.draw(st.integers(0, len(parts[idx])))]
    _parse_or_wire_error([bytes(p) for p in parts])


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(max_size=64), min_size=0, max_size=5))
def test_fuzz_random_parts(parts: list[bytes]) -> None:
    _parse_or_wire_error(parts)


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "type", "pair", "frame_index", "server_ns",
                                        "trigger_index", "counters", "crop", "width"]),
                       st.one_of(st.integers(-2**70, 2**70), st.text(max_size=8), st.none(),
                                 st.floats(), st.lists(st.integers(-3, 3), max_size=5),
                                 st.sampled_from([[1, 0], "tick", "frame", "stats", "top"]))))
def test_fuzz_structured_headers(header: dict) -> None:
    try:
        head = msgpack.packb(header, use_bin_type=True)
    except (OverflowError, ValueError):
        return
    _parse_or_wire_error([head])
    _parse_or_wire_error([head, *_GOLDEN["frame_v1_0"][1:]])

