"""Server statistics: per-pair counters and latency, written to ``stats.json``.

Every frame the ingest sees is counted once: received, rejected (with the reason), and
then either displayed or dropped where it was lost — ``late`` (out of order, or behind the
front), ``superseded`` (queued behind a slow decode, or its set overtaken), ``skipped`` (in a
front the renderer skipped to catch up) — with ``drops`` their sum. Two kinds of frame are
neither: ``before_start`` (they arrived before every pair had delivered, see the dual
buffer's start gate; the run starts when the whole object can be shown) and ``after_end``
(still on their way to the screen when the server stopped). Latency is capture -> display on
the wall clock (both ends stamp ``time.time_ns()``, so on one host or NTP/PTP-synced hosts
it is honest), from the capture instant the packet states: a ground-truth recording states
its send instant, and whoever replays one reports the figure as send -> display. The HUD
and the benchmarks read the same object.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from itertools import islice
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


STAGES = {
    "decode": "frame received -> decoded and turned into a relief face",
    "assemble": "capture -> its frame set complete in the dual buffer (network, decode, "
                "waiting for the slowest pair)",
    "queue": "frame set complete -> the render loop takes it",
    "render": "render loop takes the set -> its image is finished",
}


@dataclass
class PairStats:
    """Counters of one camera pair as the server saw it."""

    received: int = 0
    decoded: int = 0
    displayed: int = 0
    dropped_late: int = 0
    dropped_superseded: int = 0
    dropped_skipped: int = 0
    before_start: int = 0
    stale_swaps: int = 0
    bytes: int = 0
    last_trigger: int | None = None
    last_displayed_trigger: int | None = None
    run_first_trigger: int | None = None   # the run's first trigger index (start gate)
    run_received: int = 0                  # frames received with an index in the run
    run_last_trigger: int | None = None
    recent_triggers: deque[int] = field(default_factory=lambda: deque(maxlen=512))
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


#: where the server loses a received frame (``dropped_<key>`` per pair, summed in ``drops``)
SERVER_LOSSES = ("late", "superseded", "skipped", "other")


def _pair_losses(s: PairStats) -> dict[str, int]:
    """One pair's received frames split into displayed, lost (by place) and outside the run.

    What no counter names is either still on its way at the end (frames whose trigger index
    is past the last one displayed: ``after_end``) or ``dropped_other`` (e.g. undecodable),
    so ``received == before_start + after_end + displayed + drops`` holds exactly."""
    named = s.before_start + s.displayed + s.dropped_late + s.dropped_superseded \
        + s.dropped_skipped
    rest = max(0, s.received - named)
    last = s.last_displayed_trigger
    tail = sum(1 for t in s.recent_triggers if last is None or t > last)
    after_end = min(rest, tail)
    other = rest - after_end
    if s.run_first_trigger is None or s.run_last_trigger is None:
        gaps = 0
    else:   # indices of the run that never arrived: lost upstream (camera ... network)
        gaps = max(0, s.run_last_trigger - s.run_first_trigger + 1 - s.run_received)
    return {"before_start": s.before_start, "after_end": after_end, "upstream_gaps": gaps,
            "dropped_late": s.dropped_late, "dropped_superseded": s.dropped_superseded,
            "dropped_skipped": s.dropped_skipped, "dropped_other": other,
            "drops": s.dropped_late + s.dropped_superseded + s.dropped_skipped + other,
            "not_displayed": max(0, s.received - s.displayed)}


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
        # latency breakdown: named stages of a frame's way to the screen (see STAGES)
        self.stages_ns: dict[str, deque[int]] = {k: deque(maxlen=20000) for k in STAGES}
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
            s.recent_triggers.append(trigger)
            if s.run_first_trigger is not None and trigger >= s.run_first_trigger:
                s.run_received += 1
                s.run_last_trigger = max(s.run_last_trigger or trigger, trigger)
            s.last_receive_ns = now
            if s.first_receive_ns is None:
                s.first_receive_ns = now
            s.transit_ns.append(now - send_ns)
            s.timeline.append(((now - self.started_ns) / 1e9, nbytes * 8 / 1e6, trigger))

    def run_started(self, first_trigger: int) -> None:
        """The run begins at ``first_trigger`` (the start gate opened): from here on every
        trigger index a pair's frames skip is a frame lost before the server (see
        ``upstream_gaps``)."""
        with self._lock:
            for s in self.pairs.values():
                s.run_first_trigger = first_trigger
                mine = [t for t in s.recent_triggers if t >= first_trigger]
                s.run_received = len(mine)
                s.run_last_trigger = max(mine) if mine else None

    def decoded(self, pair: str) -> None:
        with self._lock:
            self._pair(pair).decoded += 1

    def reject(self, reason: str, peer: str = "?") -> None:
        with self._lock:
            self.rejects[reason] += 1
            self.rejects_by_peer[peer] += 1

    def dropped(self, pair: str, why: str) -> None:
        """A frame of ``pair`` that will not be shown: ``late`` / ``duplicate``,
        ``superseded``, ``skipped``, or ``before_start`` (not a loss, see the module doc)."""
        with self._lock:
            s = self._pair(pair)
            if why in ("late", "duplicate"):
                s.dropped_late += 1
            elif why == "superseded":
                s.dropped_superseded += 1
            elif why == "skipped":
                s.dropped_skipped += 1
            elif why == "before_start":
                s.before_start += 1
            else:
                raise ValueError(f"unknown drop reason '{why}'")

    def displayed(self, pair: str, capture_ns: int, display_ns: int, stale: bool,
                  trigger_index: int | None = None) -> None:
        with self._lock:
            s = self._pair(pair)
            if stale:
                s.stale_swaps += 1
                return
            s.displayed += 1
            if trigger_index is not None:
                s.last_displayed_trigger = trigger_index
            s.latency_ns.append(display_ns - capture_ns)
            s.latency_timeline.append(((display_ns - self.started_ns) / 1e9,
                                       (display_ns - capture_ns) / 1e6))

    def reject_count(self) -> int:
        with self._lock:
            return sum(self.rejects.values())

    def stage(self, name: str, ns: int) -> None:
        """One sample of a latency stage (a key of ``STAGES``)."""
        with self._lock:
            self.stages_ns[name].append(ns)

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
        """Everything, with percentiles. The samples are copied under the lock and the
        percentiles computed outside it, so ingest threads never wait on the statistics."""
        fps = self.render_fps()
        with self._lock:
            counters = {name: {**_pair_losses(s), "received": s.received,
                               "decoded": s.decoded, "displayed": s.displayed,
                               "stale_swaps": s.stale_swaps, "bytes": s.bytes, "fps": s.fps(),
                               "last_trigger": s.last_trigger}
                        for name, s in self.pairs.items()}
            latency = {name: list(s.latency_ns) for name, s in self.pairs.items()}
            transit = {name: list(s.transit_ns) for name, s in self.pairs.items()}
            stages = {k: list(v) for k, v in self.stages_ns.items()}
            render_ms = list(self.render_ms)
            rejects, by_peer = dict(self.rejects), dict(self.rejects_by_peer)
            rendered, sets = self.frames_rendered, self.frame_sets_displayed
        pairs = {name: {**c, "latency_ms": percentiles_ms(latency[name]),
                        "transit_ms": percentiles_ms(transit[name])}
                 for name, c in counters.items()}
        def total(key: str) -> int:
            return sum(int(c[key]) for c in counters.values())
        return {
            "frames_received": total("received"),
            "frames_displayed": total("displayed"),
            # every received frame of the run that never reached the screen, by where it was
            # lost (see _pair_losses); before_start / after_end frames are outside the run
            "drops": total("drops"),
            "losses": {k: total(f"dropped_{k}") for k in SERVER_LOSSES},
            "dropped_late": total("dropped_late"),
            "dropped_superseded": total("dropped_superseded"),
            "frames_before_start": total("before_start"),
            # trigger indices of the run no frame arrived for: lost before the server (the
            # clients' and network's counters say where; see common.losses)
            "upstream_gaps": total("upstream_gaps"),
            "frames_after_end": total("after_end"),
            "rejects": sum(rejects.values()),
            "reject_reasons": rejects,
            "rejects_by_peer": by_peer,
            "frames_rendered": rendered,
            "frame_sets_displayed": sets,
            "render_fps": fps,
            "started_unix_ns": self.started_ns,   # timelines count seconds from here
            "render_ms": percentiles_ms([int(v * 1e6) for v in render_ms]),
            "latency_ms": percentiles_ms([v for lat in latency.values() for v in lat]),
            "stage_ms": {k: percentiles_ms(v) for k, v in stages.items()},
            "pairs": pairs,
        }

    def recent(self, samples: int = 50) -> dict[str, dict[str, Any]]:
        """What the HUD shows, cheap enough for every display frame: per pair the median
        latency (ms) of the last ``samples`` displayed frames and the drop count."""
        with self._lock:
            tails = {name: (list(islice(reversed(s.latency_ns), samples)),
                            s.dropped_late + s.dropped_superseded + s.dropped_skipped)
                     for name, s in self.pairs.items()}
        return {name: {"latency_ms": float(np.median(lat)) / 1e6 if lat else None,
                       "drops": drops} for name, (lat, drops) in tails.items()}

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
