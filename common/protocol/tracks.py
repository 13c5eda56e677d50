"""A recording read back as frame packets: the track that a replay plays and a bench scores.

``common.protocol.recording`` stores a stream's wire messages as they were sent; this module
turns one recording into its :class:`Track`: every message checked by ``wire.parse`` once,
frames with their trigger index and capture -> send interval, control messages (hello,
stats) in place, the recording client's final counters, the frame period, and where its
latency starts (``capture`` for a recording of the client chain, ``send`` for ground truth).
``relief replay`` sends a track's entries; the benches read its frames as the server's
ingest parses them (:meth:`Track.packets`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError, WireError
from common.protocol import wire
from common.protocol.recording import RecordingReader

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackEntry:
    """One record of a track: a frame (its trigger index and capture -> send interval) or
    a control message (``trigger`` None, sent right after the frame before it)."""

    trigger: int | None
    interval_ns: int
    parts: list[bytes]


@dataclass
class Track:
    """One recording loaded for replay or scoring (``load_track``)."""

    name: str
    entries: list[TrackEntry]
    #: where its latency starts: 'capture' (pipeline recording) or 'send' (ground truth)
    latency_from: str
    #: frame period of the recording (its header's fps, else the capture instants')
    period_ns: int
    #: the recording client's final counters (a ClientStats record), if it carries them
    client_counters: dict[str, int | float] | None = None
    skipped: int = 0

    @property
    def triggers(self) -> list[int]:
        return [e.trigger for e in self.entries if e.trigger is not None]

    def packets(self) -> dict[int, wire.FramePacket]:
        """The track's frames as the server's ingest parses them, by trigger index (in
        recorded order; a later frame of the same index replaces an earlier one)."""
        out: dict[int, wire.FramePacket] = {}
        for e in self.entries:
            if e.trigger is not None:
                msg = wire.parse(e.parts)
                assert isinstance(msg, wire.FramePacket)  # load_track kept only frames here
                out[e.trigger] = msg
        return out

    def control(self, kind: type) -> list[list[bytes]]:
        """The parts of every control message of type ``kind`` (e.g. ``wire.ClientHello``)."""
        return [e.parts for e in self.entries
                if e.trigger is None and isinstance(wire.parse(e.parts), kind)]


def load_track(path: Path) -> Track:
    """Read every complete record of a recording (a torn tail is reported and skipped)."""
    reader = RecordingReader(path)
    entries: list[TrackEntry] = []
    frames: list[wire.FramePacket] = []
    counters: dict[str, int | float] | None = None
    pair = None
    skipped = 0
    try:
        for rec in reader:
            parts = [bytes(p) for p in rec.parts]
            try:
                msg = wire.parse(parts)
            except WireError as exc:
                skipped += 1
                log.warning("%s: skipping an unreadable message at byte %d: %s", path,
                            rec.offset, exc)
                continue
            if isinstance(msg, wire.FramePacket):
                pair = pair or msg.pair
                frames.append(msg)
                entries.append(TrackEntry(msg.trigger_index,
                                          max(0, msg.send_ns - msg.capture_ns), parts))
            else:
                if isinstance(msg, wire.ClientStats):
                    counters = dict(msg.counters)
                entries.append(TrackEntry(None, 0, parts))
        header = reader.header
    finally:
        reader.close()
    if reader.damage() is not None:   # damaged spans skipped and/or a torn tail
        log.warning("%s: %s", path, reader.damage())
        skipped += len(reader.skips)
    if not frames:
        raise ConfigError("recording holds no frame message", file=str(path),
                          hint="record one with relief record")
    gt = header.extra.get("depth") == "gt" or all(f.send_ns == f.capture_ns for f in frames)
    return Track(name=pair or path.stem, entries=entries,
                 latency_from="send" if gt else "capture",
                 period_ns=_period_ns(header.extra.get("fps"), frames, path),
                 client_counters=counters, skipped=skipped)


def _period_ns(fps: Any, frames: list[wire.FramePacket], path: Path) -> int:
    """The frame period: the header's fps, else the median capture step per trigger."""
    if isinstance(fps, int | float) and fps > 0:
        return int(round(1e9 / fps))
    steps = [(b.capture_ns - a.capture_ns) / (b.trigger_index - a.trigger_index)
             for a, b in zip(frames, frames[1:], strict=False)
             if b.trigger_index > a.trigger_index]
    if not steps:
        raise ConfigError("cannot tell the recording's frame rate (no fps in its header and "
                          "fewer than two frames)", file=str(path))
    return int(round(float(np.median(steps))))


