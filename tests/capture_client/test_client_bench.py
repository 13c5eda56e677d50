"""``relief bench client``: the record's shape and values at a small size, and the scoring
of what is streamed (decode -> disparity) against ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture_client import bench
from common.app.cli import main as relief_main
from common.protocol import wire
from common.scene import load_scene
from common.synthetic.groundtruth import stereo_sample

SCENE = Path(__file__).resolve().parents[2] / "common" / "scenes" / "one_pair.toml"


def test_record_shape_and_values(tmp_path: Path) -> None:
    out, png = tmp_path / "client.json", tmp_path / "client.png"
    code = relief_main(["bench", "client", "--json", str(out), "--plot", str(png),
                        "--size", "192x160", "--frames", "3", "--repeat", "2",
                        "--no-progress"])
    assert code == 0
    report = json.loads(out.read_text())
    assert {"commit", "machine", "versions", "results"} <= set(report)
    (rec,) = report["results"]
    assert (rec["width"], rec["height"]) == (192, 160)
    assert rec["preset"] == bench.DEFAULT_PRESET and rec["workers"] == 2
    assert rec["frames_timed"] == 6 and rec["frames_lost"] == 0
    assert rec["fps"] > 0 and rec["cpu_ms_per_frame"] > 0
    assert rec["fps_cpu_bound_2cores"] == pytest.approx(2000.0 / rec["cpu_ms_per_frame"])
    for stage in bench.STAGES:
        assert rec[f"ms_{stage}"] > 0, stage
    assert rec["ms_total"] >= rec["ms_stereo"]
    assert 0 < rec["latency_ms_p50"] <= rec["latency_ms_p95"]
    # the walker is an easy scene: what is streamed is mostly right, and it is scored on
    # the decoded packet (quantised depth), close to the disparity before encoding
    assert 0.0 <= rec["bad2"] < 15.0 and rec["bad1"] >= rec["bad2"]
    assert 0.0 <= rec["missing_pct"] <= rec["bad2"]
    assert 0.0 < rec["mae_px"] < 1.0
    assert abs(rec["bad2"] - rec["bad2_pre_encode"]) < 1.0
    assert rec["scored_on"] == "decoded packet"
    assert png.stat().st_size > 1000


def test_streamed_disparity_decodes_what_was_sent() -> None:
    scene = load_scene(SCENE)
    s = stereo_sample(scene, "front", 0.2, size=(192, 160))
    pkt = wire.FramePacket.from_images(
        pair="front", trigger_index=0, capture_ns=0, send_ns=0,
        calibration_id=s.rig.calibration_id, bgr=s.left, mask=s.silhouette,
        height01=s.height01, quality=90)
    disp = bench.streamed_disparity(pkt.serialize(), s.rig)
    truth = bench.Truth(s.disparity_gt, s.valid)
    ok = s.valid & np.isfinite(s.height01) & (s.height01 > 0) & (s.height01 < 1)
    assert ok.sum() > 1000
    # exact depth through the 16-bit codec comes back within a small fraction of a pixel
    assert np.nanmax(np.abs(disp[ok] - s.disparity_gt[ok])) < 0.05
    perfect = bench.score(s.disparity_gt, truth)
    assert perfect["bad2"] == 0.0 and perfect["missing_pct"] == 0.0
    nothing = bench.score(np.full_like(s.disparity_gt, np.nan), truth)
    assert nothing["bad2"] == 100.0 and nothing["missing_pct"] == 100.0
    off = bench.score(s.disparity_gt + 3.0, truth)
    assert off["bad2"] == 100.0 and abs(off["mae_px"] - 3.0) < 1e-4
