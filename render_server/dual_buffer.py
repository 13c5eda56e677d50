"""The server's dual buffer (pipeline step 8): one consistent frame set for the renderer.

Ingest workers ``put`` each decoded pair frame (pair, trigger index, payload, capture time)
into the back buffer, which assembles one set per trigger index. The back set becomes the
front when every live pair has delivered the same trigger index, or when the oldest open
set has waited ``deadline_s``: then a pair that is late keeps its previous frame and is
flagged stale. A pair whose frame for that index is already received (``expect``, called by
the ingest before decoding) is not late: the set waits for it up to ``hold_s`` instead.
After a host stall the deadline has counted the stall and the whole set arrives in a burst;
without the hold the first frame's deadline would swap a partial set and drop the rest as
late. Readers only ever get a front ``FrameSet``: an immutable, complete snapshot
that never changes under them. ``wait_next`` hands the renderer every front in order, from
a short history (``backlog`` sets): two sets completing within one render are both shown,
the older first; a set older than ``catch_up_s`` (since capture) is skipped when a newer
one waits, and one beyond the backlog is gone, so the lag after a stall stays bounded
(skipped sets are counted); ``wait_newer`` jumps straight to the newest. Frames for a
trigger index at or below the front's are dropped and counted (never shown after newer
ones). With ``start_gate`` (the server's choice) no front exists before every pair has
delivered a frame (with ``start_settle_frames``: that many without a pause, so a client
still warming up is not taken for a live one): a first picture that shows the whole object,
not one face while the other clients are still starting. Frames that arrive before the gate
opens are dropped as ``before_start`` (sets are assembled from the frame that opened it on);
if a pair has not arrived ``start_timeout_s`` after the first frame, the gate opens without
it.
Every frame the buffer does not hand to the renderer is reported to ``on_drop(pair, reason)``
once, with reason ``before_start``, ``late``, ``duplicate``, ``superseded`` (its set was
overtaken by a newer complete one) or ``skipped`` (its front was skipped by the renderer).
All methods are thread-safe; a lock guards a few dict operations, so ``put`` may be
called from worker threads or the event loop, and asyncio readers can ``await wait_newer_async``.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from common.errors import ConfigError
from render_server.stats import PairStats

log = logging.getLogger(__name__)

#: why the buffer did not hand a frame to the renderer (see ``on_drop``)
DROP_REASONS = ("before_start", "late", "duplicate", "superseded", "skipped")


@dataclass(frozen=True)
class PairFrame:
    """One decoded frame of one pair."""

    pair: str
    trigger_index: int
    payload: Any
    capture_ns: int
    received_ns: int
    #: wall clock (``time.time_ns()``) when the frame's message was received, if the writer
    #: says (0: unknown); the render loop measures receive -> display from it
    receive_wall_ns: int = 0


@dataclass(frozen=True)
class FrameSet:
    """What the renderer draws: one frame per pair that has delivered any.

    ``trigger_index`` is the index the set was assembled for; pairs in ``stale`` show an
    older frame (they missed the deadline); ``sequence`` counts swaps (0 = first set).
    """

    trigger_index: int
    frames: Mapping[str, PairFrame]
    stale: frozenset[str]
    missing: frozenset[str]
    sequence: int
    swapped_ns: int
    by_deadline: bool
    swapped_wall_ns: int = 0   # time.time_ns() of the swap, for the latency breakdown

    @property
    def capture_ns(self) -> int:
        """Capture time (wall clock) of the newest frame in the set."""
        return max((f.capture_ns for f in self.frames.values()), default=0)

    @property
    def complete(self) -> bool:
        """Every live pair delivered this trigger index."""
        return not self.stale and not self.missing


@dataclass
class DualBufferStats:
    swaps: int = 0
    deadline_swaps: int = 0
    skipped_sets: int = 0   # fronts the renderer never got (too old, or beyond the backlog)
    pairs: dict[str, PairStats] = field(default_factory=dict)
    gate_opened_ns: int | None = None     # wall clock when the start gate opened
    gate_missing: tuple[str, ...] = ()    # pairs it opened without (start timeout)
    gate_first_index: int | None = None   # the run's first trigger index (gate opened)
    handed_out: int = 0            # fronts handed to the renderer
    handed_out_complete: int = 0   # ... of them with every pair's frame of their index

    def as_dict(self) -> dict[str, Any]:
        return {"swaps": self.swaps, "deadline_swaps": self.deadline_swaps,
                "skipped_sets": self.skipped_sets, "gate_opened_unix_ns": self.gate_opened_ns,
                "gate_missing": list(self.gate_missing),
                "gate_first_index": self.gate_first_index, "handed_out": self.handed_out,
                "handed_out_complete": self.handed_out_complete,
                "pairs": {k: v.counts() for k, v in self.pairs.items()}}


class DualBuffer:
    """Back-buffer assembly and atomic front swap for ``pairs`` (see module docstring).

    ``dead_after_misses``: a pair that missed that many deadline swaps in a row stops being
    waited for (it is 'not live') until it delivers again. ``start_gate``: no front before
    every pair delivered (up to ``start_timeout_s``); ``on_drop(pair, reason)`` hears of every
    frame not handed on (both in the module docstring); ``on_start(index)`` is called once when
    the gate opens, with the first trigger index of the run (under the buffer's lock: keep it
    short).
    """

    #: fresh frames per pair kept for skip accounting when no reader takes fronts
    UNREAD_LIMIT = 256

    def __init__(self, pairs: Sequence[str], deadline_s: float, *,
                 dead_after_misses: int = 3, backlog: int = 4, catch_up_s: float = 0.1,
                 hold_s: float | None = None, start_gate: bool = False,
                 start_settle_frames: int = 1, start_settle_gap_s: float = 0.5,
                 start_timeout_s: float = 30.0,
                 on_drop: Callable[[str, str], None] | None = None,
                 on_start: Callable[[int], None] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if not pairs:
            raise ConfigError("the dual buffer needs at least one pair")
        if len(set(pairs)) != len(pairs):
            raise ConfigError(f"duplicate pair names: {list(pairs)}")
        if deadline_s <= 0:
            raise ConfigError(f"swap deadline must be positive, got {deadline_s} s",
                              key="server.swap_deadline_ms")
        self.pairs = tuple(pairs)
        self.deadline_ns = int(deadline_s * 1e9)
        #: how long a set may wait for frames already received (default 4 deadlines)
        self.hold_ns = int((hold_s if hold_s is not None else 4 * deadline_s) * 1e9)
        if self.hold_ns < self.deadline_ns:
            raise ConfigError(f"the hold for received frames ({self.hold_ns / 1e6:.0f} ms) is "
                              f"shorter than the swap deadline ({deadline_s * 1e3:.0f} ms)")
        self.dead_after_misses = dead_after_misses
        self._clock = clock_ns
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._open: dict[int, dict[str, PairFrame]] = {}   # trigger index -> frames
        self._opened_ns: dict[int, int] = {}
        self._expected: dict[int, set[str]] = {}   # trigger index -> pairs received, decoding
        self._shown: dict[str, PairFrame] = {}
        self._front: FrameSet | None = None
        if backlog < 1:
            raise ConfigError(f"the frame set backlog must be at least 1, got {backlog}")
        self._history: deque[FrameSet] = deque(maxlen=backlog)
        self.catch_up_ns = int(catch_up_s * 1e9)
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future[FrameSet], int]] = []
        self.stats = DualBufferStats(pairs={p: PairStats() for p in self.pairs})
        self._live = dict.fromkeys(self.pairs, True)     # waited for (see dead_after_misses)
        self._missed = dict.fromkeys(self.pairs, 0)      # deadline swaps missed in a row
        if start_timeout_s <= 0:
            raise ConfigError(f"the start timeout must be positive, got {start_timeout_s} s")
        self._gate_open = not start_gate
        self._arrived: set[str] = set()
        if start_settle_frames < 1:
            raise ConfigError(f"the start settle must be at least 1 frame, got "
                              f"{start_settle_frames}")
        self.start_settle_frames = start_settle_frames
        self.start_settle_gap_ns = int(start_settle_gap_s * 1e9)
        self._run: dict[str, tuple[int, int]] = {}   # pair -> (last capture ns, frames in run)
        self._first_ns: int | None = None
        self.start_timeout_ns = int(start_timeout_s * 1e9)
        self._on_drop = on_drop
        self._on_start = on_start
        # per pair, the trigger indices of its fresh frames in fronts not yet handed out
        self._unread: dict[str, deque[int]] = {p: deque() for p in self.pairs}

    # ------------------------------------------------------------------ writers
    def put(self, pair: str, trigger_index: int, payload: Any, capture_ns: int, *,
            receive_wall_ns: int = 0) -> bool:
        """Offer a frame; False when it was dropped (late, duplicate or unknown pair).
        ``receive_wall_ns``: when its message was received (wall clock), if known."""
        now = self._clock()
        with self._lock:
            st = self.stats.pairs.get(pair)
            if st is None:
                raise ConfigError(f"frame for unknown pair '{pair}' (the buffer has "
                                  f"{', '.join(self.pairs)})")
            st.received += 1
            if not self._live[pair]:
                self._live[pair] = True
                self._missed[pair] = 0
            front_index = self._front.trigger_index if self._front is not None else None
            if front_index is not None and trigger_index <= front_index:
                st.dropped_late += 1
                self._dropped(pair, "late")
                return False
            frames = self._open.setdefault(trigger_index, {})
            if pair in frames:
                st.dropped_duplicate += 1
                self._dropped(pair, "duplicate")
                return False
            self._opened_ns.setdefault(trigger_index, now)
            self._unexpect(pair, trigger_index)
            frames[pair] = PairFrame(pair, trigger_index, payload, capture_ns, now,
                                     receive_wall_ns)
            if not self._gate_open:
                self._settling(pair, capture_ns)
                self._first_ns = now if self._first_ns is None else self._first_ns
                self._prune_before_start(pair, trigger_index)
                if not self._check_gate(now, trigger_index):
                    return True
            if all(p in frames for p in self._live_pairs()):
                self._swap(trigger_index, now, by_deadline=False)
            else:
                self._check_deadline(now)
            return True

    def expect(self, pair: str, trigger_index: int) -> None:
        """``pair``'s frame for ``trigger_index`` was received and is being decoded: its set
        waits for it (up to ``hold_s``) rather than swap without it at the deadline."""
        with self._lock:
            if pair not in self.stats.pairs:
                return
            if self._front is None or trigger_index > self._front.trigger_index:
                self._expected.setdefault(trigger_index, set()).add(pair)

    def forget(self, pair: str, trigger_index: int) -> None:
        """The expected frame will not come (dropped or undecodable before delivery)."""
        with self._lock:
            self._unexpect(pair, trigger_index)
            self._check_deadline(self._clock())

    def waiting_for(self) -> tuple[str, ...]:
        """Pairs the start gate still waits for (empty once it is open)."""
        with self._lock:
            if self._gate_open:
                return ()
            return tuple(p for p in self.pairs if p not in self._arrived)

    @property
    def live_pairs(self) -> tuple[str, ...]:
        """Pairs the buffer waits for: not one that missed ``dead_after_misses`` deadline
        swaps in a row or that the start gate opened without, until it delivers again."""
        with self._lock:
            return tuple(self._live_pairs())

    @property
    def started(self) -> bool:
        """Whether the start gate is open (always, without ``start_gate``)."""
        with self._lock:
            return self._gate_open

    # ------------------------------------------------------------------ readers
    def front(self) -> FrameSet | None:
        """The current front set (None before the first swap); applies a due deadline."""
        with self._lock:
            self._check_deadline(self._clock())
            return self._front

    def wait_newer(self, sequence: int, timeout_s: float | None = None) -> FrameSet | None:
        """Block until a front newer than ``sequence`` exists (None on timeout)."""
        def newest() -> FrameSet | None:
            fs = self._front
            if fs is None or fs.sequence <= sequence:
                return None
            self._handed_out(fs)
            return fs
        return self._wait(newest, timeout_s)

    def wait_next(self, sequence: int, timeout_s: float | None = None) -> FrameSet | None:
        """Block until a front after ``sequence`` exists and return the *oldest* one still
        worth showing (None on timeout): rendering each in turn shows every set, except
        those older than ``catch_up_s`` with a newer one waiting (see the module docstring).
        """
        def oldest_fresh() -> FrameSet | None:
            after = [fs for fs in self._history if fs.sequence > sequence]
            if not after:
                return None
            now_wall = time.time_ns()
            pick = next((fs for fs in after[:-1]
                         if now_wall - fs.capture_ns <= self.catch_up_ns), after[-1])
            self.stats.skipped_sets += pick.sequence - (sequence + 1)
            self._handed_out(pick)
            return pick
        return self._wait(oldest_fresh, timeout_s)

    def _wait(self, choose: Callable[[], FrameSet | None],
              timeout_s: float | None) -> FrameSet | None:
        """Under the lock, apply due deadlines and return ``choose()`` once it gives a set
        (None on timeout)."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while True:
                self._check_deadline(self._clock())
                fs = choose()
                if fs is not None:
                    return fs
                remaining = None if end is None else end - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                # wake at least at the deadline of the oldest open set
                step = self.deadline_ns / 1e9 / 4
                self._cond.wait(step if remaining is None else min(step, remaining))

    async def wait_newer_async(self, sequence: int) -> FrameSet:
        """Await a front newer than ``sequence`` without blocking the event loop."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[FrameSet] = loop.create_future()
        with self._lock:
            if self._front is not None and self._front.sequence > sequence:
                return self._front
            self._waiters.append((loop, fut, sequence))
        while True:
            try:
                return await asyncio.wait_for(asyncio.shield(fut), self.deadline_ns / 4e9)
            except TimeoutError:
                fs = self.front()   # applies a due deadline swap, which resolves fut
                if fs is not None and fs.sequence > sequence:
                    return fs

    @property
    def open_indices(self) -> list[int]:
        with self._lock:
            return sorted(self._open)

    # ------------------------------------------------------------------ internals
    def _dropped(self, pair: str, reason: str) -> None:
        if self._on_drop is not None:
            self._on_drop(pair, reason)

    def _check_gate(self, now: int, newest_index: int | None = None) -> bool:
        """Open the start gate once every pair has delivered (or the start timeout passed):
        the open sets before the newest arrival are dropped as ``before_start``. True when
        the gate is open."""
        if self._gate_open:
            return True
        missing = [p for p in self.pairs if p not in self._arrived]
        timed_out = self._first_ns is not None and now - self._first_ns >= self.start_timeout_ns
        if missing and not timed_out:
            return False
        self._gate_open = True
        self.stats.gate_opened_ns = time.time_ns()
        self.stats.gate_missing = tuple(missing)
        log.info("run starts at trigger index %d: %s", newest_index if newest_index is not None
                 else max(self._open, default=0),
                 "every pair delivered" if not missing else f"without {', '.join(missing)}")
        first = newest_index if newest_index is not None else max(self._open, default=0)
        self.stats.gate_first_index = first
        if self._on_start is not None:
            self._on_start(first)
        if missing:
            log.warning("start: no frame of pair(s) %s within %.0f s; showing the others",
                        ", ".join(missing), self.start_timeout_ns / 1e9)
            for p in missing:   # not waited for until they deliver
                self._live[p] = False
        for index in sorted(k for k in self._open if k < first):
            for p in self._open.pop(index):
                self.stats.pairs[p].before_start += 1
                self._dropped(p, "before_start")
            self._opened_ns.pop(index, None)
        for index in [k for k in self._expected if k < first]:
            del self._expected[index]
        # the first set's deadline counts from the gate, not from its first frame's arrival
        for index in self._open:
            self._opened_ns[index] = max(self._opened_ns.get(index, now), now)
        return True

    def _settling(self, pair: str, capture_ns: int) -> None:
        """A pair has arrived once it delivered ``start_settle_frames`` frames none of which
        was captured more than ``start_settle_gap_s`` after the one before: a client still
        starting up (compiling its kernels on its first frames) pauses for a second or more
        and its count starts again, while a client that is merely slower than the frame rate
        arrives after a few frames."""
        last = self._run.get(pair)
        steady = last is not None and 0 <= capture_ns - last[0] <= self.start_settle_gap_ns
        in_run = last[1] + 1 if steady and last is not None else 1
        self._run[pair] = (capture_ns, in_run)
        if in_run >= self.start_settle_frames:
            self._arrived.add(pair)

    def _prune_before_start(self, pair: str, index: int) -> None:
        """While the gate is shut each pair keeps only its newest frame (a client that starts
        late must not make the others pile up decoded frames)."""
        for older in [k for k in self._open if k < index and pair in self._open[k]]:
            del self._open[older][pair]
            self.stats.pairs[pair].before_start += 1
            self._dropped(pair, "before_start")
            if not self._open[older]:
                del self._open[older]
                self._opened_ns.pop(older, None)

    def _handed_out(self, fs: FrameSet) -> None:
        """``fs`` goes to the renderer: fresh frames of skipped fronts are lost."""
        self.stats.handed_out += 1
        self.stats.handed_out_complete += int(fs.complete)
        for p, pf in fs.frames.items():
            unread = self._unread[p]
            while unread and unread[0] <= pf.trigger_index:
                if unread.popleft() != pf.trigger_index:
                    self._skipped(p)

    def _skipped(self, pair: str) -> None:
        """A fresh frame of a front that never reaches the renderer: not displayed after
        all (it was counted so when it went into its front)."""
        st = self.stats.pairs[pair]
        st.displayed -= 1
        st.dropped_skipped += 1
        self._dropped(pair, "skipped")

    def _live_pairs(self) -> list[str]:
        return [p for p in self.pairs if self._live[p]]

    def _unexpect(self, pair: str, trigger_index: int) -> None:
        pending = self._expected.get(trigger_index)
        if pending is not None:
            pending.discard(pair)
            if not pending:
                del self._expected[trigger_index]

    def _check_deadline(self, now: int) -> None:
        if not self._gate_open and not self._check_gate(now):
            return
        while self._open:
            oldest = min(self._open)
            coming = self._expected.get(oldest, set()) - self._open[oldest].keys()
            if now - self._opened_ns[oldest] < (self.hold_ns if coming else self.deadline_ns):
                return
            self._swap(oldest, now, by_deadline=True)

    def _swap(self, index: int, now: int, *, by_deadline: bool) -> None:
        frames = self._open.pop(index)
        self._opened_ns.pop(index, None)
        for k in [k for k in self._expected if k <= index]:
            del self._expected[k]
        for older in [k for k in self._open if k < index]:
            for p in self._open.pop(older):
                self.stats.pairs[p].dropped_superseded += 1
                self._dropped(p, "superseded")
            self._opened_ns.pop(older, None)
        stale: set[str] = set()
        missing: set[str] = set()
        for p in self.pairs:
            st = self.stats.pairs[p]
            if p in frames:
                self._shown[p] = frames[p]
                st.displayed += 1
                self._missed[p] = 0
                unread = self._unread[p]
                if len(unread) >= self.UNREAD_LIMIT:   # nobody reads: do not grow forever
                    unread.popleft()
                    self._skipped(p)
                unread.append(index)
            elif self._live[p]:
                self._missed[p] += 1
                if by_deadline and self._missed[p] >= self.dead_after_misses:
                    self._live[p] = False
                if p in self._shown:
                    stale.add(p)
                    st.stale_swaps += 1
                else:
                    missing.add(p)
            elif p in self._shown:
                stale.add(p)
        seq = 0 if self._front is None else self._front.sequence + 1
        self._front = FrameSet(trigger_index=index, frames=MappingProxyType(dict(self._shown)),
                               stale=frozenset(stale), missing=frozenset(missing),
                               sequence=seq, swapped_ns=now, by_deadline=by_deadline,
                               swapped_wall_ns=time.time_ns())
        self._history.append(self._front)
        self.stats.swaps += 1
        if by_deadline:
            self.stats.deadline_swaps += 1
        self._cond.notify_all()
        keep = []
        for loop, fut, after in self._waiters:
            if seq > after:
                loop.call_soon_threadsafe(_resolve, fut, self._front)
            else:
                keep.append((loop, fut, after))
        self._waiters = keep


def _resolve(fut: asyncio.Future[FrameSet], value: FrameSet) -> None:
    if not fut.done():
        fut.set_result(value)
