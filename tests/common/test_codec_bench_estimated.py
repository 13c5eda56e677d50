"""Codec bench on the depth the client streams: estimated rows beside the ground-truth ones,
from frames recorded through the real client chain."""

from __future__ import annotations

import json
from pathlib import Path

from common.app import codec_bench


def test_estimated_depth_rows_beside_ground_truth(tmp_path: Path) -> None:
    out = tmp_path / "codec.json"
    assert codec_bench.main(["--quick", "--sizes", "128x96", "--repeats", "1", "--frames",
                             "1", "--json", str(out), "--no-progress"]) == 0
    rows = json.loads(out.read_text())["results"]
    by_depth: dict[str, list[dict[str, object]]] = {}
    for r in rows:
        by_depth.setdefault(str(r["depth"]), []).append(r)
    assert set(by_depth) == {"gt", "estimated"}
    assert len(by_depth["gt"]) == len(by_depth["estimated"])   # every variant on both
    est = by_depth["estimated"]
    assert {r["source"] for r in est} == {"walker-client"}
    for r in est:
        assert r["bytes_depth"] > 0 and r["crop_w"] > 0   # the client streamed a silhouette
        bits = 16 if str(r["codec_depth"]).startswith("q16") else 12
        assert r["depth_max_err_px"] <= 30.0 * (0.5 / ((1 << bits) - 2)) + 1e-5
