"""The soak script, short (~20 s): 5 replayed pairs at 25 fps stay flat (memory, latency)."""

from __future__ import annotations

from pathlib import Path

import pytest
from soak import run_soak

pytestmark = pytest.mark.slow


def test_short_soak_is_flat(tmp_path: Path) -> None:
    # the CI box is shared: allow 60 ms of p95 noise; a growing queue at 125 frames/s would
    # add hundreds of ms within 18 s
    r = run_soak(tmp_path / "soak", duration_s=18.0, size=(96, 80), clip_frames=10,
                 latency_slack_ms=60.0)
    assert r["exit_codes"]["server"] == 0
    assert r["frames_displayed"] > 0.5 * 18 * 25 * 5, r["per_pair"]
    assert r["server_rss_mib"]["growth_last_vs_middle"] <= 20.0, r["server_rss_mib"]
    assert r["latency_ms_p95"]["last_third"] <= r["latency_ms_p95"]["first_third"] + 60.0
    assert max(r["buffer_backlog_at_end"].values()) <= 2, r["buffer_backlog_at_end"]
    assert r["flat"]
    print(f"\nsoak: RSS {r['server_rss_mib']}, latency p95 {r['latency_ms_p95']}, "
          f"displayed {r['frames_displayed']} / received {r['frames_received']}, "
          f"drops {r['drops']}")
