"""``NetworkLink``: one simulated link (serializer, shared bottleneck, delay, jitter, loss,
partitions), and ``star_network`` for several clients into one server."""


from __future__ import annotations

import asyncio
import bisect
import math
import random
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields

from common.errors import NetSpecError, SourceEnded, UsageError
from common.netsim.clock import AsyncioScheduler, Scheduler, TimerHandle
from common.netsim.spec import DEFAULT_MAX_IN_FLIGHT, MTU_BYTES, DeliverCallback, NetSpec, Parts

# --------------------------------------------------------------------------------------
# serializer: token bucket or trace, with a byte-limited FIFO queue


class _Serializer:
    """When does a message of ``size`` bytes entering at ``now`` leave? (None = tail drop)."""

    __slots__ = ("_rate_Bps", "_burst", "_limit", "_trace", "_period_ms", "_epoch",
                 "_tokens", "_last", "_backlog", "_backlog_bytes", "_op", "_credit")

    def __init__(self, spec: NetSpec, epoch_s: float) -> None:
        self._rate_Bps = None if spec.rate_bps is None else spec.rate_bps / 8.0
        self._burst = float(spec.burst_bytes)
        self._limit = spec.queue_bytes
        self._trace = spec.trace_ms
        self._period_ms = spec.trace_ms[-1] if spec.trace_ms else 0
        self._epoch = epoch_s
        self._tokens = self._burst
        self._last = epoch_s
        self._backlog: deque[tuple[float, int]] = deque()
        self._backlog_bytes = 0
        self._op = 0          # next unused trace opportunity (absolute index)
        self._credit = 0      # bytes left in opportunity _op - 1

    @property
    def unlimited(self) -> bool:
        return self._rate_Bps is None and not self._trace

    def queued_bytes(self, now_s: float) -> int:
        self._drain(now_s)
        return self._backlog_bytes

    def _drain(self, now_s: float) -> None:
        backlog = self._backlog
        while backlog and backlog[0][0] <= now_s:
            self._backlog_bytes -= backlog.popleft()[1]

    def admit(self, now_s: float, size: int) -> float | None:
        if self.unlimited:
            return now_s
        self._drain(now_s)
        if (self._limit is not None and self._backlog
                and self._backlog_bytes + size > self._limit):
            return None
        if self._trace:
            departure = self._trace_departure(now_s, size)
        else:
            assert self._rate_Bps is not None
            # token bucket whose tokens may go negative (debt = bytes still to serialise)
            self._tokens = min(self._burst, self._tokens + (now_s - self._last) * self._rate_Bps)
            self._last = now_s
            self._tokens -= size
            departure = now_s if self._tokens >= 0 else now_s - self._tokens / self._rate_Bps
        if departure > now_s:
            self._backlog.append((departure, size))
            self._backlog_bytes += size
        return departure

    def _op_time(self, k: int) -> float:
        n = len(self._trace)
        return self._epoch + (self._trace[k % n] + (k // n) * self._period_ms) / 1000.0

    def _trace_departure(self, now_s: float, size: int) -> float:
        n = len(self._trace)
        if not self._backlog:
            # idle: opportunities passed while nothing was queued are lost
            rel_ms = (now_s - self._epoch) * 1000.0
            cycle = int(rel_ms // self._period_ms)
            i = bisect.bisect_left(self._trace, rel_ms - cycle * self._period_ms)
            k = cycle * n + i
            while self._op_time(k) < now_s:  # float guard at cycle boundaries
                k += 1
            self._op = max(k, self._op)
            self._credit = 0
        if size <= self._credit:
            self._credit -= size
            return max(now_s, self._op_time(self._op - 1))
        need = size - self._credit
        m = -(-need // MTU_BYTES)
        self._op += m
        self._credit = m * MTU_BYTES - need
        return max(now_s, self._op_time(self._op - 1))


# --------------------------------------------------------------------------------------
# links


@dataclass
class LinkStats:
    """Counters of one link (messages unless ``_bytes``)."""

    sent: int = 0
    sent_bytes: int = 0
    delivered: int = 0
    delivered_bytes: int = 0
    dropped_loss: int = 0
    dropped_queue: int = 0
    dropped_partition: int = 0
    dropped_closed: int = 0
    reordered: int = 0

    @property
    def dropped(self) -> int:
        return self.dropped_loss + self.dropped_queue + self.dropped_partition

    @property
    def in_flight(self) -> int:
        return self.sent - self.delivered - self.dropped - self.dropped_closed

    def as_dict(self) -> dict[str, int]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["dropped"] = self.dropped
        out["in_flight"] = self.in_flight
        return out


class _Message:
    __slots__ = ("parts", "size", "sent_s", "handle")

    def __init__(self, parts: Parts, size: int, sent_s: float) -> None:
        self.parts = parts
        self.size = size
        self.sent_s = sent_s
        self.handle: TimerHandle | None = None


def _rng(seed: int | str, purpose: str) -> random.Random:
    return random.Random(f"relief-netsim:{seed}:{purpose}")


class Bottleneck:
    """A serializer several links share (the studio switch port towards the server).

    Only rate / burst / queue / trace apply; links add their own delay, jitter and loss.
    Arrivals are served first come, first served across all feeding links.
    """

    def __init__(self, spec: NetSpec | str, *, scheduler: Scheduler | None = None,
                 name: str = "bottleneck") -> None:
        spec = NetSpec.parse(spec) if isinstance(spec, str) else spec
        if spec.path_part() != NetSpec():
            raise NetSpecError(f"a Bottleneck models only rate, burst, queue and trace, got "
                              f"'{spec}'; put delay, jitter, loss, reorder and partitions on "
                              f"the links", key="net")
        self.spec = spec
        self.name = name
        self._scheduler = scheduler
        self._serializer: _Serializer | None = None
        self.forwarded = 0
        self.forwarded_bytes = 0
        self.dropped_queue = 0

    def _ensure(self) -> tuple[Scheduler, _Serializer]:
        if self._scheduler is None:
            self._scheduler = AsyncioScheduler()
        if self._serializer is None:
            self._serializer = _Serializer(self.spec, self._scheduler.now())
        return self._scheduler, self._serializer

    def admit(self, size: int) -> float | None:
        """Departure time of a message of ``size`` bytes arriving now, or None if dropped."""
        sched, ser = self._ensure()
        departure = ser.admit(sched.now(), size)
        if departure is None:
            self.dropped_queue += 1
        else:
            self.forwarded += 1
            self.forwarded_bytes += size
        return departure

    def queued_bytes(self) -> int:
        sched, ser = self._ensure()
        return ser.queued_bytes(sched.now())

    def stats(self) -> dict[str, int]:
        return {"forwarded": self.forwarded, "forwarded_bytes": self.forwarded_bytes,
                "dropped_queue": self.dropped_queue}


class NetworkLink:
    """One simulated path carrying whole multipart messages from a sender to a receiver.

    ``await link.send(parts)`` (or ``send_nowait``) queues and returns at once; the message
    reaches ``on_deliver(parts)`` or ``await link.recv()`` / ``async for parts in link`` at
    its delivery time, or is counted in ``link.stats`` as dropped. The random draws come
    from ``seed`` only. With no ``scheduler`` the link runs on the running asyncio loop
    (resolved at first use); the link's start (for partitions and traces) is that moment,
    or construction time when a scheduler is given.
    """

    def __init__(self, spec: NetSpec | str = "", seed: int | str = 0, *,
                 bottleneck: Bottleneck | None = None, scheduler: Scheduler | None = None,
                 on_deliver: DeliverCallback | None = None,
                 max_in_flight: int = DEFAULT_MAX_IN_FLIGHT, name: str = "link") -> None:
        self.spec = NetSpec.parse(spec) if isinstance(spec, str) else spec
        self.name = name
        self.stats = LinkStats()
        self._bottleneck = bottleneck
        self._on_deliver = on_deliver
        self._max_in_flight = max_in_flight
        self._loss_rng = _rng(seed, "loss")
        self._jitter_rng = _rng(seed, "jitter")
        self._reorder_rng = _rng(seed, "reorder")
        self._ge_bad = False
        self._last_delivery_s = -math.inf
        self._pending: set[_Message] = set()
        self._queue: asyncio.Queue[Parts | None] | None = None
        self._closed = False
        self._manual_partition = False
        self._scheduler: Scheduler | None = None
        self._serializer: _Serializer | None = None
        self.start_s = math.nan
        if scheduler is not None:
            self._bind(scheduler)

    # ---- lifecycle ----------------------------------------------------------------------

    def _bind(self, scheduler: Scheduler) -> Scheduler:
        self._scheduler = scheduler
        self.start_s = scheduler.now()
        self._serializer = _Serializer(self.spec, self.start_s)
        return scheduler

    def _sched(self) -> Scheduler:
        if self._scheduler is not None:
            return self._scheduler
        return self._bind(AsyncioScheduler())

    def set_partitioned(self, partitioned: bool) -> None:
        """Cut (True) or heal (False) the link now, on top of the spec's partition windows."""
        self._manual_partition = partitioned

    def partitioned(self, at_s: float | None = None) -> bool:
        """Whether the link is cut at ``at_s`` (default: now)."""
        if self._manual_partition:
            return True
        if not self.spec.partitions_s:
            return False
        t = (self._sched().now() if at_s is None else at_s) - self.start_s
        return any(a <= t < b for a, b in self.spec.partitions_s)

    def close(self) -> None:
        """Stop: cancel what is still in flight (counted as dropped_closed); idempotent."""
        if self._closed:
            return
        self._closed = True
        for msg in self._pending:
            if msg.handle is not None:
                msg.handle.cancel()
        self.stats.dropped_closed += len(self._pending)
        self._pending.clear()
        if self._queue is not None:
            self._queue.put_nowait(None)

    @property
    def closed(self) -> bool:
        return self._closed

    # ---- sending --------------------------------------------------------------------

    async def send(self, parts: Iterable[bytes]) -> None:
        """Queue a message; returns at once (the network never pushes back on a sender)."""
        self.send_nowait(parts)

    def send_nowait(self, parts: Iterable[bytes]) -> None:
        if self._closed:
            raise UsageError(f"send on closed NetworkLink '{self.name}' (hint: send before "
                             f"close(), or make a new link)")
        sched = self._sched()
        now = sched.now()
        msg_parts = list(parts)
        size = sum(len(p) for p in msg_parts)
        st = self.stats
        st.sent += 1
        st.sent_bytes += size
        if self.partitioned(now):
            st.dropped_partition += 1
            return
        if self._lose():
            st.dropped_loss += 1
            return
        if len(self._pending) >= self._max_in_flight:
            st.dropped_queue += 1
            return
        assert self._serializer is not None
        departure = self._serializer.admit(now, size)
        if departure is None:
            st.dropped_queue += 1
            return
        msg = _Message(msg_parts, size, now)
        self._pending.add(msg)
        if self._bottleneck is None:
            self._propagate(msg, departure)
        elif departure <= now:
            self._enter_bottleneck(msg)
        else:
            msg.handle = sched.call_at(departure, self._enter_bottleneck, msg)

    def _lose(self) -> bool:
        ge = self.spec.gilbert
        rng = self._loss_rng
        if ge is not None:
            lost = rng.random() < (ge.loss_bad if self._ge_bad else ge.loss_good)
            if self._ge_bad:
                if rng.random() < ge.r:
                    self._ge_bad = False
            elif rng.random() < ge.p:
                self._ge_bad = True
            return lost
        return self.spec.loss > 0 and rng.random() < self.spec.loss

    def _enter_bottleneck(self, msg: _Message) -> None:
        assert self._bottleneck is not None
        departure = self._bottleneck.admit(msg.size)
        if departure is None:
            self._pending.discard(msg)
            self.stats.dropped_queue += 1
            return
        self._propagate(msg, departure)

    def _propagate(self, msg: _Message, departure_s: float) -> None:
        spec = self.spec
        if spec.reorder > 0 and self._reorder_rng.random() < spec.reorder:
            self.stats.reordered += 1
            when = departure_s
        else:
            extra = spec.delay_s
            if spec.jitter_s > 0:
                if spec.jitter_dist == "normal":
                    extra += self._jitter_rng.gauss(0.0, spec.jitter_s)
                else:
                    extra += self._jitter_rng.uniform(-spec.jitter_s, spec.jitter_s)
            when = max(departure_s + max(extra, 0.0), self._last_delivery_s)
            self._last_delivery_s = when
        assert self._scheduler is not None
        msg.handle = self._scheduler.call_at(when, self._deliver, msg)

    def _deliver(self, msg: _Message) -> None:
        self._pending.discard(msg)
        st = self.stats
        if self.partitioned():
            st.dropped_partition += 1
            return
        st.delivered += 1
        st.delivered_bytes += msg.size
        if self._on_deliver is not None:
            self._on_deliver(msg.parts)
        else:
            self._receive_queue().put_nowait(msg.parts)

    # ---- receiving ------------------------------------------------------------------

    def _receive_queue(self) -> asyncio.Queue[Parts | None]:
        if self._queue is None:
            self._queue = asyncio.Queue()
        return self._queue

    async def recv(self) -> Parts:
        """The next delivered message; raises SourceEnded once the link is closed and drained."""
        if self._on_deliver is not None:
            raise UsageError(f"NetworkLink '{self.name}' delivers to a callback, not recv() "
                             f"(hint: make the link without on_deliver to read it with recv())")
        queue = self._receive_queue()
        if self._closed and queue.empty():
            raise SourceEnded(f"network link '{self.name}' is closed")
        parts = await queue.get()
        if parts is None:
            queue.put_nowait(None)  # wake other waiters too
            raise SourceEnded(f"network link '{self.name}' is closed")
        return parts

    def __aiter__(self) -> NetworkLink:
        return self

    async def __anext__(self) -> Parts:
        try:
            return await self.recv()
        except SourceEnded:
            raise StopAsyncIteration from None


def star_network(spec: NetSpec | str, names: Sequence[str], seed: int = 0, *,
                 scheduler: Scheduler | None = None,
                 on_deliver: Callable[[str], DeliverCallback] | None = None,
                 ) -> tuple[Bottleneck | None, dict[str, NetworkLink]]:
    """Links ``names`` (one per pair) that all feed one shared bottleneck (the studio switch).

    The spec's rate / burst / queue / trace go to the shared ``Bottleneck`` (None if the
    spec sets no rate); delay, jitter, loss, reorder and partitions apply per link, each
    link drawing from its own seeded stream. ``on_deliver(name)`` may return a callback
    per link.
    """
    spec = NetSpec.parse(spec) if isinstance(spec, str) else spec
    shared = spec.serializer_part()
    bottleneck = (Bottleneck(shared, scheduler=scheduler) if spec.shapes_rate else None)
    path = spec.path_part()
    links = {name: NetworkLink(path, f"{seed}:{name}", bottleneck=bottleneck,
                               scheduler=scheduler,
                               on_deliver=None if on_deliver is None else on_deliver(name),
                               name=name)
             for name in names}
    return bottleneck, links
