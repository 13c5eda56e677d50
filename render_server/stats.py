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

While the server runs, :class:`LiveStatus` (a thread) rewrites ``stats.json`` every few
seconds (:func:`write_json_atomic`: a kill -9 or an OOM leaves the last complete file, never
a torn one) and logs one line when a pair goes stale, comes back, or has not appeared some
seconds after the start (:class:`PairWatch`, pure, driven by a clock), so a headless server
tells the crew what it sees.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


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
    "receive_display": "frame received -> the first image showing it is finished (the "
                       "render PC's own latency)",
}


#: what happened to a pair's frames, the same word wherever they are counted (PairStats)
FRAME_COUNTS = ("received", "displayed", "before_start", "dropped_late", "dropped_duplicate",
                "dropped_superseded", "dropped_skipped", "stale_swaps")


@dataclass
class PairStats:
    """Counters of one camera pair, with one word for each thing wherever they are kept:
    :class:`ServerStats` (what the server received and what reached the screen, with the
    timings) and the dual buffer (what it took in and where each frame went).

    ``received`` frames that arrived (the server: every message; the buffer: every decoded
    frame put into it); ``displayed`` frames that reached the screen (the buffer: went into
    a front that was not skipped, so the last fronts at a stop count too); ``before_start``
    frames that came before the start gate opened (not a loss); ``dropped_late`` (at or
    below the front's trigger index; the server counts a duplicate here too),
    ``dropped_duplicate`` (a second frame for an open index: the buffer's alone),
    ``dropped_superseded`` (its set overtaken by a newer complete one), ``dropped_skipped``
    (in a front the renderer skipped to catch up); ``stale_swaps`` swaps where the pair kept
    an older frame. The rest only the server fills."""

    received: int = 0
    displayed: int = 0
    before_start: int = 0
    dropped_late: int = 0
    dropped_duplicate: int = 0
    dropped_superseded: int = 0
    dropped_skipped: int = 0
    stale_swaps: int = 0
    decoded: int = 0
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

    def counts(self) -> dict[str, int]:
        """The frame counters (``FRAME_COUNTS``) by name."""
        return {name: int(getattr(self, name)) for name in FRAME_COUNTS}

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
        #: thread CPU seconds by part of the server (see ``cpu``)
        self.cpu_s: Counter[str] = Counter()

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

    def cpu(self, part: str, seconds: float) -> None:
        """Thread CPU time spent in ``part`` of the server ('decode', 'deliver': the ingest's
        workers, see ``render_server.ingest``)."""
        with self._lock:
            self.cpu_s[part] += seconds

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
            cpu = dict(self.cpu_s)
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
            "cpu_s": cpu,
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

    def presence(self) -> dict[str, int | None]:
        """Per pair, when its last frame was received (wall-clock ns; None: never)."""
        with self._lock:
            return {name: s.last_receive_ns for name, s in self.pairs.items()}

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, self.snapshot())


def write_json_atomic(path: Path, data: Any, *, indent: int | None = 2) -> None:
    """``path`` replaced in one step (a temporary file beside it, then ``os.replace``): a
    reader, or a process killed mid-write, sees the old file or the new one, never half."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(json.dumps(data, indent=indent, default=str))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@dataclass(frozen=True)
class LiveStatusConfig:
    """How often ``stats.json`` is rewritten, when a pair counts as stale (no frame for
    ``stale_s``) and when one that never sent a frame is reported (``absent_s`` after the
    start)."""

    every_s: float = 2.0
    stale_s: float = 2.0
    absent_s: float = 10.0


class PairWatch:
    """Which pairs deliver: one line per change, from receive times and a clock (seconds).

    ``check(now_s, last_s, hello)`` takes each pair's last receive time (None: never) and
    the pairs whose client said hello, and returns (level, line) for every change since the
    last call: a pair stale after ``stale_s`` without a frame, back when frames return, and
    once, ``absent_s`` after ``start_s``, each pair that has not delivered a frame yet, or,
    when every pair delivers but no frame set was displayed (``sets_displayed`` 0), that."""

    def __init__(self, pairs: Iterable[str], config: LiveStatusConfig, start_s: float) -> None:
        self.config = config
        self.start_s = start_s
        self.pairs = list(pairs)
        self.stale: dict[str, float] = {}       # pair -> since when (its last frame)
        self._absent_told = False

    def check(self, now_s: float, last_s: dict[str, float | None], hello: set[str],
              sets_displayed: int | None = None) -> list[tuple[int, str]]:
        lines: list[tuple[int, str]] = []
        cfg = self.config
        for pair in self.pairs:
            last = last_s.get(pair)
            if last is None:
                continue
            since = self.stale.get(pair)
            if since is None and now_s - last > cfg.stale_s:
                self.stale[pair] = last
                lines.append((logging.WARNING,
                              f"pair '{pair}' stale: no frame for {now_s - last:.1f} s (its last "
                              f"frame stays on screen; is its client or network down?)"))
            elif since is not None and last > since:
                del self.stale[pair]
                lines.append((logging.INFO, f"pair '{pair}' back after {last - since:.1f} s "
                                            f"without frames"))
        if not self._absent_told and now_s - self.start_s >= cfg.absent_s:
            self._absent_told = True
            for pair in self.pairs:
                if last_s.get(pair) is not None:
                    continue
                if pair in hello:
                    why = "its client said hello but no frame came (its cameras or trigger?)"
                else:
                    why = f"no hello and no frame from its client (is relief-client@{pair} " \
                          f"running, and can it reach this server?)"
                lines.append((logging.WARNING, f"pair '{pair}' has not appeared "
                                               f"{cfg.absent_s:.0f} s after start: {why}"))
            if not lines and sets_displayed == 0:
                lines.append((logging.WARNING, f"every pair delivers, but no frame set was "
                                               f"displayed {cfg.absent_s:.0f} s after start: "
                                               f"their trigger indices do not meet (check the "
                                               f"scene's [trigger] mode)"))
        return lines


class LiveStatus:
    """A thread that, while the server runs, logs :class:`PairWatch` lines and rewrites
    ``out/stats.json`` every ``every_s`` (``snapshot()`` builds it); start/stop pair. A
    failing rewrite (disk full) is logged once and retried; the final write at exit is the
    caller's and raises as before."""

    def __init__(self, stats: ServerStats, config: LiveStatusConfig, *,
                 snapshot: Callable[[], dict[str, Any]] | None = None, out: Path | None = None,
                 hello: Callable[[], set[str]] = set, poll_s: float = 0.25) -> None:
        self.stats = stats
        self.config = config
        self.snapshot = snapshot
        self.out = out
        self.hello = hello
        self.poll_s = poll_s
        self.writes = 0
        self.watch = PairWatch(stats.pairs, config, time.time())
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._write_failed = False

    def start(self) -> None:
        if self._thread is not None:
            return
        self.watch.start_s = time.time()
        self._thread = threading.Thread(target=self._run, name="live-status", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(10)

    def _run(self) -> None:
        next_write = time.monotonic() + self.config.every_s
        while not self._stop.wait(self.poll_s):
            try:
                self.step()
                if self.out is not None and self.snapshot is not None \
                        and time.monotonic() >= next_write:
                    next_write = time.monotonic() + self.config.every_s
                    self.write()
            except Exception:   # the status must never take the server down
                log.exception("live status failed")

    def step(self, now_s: float | None = None) -> None:
        """Log what changed (one PairWatch check)."""
        now = time.time() if now_s is None else now_s
        last = {k: (v / 1e9 if v is not None else None)
                for k, v in self.stats.presence().items()}
        sets = self.stats.frame_sets_displayed
        for level, line in self.watch.check(now, last, self.hello(), sets):
            log.log(level, "%s", line)

    def write(self) -> None:
        assert self.out is not None and self.snapshot is not None
        try:
            write_json_atomic(self.out / "stats.json", self.snapshot())
        except OSError as exc:
            if not self._write_failed:
                log.warning("cannot rewrite %s: %s (retrying; the server goes on)",
                            self.out / "stats.json", exc.strerror)
            self._write_failed = True
            return
        self._write_failed = False
        self.writes += 1
