"""Trigger sync: pair the left and right frames of one trigger instant, and say when it holds.

The second pipeline stage. A :class:`TriggerPairer` takes frames from both cameras of a
pair in arrival order and emits :class:`StereoPair` objects in one of three modes:

- ``hardware``: frames carry the camera's trigger counter; pair by counter. Time is only a
  sanity check: a counter match whose timestamps disagree by more than the slop is rejected,
  and if the timestamps show the two counters are offset (one camera missed the first pulse)
  the offset is learnt from a time match and the counters realigned.
- ``software``: the server publishes trigger ticks (global frame index, server time) on a
  ZeroMQ PUB socket; :class:`TriggerTickListener` maps them onto this machine's clock and
  each frame is stamped with the nearest tick within the slop. Every pair in the studio then
  shares the index.
- ``free``: nearest timestamps within the slop, ROS ApproximateTime-style: a pair is formed
  only when each frame is the other's best match, and every frame is used at most once.

The slop must stay below half the frame period, so that two different instants can never
be within slop of each other. :class:`SyncGate` reports "synced" (an ``asyncio.Event``) only
after N consecutive good pairs, and drops back on any sign of trouble. Counters (pairs,
unpaired / rejected frames, skew) are exposed as frozen :class:`SyncStats` snapshots.
:class:`StereoCapture` runs two sources, the pairer and the gate behind one ``recv()``.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import dataclasses
import enum
import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Literal, Protocol

import zmq

from capture_client.sources.base import Frame, FrameSource
from common import wire
from common.errors import ConfigError, SourceEnded, WireError

log = logging.getLogger(__name__)

Side = Literal["left", "right"]
#: version of the trigger-tick message (see TriggerTickPublisher / parse_tick)


class SyncMode(enum.StrEnum):
    HARDWARE = "hardware"
    SOFTWARE = "software"
    FREE = "free"


@dataclass(frozen=True)
class SyncConfig:
    """The scene's sync settings for one pair: mode, slop (ns), gate length, buffer bound."""

    mode: SyncMode = SyncMode.FREE
    slop_ns: int = 10_000_000
    stable_pairs: int = 10
    max_pending: int = 8

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "mode", SyncMode(self.mode))
        except ValueError:
            raise ConfigError(f"unknown sync mode '{self.mode}'", key="sync.mode",
                              hint="hardware, software or free") from None
        if self.slop_ns <= 0:
            raise ConfigError(f"slop must be > 0 ns, got {self.slop_ns}", key="sync.slop_ns")
        if self.stable_pairs < 1 or self.max_pending < 1:
            raise ConfigError("stable_pairs and max_pending must be >= 1", key="sync")


@dataclass(frozen=True)
class StereoPair:
    """Left and right frames of one trigger instant.

    trigger_index: the trigger counter (hardware, in the left camera's count), the server's
    global tick index (software) or the left frame's sequence number (free).
    skew_ns: right.timestamp_ns - left.timestamp_ns.
    """

    left: Frame
    right: Frame
    trigger_index: int
    skew_ns: int


@dataclass(frozen=True)
class SyncStats:
    """Counters of a pairer. Per side: frames = paired + unpaired + pending.

    unpaired_*: frames discarded without a partner (the other camera dropped it, it came too
    late, it had no trigger id / tick, the buffer overflowed, or a time check failed);
    rejected_time: counter matches refused because the timestamps disagreed; untagged:
    frames with no trigger id (hardware) or no tick within slop (software).
    """

    mode: str
    left_frames: int
    right_frames: int
    pairs: int
    unpaired_left: int
    unpaired_right: int
    pending_left: int
    pending_right: int
    rejected_time: int
    untagged: int
    realignments: int
    counter_resets: int
    counter_offset: int
    skew_ns_last: int | None
    skew_ns_mean_abs: float | None
    skew_ns_max_abs: int | None


class TickLookup(Protocol):
    def index_for(self, timestamp_ns: int, slop_ns: int) -> int | None: ...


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


class TriggerPairer:
    """Pairs left/right frames of the same trigger instant (see the module docstring).

    ``push(side, frame)`` returns the pairs that frame completes (usually 0 or 1);
    ``flush()`` at the end settles what is left. ``ticks`` is required in software mode.
    Not thread-safe: call from one thread (the event loop).
    """

    def __init__(self, mode: SyncMode | str, slop_ns: int, *, ticks: TickLookup | None = None,
                 max_pending: int = 8) -> None:
        self.config = SyncConfig(mode=mode, slop_ns=slop_ns,  # type: ignore[arg-type]
                                 max_pending=max_pending)
        self.mode = self.config.mode
        self.slop_ns = slop_ns
        if self.mode is SyncMode.SOFTWARE and ticks is None:
            raise ConfigError("software sync needs the server's trigger ticks "
                              "(a TriggerTickListener)", key="sync.mode")
        self._ticks = ticks
        self._max_pending = max_pending
        # keyed modes: key -> frame, in arrival (= key) order
        self._keyed: dict[str, OrderedDict[int, Frame]] = {"left": OrderedDict(),
                                                            "right": OrderedDict()}
        self._last_key: dict[str, int | None] = {"left": None, "right": None}
        self._floor: int | None = None  # keys below this can no longer pair
        self._offset = 0  # right counter - left counter for the same instant
        # free mode
        self._free: dict[str, deque[Frame]] = {"left": deque(), "right": deque()}
        self._gaps: dict[str, deque[int]] = {"left": deque(maxlen=16),
                                             "right": deque(maxlen=16)}
        self._last_ts: dict[str, int | None] = {"left": None, "right": None}
        # counters
        self._frames = {"left": 0, "right": 0}
        self._unpaired = {"left": 0, "right": 0}
        self._pairs = 0
        self._rejected_time = 0
        self._untagged = 0
        self._realignments = 0
        self._resets = 0
        self._skew_last: int | None = None
        self._skew_sum_abs = 0
        self._skew_max_abs: int | None = None

    # -- public -----------------------------------------------------------------------------
    def push(self, side: Side, frame: Frame) -> list[StereoPair]:
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self._frames[side] += 1
        if self.mode is SyncMode.FREE:
            return self._push_free(side, frame)
        if self.mode is SyncMode.HARDWARE:
            if frame.trigger_id is None:
                self._untagged += 1
                self._unpaired[side] += 1
                return []
            return self._push_hardware(side, frame)
        assert self._ticks is not None
        index = self._ticks.index_for(frame.timestamp_ns, self.slop_ns)
        if index is None:
            self._untagged += 1
            self._unpaired[side] += 1
            return []
        return self._push_keyed(side, frame, index)

    def flush(self) -> list[StereoPair]:
        """Settle everything pending (end of stream): remaining best matches pair, rest count."""
        out: list[StereoPair] = []
        if self.mode is SyncMode.FREE:
            out = self._settle_free(final=True)
            for side in ("left", "right"):
                self._unpaired[side] += len(self._free[side])
                self._free[side].clear()
        else:
            for side in ("left", "right"):
                self._unpaired[side] += len(self._keyed[side])
                self._keyed[side].clear()
        return out

    @property
    def stats(self) -> SyncStats:
        pending = ({s: len(self._free[s]) for s in ("left", "right")}
                   if self.mode is SyncMode.FREE
                   else {s: len(self._keyed[s]) for s in ("left", "right")})
        return SyncStats(
            mode=str(self.mode), left_frames=self._frames["left"],
            right_frames=self._frames["right"], pairs=self._pairs,
            unpaired_left=self._unpaired["left"], unpaired_right=self._unpaired["right"],
            pending_left=pending["left"], pending_right=pending["right"],
            rejected_time=self._rejected_time, untagged=self._untagged,
            realignments=self._realignments, counter_resets=self._resets,
            counter_offset=self._offset, skew_ns_last=self._skew_last,
            skew_ns_mean_abs=(self._skew_sum_abs / self._pairs) if self._pairs else None,
            skew_ns_max_abs=self._skew_max_abs)

    @property
    def trouble(self) -> int:
        """A count that grows whenever sync is in doubt (rejections, realignments, resets)."""
        return self._rejected_time + self._realignments + self._resets

    # -- keyed modes (hardware counter, software tick) ---------------------------------------
    def _push_hardware(self, side: Side, frame: Frame) -> list[StereoPair]:
        assert frame.trigger_id is not None
        key = frame.trigger_id if side == "left" else frame.trigger_id - self._offset
        last = self._last_key[side]
        if last is not None and key <= last:
            # a camera's counter went backwards (camera restarted): start over
            log.warning("%s trigger counter went back from %d to %d: resetting sync",
                        side, last, key)
            self._resets += 1
            for s in ("left", "right"):
                self._unpaired[s] += len(self._keyed[s])
                self._keyed[s].clear()
                self._last_key[s] = None
            self._floor = None
        return self._push_keyed(side, frame, key)

    def _push_keyed(self, side: Side, frame: Frame, key: int) -> list[StereoPair]:
        other: Side = "right" if side == "left" else "left"
        mine, theirs = self._keyed[side], self._keyed[other]
        if self._floor is not None and key < self._floor:
            self._unpaired[side] += 1  # its partner instant is already settled
            return []
        if key in mine:  # same instant twice on one side (camera faster than ticks): keep new
            del mine[key]
            self._unpaired[side] += 1
        self._last_key[side] = key
        partner = theirs.get(key)
        if partner is not None:
            if abs(partner.timestamp_ns - frame.timestamp_ns) <= self._check_ns():
                del theirs[key]
                return [self._emit(side, frame, partner, key)]
            self._rejected_time += 1
            log.warning("trigger %d: %s and %s are %.1f ms apart (slop %.1f ms): not paired",
                        key, frame.source, partner.source,
                        abs(partner.timestamp_ns - frame.timestamp_ns) / 1e6, self.slop_ns / 1e6)
        if self.mode is SyncMode.HARDWARE:
            match = self._time_match(frame, theirs)
            if match is not None and match != key:
                return [self._realign(side, frame, key, match)]
        mine[key] = frame
        while len(mine) > self._max_pending:
            mine.popitem(last=False)
            self._unpaired[side] += 1
        return []

    def _check_ns(self) -> int:
        # software frames are each within slop of their tick, so of each other within 2 slop
        return self.slop_ns * (2 if self.mode is SyncMode.SOFTWARE else 1)

    def _time_match(self, frame: Frame, theirs: OrderedDict[int, Frame]) -> int | None:
        best: tuple[int, int] | None = None
        for k, f in theirs.items():
            d = abs(f.timestamp_ns - frame.timestamp_ns)
            if d <= self.slop_ns and (best is None or d < best[0]):
                best = (d, k)
        return None if best is None else best[1]

    def _realign(self, side: Side, frame: Frame, key: int, their_key: int) -> StereoPair:
        """The counters disagree by a constant: re-key the right side so they agree again."""
        # right key = right id - offset; make their_key and key the same instant
        shift = (their_key - key) if side == "left" else (key - their_key)
        self._offset += shift
        self._realignments += 1
        log.warning("trigger counters realigned by timestamps: right = left %+d",
                    self._offset)
        right = self._keyed["right"]
        rekeyed = OrderedDict((k - shift, f) for k, f in right.items())
        self._keyed["right"] = rekeyed
        if self._last_key["right"] is not None:
            self._last_key["right"] = self._last_key["right"] - shift  # type: ignore[operator]
        if side == "right":
            key -= shift
            self._last_key["right"] = key
        partner = self._keyed["left" if side == "right" else "right"].pop(key)
        self._floor = None
        return self._emit(side, frame, partner, key)

    def _emit(self, side: Side, frame: Frame, partner: Frame, key: int) -> StereoPair:
        left, right = (frame, partner) if side == "left" else (partner, frame)
        # everything older on either side lost its partner for good
        for s in ("left", "right"):
            buf = self._keyed[s]
            for k in [k for k in buf if k < key]:
                del buf[k]
                self._unpaired[s] += 1
        self._floor = key + 1
        index = (left.trigger_id if self.mode is SyncMode.HARDWARE and left.trigger_id
                 is not None else key)
        return self._record(left, right, index)

    def _record(self, left: Frame, right: Frame, index: int) -> StereoPair:
        skew = right.timestamp_ns - left.timestamp_ns
        self._pairs += 1
        self._skew_last = skew
        self._skew_sum_abs += abs(skew)
        self._skew_max_abs = abs(skew) if self._skew_max_abs is None \
            else max(self._skew_max_abs, abs(skew))
        return StereoPair(left=left, right=right, trigger_index=index, skew_ns=skew)

    # -- free mode ---------------------------------------------------------------------------
    def _push_free(self, side: Side, frame: Frame) -> list[StereoPair]:
        last = self._last_ts[side]
        if last is not None and frame.timestamp_ns > last:
            self._gaps[side].append(frame.timestamp_ns - last)
        self._last_ts[side] = frame.timestamp_ns
        queue = self._free[side]
        queue.append(frame)
        while len(queue) > self._max_pending:
            queue.popleft()
            self._unpaired[side] += 1
        return self._settle_free(final=False)

    def _settle_free(self, *, final: bool) -> list[StereoPair]:
        out: list[StereoPair] = []
        left_q, right_q = self._free["left"], self._free["right"]
        while left_q and right_q:
            lf, rf = left_q[0], right_q[0]
            dt = rf.timestamp_ns - lf.timestamp_ns
            if abs(dt) > self.slop_ns:
                # the older head cannot pair: every frame on the other side is later still
                if dt > 0:
                    left_q.popleft()
                    self._unpaired["left"] += 1
                else:
                    right_q.popleft()
                    self._unpaired["right"] += 1
                continue
            # the older head's best match is the other head; is it the newer head's best too?
            older_side: Side = "left" if dt >= 0 else "right"
            older_q = left_q if older_side == "left" else right_q
            newer = rf if older_side == "left" else lf
            if len(older_q) >= 2:
                if abs(older_q[1].timestamp_ns - newer.timestamp_ns) < abs(dt):
                    older_q.popleft()
                    self._unpaired[older_side] += 1
                    continue
            elif not final and not self._surely_best(older_side, abs(dt)):
                break  # the older side's next frame might match better: wait for it
            left_q.popleft()
            right_q.popleft()
            index = lf.trigger_id if lf.trigger_id is not None else lf.sequence
            out.append(self._record(lf, rf, index))
        return out

    def _surely_best(self, side: Side, dt_abs: int) -> bool:
        """No future frame of ``side`` can beat a match dt_abs away (its next frame is at least
        the smallest recent frame interval later)."""
        gaps = self._gaps[side]
        return len(gaps) >= 2 and 2 * dt_abs < min(gaps)


# -- gate -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class GateStats:
    synced: bool
    consecutive_good: int
    admitted: int
    held_back: int
    times_synced: int
    times_lost: int


class SyncGate:
    """Reports synced only after ``stable_pairs`` consecutive good pairs (picamera2-style).

    ``admit(pair)`` returns whether the pair may go down the pipeline. Sync is lost again on
    pairer trouble (time-check rejections, counter realignments / resets) or when more than
    ``stable_pairs`` frames went unpaired since the last pair. ``synced`` is an asyncio.Event.
    """

    def __init__(self, pairer: TriggerPairer, stable_pairs: int = 10) -> None:
        if stable_pairs < 1:
            raise ConfigError("stable_pairs must be >= 1", key="sync.stable_pairs")
        self.pairer = pairer
        self.stable_pairs = stable_pairs
        self.synced = asyncio.Event()
        self._trouble = pairer.trouble
        self._unpaired = 0
        self._good = 0
        self._admitted = 0
        self._held = 0
        self._times_synced = 0
        self._times_lost = 0

    @property
    def is_synced(self) -> bool:
        return self.synced.is_set()

    async def wait_synced(self) -> None:
        await self.synced.wait()

    def admit(self, pair: StereoPair) -> bool:
        s = self.pairer.stats
        unpaired = s.unpaired_left + s.unpaired_right
        trouble = self.pairer.trouble
        bad = trouble != self._trouble or unpaired - self._unpaired > self.stable_pairs \
            or abs(pair.skew_ns) > self.pairer.slop_ns * 2
        self._trouble, self._unpaired = trouble, unpaired
        if bad:
            self._good = 0
            if self.synced.is_set():
                self.synced.clear()
                self._times_lost += 1
                log.warning("stereo sync lost (%s)", s)
        else:
            self._good += 1
            if self._good >= self.stable_pairs and not self.synced.is_set():
                self.synced.set()
                self._times_synced += 1
                log.info("stereo sync established after %d good pairs", self._good)
        if self.synced.is_set():
            self._admitted += 1
            return True
        self._held += 1
        return False

    @property
    def stats(self) -> GateStats:
        return GateStats(synced=self.is_synced, consecutive_good=self._good,
                         admitted=self._admitted, held_back=self._held,
                         times_synced=self._times_synced, times_lost=self._times_lost)


# -- software trigger ticks over ZeroMQ --------------------------------------------------------

@dataclass(frozen=True)
class Tick:
    """One trigger tick: the global frame index, the server's clock and ours (ns)."""

    index: int
    server_ns: int
    local_ns: int


def serialize_tick(index: int, server_ns: int) -> list[bytes]:
    """The PUB message of one tick: a ``common.wire.TriggerTick`` (the one wire format)."""
    return wire.TriggerTick(frame_index=int(index), server_ns=int(server_ns)).serialize()


def parse_tick(parts: list[bytes]) -> tuple[int, int]:
    """(index, server_ns) of a tick message; WireError naming what is malformed."""
    msg = wire.parse(parts)
    if not isinstance(msg, wire.TriggerTick):
        raise WireError(f"expected a trigger tick, got a '{type(msg).__name__}' message")
    return msg.frame_index, msg.server_ns


class TriggerTickPublisher:
    """Server side: binds a PUB socket and publishes ticks (used by the server and tests)."""

    def __init__(self, endpoint: str, *, context: zmq.Context | None = None) -> None:
        self._context = context or zmq.Context.instance()
        self._socket = self._context.socket(zmq.PUB)
        self._socket.setsockopt(zmq.SNDHWM, 16)
        self._socket.setsockopt(zmq.LINGER, 0)
        self._socket.bind(endpoint)
        self.endpoint = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def publish(self, index: int, server_ns: int | None = None) -> None:
        self._socket.send_multipart(serialize_tick(
            index, time.monotonic_ns() if server_ns is None else server_ns))

    def close(self) -> None:
        self._socket.close(0)


class TriggerTickListener:
    """Client side: a SUB thread that keeps the server's ticks, mapped onto our clock.

    The server clock -> local offset is the minimum of (receive time - server time) over the
    last ``window`` ticks: the least-delayed message bounds the one-way latency best (NTP's
    minimum filter), so the mapping errs late by only the network's minimum latency.
    ``index_for(local_ns, slop_ns)`` is the pairer's tick lookup. Malformed ticks are counted
    (``rejected``) and logged, never fatal.
    """

    #: ticks kept for ``wait_after``: a camera driver's ring of frame buffers
    RING: ClassVar[int] = 8

    def __init__(self, endpoint: str, *, window: int = 64,
                 context: zmq.Context | None = None) -> None:
        self.endpoint = endpoint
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
        try:
            while not self._stop.is_set():
                if not poller.poll(50):
                    continue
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

    def wait_for_tick(self, timeout_s: float = 5.0) -> Tick | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            tick = self.current()
            if tick is not None:
                return tick
            time.sleep(0.005)
        return None

    def index_for(self, timestamp_ns: int, slop_ns: int) -> int | None:
        with self._lock:
            offset = self._offset_ns
        if offset is None:
            return None
        return self._timeline.index_for(timestamp_ns - offset, slop_ns)


# -- two sources, one pairer, one gate -------------------------------------------------------

@dataclass(frozen=True)
class WatchdogConfig:
    """When a camera counts as stalled and how its restarts back off.

    stall_s: no frame for this long = a stall (default: max(1 s, 10 frame periods), see
    :meth:`for_fps`). Restarts wait backoff_s, then double it up to max_backoff_s; the
    backoff starts over once the camera delivers again.
    """

    stall_s: float = 1.0
    backoff_s: float = 0.5
    max_backoff_s: float = 10.0

    def __post_init__(self) -> None:
        if self.stall_s <= 0 or self.backoff_s <= 0 or self.max_backoff_s < self.backoff_s:
            raise ConfigError("watchdog needs stall_s > 0 and 0 < backoff_s <= max_backoff_s",
                              key="watchdog")

    @classmethod
    def for_fps(cls, fps: float | None, periods: int = 10) -> WatchdogConfig:
        return cls(stall_s=max(1.0, periods / fps) if fps else 1.0)


@dataclass(frozen=True)
class CameraHealth:
    """Watchdog counters of one side: stalls, device errors, restarts (done / failed), the
    last recovery time (fault detected -> first frame again) and whether it is down now."""

    stalls: int = 0
    errors: int = 0
    restarts: int = 0
    restart_failures: int = 0
    last_recovery_s: float | None = None
    max_recovery_s: float | None = None
    down: bool = False


@dataclass(frozen=True)
class StereoCaptureStats:
    sync: SyncStats
    gate: GateStats | None
    dropped_pairs: int
    health: dict[str, CameraHealth] | None = None

    def camera_counters(self) -> dict[str, int | float]:
        """The watchdog's totals over both cameras, for the client's ClientStats."""
        hs = list((self.health or {}).values())
        last = [h.last_recovery_s for h in hs if h.last_recovery_s is not None]
        worst = [h.max_recovery_s for h in hs if h.max_recovery_s is not None]
        return {"camera_stalls": sum(h.stalls for h in hs),
                "camera_errors": sum(h.errors for h in hs),
                "camera_restarts": sum(h.restarts for h in hs),
                "camera_restart_failures": sum(h.restart_failures for h in hs),
                "cameras_down": sum(h.down for h in hs),
                "camera_recovery_ms_last": round(max(last) * 1e3, 1) if last else -1.0,
                "camera_recovery_ms_max": round(max(worst) * 1e3, 1) if worst else -1.0}


class StereoCapture:
    """``await recv() -> StereoPair`` from two sources: reads both, pairs, gates, queues.

    The hand-over queue holds ``queue_pairs`` pairs and drops the oldest (latest wins); pairs
    the gate holds back while not synced never reach the queue. When either source ends the
    pairer is flushed and ``recv`` raises SourceEnded once the queue is empty.

    With a ``watchdog``, a camera that delivers nothing for ``stall_s`` or raises (a
    DeviceError, a driver failure) is reported and restarted (``FrameSource.restart``) with
    exponential backoff while the other camera keeps being read; its counters are in
    ``stats.health``. ``trigger_alive`` (software trigger) says whether ticks arrive: no
    frames without ticks is the server's absence, not a camera stall.
    """

    def __init__(self, left: FrameSource, right: FrameSource, pairer: TriggerPairer, *,
                 gate: SyncGate | None = None, queue_pairs: int = 2,
                 watchdog: WatchdogConfig | None = None,
                 trigger_alive: Callable[[], bool] | None = None) -> None:
        self.left, self.right = left, right
        self.pairer = pairer
        self.gate = gate
        self.watchdog = watchdog
        self._trigger_alive = trigger_alive
        self._queue_pairs = queue_pairs
        self._queue: asyncio.Queue[StereoPair | BaseException | None] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._dropped = 0
        self._ended = False
        self._last_ns: dict[str, int] = {}
        self._done_at: dict[str, int] = {}
        self._health: dict[str, CameraHealth] = {"left": CameraHealth(),
                                                 "right": CameraHealth()}

    async def start(self) -> None:
        if self._tasks:
            return
        self._queue = asyncio.Queue()
        await asyncio.gather(self.left.start(), self.right.start())
        self._tasks = [asyncio.create_task(self._pump("left", self.left)),
                       asyncio.create_task(self._pump("right", self.right))]

    async def stop(self) -> None:
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await asyncio.gather(self.left.stop(), self.right.stop())
        if self._queue is not None:
            self._queue.put_nowait(None)

    async def recv(self) -> StereoPair:
        if not self._tasks and not self._ended:
            await self.start()
        assert self._queue is not None
        if self._ended and self._queue.empty():
            raise SourceEnded("stereo capture ended")
        item = await self._queue.get()
        if item is None:
            self._ended = True
            self._queue.put_nowait(None)
            raise SourceEnded("stereo capture ended")
        if isinstance(item, BaseException):
            self._ended = True
            self._queue.put_nowait(None)
            raise item
        return item

    @property
    def stats(self) -> StereoCaptureStats:
        return StereoCaptureStats(sync=self.pairer.stats,
                                  gate=None if self.gate is None else self.gate.stats,
                                  dropped_pairs=self._dropped, health=dict(self._health))

    def _note(self, side: Side, **changes: object) -> None:
        self._health[side] = dataclasses.replace(self._health[side], **changes)  # type: ignore[arg-type]

    async def _next(self, side: Side, source: FrameSource) -> Frame:
        """The source's next frame; TimeoutError when the watchdog sees a stall."""
        if self.watchdog is None:
            return await source.recv()
        recv = asyncio.ensure_future(source.recv())
        try:
            while True:
                done, _ = await asyncio.wait({recv}, timeout=self.watchdog.stall_s)
                if recv in done:
                    return recv.result()
                # without trigger ticks (server away) the camera cannot fire: keep waiting
                if self._trigger_alive is None or self._trigger_alive():
                    raise TimeoutError(f"no frame for {self.watchdog.stall_s:.1f} s")
        finally:
            if not recv.done():
                recv.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await recv

    async def _recover(self, side: Side, source: FrameSource, why: str) -> bool:
        """Restart a faulty source with backoff until it delivers; False if it cannot."""
        assert self.watchdog is not None
        wd = self.watchdog
        t0 = time.monotonic()
        self._note(side, down=True)
        backoff = wd.backoff_s
        while True:
            log.warning("camera %s (%s): %s; restarting in %.1f s", source.name, side, why,
                        backoff)
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, wd.max_backoff_s)
            try:
                await source.restart()
            except SourceEnded:
                log.warning("camera %s cannot be reopened: treated as ended", source.name)
                return False
            except Exception as exc:
                self._note(side, restart_failures=self._health[side].restart_failures + 1)
                why = f"reopening failed ({exc})"
                continue
            self._note(side, restarts=self._health[side].restarts + 1)
            try:
                frame = await self._next(side, source)
            except SourceEnded:
                return False
            except TimeoutError:
                self._note(side, stalls=self._health[side].stalls + 1)
                why = f"still no frame {wd.stall_s:.1f} s after the restart"
                continue
            except Exception as exc:
                self._note(side, errors=self._health[side].errors + 1)
                why = f"failed again after the restart ({exc})"
                continue
            took = time.monotonic() - t0
            h = self._health[side]
            self._note(side, down=False, last_recovery_s=took,
                       max_recovery_s=max(took, h.max_recovery_s or 0.0))
            log.warning("camera %s (%s) delivers again, %.2f s after the fault", source.name,
                        side, took)
            self._take(side, frame)
            return True

    def _take(self, side: Side, frame: Frame) -> bool:
        """Pair one frame; True when the other side ended and nothing later can pair."""
        self._last_ns[side] = frame.timestamp_ns
        self._offer(self.pairer.push(side, frame))
        other: Side = "right" if side == "left" else "left"
        done = self._done_at.get(other)
        return done is not None and frame.timestamp_ns > done + self.pairer.slop_ns

    async def _pump(self, side: Side, source: FrameSource) -> None:
        assert self._queue is not None
        other: Side = "right" if side == "left" else "left"
        try:
            while True:
                try:
                    frame = await self._next(side, source)
                except (SourceEnded, asyncio.CancelledError):
                    raise
                except TimeoutError as exc:
                    self._note(side, stalls=self._health[side].stalls + 1)
                    if not await self._recover(side, source, f"stalled ({exc})"):
                        break
                    continue
                except Exception as exc:
                    if self.watchdog is None:
                        raise
                    log.error("camera %s (%s) failed: %s", source.name, side, exc)
                    self._note(side, errors=self._health[side].errors + 1)
                    if not await self._recover(side, source, f"failed ({exc})"):
                        break
                    continue
                if self._take(side, frame):
                    break  # the other side ended: nothing later can find a partner
        except SourceEnded:
            pass
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.exception("stereo capture: %s source failed", side)
            self._queue.put_nowait(exc)
            return
        self._done_at.setdefault(side, self._last_ns.get(side, -1))
        if other in self._done_at or self._last_ns.get(other, -1) > \
                self._done_at[side] + self.pairer.slop_ns:
            self._offer(self.pairer.flush())
            self._queue.put_nowait(None)

    def _offer(self, pairs: list[StereoPair]) -> None:
        assert self._queue is not None
        for pair in pairs:
            if self.gate is not None and not self.gate.admit(pair):
                continue
            while self._queue.qsize() >= self._queue_pairs:
                old = self._queue.get_nowait()
                if isinstance(old, StereoPair):
                    self._dropped += 1
                else:
                    self._queue.put_nowait(old)
                    break
            self._queue.put_nowait(pair)
