"""Stall injector: a real child process is frozen for the stall and continues after it."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from common.app.stall_injector import StallInjector, StallPlan

# prints the monotonic time every 5 ms: a frozen process leaves a gap in what it printed
TICKER = ("import sys, time\n"
          "while True:\n"
          "    print(time.monotonic(), flush=True)\n"
          "    time.sleep(0.005)\n")


def test_a_frozen_process_makes_no_progress_for_the_stall_and_resumes() -> None:
    proc = subprocess.Popen([sys.executable, "-c", TICKER], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        proc.stdout.readline()
        time.sleep(0.05)                   # it prints for a while first
        inj = StallInjector(StallPlan(stall_ms=200, every_s=60), lambda: [proc.pid])
        t0 = time.monotonic()
        inj.freeze(200)
        assert time.monotonic() - t0 >= 0.2
        stamps = []
        while not stamps or stamps[-1] < t0 + 0.25:
            stamps.append(float(proc.stdout.readline()))
        before = [t for t in stamps if t < t0]
        after = [t for t in stamps if t >= t0]
        assert before and after
        assert after[0] - t0 >= 0.18, after[:3]   # nothing ran while it was stopped
        assert proc.poll() is None         # ... and it runs again
        assert len(inj.stalls) == 1 and inj.stalls[0][1] >= 200
        assert inj.summary()["injected_stalls"] == 1
    finally:
        proc.kill()
        proc.wait()


def test_an_exited_process_is_skipped() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    inj = StallInjector(StallPlan(stall_ms=10, every_s=1), lambda: [proc.pid])
    inj.freeze(10)
    assert len(inj.stalls) == 1


def test_the_schedule_runs_in_a_thread_and_stops() -> None:
    seen: list[float] = []
    inj = StallInjector(StallPlan(stall_ms=5, every_s=0.02, seed=3),
                        lambda: seen.append(time.monotonic()) or [])
    with inj:
        time.sleep(0.4)
    n = len(inj.stalls)
    assert n >= 5 and len(seen) == n
    time.sleep(0.1)
    assert len(inj.stalls) == n


@pytest.mark.parametrize(("ms", "every"), [(0, 1.0), (10, 0), (1000, 0.5)])
def test_plans_that_cannot_run_are_refused(ms: float, every: float) -> None:
    with pytest.raises(ValueError, match="stall"):
        StallPlan(stall_ms=ms, every_s=every)
