"""Host-stall injector: freezes a group of processes together, the way a VM's host does.

The 2-core virtual machine the benchmarks run on freezes every process of the guest at
once, tens of times a minute and for up to ~200 ms (``common.app.host_jitter`` measures it),
but how often depends on the hour. ``StallInjector`` makes that case reproducible: on a
seeded schedule (exponential gaps of mean ``every_s``) it sends SIGSTOP to every process of
a run, sleeps ``stall_ms`` and sends SIGCONT, from a thread of the process that launched
them. Frames in flight wait exactly as they would in a host stall, so the e2e bench can
show what stalls of a known size cost (``relief bench e2e --inject-stall-ms 100
--inject-every-s 2``). POSIX only; a process that already exited is skipped.
"""

from __future__ import annotations

import os
import random
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field


@dataclass(frozen=True)
class StallPlan:
    """Stalls of ``stall_ms`` at exponential gaps of mean ``every_s``, seeded."""

    stall_ms: float
    every_s: float
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.stall_ms > 0 and self.every_s > 0):
            raise ValueError(f"stall plan needs stall_ms > 0 and every_s > 0, got "
                             f"{self.stall_ms} ms every {self.every_s} s")
        if self.stall_ms / 1e3 >= self.every_s:
            raise ValueError(f"stalls of {self.stall_ms} ms every {self.every_s} s would "
                             f"freeze the run for good: make them shorter or rarer")


@dataclass
class StallInjector:
    """Runs ``plan`` against the pids ``pids()`` returns (asked before every stall)."""

    plan: StallPlan
    pids: Callable[[], Sequence[int]]
    #: (wall-clock s at the end of the stall, stall ms) of every stall injected
    stalls: list[tuple[float, float]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="stall-injector",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None

    def __enter__(self) -> StallInjector:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        rng = random.Random(self.plan.seed)
        while not self._stop.wait(rng.expovariate(1.0 / self.plan.every_s)):
            self.freeze(self.plan.stall_ms)

    def freeze(self, ms: float) -> None:
        """One stall now: every live pid stopped for ``ms``, then continued (always)."""
        stopped: list[int] = []
        t0 = time.monotonic()
        try:
            for pid in self.pids():
                try:
                    os.kill(pid, signal.SIGSTOP)
                    stopped.append(pid)
                except ProcessLookupError:
                    continue
            time.sleep(max(0.0, ms / 1e3 - (time.monotonic() - t0)))
        finally:
            for pid in stopped:
                try:
                    os.kill(pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
        self.stalls.append((time.time(), (time.monotonic() - t0) * 1e3))

    def summary(self) -> dict[str, float | int]:
        return {"injected_stalls": len(self.stalls),
                "injected_stall_ms": self.plan.stall_ms,
                "injected_every_s": self.plan.every_s,
                "injected_stalled_s": sum(ms for _, ms in self.stalls) / 1e3}
