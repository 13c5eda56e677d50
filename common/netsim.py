"""In-process network simulator: the studio network between capture clients and the server.

``relief replay``, ``relief demo`` and the ``relief netsim`` proxy push every pair's
messages (whole ZeroMQ multipart messages, sized by their total length) through a
``NetworkLink`` described by a readable ``NetSpec`` string such as
``rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%``. A message travels

    sender -> link serializer (token bucket or Mahimahi trace, tail-drop queue)
           -> shared ``Bottleneck`` (optional: the 100 Mbit/s studio switch several links feed)
           -> propagation delay + jitter (+ optional netem-style reordering) -> receiver

and is either delivered at its computed time or counted as a drop by cause (random /
Gilbert-Elliott loss, queue overflow, partition). Everything random is drawn from
``random.Random`` streams seeded from the link's seed, so a run is reproducible. The work
per message is O(1) and at most two event-loop timers, no per-byte work. Time comes from
a ``Scheduler``: the running asyncio loop by default, or a ``VirtualScheduler``
(discrete-event, virtual time) for exact, fast offline simulation and tests.

Semantics worth knowing:

- Jitter never reorders: a link is FIFO, a message is delivered no earlier than the one
  before it (like netem with a rate). Only ``reorder=P`` reorders: with probability P a
  message skips the propagation delay (netem's "sent immediately"), so it overtakes
  messages still in flight; it has an effect only when the delay exceeds the gap between
  messages.
- Jitter ``uniform`` adds U(-j, +j); ``normal`` adds N(0, j^2); the total one-way delay
  is clipped at zero.
- ``queue=`` limits the bytes waiting in a serializer (messages not yet fully sent);
  a message that would exceed it is tail-dropped, except that an empty queue always
  accepts one message (so a message larger than the limit still passes an idle link).
  Without ``queue=`` the queue is unbounded (a link still caps in-flight messages at
  ``max_in_flight``, counted as queue drops, so memory stays bounded).
- Loss is decided when a message enters the link; Gilbert-Elliott moves its two-state
  chain once per message (good -> bad with p, bad -> good with r), so the mean bad-state
  run is 1/r messages; it loses ``bad`` (default 100%) of messages in the bad state and
  ``good`` (default 0%) in the good state.
- Partition windows (``partition=2s-3s``, relative to the link's start) and
  ``NetworkLink.set_partitioned`` drop what is sent during the cut and what would
  arrive during it, so nothing stale piles up: traffic resumes as soon as it heals.
- Mahimahi traces: one millisecond timestamp per line = one 1500-byte delivery
  opportunity, looping with the period of the last timestamp; unused opportunities are
  lost, a message leaves at the opportunity that carries its last byte.
"""

from __future__ import annotations

import asyncio
import bisect
import heapq
import itertools
import math
import random
import re
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from decimal import Decimal
from pathlib import Path
from typing import Any, Protocol

from common.errors import NetSpecError, SourceEnded, UsageError

MTU_BYTES = 1500
"""Bytes per Mahimahi delivery opportunity, and the default token-bucket burst."""

DEFAULT_MAX_IN_FLIGHT = 10_000
"""Safety cap on messages inside one link, whatever the spec (bounded memory)."""

Parts = list[bytes]
DeliverCallback = Callable[[Parts], object]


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


# --------------------------------------------------------------------------------------
# the spec


_NUM = r"([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)"
_RATE_UNITS = {"gbit": 1e9, "mbit": 1e6, "kbit": 1e3, "bit": 1.0}
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
_BYTE_UNITS = {"gib": 2**30, "gb": 10**9, "mib": 2**20, "mb": 10**6, "kib": 1024, "kb": 1000,
               "b": 1}
_JITTER_DISTS = ("uniform", "normal")
_GE_KEYS = ("p", "r", "bad", "good")

_FORMS = {
    "rate": "a bit rate such as 'rate=100mbit' (units bit, kbit, mbit, gbit; '/s' optional)",
    "burst": "a byte count such as 'burst=1500B' (units B, kB, KiB, MB, MiB)",
    "delay": "a time such as 'delay=5ms' (units s, ms, us)",
    "jitter": "a time with an optional distribution, 'jitter=2ms' or 'jitter=2ms:normal' "
              "(uniform | normal)",
    "loss": "a percentage 'loss=0.1%' or Gilbert-Elliott 'loss=ge:p=1%,r=30%[,bad=100%]"
            "[,good=0%]'",
    "reorder": "a percentage such as 'reorder=1%'",
    "queue": "a byte limit such as 'queue=256kB' (units B, kB, KiB, MB, MiB)",
    "trace": "a Mahimahi trace file, 'trace=PATH' (one millisecond timestamp per line)",
    "partition": "time windows from the link's start, 'partition=2s-3s' (several: "
                 "'partition=2s-3s;10s-12s')",
}


def _spec_error(name: str, value: str, why: str, text: str) -> NetSpecError:
    return NetSpecError(f"network spec field '{name}={value}' {why}; expected {_FORMS[name]}",
                        key=name, hint=f"in --net '{text}'")


def _parse_unit(name: str, value: str, units: dict[str, float], text: str,
                *, suffix_opt: str = "") -> float:
    v = value.strip().lower()
    if suffix_opt and v.endswith(suffix_opt):
        v = v[: -len(suffix_opt)]
    m = re.fullmatch(_NUM + r"\s*([a-z]*)", v)
    if not m:
        raise _spec_error(name, value, "is not a number with a unit", text)
    unit = m.group(2)
    if unit not in units:
        why = "has no unit" if not unit else f"has unknown unit '{unit}'"
        raise _spec_error(name, value, why, text)
    return _scaled(m.group(1), units[unit])


def _parse_percent(name: str, value: str, text: str) -> float:
    m = re.fullmatch(_NUM + r"\s*%", value.strip())
    if not m:
        raise _spec_error(name, value, "is not a percentage like '1%'", text)
    frac = _scaled(m.group(1), 0.01)
    if not 0.0 <= frac <= 1.0:
        raise _spec_error(name, value, "is outside 0%..100%", text)
    return frac


def _scaled(number: str, mult: float) -> float:
    # decimal arithmetic, so '0.1ms' is exactly the float nearest 0.0001 and round-trips
    return float(Decimal(number) * Decimal(repr(mult)))


def _fmt(value: float, units: dict[str, float]) -> str:
    """'<number><unit>' in the largest unit giving a number >= 1 (exact round trip)."""
    items = list(units.items())
    exact = Decimal(repr(value))
    for i, (unit, mult) in enumerate(items):
        q = exact / Decimal(repr(mult))
        if q < 1 and i < len(items) - 1:
            continue
        s = format(q.normalize(), "f")
        if _scaled(s, mult) == value:
            return s + unit
    return f"{value!r}{items[-1][0]}"


def _fmt_pct(frac: float) -> str:
    return _fmt(frac, {"%": 0.01})


@dataclass(frozen=True)
class GilbertElliott:
    """Two-state burst-loss chain, stepped once per message.

    p: P(good -> bad); r: P(bad -> good) (mean bad run = 1/r messages);
    loss_bad / loss_good: probability a message is lost in that state.
    """

    p: float
    r: float
    loss_bad: float = 1.0
    loss_good: float = 0.0

    @property
    def mean_loss(self) -> float:
        """Stationary loss probability."""
        if self.p + self.r == 0:
            return self.loss_good
        bad = self.p / (self.p + self.r)
        return bad * self.loss_bad + (1 - bad) * self.loss_good


@dataclass(frozen=True)
class NetSpec:
    """What one link (or a bottleneck) does to messages; ``NetSpec.parse`` reads the string form.

    Units: rate in bit/s, times in seconds, sizes in bytes, probabilities as fractions.
    ``None`` rate (and no trace) means unlimited; ``None`` queue means unbounded.
    """

    rate_bps: float | None = None
    burst_bytes: int = MTU_BYTES
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter_dist: str = "uniform"
    loss: float = 0.0
    gilbert: GilbertElliott | None = None
    reorder: float = 0.0
    queue_bytes: int | None = None
    trace_path: str | None = None
    trace_ms: tuple[int, ...] = field(default=(), repr=False)
    partitions_s: tuple[tuple[float, float], ...] = ()

    # ---- parsing -------------------------------------------------------------------

    @classmethod
    def parse(cls, text: str) -> NetSpec:
        """Parse 'rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%'; '' or 'none' is a perfect link.

        Raises ConfigError naming the wrong field and its expected form.
        """
        src = text.strip()
        if src.lower() in ("", "none", "off"):
            return cls()
        values: dict[str, Any] = {}
        partitions: list[tuple[float, float]] = []
        ge_open: dict[str, float] | None = None
        seen: set[str] = set()
        for raw in src.split(","):
            token = raw.strip()
            if not token:
                continue
            if "=" not in token:
                raise NetSpecError(
                    f"network spec item '{token}' is not 'field=value'; expected fields "
                    f"{', '.join(_FORMS)}, e.g. 'rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%'",
                    key=token, hint=f"in --net '{text}'")
            name, value = (s.strip() for s in token.split("=", 1))
            name = name.lower()
            if name in _GE_KEYS and name not in _FORMS:
                if ge_open is None:
                    raise NetSpecError(
                        f"network spec field '{name}' belongs to a Gilbert-Elliott loss; "
                        f"expected {_FORMS['loss']}", key=name, hint=f"in --net '{text}'")
                ge_open[name] = _parse_percent("loss", value, text)
                continue
            ge_open = None
            if name not in _FORMS:
                raise NetSpecError(
                    f"unknown network spec field '{name}'; expected one of "
                    f"{', '.join(_FORMS)} (e.g. 'rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%')",
                    key=name or token, hint=f"in --net '{text}'")
            if name == "partition":
                partitions.extend(_parse_partitions(value, text))
                continue
            if name in seen:
                raise _spec_error(name, value, "is given twice", text)
            seen.add(name)
            if name == "rate":
                rate = _parse_unit(name, value, _RATE_UNITS, text, suffix_opt="/s")
                if not rate > 0 or not math.isfinite(rate):
                    raise _spec_error(name, value, "must be positive", text)
                values["rate_bps"] = rate
            elif name == "burst":
                values["burst_bytes"] = _parse_bytes(name, value, text)
            elif name == "queue":
                values["queue_bytes"] = _parse_bytes(name, value, text)
            elif name == "delay":
                values["delay_s"] = _parse_time(name, value, text)
            elif name == "jitter":
                amount, _, dist = value.partition(":")
                dist = dist.strip().lower() or "uniform"
                if dist not in _JITTER_DISTS:
                    raise _spec_error(name, value, f"has unknown distribution '{dist}'", text)
                values["jitter_s"] = _parse_time(name, amount, text)
                values["jitter_dist"] = dist
            elif name == "loss":
                if value.lower().startswith("ge:"):
                    ge_open = {}
                    values["_ge"] = ge_open
                    rest = value[3:].strip()
                    if rest:
                        if "=" not in rest:
                            raise _spec_error(name, value, "has a malformed Gilbert-Elliott part",
                                              text)
                        sub, subval = (s.strip() for s in rest.split("=", 1))
                        if sub.lower() not in _GE_KEYS:
                            raise _spec_error(name, value, f"has unknown Gilbert-Elliott "
                                              f"parameter '{sub}'", text)
                        ge_open[sub.lower()] = _parse_percent(name, subval, text)
                else:
                    values["loss"] = _parse_percent(name, value, text)
                values["_loss_given"] = True
            elif name == "reorder":
                values["reorder"] = _parse_percent(name, value, text)
            elif name == "trace":
                values["trace_path"] = value
                values["trace_ms"] = load_mahimahi_trace(value)
        ge = values.pop("_ge", None)
        values.pop("_loss_given", None)
        if ge is not None:
            missing = [k for k in ("p", "r") if k not in ge]
            if missing:
                raise NetSpecError(
                    f"network spec Gilbert-Elliott loss lacks {' and '.join(missing)}; expected "
                    f"{_FORMS['loss']}", key="loss", hint=f"in --net '{text}'")
            values["gilbert"] = GilbertElliott(p=ge["p"], r=ge["r"],
                                               loss_bad=ge.get("bad", 1.0),
                                               loss_good=ge.get("good", 0.0))
        if "rate_bps" in values and "trace_ms" in values:
            raise NetSpecError("network spec gives both 'rate' and 'trace'; a trace sets the "
                              "rate itself, keep one", key="trace", hint=f"in --net '{text}'")
        if partitions:
            values["partitions_s"] = tuple(sorted(partitions))
        return cls(**values)

    def __str__(self) -> str:
        """The canonical spec string; ``NetSpec.parse(str(spec)) == spec``."""
        items: list[str] = []
        if self.rate_bps is not None:
            items.append("rate=" + _fmt(self.rate_bps, _RATE_UNITS))
        if self.trace_path is not None:
            items.append(f"trace={self.trace_path}")
        if self.burst_bytes != MTU_BYTES:
            items.append("burst=" + _fmt_bytes(self.burst_bytes))
        if self.queue_bytes is not None:
            items.append("queue=" + _fmt_bytes(self.queue_bytes))
        if self.delay_s:
            items.append("delay=" + _fmt(self.delay_s, _TIME_UNITS))
        if self.jitter_s:
            dist = "" if self.jitter_dist == "uniform" else f":{self.jitter_dist}"
            items.append("jitter=" + _fmt(self.jitter_s, _TIME_UNITS) + dist)
        if self.gilbert is not None:
            g = self.gilbert
            ge = f"loss=ge:p={_fmt_pct(g.p)},r={_fmt_pct(g.r)}"
            if g.loss_bad != 1.0:
                ge += f",bad={_fmt_pct(g.loss_bad)}"
            if g.loss_good != 0.0:
                ge += f",good={_fmt_pct(g.loss_good)}"
            items.append(ge)
        elif self.loss:
            items.append("loss=" + _fmt_pct(self.loss))
        if self.reorder:
            items.append("reorder=" + _fmt_pct(self.reorder))
        if self.partitions_s:
            items.append("partition=" + ";".join(
                f"{_fmt(a, _TIME_UNITS)}-{_fmt(b, _TIME_UNITS)}" for a, b in self.partitions_s))
        return ",".join(items) if items else "none"

    # ---- splitting for a star network -----------------------------------------------

    @property
    def shapes_rate(self) -> bool:
        """True if this spec limits throughput (rate or trace)."""
        return self.rate_bps is not None or bool(self.trace_ms)

    def serializer_part(self) -> NetSpec:
        """Only the rate / burst / queue / trace fields (what a shared bottleneck models)."""
        return NetSpec(rate_bps=self.rate_bps, burst_bytes=self.burst_bytes,
                       queue_bytes=self.queue_bytes, trace_path=self.trace_path,
                       trace_ms=self.trace_ms)

    def path_part(self) -> NetSpec:
        """Everything except rate / burst / queue / trace (what each link of a star keeps)."""
        return replace(self, rate_bps=None, burst_bytes=MTU_BYTES, queue_bytes=None,
                       trace_path=None, trace_ms=())


def _fmt_bytes(n: int) -> str:
    for unit, mult in (("MiB", 2**20), ("MB", 10**6), ("KiB", 1024), ("kB", 1000)):
        if n >= mult and n % mult == 0:
            return f"{n // mult}{unit}"
    return f"{n}B"


def _parse_bytes(name: str, value: str, text: str) -> int:
    n = _parse_unit(name, value, {k: float(v) for k, v in _BYTE_UNITS.items()}, text)
    if n < 0 or not math.isfinite(n):
        raise _spec_error(name, value, "must not be negative", text)
    return int(round(n))


def _parse_time(name: str, value: str, text: str) -> float:
    t = _parse_unit(name, value, _TIME_UNITS, text)
    if not math.isfinite(t):
        raise _spec_error(name, value, "must be finite", text)
    return t


def _parse_partitions(value: str, text: str) -> list[tuple[float, float]]:
    out = []
    for window in value.split(";"):
        a, sep, b = window.strip().partition("-")
        if not sep:
            raise _spec_error("partition", value, f"window '{window}' is not START-END", text)
        start = _parse_time("partition", a, text)
        end = _parse_time("partition", b, text)
        if end <= start:
            raise _spec_error("partition", value, f"window '{window}' ends before it starts",
                              text)
        out.append((start, end))
    return out


def load_mahimahi_trace(path: str | Path) -> tuple[int, ...]:
    """Read a Mahimahi delivery trace: one non-decreasing integer millisecond per line."""
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except OSError as exc:
        raise NetSpecError(f"cannot read the Mahimahi trace: {exc.strerror}", file=str(p),
                          key="trace", hint="give an existing file, one ms timestamp per line"
                          ) from exc
    out: list[int] = []
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if not s.isdigit():
            raise NetSpecError(f"line {i} '{s}' is not a whole number of milliseconds",
                              file=str(p), key="trace")
        v = int(s)
        if out and v < out[-1]:
            raise NetSpecError(f"line {i}: timestamps must not decrease ({v} < {out[-1]})",
                              file=str(p), key="trace")
        out.append(v)
    if not out or out[-1] <= 0:
        raise NetSpecError("the trace needs at least one timestamp and a last timestamp > 0 "
                          "(it is the loop period)", file=str(p), key="trace")
    return tuple(out)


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
