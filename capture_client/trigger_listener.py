"""Client side of the software trigger: follows the server's tick stream on a SUB socket.

A small thread owns a ZeroMQ SUB socket connected to the scene's ``trigger_address`` and
keeps the latest ``TriggerTick``; sources and the pairer ask for the tick after the one they
last used (``wait_after``) or for the tick nearest a capture instant (``nearest``). The
server's wall clock and ours are the same on one host; across hosts NTP/PTP keeps them
within a fraction of a frame, and the slop of the trigger config bounds what we accept.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import zmq

from common import wire
from common.errors import WireError

log = logging.getLogger(__name__)


class TriggerTickListener:
    """Thread-backed subscriber to the server's trigger ticks."""

    def __init__(self, address: str, *, history: int = 256,
                 context: zmq.Context | None = None) -> None:
        self.address = address
        self._ctx = context or zmq.Context.instance()
        self._cond = threading.Condition()
        self._ticks: deque[wire.TriggerTick] = deque(maxlen=history)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rejected = 0

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="trigger-listener",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def _run(self) -> None:
        sock = self._ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        sock.setsockopt(zmq.RCVHWM, 64)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RECONNECT_IVL, 100)
        sock.connect(self.address)
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                if not poller.poll(100):
                    continue
                parts = sock.recv_multipart()
                try:
                    msg = wire.parse(parts)
                except WireError as exc:
                    self.rejected += 1
                    log.warning("ignored a malformed trigger tick: %s", exc)
                    continue
                if isinstance(msg, wire.TriggerTick):
                    with self._cond:
                        if self._ticks and msg.frame_index < self._ticks[-1].frame_index:
                            self._ticks.clear()  # the server restarted: a new numbering
                        self._ticks.append(msg)
                        self._cond.notify_all()
        finally:
            sock.close(linger=0)

    @property
    def latest(self) -> wire.TriggerTick | None:
        with self._cond:
            return self._ticks[-1] if self._ticks else None

    def wait_after(self, index: int, timeout_s: float = 1.0) -> wire.TriggerTick | None:
        """The first tick with frame_index > ``index`` (or None on timeout / stop)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._stop.is_set():
                for tick in self._ticks:
                    if tick.frame_index > index:
                        # the oldest unseen tick, unless we fell far behind: then the newest
                        newest = self._ticks[-1]
                        return tick if newest.frame_index - tick.frame_index < 3 else newest
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
        return None

    def nearest(self, wall_ns: int, slop_ns: int) -> wire.TriggerTick | None:
        """The tick whose server time is nearest ``wall_ns``, if within ``slop_ns``."""
        with self._cond:
            best = min(self._ticks, key=lambda t: abs(t.server_ns - wall_ns), default=None)
        if best is None or abs(best.server_ns - wall_ns) > slop_ns:
            return None
        return best
