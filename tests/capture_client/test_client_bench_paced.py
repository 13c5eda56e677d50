"""``relief bench client``'s client-PC pass: frames handed over at the camera rate, the share
processed and the client's own capture -> send counters of that pass."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from capture_client import bench
from common.app.cli import main as relief_main


@pytest.mark.slow   # the whole client chain warmed up and run (~5 s quiet, ~15 s at load 6)
def test_paced_pass_reports_share_processed_and_capture_to_send(tmp_path: Path) -> None:
    out = tmp_path / "client.json"
    assert relief_main(["bench", "client", "--json", str(out), "--size", "192x160",
                        "--frames", "3", "--repeat", "1", "--no-progress",
                        "--paced-seconds", "1", "--fps", "20"]) == 0
    (rec,) = json.loads(out.read_text())["results"]
    # 20 frames handed over at 20 fps, each ~10 ms of work on two workers: a loaded host may
    # make a worker miss one, never more than a few
    assert rec["paced_fps"] == 20.0 and rec["paced_pairs_in"] == 20
    assert 16 <= rec["paced_processed"] <= 20
    assert rec["pairs_processed_pct"] == 100.0 * rec["paced_processed"] / 20
    p50, p95, top = (rec[f"ms_capture_to_send_{q}"] for q in ("p50", "p95", "max"))
    # from the hand-over to the send: at least part of the chain's own stage time
    assert 0.3 * rec["ms_total"] <= p50 <= p95 <= top
    assert rec["meets_client_pc_target"] == (
        p95 <= bench.TARGET_CAPTURE_TO_SEND_P95_MS
        and rec["pairs_processed_pct"] >= bench.TARGET_PROCESSED_PCT)
