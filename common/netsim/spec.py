"""``NetSpec``: the readable network description (``rate=100mbit,delay=5ms,...``), parsed
field by field from a table of field parsers, with Gilbert-Elliott loss and Mahimahi traces."""


from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from decimal import Decimal
from pathlib import Path
from typing import Any

from common.errors import NetSpecError

MTU_BYTES = 1500
"""Bytes per Mahimahi delivery opportunity, and the default token-bucket burst."""

DEFAULT_MAX_IN_FLIGHT = 10_000
"""Safety cap on messages inside one link, whatever the spec (bounded memory)."""

Parts = list[bytes]
DeliverCallback = Callable[[Parts], object]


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
