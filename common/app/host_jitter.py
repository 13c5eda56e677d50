"""Host jitter probe: how long this machine keeps a ready process off the CPU.

The end-to-end benchmark runs it beside the system under test. A process that only sleeps
1 ms at a time should wake within a fraction of a millisecond; every wake-up later than
``threshold_ms`` is a *host stall* (a virtual machine whose vCPU was not scheduled, other
load, power management). During a stall every process of the pipeline is frozen too, so
frames in flight then are late whatever the software does: the benchmark reports the stalls
beside its latency figures and the latency of the frames no stall touched.

``relief bench e2e`` starts it as ``python -m common.app.host_jitter --seconds S --json OUT``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class HostJitter:
    """Stalls seen by the probe: (wall-clock end time in s since the epoch, stall ms)."""

    seconds: float
    interval_ms: float
    threshold_ms: float
    wakeups: int
    stalls: list[tuple[float, float]] = field(default_factory=list)

    @property
    def stalled_s(self) -> float:
        return sum(ms for _, ms in self.stalls) / 1e3

    def summary(self) -> dict[str, float | int]:
        ms = [m for _, m in self.stalls]
        return {"host_stalls": len(ms),
                "host_stall_max_ms": max(ms) if ms else 0.0,
                "host_stalled_fraction": self.stalled_s / self.seconds if self.seconds else 0.0}

    def covers(self, start_unix_s: float, end_unix_s: float) -> bool:
        """True when a stall overlaps the interval (both ends in s since the epoch)."""
        return not bool(self.clear_mask(np.array([start_unix_s]), np.array([end_unix_s]))[0])

    def clear_mask(self, start_unix_s: np.ndarray, end_unix_s: np.ndarray) -> np.ndarray:
        """Vectorised ``not covers`` for many intervals."""
        if not self.stalls:
            return np.ones(len(start_unix_s), bool)
        st = np.asarray(self.stalls, np.float64)
        s_end, s_start = st[:, 0], st[:, 0] - st[:, 1] / 1e3
        hit = (s_start[None, :] < np.asarray(end_unix_s)[:, None]) & \
              (s_end[None, :] > np.asarray(start_unix_s)[:, None])
        return ~hit.any(axis=1)


def probe(seconds: float, *, interval_ms: float = 1.0, threshold_ms: float = 10.0
          ) -> HostJitter:
    """Sleep ``interval_ms`` at a time for ``seconds`` and record the late wake-ups."""
    if seconds <= 0 or interval_ms <= 0 or threshold_ms <= 0:
        raise ValueError("seconds, interval_ms and threshold_ms must be positive")
    out = HostJitter(seconds=seconds, interval_ms=interval_ms, threshold_ms=threshold_ms,
                     wakeups=0)
    step = interval_ms / 1e3
    end = time.perf_counter() + seconds
    while True:
        t0 = time.perf_counter()
        if t0 >= end:
            break
        time.sleep(step)
        late_ms = (time.perf_counter() - t0 - step) * 1e3
        out.wakeups += 1
        if late_ms > threshold_ms:
            out.stalls.append((time.time(), late_ms))
    return out


def load(path: Path) -> HostJitter:
    data = json.loads(Path(path).read_text())
    return HostJitter(seconds=data["seconds"], interval_ms=data["interval_ms"],
                      threshold_ms=data["threshold_ms"], wakeups=data["wakeups"],
                      stalls=[(float(t), float(m)) for t, m in data["stalls"]])


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m common.app.host_jitter",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--json", required=True, help="where to write the stalls")
    parser.add_argument("--threshold-ms", type=float, default=10.0)
    args = parser.parse_args(list(argv))
    result = probe(args.seconds, threshold_ms=args.threshold_ms)
    Path(args.json).write_text(json.dumps(asdict(result)))
    print(json.dumps(result.summary()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
