"""Time sources of the network simulator: the running asyncio loop, or a discrete-event
virtual clock for exact, fast offline simulation and tests."""


from __future__ import annotations

import asyncio
import heapq
import itertools
from collections.abc import Callable
from typing import Any, Protocol

# --------------------------------------------------------------------------------------
# time sources


class TimerHandle(Protocol):
    def cancel(self) -> None: ...


class Scheduler(Protocol):
    """The clock and timers a link runs on (seconds, monotonic)."""

    def now(self) -> float: ...

    def call_at(self, when_s: float, callback: Callable[..., object],
                *args: Any) -> TimerHandle: ...


class AsyncioScheduler:
    """Real time: the asyncio loop's monotonic clock and ``loop.call_at`` timers."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._loop = loop if loop is not None else asyncio.get_running_loop()

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        return self._loop

    def now(self) -> float:
        return self._loop.time()

    def call_at(self, when_s: float, callback: Callable[..., object],
                *args: Any) -> TimerHandle:
        return self._loop.call_at(when_s, callback, *args)


class _VirtualTimer:
    __slots__ = ("callback", "args", "cancelled")

    def __init__(self, callback: Callable[..., object], args: tuple[Any, ...]) -> None:
        self.callback = callback
        self.args = args
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class VirtualScheduler:
    """Discrete-event virtual time: timers fire in (time, insertion) order when ``run`` is called.

    Nothing waits for real time, so a minute of studio traffic simulates in milliseconds
    and every timestamp is exact; use it for tests and offline what-if runs.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)
        self._heap: list[tuple[float, int, _VirtualTimer]] = []
        self._seq = itertools.count()

    def now(self) -> float:
        return self._now

    def call_at(self, when_s: float, callback: Callable[..., object],
                *args: Any) -> TimerHandle:
        timer = _VirtualTimer(callback, args)
        heapq.heappush(self._heap, (max(float(when_s), self._now), next(self._seq), timer))
        return timer

    def call_later(self, delay_s: float, callback: Callable[..., object],
                   *args: Any) -> TimerHandle:
        return self.call_at(self._now + delay_s, callback, *args)

    @property
    def pending(self) -> int:
        return sum(1 for _, _, t in self._heap if not t.cancelled)

    def run(self, until_s: float | None = None) -> int:
        """Fire timers due up to ``until_s`` (all of them if None); return how many fired."""
        fired = 0
        while self._heap and (until_s is None or self._heap[0][0] <= until_s):
            when, _, timer = heapq.heappop(self._heap)
            if timer.cancelled:
                continue
            self._now = when
            timer.callback(*timer.args)
            fired += 1
        if until_s is not None and until_s > self._now:
            self._now = until_s
        return fired
