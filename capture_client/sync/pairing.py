"""Trigger pairing: the left and right frames of one trigger instant become a StereoPair.

The second pipeline stage. A :class:`TriggerPairer` takes frames from both cameras of a
pair in arrival order and emits :class:`StereoPair` objects in one of three modes:

- ``hardware``: frames carry the camera's trigger counter; pair by counter. Time is only a
  sanity check: a counter match whose timestamps disagree by more than the slop is rejected,
  and if the timestamps show the two counters are offset (one camera missed the first pulse)
  the offset is learnt from a time match and the counters realigned.
- ``software``: the server publishes trigger ticks (global frame index, server time) on a
  ZeroMQ PUB socket; ``capture_client.sync.ticks.TriggerTickListener`` maps them onto this
  machine's clock and each frame is stamped with the nearest tick within the slop (the
  pairer only needs a :class:`TickLookup`). Every pair in the studio then shares the index.
- ``free``: nearest timestamps within the slop, ROS ApproximateTime-style: a pair is formed
  only when each frame is the other's best match, and every frame is used at most once.
- ``index``: frame-locked files (``trigger=index``, a raw take): the trigger id is the frame's
  index in its file and pairs by that index alone. Timestamps are never compared and never
  realign anything: a frame whose partner is missing is counted (and named in the log), the
  rest of the take pairs as it is.

The slop must stay below half the frame period, so that two different instants can never
be within slop of each other. Counters (pairs, unpaired / rejected frames, skew) are exposed
as frozen :class:`SyncStats` snapshots; ``capture_client.sync.gate`` decides from them when
sync holds.
"""

from __future__ import annotations

import enum
import logging
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Literal, Protocol

from capture_client.sources.base import Frame
from common.errors import ConfigError

# the package's logger: log lines keep the name they had before sync.py became a package
log = logging.getLogger(__package__)

Side = Literal["left", "right"]


class SyncMode(enum.StrEnum):
    HARDWARE = "hardware"
    SOFTWARE = "software"
    FREE = "free"
    INDEX = "index"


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
                              hint="hardware, software, free or index") from None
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
    """What software mode needs of the ticks: the index of the tick nearest a local timestamp
    within the slop, or None (``TriggerTickListener`` and ``TickTimeline`` provide it)."""

    def index_for(self, timestamp_ns: int, slop_ns: int) -> int | None: ...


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
        if self.mode in (SyncMode.HARDWARE, SyncMode.INDEX):
            if frame.trigger_id is None:
                self._untagged += 1
                self._unpaired[side] += 1
                return []
            if self.mode is SyncMode.INDEX:
                return self._push_keyed(side, frame, frame.trigger_id)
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
                if self.mode is SyncMode.INDEX:
                    for k, f in self._keyed[side].items():
                        log.error("frame %d of %s has no partner (the other file ended "
                                  "first): not paired", k, f.source)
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

    def pending(self, side: Side) -> int:
        """Frames of ``side`` waiting for a partner."""
        return len(self._free[side] if self.mode is SyncMode.FREE else self._keyed[side])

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
        if partner is not None and self.mode is SyncMode.INDEX:
            del theirs[key]
            return [self._emit(side, frame, partner, key)]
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
                if self.mode is SyncMode.INDEX:
                    log.error("frame %d of %s has no partner (the other file has no frame "
                              "%d): not paired", k, buf[k].source, k)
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
