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
ones). All methods are thread-safe; a lock guards a few dict operations, so ``put`` may be
called from worker threads or the event loop, and asyncio readers can ``await wait_newer_async``.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from common.errors import ConfigError


@dataclass(frozen=True)
class PairFrame:
    """One decoded frame of one pair."""

    pair: str
    trigger_index: int
    payload: Any
    capture_ns: int
    received_ns: int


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
class PairStats:
    received: int = 0
    shown: int = 0
    dropped_late: int = 0        # trigger index at or below the front's
    dropped_duplicate: int = 0   # a second frame for an open trigger index
    dropped_superseded: int = 0  # its set was overtaken by a newer complete set
    stale_swaps: int = 0         # swaps where this pair kept an older frame
    live: bool = True
    missed_in_row: int = 0


@dataclass
class DualBufferStats:
    swaps: int = 0
    deadline_swaps: int = 0
    skipped_sets: int = 0   # fronts the renderer never got (too old, or beyond the backlog)
    pairs: dict[str, PairStats] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"swaps": self.swaps, "deadline_swaps": self.deadline_swaps,
                "skipped_sets": self.skipped_sets,
                "pairs": {k: {n: getattr(v, n) for n in v.__dataclass_fields__}
                          for k, v in self.pairs.items()}}


class DualBuffer:
    """Back-buffer assembly and atomic front swap for ``pairs`` (see module docstring).

    ``dead_after_misses``: a pair that missed that many deadline swaps in a row stops being
    waited for (it is 'not live') until it delivers again.
    """

    def __init__(self, pairs: Sequence[str], deadline_s: float, *,
                 dead_after_misses: int = 3, backlog: int = 4, catch_up_s: float = 0.1,
                 hold_s: float | None = None,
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

    # ------------------------------------------------------------------ writers
    def put(self, pair: str, trigger_index: int, payload: Any, capture_ns: int) -> bool:
        """Offer a frame; False when it was dropped (late, duplicate or unknown pair)."""
        now = self._clock()
        with self._lock:
            st = self.stats.pairs.get(pair)
            if st is None:
                raise ConfigError(f"frame for unknown pair '{pair}' (the buffer has "
                                  f"{', '.join(self.pairs)})")
            st.received += 1
            if not st.live:
                st.live = True
                st.missed_in_row = 0
            front_index = self._front.trigger_index if self._front is not None else None
            if front_index is not None and trigger_index <= front_index:
                st.dropped_late += 1
                return False
            frames = self._open.setdefault(trigger_index, {})
            if pair in frames:
                st.dropped_duplicate += 1
                return False
            self._opened_ns.setdefault(trigger_index, now)
            self._unexpect(pair, trigger_index)
            frames[pair] = PairFrame(pair, trigger_index, payload, capture_ns, now)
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

    def set_live(self, pair: str, live: bool) -> None:
        """Mark a pair as (not) waited for, e.g. when its client disconnects."""
        with self._lock:
            self.stats.pairs[pair].live = live
            self.stats.pairs[pair].missed_in_row = 0
            self._check_complete(self._clock())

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
            return fs if fs is not None and fs.sequence > sequence else None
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
    def _live_pairs(self) -> list[str]:
        return [p for p in self.pairs if self.stats.pairs[p].live]

    def _check_complete(self, now: int) -> None:
        live = self._live_pairs()
        for index in sorted(self._open, reverse=True):
            if all(p in self._open[index] for p in live):
                self._swap(index, now, by_deadline=False)
                return

    def _unexpect(self, pair: str, trigger_index: int) -> None:
        pending = self._expected.get(trigger_index)
        if pending is not None:
            pending.discard(pair)
            if not pending:
                del self._expected[trigger_index]

    def _check_deadline(self, now: int) -> None:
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
            self._opened_ns.pop(older, None)
        stale: set[str] = set()
        missing: set[str] = set()
        for p in self.pairs:
            st = self.stats.pairs[p]
            if p in frames:
                self._shown[p] = frames[p]
                st.shown += 1
                st.missed_in_row = 0
            elif st.live:
                st.missed_in_row += 1
                if by_deadline and st.missed_in_row >= self.dead_after_misses:
                    st.live = False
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
