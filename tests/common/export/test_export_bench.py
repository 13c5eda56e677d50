"""relief bench export writes the bench JSON contract with a record per format."""

from __future__ import annotations

import json
from pathlib import Path

from common.app.cli import main as relief


def test_bench_export_writes_a_record_per_format(tmp_path: Path) -> None:
    out = tmp_path / "export.json"
    assert relief(["bench", "export", "--frames", "2", "--size", "96x80", "--formats",
                   "ply,mcap", "--cache-dir", str(tmp_path / "cache"), "--json",
                   str(out)]) == 0
    report = json.loads(out.read_text())
    assert {"commit", "machine", "versions", "results"} <= set(report)
    rows = {r["format"]: r for r in report["results"]}
    assert set(rows) == {"ply", "mcap"}
    for r in rows.values():
        assert r["pairs"] == 5 and (r["width"], r["height"]) == (96, 80)
        assert r["frame_sets"] == 2 and r["sets_per_s"] > 0 and r["bytes_per_set"] > 1000
    assert rows["ply"]["points_per_set"] > 100
