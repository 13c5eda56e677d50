"""The client chain's async runner: pair-frames on worker threads, sent in trigger order.

:class:`PipelineRunner` overlaps the per-frame chain (``capture_client.pipeline.
PairProcessor``) with capture and sending on the event loop: at most ``workers`` pairs are
in flight. From a live camera (``submit``) a newer pair replaces one still waiting (latest
wins, counted as busy), so a slow stage drops frames instead of queueing without bound; a
source that can wait (``submit_wait``: files, takes) makes the caller wait for a worker
instead, losing nothing. Frames are sent in trigger order: one that finishes first waits
for the older one still being processed rather than getting it dropped. Its counters,
stage times and capture -> send latency are :class:`RunnerStats`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from common.drop_oldest import DropOldest

if TYPE_CHECKING:
    from capture_client.pipeline import PairProcessor, ProcessedPair

log = logging.getLogger("capture_client.pipeline")   # its log lines read as before the split


#: frames whose capture -> send latency the runner keeps for its percentiles
LATENCY_WINDOW = 2048


@dataclass
class RunnerStats:
    pairs_in: int = 0
    processed: int = 0
    dropped_busy: int = 0
    dropped_stale: int = 0
    errors: int = 0
    stage_ms: dict[str, float] = field(default_factory=dict)
    #: ms from each sent frame's capture instant to the moment it was handed to the sender
    #: (the last LATENCY_WINDOW frames)
    capture_to_send_ms: deque[float] = field(
        default_factory=lambda: deque(maxlen=LATENCY_WINDOW))

    def add_stages(self, ms: dict[str, float]) -> None:
        for k, v in ms.items():   # exponential moving average: what the HUD wants
            self.stage_ms[k] = v if k not in self.stage_ms else 0.9 * self.stage_ms[k] + 0.1 * v

    def latency_counters(self) -> dict[str, float]:
        """``ms_capture_to_send_p50`` / ``_p95`` / ``_max`` over the recent frames (-1 before
        the first frame is sent)."""
        lat = np.asarray(self.capture_to_send_ms, dtype=np.float64)
        if lat.size == 0:
            return {"ms_capture_to_send_p50": -1.0, "ms_capture_to_send_p95": -1.0,
                    "ms_capture_to_send_max": -1.0}
        p50, p95 = np.percentile(lat, [50, 95])
        return {"ms_capture_to_send_p50": round(float(p50), 2),
                "ms_capture_to_send_p95": round(float(p95), 2),
                "ms_capture_to_send_max": round(float(lat.max()), 2)}


class PipelineRunner:
    """Overlaps processing of consecutive pairs on ``workers`` threads, latest wins, and
    sends what they make in trigger order.

    Each worker takes a whole pair-frame, so with two workers frame n+1 is matched while
    frame n is still in post-processing or encoding. A frame that finishes before an older
    one still in flight waits for it (a reorder step, at most one frame's processing time)
    instead of overtaking it and getting the older one dropped as stale; the worker itself
    is free again as soon as its frame is processed.
    """

    def __init__(self, processors: list[PairProcessor],
                 send: Callable[[ProcessedPair], Awaitable[None]]) -> None:
        if not processors:
            raise ValueError("PipelineRunner needs at least one PairProcessor")
        if any(p.stream is not processors[0].stream for p in processors):
            raise ValueError("a PipelineRunner's processors must share one StreamState "
                             "(make_runner builds them so)")
        # one processor per worker: matchers and mattes keep per-frame scratch state
        self._free = list(processors)
        self.processors = list(processors)
        self.send = send
        self.workers = len(processors)
        self.stats = RunnerStats()
        self._inflight = 0
        # the one pair waiting for a worker: a newer one replaces it (dropped_busy)
        self._pending: DropOldest[tuple[NDArray[np.uint8], NDArray[np.uint8], int, int]] = \
            DropOldest(1)
        self._last_sent = -1
        self._next_index = 0            # each launched frame's place in the stream
        self._order: deque[int] = deque()                      # launched, not yet sent
        self._done: dict[int, ProcessedPair | None] = {}        # processed (None: failed)
        self._send_lock = asyncio.Lock()
        self._tasks: set[asyncio.Task[None]] = set()
        self._idle = asyncio.Event()
        self._idle.set()
        self._slot = asyncio.Event()   # set whenever a worker may have come free

    async def warm_up(self) -> None:
        """Every processor's :meth:`PairProcessor.warm_up`, on the workers, in parallel."""
        loop = asyncio.get_running_loop()
        await asyncio.gather(*(loop.run_in_executor(None, p.warm_up) for p in self.processors))

    def submit(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
               capture_ns: int) -> None:
        """Hand over one synchronised pair (called on the event loop; never blocks)."""
        self.stats.pairs_in += 1
        if self._inflight >= self.workers:
            self.stats.dropped_busy += len(self._pending.put(
                (left, right, trigger_index, capture_ns)))
            return
        self._launch(left, right, trigger_index, capture_ns)

    async def submit_wait(self, left: NDArray[np.uint8], right: NDArray[np.uint8],
                          trigger_index: int, capture_ns: int) -> None:
        """Hand over one pair as soon as a worker is free, never dropping it as busy: for a
        source that can wait (frames in memory, a file), e.g. ``relief bench client``."""
        while self._inflight >= self.workers or self._pending:
            self._slot.clear()
            await self._slot.wait()
        self.stats.pairs_in += 1
        self._launch(left, right, trigger_index, capture_ns)

    def _launch(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
                capture_ns: int) -> None:
        self._inflight += 1
        self._idle.clear()
        self._order.append(trigger_index)
        index, self._next_index = self._next_index, self._next_index + 1
        task = asyncio.create_task(self._work(left, right, trigger_index, capture_ns, index))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _work(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
                    capture_ns: int, index: int) -> None:
        loop = asyncio.get_running_loop()
        proc = self._free.pop()
        out: ProcessedPair | None = None
        try:
            out = await loop.run_in_executor(
                None, lambda: proc.process(left, right, trigger_index=trigger_index,
                                           capture_ns=capture_ns, index=index))
        except asyncio.CancelledError:
            self._done[trigger_index] = None
            raise
        except Exception:
            self.stats.errors += 1
            log.exception("pair frame %d failed in the pipeline", trigger_index)
        finally:
            self._free.append(proc)
            self._inflight -= 1
            pending = self._pending.pop()
            if pending is not None:
                self._launch(*pending)
            self._slot.set()
        self._done[trigger_index] = out
        try:
            await self._send_in_order()
        finally:
            if self._inflight == 0 and not self._order:
                self._idle.set()

    async def _send_in_order(self) -> None:
        """Send every processed frame whose older ones are all sent (or failed)."""
        async with self._send_lock:
            while self._order and self._order[0] in self._done:
                k = self._order.popleft()
                out = self._done.pop(k)
                if out is None:
                    continue
                if k <= self._last_sent:   # submitted out of order by the caller
                    self.stats.dropped_stale += 1
                    continue
                self._last_sent = k
                self.stats.processed += 1
                self.stats.add_stages(out.stage_ms)
                self.stats.capture_to_send_ms.append(
                    (time.time_ns() - out.packet.capture_ns) / 1e6)
                try:
                    await self.send(out)
                except asyncio.CancelledError:
                    raise
                except Exception:
                    self.stats.errors += 1
                    log.exception("pair frame %d could not be sent", k)

    async def drain(self) -> None:
        """Wait until every submitted pair has been processed and sent, or dropped."""
        while self._inflight or self._pending or self._order:
            await self._idle.wait()
            await asyncio.sleep(0)

    async def cancel(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    def close(self) -> None:
        for proc in self.processors:
            proc.close()
