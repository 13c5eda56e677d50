"""``relief replay``: play recordings into a server as if their clients were live.

Each recording (one per pair) gets its own ZeroMQ PUSH socket, like a real client. All
recordings share one time origin, so their frames keep the original spacing and the
pairs stay in step; ``--speed`` scales time and ``--loop`` repeats, with trigger indices
continuing upward so the server never takes a replayed frame for a late one. Every frame
is re-stamped when it is sent — capture time shifted by the same amount, send time = now
— so the server measures latency honestly. With ``--net`` the messages go through the
in-process network simulator: a shared bottleneck (the studio switch) and one link per
pair. Non-frame records (hello, stats) are passed through unchanged.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import heapq
import json
import logging
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq

from common import wire
from common.cli import summary
from common.errors import ConfigError, WireError
from common.netsim import NetworkLink, star_network
from common.recording import RecordingReader

log = logging.getLogger(__name__)


@dataclass
class Track:
    """One recording loaded for replay: (offset from its first record ns, parts) in order."""

    name: str
    records: list[tuple[int, list[bytes]]]
    first_ns: int
    trigger_span: int
    skipped: int = 0


@dataclass
class ReplayStats:
    sent: dict[str, int] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=dict)
    dropped_busy: dict[str, int] = field(default_factory=dict)
    send_times_ns: dict[str, list[int]] = field(default_factory=dict)
    link: dict[str, dict[str, int]] = field(default_factory=dict)
    loops: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        total_bytes = sum(self.bytes.values())
        return {"sent": self.sent, "bytes": self.bytes, "dropped_busy": self.dropped_busy,
                "frames_sent": sum(self.sent.values()), "bytes_total": total_bytes,
                "mbit_per_s": total_bytes * 8 / 1e6 / self.seconds if self.seconds else 0.0,
                "loops": self.loops, "seconds": self.seconds, "link": self.link}


def load_track(path: Path) -> Track:
    """Read every complete record of a recording (a torn tail is reported and skipped)."""
    reader = RecordingReader(path)
    records: list[tuple[int, list[bytes]]] = []
    pair = None
    triggers: list[int] = []
    skipped = 0
    for rec in reader:
        parts = [bytes(p) for p in rec.parts]
        try:
            msg = wire.parse(parts)
        except WireError as exc:
            skipped += 1
            log.warning("%s: skipping an unreadable message at byte %d: %s", path, rec.offset,
                        exc)
            continue
        if isinstance(msg, wire.FramePacket):
            pair = pair or msg.pair
            triggers.append(msg.trigger_index)
        records.append((rec.timestamp_ns, parts))
    if reader.tail_reason:
        log.warning("%s: %s (%d bytes at the end skipped)", path, reader.tail_reason,
                    reader.tail_bytes)
    if not records:
        raise ConfigError("recording holds no complete message", file=str(path))
    first = records[0][0]
    span = (max(triggers) - min(triggers) + 1) if triggers else 0
    return Track(name=pair or path.stem, records=[(t - first, p) for t, p in records],
                 first_ns=first, trigger_span=span, skipped=skipped)


class Replayer:
    """Schedules every track's records on one clock and sends them (through the netsim)."""

    def __init__(self, tracks: list[Track], server: str, *, net: str = "", speed: float = 1.0,
                 loop: bool = False, duration_s: float | None = None, seed: int = 0,
                 context: zmq.Context | None = None) -> None:
        names = [t.name for t in tracks]
        if len(set(names)) != len(names):
            raise ConfigError(f"two recordings are of the same pair: {names}",
                              hint="give one recording per pair")
        if speed <= 0:
            raise ConfigError(f"must be positive, got {speed}", key="--speed")
        self.tracks = tracks
        self.server = server
        self.net = net
        self.speed = speed
        self.loop = loop
        self.duration_s = duration_s
        self.seed = seed
        self.stats = ReplayStats()
        # plain sockets: a NOBLOCK send never waits, so it is safe on the event loop, and
        # its zmq.Again is raised here (an asyncio socket would hide it in a future)
        self._ctx = context or zmq.Context.instance()
        self._socks: dict[str, zmq.Socket] = {}
        self._links: dict[str, NetworkLink] = {}
        self._stop = asyncio.Event()

    def stop(self) -> None:
        self._stop.set()

    def _open(self) -> None:
        for t in self.tracks:
            s = self._ctx.socket(zmq.PUSH)
            s.setsockopt(zmq.SNDHWM, 4)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.IMMEDIATE, 1)
            s.connect(self.server)
            self._socks[t.name] = s
            self.stats.sent[t.name] = 0
            self.stats.bytes[t.name] = 0
            self.stats.dropped_busy[t.name] = 0
            self.stats.send_times_ns[t.name] = []
        if self.net:
            _, self._links = star_network(self.net, [t.name for t in self.tracks],
                                          seed=self.seed, on_deliver=self._deliverer)

    def _deliverer(self, name: str) -> Any:
        def deliver(parts: list[bytes]) -> None:
            self._push(name, parts)
        return deliver

    def _push(self, name: str, parts: list[bytes]) -> None:
        try:
            self._socks[name].send_multipart(parts, flags=zmq.NOBLOCK)
        except zmq.Again:
            self.stats.dropped_busy[name] += 1
            return
        self.stats.sent[name] += 1
        self.stats.bytes[name] += sum(len(p) for p in parts)
        self.stats.send_times_ns[name].append(time.monotonic_ns())

    def _restamp(self, parts: list[bytes], loop_index: int, span: int) -> list[bytes]:
        msg = wire.parse(parts)
        if not isinstance(msg, wire.FramePacket):
            return parts
        now = time.time_ns()
        fresh = dataclasses.replace(
            msg, trigger_index=msg.trigger_index + loop_index * span,
            capture_ns=now - max(0, msg.send_ns - msg.capture_ns), send_ns=now)
        return fresh.serialize()

    async def run(self) -> ReplayStats:
        self._open()
        # settle the TCP connections first: frames sent before that would only count as drops
        await asyncio.sleep(0.3)
        length_ns = max(t.records[-1][0] for t in self.tracks)
        period_ns = length_ns + min(
            (t.records[-1][0] - t.records[-2][0]) if len(t.records) > 1 else 40_000_000
            for t in self.tracks)
        start = time.monotonic_ns()
        heap: list[tuple[int, int, int, int]] = []   # (due ns, track, record, loop)
        for ti, t in enumerate(self.tracks):
            heap.append((0 + t.records[0][0], ti, 0, 0))
        heapq.heapify(heap)
        try:
            while heap and not self._stop.is_set():
                offset_ns, ti, ri, loop_i = heapq.heappop(heap)
                due = start + int(offset_ns / self.speed)
                if self.duration_s is not None and due - start > self.duration_s * 1e9:
                    break
                delay = (due - time.monotonic_ns()) / 1e9
                if delay > 0:
                    try:
                        await asyncio.wait_for(self._stop.wait(), delay)
                        break
                    except TimeoutError:
                        pass
                track = self.tracks[ti]
                parts = self._restamp(track.records[ri][1], loop_i, track.trigger_span)
                if self._links:
                    self._links[track.name].send_nowait(parts)
                else:
                    self._push(track.name, parts)
                ri += 1
                if ri == len(track.records):
                    if not self.loop:
                        continue
                    ri, loop_i = 0, loop_i + 1
                    self.stats.loops = max(self.stats.loops, loop_i)
                heapq.heappush(heap, (track.records[ri][0] + loop_i * period_ns, ti, ri,
                                      loop_i))
            if self._links:   # let what is in flight arrive
                await asyncio.sleep(0.2)
        finally:
            self.stats.seconds = (time.monotonic_ns() - start) / 1e9
            for name, link in self._links.items():
                self.stats.link[name] = link.stats.as_dict()
                link.close()
            for s in self._socks.values():
                s.close(linger=0)
        return self.stats


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief replay", description=summary(__doc__))
    parser.add_argument("recordings", nargs="+", help="recording files, one per pair")
    parser.add_argument("--server", required=True, help="the server's address")
    parser.add_argument("--net", default="", help="simulated network spec, e.g. "
                        "'rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%%'")
    parser.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    parser.add_argument("--loop", action="store_true", help="repeat the recordings")
    parser.add_argument("--duration", type=float, default=None, help="stop after seconds")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated network")
    parser.add_argument("--stats", default=None, help="write replay counters (JSON) here")
    args = parser.parse_args(list(argv))
    tracks = [load_track(Path(p)) for p in args.recordings]

    async def _run() -> ReplayStats:
        rep = Replayer(tracks, args.server, net=args.net, speed=args.speed, loop=args.loop,
                       duration_s=args.duration, seed=args.seed)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, rep.stop)
        return await rep.run()

    stats = asyncio.run(_run())
    out = stats.as_dict()
    if args.stats:
        Path(args.stats).parent.mkdir(parents=True, exist_ok=True)
        data = dict(out)
        data["send_times_ns"] = stats.send_times_ns
        Path(args.stats).write_text(json.dumps(data))
    print(json.dumps({k: out[k] for k in ("frames_sent", "mbit_per_s", "loops", "seconds")}))
    return 0
