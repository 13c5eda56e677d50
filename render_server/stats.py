"""Server statistics: per-pair counters and latency, written to ``stats.json``.

Every frame the ingest sees is counted once: received, rejected (with the reason),
dropped (late, out of order, or superseded before display) or displayed. Latency is
capture -> display on the wall clock (both ends stamp ``time.time_ns()``, so on one host or
NTP/PTP-synced hosts it is honest). The HUD and the benchmarks read the same object.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


def percentiles_ms(samples_ns: list[int] | deque[int]) -> dict[str, float | None]:
    if not samples_ns:
        return {"p50": None, "p95": None, "p99": None, "mean": None, "max": None}
    a = np.asarray(samples_ns, dtype=np.float64) / 1e6
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "mean": float(a.mean()),
            "max": float(a.max())}


@dataclass
class PairStats:
    """Counters of one camera pair as the server saw it."""

    received: int = 0
    decoded: int = 0
    displayed: int = 0
    dropped_late: int = 0
    dropped_superseded: int = 0
    stale_swaps: int = 0
    bytes: int = 0
    last_trigger: int | None = None
    last_receive_ns: int | None = None
    first_receive_ns: int | None = None
    latency_ns: deque[int] = field(default_factory=lambda: deque(maxlen=20000))
    transit_ns: deque[int] = field(default_factory=lambda: deque(maxlen=20000))
    timeline: deque[tuple[float, float, int]] = field(default_factory=lambda: deque(maxlen=20000))
    latency_timeline: deque[tuple[float, float]] = field(
        default_factory=lambda: deque(maxlen=20000))

    def fps(self) -> float:
        if self.first_receive_ns is None or self.last_receive_ns is None or self.received < 2:
            return 0.0
        span = (self.last_receive_ns - self.first_receive_ns) / 1e9
        return (self.received - 1) / span if span > 0 else 0.0


class ServerStats:
    """Thread-safe stats of the server (ingest on the event loop, display on the GL thread)."""

    def __init__(self, pairs: list[str]) -> None:
        self._lock = threading.Lock()
        self.pairs: dict[str, PairStats] = {p: PairStats() for p in pairs}
        self.rejects: Counter[str] = Counter()
        self.rejects_by_peer: Counter[str] = Counter()
        self.frames_rendered = 0
        self.frame_sets_displayed = 0
        self.render_ms: deque[float] = deque(maxlen=5000)
        self.started_ns = time.time_ns()
        self.first_render_ns: int | None = None
        self.last_render_ns: int | None = None

    def _pair(self, pair: str) -> PairStats:
        if pair not in self.pairs:
            self.pairs[pair] = PairStats()
        return self.pairs[pair]

    def received(self, pair: str, nbytes: int, send_ns: int, trigger: int) -> None:
        now = time.time_ns()
        with self._lock:
            s = self._pair(pair)
            s.received += 1
            s.bytes += nbytes
            s.last_trigger = trigger
            s.last_receive_ns = now
            if s.first_receive_ns is None:
                s.first_receive_ns = now
            s.transit_ns.append(now - send_ns)
            s.timeline.append(((now - self.started_ns) / 1e9, nbytes * 8 / 1e6, trigger))

    def decoded(self, pair: str) -> None:
        with self._lock:
            self._pair(pair).decoded += 1

    def reject(self, reason: str, peer: str = "?") -> None:
        with self._lock:
            self.rejects[reason] += 1
            self.rejects_by_peer[peer] += 1

    def dropped(self, pair: str, why: str) -> None:
        with self._lock:
            s = self._pair(pair)
            if why == "late":
                s.dropped_late += 1
            else:
                s.dropped_superseded += 1

    def displayed(self, pair: str, capture_ns: int, display_ns: int, stale: bool) -> None:
        with self._lock:
            s = self._pair(pair)
            if stale:
                s.stale_swaps += 1
                return
            s.displayed += 1
            s.latency_ns.append(display_ns - capture_ns)
            s.latency_timeline.append(((display_ns - self.started_ns) / 1e9,
                                       (display_ns - capture_ns) / 1e6))

    def rendered(self, ms: float, new_set: bool) -> None:
        now = time.time_ns()
        with self._lock:
            self.frames_rendered += 1
            self.frame_sets_displayed += int(new_set)
            self.render_ms.append(ms)
            if self.first_render_ns is None:
                self.first_render_ns = now
            self.last_render_ns = now

    def render_fps(self) -> float:
        with self._lock:
            if self.first_render_ns is None or self.last_render_ns is None \
                    or self.frames_rendered < 2:
                return 0.0
            span = (self.last_render_ns - self.first_render_ns) / 1e9
            return (self.frames_rendered - 1) / span if span > 0 else 0.0

    def snapshot(self) -> dict[str, Any]:
        fps = self.render_fps()
        with self._lock:
            pairs = {}
            all_latency: list[int] = []
            for name, s in self.pairs.items():
                all_latency += list(s.latency_ns)
                pairs[name] = {
                    "received": s.received, "decoded": s.decoded, "displayed": s.displayed,
                    "dropped_late": s.dropped_late, "dropped_superseded": s.dropped_superseded,
                    "not_displayed": max(0, s.received - s.displayed),
                    "stale_swaps": s.stale_swaps, "bytes": s.bytes, "fps": s.fps(),
                    "last_trigger": s.last_trigger,
                    "latency_ms": percentiles_ms(s.latency_ns),
                    "transit_ms": percentiles_ms(s.transit_ns),
                }
            return {
                "frames_received": sum(s.received for s in self.pairs.values()),
                "frames_displayed": sum(s.displayed for s in self.pairs.values()),
                # every received frame that never reached the screen, whatever the reason
                # (late, superseded in the ingest or the dual buffer, replaced before a render)
                "drops": sum(max(0, s.received - s.displayed) for s in self.pairs.values()),
                "dropped_late": sum(s.dropped_late for s in self.pairs.values()),
                "dropped_superseded": sum(s.dropped_superseded for s in self.pairs.values()),
                "rejects": sum(self.rejects.values()),
                "reject_reasons": dict(self.rejects),
                "rejects_by_peer": dict(self.rejects_by_peer),
                "frames_rendered": self.frames_rendered,
                "frame_sets_displayed": self.frame_sets_displayed,
                "render_fps": fps,
                "render_ms": percentiles_ms([int(v * 1e6) for v in self.render_ms]),
                "latency_ms": percentiles_ms(all_latency),
                "pairs": pairs,
            }

    def timelines(self) -> dict[str, dict[str, list[tuple[float, ...]]]]:
        """Per pair: 'received' (t_s, Mbit of the message, trigger) and 'latency'
        (t_s displayed, capture -> display ms), t from the server's start."""
        with self._lock:
            return {k: {"received": list(v.timeline), "latency": list(v.latency_timeline)}
                    for k, v in self.pairs.items()}

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.snapshot(), indent=2))
        tmp.replace(path)
