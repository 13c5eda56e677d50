"""Software trigger ticks over ZeroMQ: the client's view of the server's trigger clock.

In ``software`` sync mode the server (``render_server/trigger.py``) publishes one
``common.protocol.wire.TriggerTick`` (global frame index, server time) per frame period on a ZeroMQ
PUB socket. :class:`TriggerTickListener` subscribes in a thread, maps the server's clock
onto this machine's (:class:`TickTimeline` keeps the recent ticks), and answers the pairer's
``index_for(timestamp_ns, slop_ns)`` lookup; synthetic cameras also fire on its ticks
(``wait_after``). :func:`parse_tick` / :func:`serialize_tick` are the symmetric pair over
the one wire format. Nothing here publishes: the tests' stand-in publisher lives in
``tests/capture_client/tick_publisher.py``.
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import zmq

from common.errors import SourceEnded, WireError
from common.protocol import wire

# the package's logger: log lines keep the name they had before sync.py became a package
log = logging.getLogger(__package__)


@dataclass(frozen=True)
class Tick:
    """One trigger tick: the global frame index, the server's clock and ours (ns)."""

    index: int
    server_ns: int
    local_ns: int


def serialize_tick(index: int, server_ns: int) -> list[bytes]:
    """The PUB message of one tick: a ``common.protocol.wire.TriggerTick`` (the one wire format)."""
    return wire.TriggerTick(frame_index=int(index), server_ns=int(server_ns)).serialize()


def parse_tick(parts: list[bytes]) -> tuple[int, int]:
    """(index, server_ns) of a tick message; WireError naming what is malformed."""
    msg = wire.parse(parts)
    if not isinstance(msg, wire.TriggerTick):
        raise WireError(f"expected a trigger tick, got a '{type(msg).__name__}' message")
    return msg.frame_index, msg.server_ns


class TickTimeline:
    """Known ticks (index -> time) and the tick nearest a timestamp; thread-safe.

    Beyond the last known tick the index is extrapolated with the median tick period, so a
    frame that arrives before its tick message is still stamped correctly.
    """

    def __init__(self, history: int = 128) -> None:
        self._lock = threading.Lock()
        self._history = history
        self._times: list[int] = []
        self._indices: list[int] = []

    def add(self, index: int, time_ns: int) -> None:
        with self._lock:
            if self._indices and index <= self._indices[-1]:
                if index < self._indices[-1] - self._history:  # server restarted its count
                    self._times.clear()
                    self._indices.clear()
                else:
                    return  # duplicate / reordered tick: already known
            self._times.append(int(time_ns))
            self._indices.append(int(index))
            if len(self._times) > self._history:
                del self._times[0], self._indices[0]

    def latest(self) -> tuple[int, int] | None:
        with self._lock:
            return (self._indices[-1], self._times[-1]) if self._indices else None

    def period_ns(self) -> float | None:
        with self._lock:
            return self._period_locked()

    def _period_locked(self) -> float | None:
        steps = [(t1 - t0) / (i1 - i0) for t0, t1, i0, i1 in
                 zip(self._times, self._times[1:], self._indices, self._indices[1:],
                     strict=False) if i1 > i0]
        if not steps:
            return None
        steps.sort()
        return steps[len(steps) // 2]

    def index_for(self, timestamp_ns: int, slop_ns: int) -> int | None:
        with self._lock:
            if not self._times:
                return None
            pos = bisect.bisect_left(self._times, timestamp_ns)
            best: tuple[int, int] | None = None
            for j in (pos - 1, pos):
                if 0 <= j < len(self._times):
                    d = abs(self._times[j] - timestamp_ns)
                    if best is None or d < best[0]:
                        best = (d, j)
            assert best is not None
            d, j = best
            if d <= slop_ns:
                return self._indices[j]
            # a lost tick message or a frame ahead of its tick: count periods from the nearest
            period = self._period_locked()
            if period is None or period <= 0:
                return None
            steps = round((timestamp_ns - self._times[j]) / period)
            if abs(self._times[j] + steps * period - timestamp_ns) <= slop_ns:
                return self._indices[j] + steps
            return None


class TriggerTickListener:
    """Client side: a SUB thread that keeps the server's ticks, mapped onto our clock.

    The server clock -> local offset is the minimum of (receive time - server time) over the
    last ``window`` ticks: the least-delayed message bounds the one-way latency best (NTP's
    minimum filter), so the mapping errs late by only the network's minimum latency.
    ``index_for(local_ns, slop_ns)`` is the pairer's tick lookup. Malformed ticks are counted
    (``rejected``) and logged, never fatal. While no tick arrives (the server is down, not
    reachable, or runs without its trigger) it says so after ``first_log_s`` and then every
    ``silence_log_s`` seconds, naming the endpoint, and once when ticks come back: frames
    missing then are not a camera fault.
    """

    #: ticks kept for ``wait_after``: a camera driver's ring of frame buffers
    RING: ClassVar[int] = 8

    def __init__(self, endpoint: str, *, window: int = 64,
                 context: zmq.Context | None = None, silence_log_s: float = 5.0,
                 first_log_s: float = 2.0) -> None:
        self.endpoint = endpoint
        self.silence_log_s = silence_log_s
        self.first_log_s = first_log_s
        self._silent_logged = False
        self._context = context or zmq.Context.instance()
        self._timeline = TickTimeline()
        self._delays: deque[int] = deque(maxlen=window)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._recent: deque[Tick] = deque(maxlen=self.RING)
        self._offset_ns: int | None = None
        self._latest: Tick | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.received = 0
        self.rejected = 0

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,), daemon=True,
                                        name="trigger-ticks")
        self._thread.start()
        ready.wait(5)

    def stop(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(5)

    def __enter__(self) -> TriggerTickListener:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self, ready: threading.Event) -> None:
        sock = self._context.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 64)
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        sock.connect(self.endpoint)
        ready.set()
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        quiet_since = time.monotonic()
        next_log = quiet_since + self.first_log_s
        try:
            while not self._stop.is_set():
                if not poller.poll(50):
                    now = time.monotonic()
                    if now >= next_log:
                        next_log = now + self.silence_log_s
                        self._silent_logged = True
                        log.warning("no trigger ticks from %s for %.0f s (server not reachable, "
                                    "or it runs without its trigger): the cameras wait for them; "
                                    "not a camera fault", self.endpoint, now - quiet_since)
                    continue
                now = time.monotonic()
                if self._silent_logged:
                    self._silent_logged = False
                    log.info("trigger ticks from %s again after %.1f s", self.endpoint,
                             now - quiet_since)
                quiet_since = now
                next_log = now + self.first_log_s
                while True:
                    try:
                        parts = sock.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    self.handle(parts, time.monotonic_ns())
        finally:
            sock.close(0)

    def handle(self, parts: list[bytes], received_ns: int) -> None:
        """Take one tick message received at ``received_ns`` (local monotonic)."""
        try:
            index, server_ns = parse_tick(parts)
        except WireError as exc:
            self.rejected += 1
            log.warning("trigger tick rejected (%d so far): %s", self.rejected, exc)
            return
        with self._lock:
            self.received += 1
            self._delays.append(received_ns - server_ns)
            self._offset_ns = min(self._delays)
            self._timeline.add(index, server_ns)
            if self._latest is not None and index < self._latest.index:
                self._recent.clear()   # the server restarted: a new numbering
            self._latest = Tick(index=index, server_ns=server_ns,
                                local_ns=server_ns + self._offset_ns)
            self._recent.append(self._latest)
            self._cond.notify_all()

    @property
    def offset_ns(self) -> int | None:
        """local clock - server clock (ns), once a tick arrived."""
        return self._offset_ns

    def current(self) -> Tick | None:
        """The latest tick (None before the first)."""
        with self._lock:
            return self._latest

    def next_tick(self, index: int, stop: threading.Event, source: str) -> Tick:
        """The tick after ``index`` for a triggered camera's reader thread: waits as long as
        it takes; a camera stopped meanwhile (``stop``) ends (SourceEnded, naming
        ``source``)."""
        while True:
            tick = self.wait_after(index, timeout_s=0.5)
            if tick is not None:
                return tick
            if stop.is_set():
                raise SourceEnded(f"source '{source}' was stopped")

    def wait_after(self, index: int, timeout_s: float = 1.0) -> Tick | None:
        """The oldest kept tick with an index above ``index``; None on timeout or stop.

        A triggered camera fires on every tick and its driver holds the frames in a ring, so
        a reader that fell behind (a stalled process) gets every instant in order, late,
        as long as the last ``RING`` ticks cover it; older ones are lost, as in the ring."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._stop.is_set():
                newer = [t for t in self._recent if t.index > index]
                if newer:
                    return newer[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))
        return None

    def index_for(self, timestamp_ns: int, slop_ns: int) -> int | None:
        with self._lock:
            offset = self._offset_ns
        if offset is None:
            return None
        return self._timeline.index_for(timestamp_ns - offset, slop_ns)
