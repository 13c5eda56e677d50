"""Host jitter probe: stalls are found, summarised and matched against frame intervals."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.app.host_jitter import HostJitter, load, probe


def test_probe_sees_a_stall_the_process_itself_causes() -> None:
    # a thread that holds the GIL for 60 ms stands in for the host not running the probe
    def hog() -> None:
        time.sleep(0.1)
        end = time.perf_counter() + 0.06
        while time.perf_counter() < end:
            pass
    t = threading.Thread(target=hog)
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.2)   # the hog keeps the GIL for its whole busy loop
    try:
        t.start()
        result = probe(0.4, threshold_ms=30.0)
        t.join()
    finally:
        sys.setswitchinterval(old)
    assert result.wakeups > 50
    assert any(ms > 30.0 for _, ms in result.stalls)
    summary = result.summary()
    assert summary["host_stalls"] == len(result.stalls) >= 1
    assert summary["host_stall_max_ms"] > 30.0
    assert 0 < summary["host_stalled_fraction"] < 1


def test_clear_mask_marks_intervals_that_overlap_a_stall() -> None:
    j = HostJitter(seconds=10, interval_ms=1, threshold_ms=10, wakeups=1000,
                   stalls=[(100.0, 50.0)])   # stalled from 99.95 to 100.0
    starts = np.array([99.90, 99.96, 100.01, 99.0])
    ends = np.array([99.94, 100.05, 100.05, 101.0])
    assert j.clear_mask(starts, ends).tolist() == [True, False, True, False]
    assert j.covers(99.96, 100.05) and not j.covers(100.01, 100.05)
    assert HostJitter(1, 1, 10, 1).clear_mask(starts, ends).all()


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="positive"):
        probe(0.0)


def test_cli_writes_a_json_the_bench_can_load(tmp_path: Path) -> None:
    out = tmp_path / "jitter.json"
    proc = subprocess.run([sys.executable, "-m", "common.app.host_jitter", "--seconds", "0.2",
                           "--json", str(out)], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert "host_stalls" in json.loads(proc.stdout)
    back = load(out)
    assert back.seconds == pytest.approx(0.2) and back.wakeups > 20
