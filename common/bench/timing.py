"""How the benches time: the wall clock of a call (warm-up, median and spread of runs) and
CPU time, of this process, of another process and of the whole host.

On a shared 2-core host the wall clock says as much about the neighbours as about the code
timed; the CPU time a process spent says least about them, so the benches report both
(DESIGN.md "How we measure": warm-up, then the median of several runs).
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def time_call(fn: Callable[[], Any], *, repeats: int = 5, warmup: int = 1) -> tuple[float, float]:
    """Median and spread (max - min) in ms of ``fn()`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    samples.sort()
    return samples[len(samples) // 2], samples[-1] - samples[0]


def cpu_samples_ms(fn: Callable[[], Any], *, repeats: int, warmup: int = 0) -> list[float]:
    """This process's CPU time (ms, every thread) of each of ``repeats`` calls of ``fn()``
    after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        samples.append((time.process_time() - c0) * 1e3)
    return samples


def process_cpu_s(*, children: bool = False) -> float:
    """CPU seconds this process has used so far (every thread), with ``children`` those of
    its waited-for child processes (e.g. ffmpeg) added."""
    cpu = time.process_time()
    if children:
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu += kids.ru_utime + kids.ru_stime
    return cpu


def pid_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (its threads included)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def host_busy_s() -> float:
    """CPU seconds every core of the host has been busy (all processes, /proc/stat)."""
    vals = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = vals[3] + vals[4]
    return (sum(vals[:8]) - idle) / os.sysconf("SC_CLK_TCK")
