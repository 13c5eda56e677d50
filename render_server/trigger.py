"""Software trigger clock: the server numbers every frame instant of the whole studio.

A ZeroMQ PUB socket (bound at the scene's ``trigger_address``) publishes a
``common.wire.TriggerTick`` (global frame index, server wall-clock ns) at the scene's frame
rate on absolute deadlines, so ticks do not drift. Clients in ``software`` trigger mode
stamp each captured pair with the tick it belongs to; every pair then shares the index the
dual buffer assembles frame sets by.
"""

from __future__ import annotations

import asyncio
import logging
import time

import zmq
import zmq.asyncio

from common import wire
from common.tasks import cancel_and_wait

log = logging.getLogger(__name__)


class TriggerClock:
    """Publishes ticks at ``fps``; ``index`` is the last published frame index."""

    def __init__(self, bind: str, fps: float, *,
                 context: zmq.asyncio.Context | None = None) -> None:
        self.bind = bind
        self.period_ns = int(round(1e9 / fps))
        self._ctx = context or zmq.asyncio.Context.instance()
        self._sock: zmq.asyncio.Socket | None = None
        self._task: asyncio.Task[None] | None = None
        self.index = -1
        self.start_ns: int | None = None

    async def start(self) -> None:
        if self._task is not None:
            return
        sock = self._ctx.socket(zmq.PUB)
        sock.setsockopt(zmq.SNDHWM, 16)
        sock.setsockopt(zmq.LINGER, 0)
        sock.bind(self.bind)
        self._sock = sock
        self._task = asyncio.create_task(self._run(), name="trigger-clock")

    async def stop(self) -> None:
        task, self._task = self._task, None
        await cancel_and_wait(task)
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    async def _run(self) -> None:
        assert self._sock is not None
        self.start_ns = time.time_ns()
        # the index counts frame periods since the Unix epoch: a restarted server continues
        # upward, so clients and the dual buffer never take new frames for old ones
        first = -(-self.start_ns // self.period_ns)
        mono0 = time.monotonic_ns() + (first * self.period_ns - self.start_ns)
        i = 0
        while True:
            due = mono0 + i * self.period_ns
            delay = (due - time.monotonic_ns()) / 1e9
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                # we fell behind (a stalled loop): skip the missed instants, keep the grid
                i = max(i, (time.monotonic_ns() - mono0) // self.period_ns)
            tick = wire.TriggerTick(frame_index=int(first + i), server_ns=time.time_ns())
            try:
                await self._sock.send_multipart(tick.serialize(), flags=zmq.NOBLOCK)
            except zmq.Again:
                pass
            self.index = int(first + i)
            i += 1
