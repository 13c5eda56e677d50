"""Software trigger clock: the server numbers every frame instant of the whole studio.

A ZeroMQ PUB socket (bound at the scene's ``trigger_address``) publishes a
``common.protocol.wire.TriggerTick`` (global frame index, server wall-clock ns) at the scene's frame
rate on absolute deadlines, so ticks do not drift. Clients in ``software`` trigger mode
stamp each captured pair with the tick it belongs to; every pair then shares the index the
dual buffer assembles frame sets by.

A tick is stamped with the instant it was due (wall-clock ns), not with the moment it left.
When the server's loop stalls, the instants it missed are published at once, each with its
own stamp, up to ``max_catch_up`` of them: a trigger generator keeps firing while a PC
stalls, and a triggered camera holds those frames in its driver ring, so a short stall
delays frames instead of losing them. A longer stall skips ahead on the grid.

A bind that fails is a :class:`common.errors.BindError` naming ``key`` (the scene's
``server.trigger_address`` unless told otherwise).

``relief trigger --scene S`` runs the clock on its own, without a renderer: the studio's
trigger generator while a client PC is tested alone (its frames go to the scene's server
address; with nobody there the client counts them as send drops, and its ``processed``
counter says whether it kept up).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from collections.abc import Sequence

import zmq
import zmq.asyncio

from common.clock import mono_to_wall_ns
from common.errors import BindError, ConfigError
from common.protocol import wire
from common.tasks import cancel_and_wait

log = logging.getLogger(__name__)


class TriggerClock:
    """Publishes ticks at ``fps``; ``index`` is the last published frame index."""

    def __init__(self, bind: str, fps: float, *, max_catch_up: int = 8,
                 context: zmq.asyncio.Context | None = None,
                 key: str = "server.trigger_address", file: str | None = None) -> None:
        if max_catch_up < 1:
            raise ConfigError(f"TriggerClock max_catch_up must be >= 1, got {max_catch_up}",
                              file=file, key="max_catch_up",
                              hint="give max_catch_up 1 or more (default 8)")
        if not fps > 0:
            raise ConfigError(f"TriggerClock fps must be > 0, got {fps}", file=file,
                              key="frames.fps", hint="give the scene's frame rate, e.g. 25")
        self.bind = bind
        self.key = key
        self.file = file
        self.period_ns = int(round(1e9 / fps))
        self.max_catch_up = max_catch_up
        #: ticks published more than a period late (after a stall), instants skipped (too long)
        self.late_ticks = 0
        self.skipped_ticks = 0
        self._ctx = context or zmq.asyncio.Context.instance()
        self._sock: zmq.asyncio.Socket | None = None
        self._task: asyncio.Task[None] | None = None
        self.index = -1
        #: ticks sent so far
        self.published = 0
        self.start_ns: int | None = None

    async def start(self) -> None:
        if self._task is not None:
            return
        sock = self._ctx.socket(zmq.PUB)
        sock.setsockopt(zmq.SNDHWM, 16)
        sock.setsockopt(zmq.LINGER, 0)
        try:
            sock.bind(self.bind)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            raise BindError(self.bind, key=self.key, code=exc.errno, reason=exc.strerror,
                            file=self.file) from None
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
            elif delay < -self.period_ns / 1e9:
                # a stalled loop: publish the missed instants now (see the module docstring),
                # the newest max_catch_up of them; older ones are skipped, the grid is kept
                behind = (time.monotonic_ns() - mono0) // self.period_ns
                oldest = max(i, behind - self.max_catch_up + 1)
                self.skipped_ticks += oldest - i
                i = oldest
                due = mono0 + i * self.period_ns
                self.late_ticks += 1
            tick = wire.TriggerTick(frame_index=int(first + i), server_ns=mono_to_wall_ns(due))
            try:
                await self._sock.send_multipart(tick.serialize(), flags=zmq.NOBLOCK)
            except zmq.Again:
                pass
            self.index = int(first + i)
            self.published += 1
            i += 1


def main(argv: Sequence[str]) -> int:
    """``relief trigger``: publish the scene's trigger ticks until ``--duration`` or Ctrl-C."""
    from common.cliargs import summary
    from common.scene import load_scene
    parser = argparse.ArgumentParser(prog="relief trigger", description=summary(__doc__))
    parser.add_argument("--scene", required=True, help="scene TOML")
    parser.add_argument("--bind", default=None,
                        help="PUB address (default: the scene's server.trigger_address)")
    parser.add_argument("--duration", type=float, default=None, help="stop after seconds")
    args = parser.parse_args(list(argv))
    scene = load_scene(args.scene)

    async def run() -> int:
        clock = TriggerClock(args.bind or scene.server.trigger_address, scene.frames.fps,
                             key="--bind" if args.bind else "server.trigger_address",
                             file=str(scene.source_path) if scene.source_path else None)
        await clock.start()
        log.info("trigger ticks at %g fps on %s", scene.frames.fps, clock.bind)
        try:
            await asyncio.sleep(args.duration if args.duration is not None else float("inf"))
        finally:
            await clock.stop()
        log.info("published %d ticks (%d late, %d skipped)", clock.published,
                 clock.late_ticks, clock.skipped_ticks)
        return 0

    try:
        return asyncio.run(run())
    except KeyboardInterrupt:
        return 0
