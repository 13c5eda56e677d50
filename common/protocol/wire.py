"""Wire protocol between capture clients and the render server: the one place it is defined.

Protocol version 1.0 (``PROTOCOL_VERSION``). Every message is a ZeroMQ multipart message:
part 0 is a msgpack map, the *header* (at most ``MAX_HEADER_BYTES`` = 4096 bytes); the
following parts are raw payloads (each at most ``MAX_PAYLOAD_BYTES`` = 8000000 bytes; the
whole message at most ``MAX_MESSAGE_BYTES`` = 16000000 bytes). Every header starts with
``v`` = [major, minor] and ``type``. A receiver rejects another major version, accepts a
newer minor version (ignoring fields it does not know) and, at its own minor version or
older, rejects unknown fields by name. Header keys are written in the order listed, so
``serialize`` output is byte-for-byte reproducible. Integers are >= 0 and < 2**63; times
are ``time.time_ns()`` wall-clock nanoseconds (latency = display_ns - capture_ns).

Messages, with their header fields after ``v`` and ``type``, in wire order::

    frame (4 parts: header, color, mask, depth)
        pair: str                  box face: front, right, back, left or top
        trigger_index: int         trigger pulse / software tick the frame belongs to
        capture_ns: int
        send_ns: int
        calibration_id: str
        width: int                 full frame size, px
        height: int
        crop: [int, int, int, int] x, y, w, h of the coded region inside the frame
        codecs: [str, str, str]    codec ids of the color, mask and depth payloads
    tick (1 part)
        frame_index: int           global frame index of a software trigger
        server_ns: int
    hello (1 part)
        pair: str
        client_id: str
        calibration_id: str
        width: int
        height: int
        fps: float
        software: str
    stats (1 part)
        pair: str
        sent_ns: int
        counters: {str: int | float}

``frame`` (client -> server): one pair-frame; ``crop`` is the silhouette's bounding box;
parts 1-3 are the color, mask and depth payloads of ``common.protocol.codecs``, each w x h, and
``codecs`` names their codecs (e.g. "jpeg", "bits-zstd", "q16-grad-zstd"), which
must agree with the payloads' own headers. ``tick`` (server -> clients, PUB): the global
frame index of a software trigger and the server clock. ``hello`` (client -> server, once
per connection) and ``stats`` (client -> server, periodically; at most 64 counters).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np
import numpy.typing as npt

from common.errors import WireError
from common.protocol import codecs
from common.scene import FACES

PROTOCOL_VERSION: tuple[int, int] = (1, 0)
MAX_HEADER_BYTES = 4096
MAX_PAYLOAD_BYTES = 8_000_000
MAX_MESSAGE_BYTES = 16_000_000
MAX_STR_LEN = 256
MAX_COUNTERS = 64
_INT_MAX = 2**63

Part = bytes | bytearray | memoryview


def _unpack_header(data: memoryview, what: str = "header") -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True,
                              max_bin_len=0, max_ext_len=0, max_str_len=MAX_STR_LEN,
                              max_array_len=16, max_map_len=MAX_COUNTERS + 16)
    except msgpack.ExtraData:
        raise WireError(f"{what} has trailing bytes after its msgpack map") from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as exc:
        raise WireError(f"{what} is not valid msgpack within the limits ({exc})") from None
    if not isinstance(obj, dict):
        raise WireError(f"{what} is a msgpack {type(obj).__name__}, expected a map")
    return obj


class _Fields:
    """Typed, named access to a header map; every problem names the message and field."""

    def __init__(self, header: dict[str, Any], kind: str, strict: bool) -> None:
        self.header = header
        self.kind = kind
        self.strict = strict
        self.seen = {"v", "type"}

    def _get(self, name: str) -> Any:
        if name not in self.header:
            raise WireError(f"{self.kind} header missing field '{name}'")
        self.seen.add(name)
        return self.header[name]

    def _bad(self, name: str, value: Any, expected: str) -> WireError:
        shown = repr(value) if len(repr(value)) <= 40 else type(value).__name__
        return WireError(f"{self.kind} header field '{name}' is {shown}, expected {expected}")

    def int(self, name: str, lo: int = 0, hi: int = _INT_MAX - 1) -> int:
        value = self._get(name)
        if not isinstance(value, int) or isinstance(value, bool):
            raise self._bad(name, value, "an int")
        if not lo <= value <= hi:
            raise self._bad(name, value, f"an int in {lo}..{hi}")
        return value

    def float(self, name: str, lo: float, hi: float) -> float:
        value = self._get(name)
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value) or not lo <= value <= hi:
            raise self._bad(name, value, f"a finite number in {lo:g}..{hi:g}")
        return float(value)

    def str(self, name: str, choices: Sequence[str] | None = None) -> str:
        value = self._get(name)
        if not isinstance(value, str):
            raise self._bad(name, value, "a str")
        if choices is not None and value not in choices:
            raise self._bad(name, value, "one of " + ", ".join(choices))
        return value

    def list(self, name: str, n: int, kind: type) -> list[Any]:
        value = self._get(name)
        if not isinstance(value, list) or len(value) != n or not all(
                isinstance(v, kind) and not isinstance(v, bool) for v in value):
            raise self._bad(name, value, f"a list of {n} {kind.__name__}")
        return value

    def counters(self, name: str) -> dict[str, int | float]:
        value = self._get(name)
        if not isinstance(value, dict) or len(value) > MAX_COUNTERS:
            raise self._bad(name, value, f"a map of at most {MAX_COUNTERS} counters")
        for key, v in value.items():
            if isinstance(v, bool) or not isinstance(v, int | float) or \
                    (isinstance(v, float) and not math.isfinite(v)) or \
                    (isinstance(v, int) and not -_INT_MAX <= v < _INT_MAX):
                raise WireError(f"{self.kind} header counter '{key}' is {v!r}, expected a "
                                f"finite number")
        return dict(value)

    def finish(self) -> None:
        if self.strict:
            unknown = sorted(set(self.header) - self.seen)
            if unknown:
                raise WireError(f"{self.kind} header has unknown field '{unknown[0]}' "
                                f"(protocol {PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]})")


def _version_header(kind: str) -> dict[str, Any]:
    return {"v": list(PROTOCOL_VERSION), "type": kind}


def _pack(header: dict[str, Any]) -> bytes:
    data = msgpack.packb(header, use_bin_type=True)
    if len(data) > MAX_HEADER_BYTES:
        raise WireError(f"{header['type']} header is {len(data)} bytes, limit {MAX_HEADER_BYTES}")
    return data


def _header_only(kind: str, **fields: Any) -> list[bytes]:
    """A one-part message: the versioned header with ``fields`` in wire order, checked by
    the same ``parse`` the receiver runs (a sender never emits what a receiver refuses)."""
    header = _version_header(kind)
    header.update(fields)
    parts = [_pack(header)]
    parse(parts)
    return parts


@dataclass(frozen=True)
class FramePacket:
    """One pair-frame, client -> server. Payloads are ``common.protocol.codecs`` payloads of
    the crop."""

    TYPE: ClassVar[str] = "frame"
    PAYLOADS: ClassVar[tuple[str, str, str]] = ("color", "mask", "depth")

    pair: str
    trigger_index: int
    capture_ns: int
    send_ns: int
    calibration_id: str
    width: int
    height: int
    crop: tuple[int, int, int, int]
    color: bytes
    mask: bytes
    depth: bytes

    @classmethod
    def from_images(cls, *, pair: str, trigger_index: int, capture_ns: int, send_ns: int,
                    calibration_id: str, bgr: npt.NDArray[np.uint8],
                    mask: npt.NDArray[np.bool_], height01: npt.NDArray[np.floating],
                    quality: int = 90,
                    depth_codec: codecs.DepthCodec = codecs.DEFAULT_DEPTH_CODEC) -> FramePacket:
        """Encode full-frame images (see :func:`common.protocol.codecs.encode_frame`)."""
        enc = codecs.encode_frame(bgr, mask, height01, quality=quality, depth_codec=depth_codec)
        h, w = bgr.shape[:2]
        return cls(pair, trigger_index, capture_ns, send_ns, calibration_id, w, h, enc.crop,
                   enc.color, enc.mask, enc.depth)

    def decode(self, limits: codecs.CodecLimits = codecs.DEFAULT_LIMITS) -> codecs.DecodedFrame:
        """Full-frame color, mask and height (CPU work: run it off the event loop)."""
        enc = codecs.EncodedFrame(self.crop, self.color, self.mask, self.depth)
        return codecs.decode_frame(enc, self.width, self.height, limits=limits)

    @property
    def codecs(self) -> tuple[str, str, str]:
        return (codecs.peek(self.color).codec, codecs.peek(self.mask).codec,
                codecs.peek(self.depth).codec)

    def payload_bytes(self) -> int:
        return len(self.color) + len(self.mask) + len(self.depth)

    def serialize(self) -> list[bytes]:
        header = _version_header(self.TYPE)
        header.update(pair=self.pair, trigger_index=self.trigger_index,
                      capture_ns=self.capture_ns, send_ns=self.send_ns,
                      calibration_id=self.calibration_id, width=self.width, height=self.height,
                      crop=list(self.crop), codecs=list(self.codecs))
        parts = [_pack(header), bytes(self.color), bytes(self.mask), bytes(self.depth)]
        parse(parts)  # the sender checks exactly what the receiver will
        return parts

    @classmethod
    def _from(cls, f: _Fields, parts: Sequence[memoryview]) -> FramePacket:
        _expect_parts(f.kind, parts, 4, "header, color, mask, depth")
        pair = f.str("pair", FACES)
        trigger_index = f.int("trigger_index")
        capture_ns = f.int("capture_ns")
        send_ns = f.int("send_ns")
        calibration_id = f.str("calibration_id")
        lim = codecs.DEFAULT_LIMITS
        width = f.int("width", 1, lim.max_width_px)
        height = f.int("height", 1, lim.max_height_px)
        x, y, w, h = f.list("crop", 4, int)
        if not (0 <= x and 0 <= y and 0 <= w and 0 <= h and x + w <= width
                and y + h <= height):
            raise WireError(f"frame header field 'crop' is {[x, y, w, h]}, which does not fit "
                            f"the {width}x{height} frame")
        names = f.list("codecs", 3, str)
        f.finish()
        kinds = (codecs.KIND_COLOR, codecs.KIND_MASK, codecs.KIND_DEPTH)
        for name, part, kind, claimed in zip(cls.PAYLOADS, parts[1:], kinds, names, strict=True):
            try:
                info = codecs.peek(part, expect=kind, limits=lim)
            except WireError as exc:
                raise WireError(f"payload '{name}': {exc}") from None
            if (info.width, info.height) != (w, h):
                raise WireError(f"payload '{name}' is {info.width}x{info.height} px, crop is "
                                f"{w}x{h}")
            if info.codec != claimed:
                raise WireError(f"payload '{name}' is coded '{info.codec}', header says "
                                f"'{claimed}'")
        return cls(pair, trigger_index, capture_ns, send_ns, calibration_id, width, height,
                   (x, y, w, h), bytes(parts[1]), bytes(parts[2]), bytes(parts[3]))


@dataclass(frozen=True)
class TriggerTick:
    """Software trigger, server -> clients: the global frame index and the server clock."""

    TYPE: ClassVar[str] = "tick"

    frame_index: int
    server_ns: int

    def serialize(self) -> list[bytes]:
        return _header_only(self.TYPE, frame_index=self.frame_index, server_ns=self.server_ns)

    @classmethod
    def _from(cls, f: _Fields, parts: Sequence[memoryview]) -> TriggerTick:
        _expect_parts(f.kind, parts, 1, "header")
        tick = cls(f.int("frame_index"), f.int("server_ns"))
        f.finish()
        return tick


@dataclass(frozen=True)
class ClientHello:
    """Sent once per connection by a client: who it is and what it will stream."""

    TYPE: ClassVar[str] = "hello"

    pair: str
    client_id: str
    calibration_id: str
    width: int
    height: int
    fps: float
    software: str = ""

    def serialize(self) -> list[bytes]:
        return _header_only(self.TYPE, pair=self.pair, client_id=self.client_id,
                            calibration_id=self.calibration_id, width=self.width,
                            height=self.height, fps=float(self.fps), software=self.software)

    @classmethod
    def _from(cls, f: _Fields, parts: Sequence[memoryview]) -> ClientHello:
        _expect_parts(f.kind, parts, 1, "header")
        lim = codecs.DEFAULT_LIMITS
        hello = cls(f.str("pair", FACES), f.str("client_id"), f.str("calibration_id"),
                    f.int("width", 1, lim.max_width_px), f.int("height", 1, lim.max_height_px),
                    f.float("fps", 0.0, 1000.0), f.str("software"))
        f.finish()
        return hello


@dataclass(frozen=True)
class ClientStats:
    """Periodic client counters (frames captured / sent / dropped, stage timings ...)."""

    TYPE: ClassVar[str] = "stats"

    pair: str
    sent_ns: int
    counters: Mapping[str, int | float] = field(default_factory=dict)

    def serialize(self) -> list[bytes]:
        return _header_only(self.TYPE, pair=self.pair, sent_ns=self.sent_ns,
                            counters=dict(self.counters))

    @classmethod
    def _from(cls, f: _Fields, parts: Sequence[memoryview]) -> ClientStats:
        _expect_parts(f.kind, parts, 1, "header")
        stats = cls(f.str("pair", FACES), f.int("sent_ns"), f.counters("counters"))
        f.finish()
        return stats


Message = FramePacket | TriggerTick | ClientHello | ClientStats
MESSAGE_TYPES: dict[str, Callable[[_Fields, Sequence[memoryview]], Message]] = {
    cls.TYPE: cls._from for cls in (FramePacket, TriggerTick, ClientHello, ClientStats)
}


def _expect_parts(kind: str, parts: Sequence[memoryview], n: int, names: str) -> None:
    if len(parts) != n:
        raise WireError(f"{kind} message has {len(parts)} parts, expected {n} ({names})")


def parse(parts: Sequence[Part]) -> Message:
    """Parse one multipart message (as from ``socket.recv_multipart()``). Sizes are checked
    before anything is unpacked; raises :class:`~common.errors.WireError` saying exactly what
    is malformed. Payloads are checked (headers, dims, codec ids) but not decoded."""
    if isinstance(parts, bytes | bytearray | memoryview):
        raise WireError("message must be a sequence of parts (multipart), got a single buffer")
    if not 1 <= len(parts) <= 8:
        raise WireError(f"message has {len(parts)} parts, expected 1 to 8")
    views: list[memoryview] = []
    for i, part in enumerate(parts):
        try:
            views.append(memoryview(part).cast("B"))
        except TypeError:
            raise WireError(f"part {i} is a {type(part).__name__}, expected bytes") from None
    total = sum(v.nbytes for v in views)
    if total > MAX_MESSAGE_BYTES:
        raise WireError(f"message is {total} bytes, limit {MAX_MESSAGE_BYTES}")
    if views[0].nbytes > MAX_HEADER_BYTES:
        raise WireError(f"header is {views[0].nbytes} bytes, limit {MAX_HEADER_BYTES}")
    if views[0].nbytes == 0:
        raise WireError("header part is empty")
    header = _unpack_header(views[0])
    version = header.get("v")
    if not (isinstance(version, list) and len(version) == 2 and all(
            isinstance(v, int) and not isinstance(v, bool) for v in version)):
        raise WireError(f"header field 'v' is {version!r}, expected [major, minor]"
                        if "v" in header else "header missing field 'v' (protocol version)")
    major, minor = version
    if major != PROTOCOL_VERSION[0]:
        raise WireError(f"protocol version {major}.{minor} not supported: this build speaks "
                        f"{PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]} (update the older side)")
    kind = header.get("type")
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        raise WireError(f"header field 'type' is {kind!r}, expected one of "
                        + ", ".join(MESSAGE_TYPES) if "type" in header
                        else "header missing field 'type'")
    payload_names = FramePacket.PAYLOADS if kind == FramePacket.TYPE else ()
    for i, v in enumerate(views[1:]):
        if v.nbytes > MAX_PAYLOAD_BYTES:
            name = payload_names[i] if i < len(payload_names) else str(i + 1)
            raise WireError(f"payload '{name}' is {v.nbytes} bytes, limit {MAX_PAYLOAD_BYTES}")
    strict = minor <= PROTOCOL_VERSION[1]
    return MESSAGE_TYPES[kind](_Fields(header, kind, strict), views)
