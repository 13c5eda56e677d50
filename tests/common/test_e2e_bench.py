"""e2e bench bookkeeping: host stalls beside the latency, and the scene's catch-up bound."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from common.app.e2e_bench import (
    _host_figures,
    _loss_fields,
    _record,
    meets_target,
    name_latency,
)
from common.app.host_jitter import HostJitter
from common.app.launch import write_run_scene
from common.errors import ConfigError
from common.losses import PLACES, attribute, client_losses, server_losses, total
from common.protocol import wire
from common.protocol.recording import RecordingReader


def test_latency_of_frames_no_stall_touched(tmp_path: Path) -> None:
    t0 = 1000.0
    # ten frames displayed 0.1 s apart with 40 ms latency, one of them (at 0.5 s) 200 ms
    # late because the host stalled from t0 + 0.35 to t0 + 0.45; the frame shown at 0.4 s
    # (captured at 0.36 s) was in flight during the stall too
    latency = [[0.1 * k, 200.0 if k == 5 else 40.0] for k in range(1, 11)]
    timeline = {"front": {"latency": latency, "received": []}}
    probe = tmp_path / "jitter.json"
    probe.write_text(json.dumps(asdict(HostJitter(2.0, 1.0, 10.0, 2000,
                                                  stalls=[(t0 + 0.45, 100.0)]))))
    rec: dict[str, object] = {}
    jitter = _host_figures(rec, {"started_unix_ns": int(t0 * 1e9)}, timeline, probe)
    assert jitter is not None and rec["host_stalls"] == 1
    assert rec["host_stall_max_ms"] == pytest.approx(100.0)
    assert rec["frames_clear_share"] == pytest.approx(0.8)
    assert rec["latency_ms_p95_clear"] == pytest.approx(40.0)
    assert _host_figures({}, {}, timeline, tmp_path / "missing.json") is None


def test_run_scene_carries_catch_up_and_refuses_a_bad_one(tmp_path: Path) -> None:
    scene = write_run_scene(tmp_path / "s.toml", pairs=2, fps=25.0, size=(64, 48),
                            server_port=5999, trigger_port=5998, catch_up_ms=60.0)
    assert scene.server.catch_up_ms == 60.0
    text = (tmp_path / "s.toml").read_text().replace("catch_up_ms = 60.0", "catch_up_ms = -1")
    (tmp_path / "bad.toml").write_text(text)
    from common.scene import load_scene
    with pytest.raises(ConfigError, match="catch_up_ms"):
        load_scene(tmp_path / "bad.toml")


@pytest.mark.parametrize(("rec", "ok"), [
    ({"run": "replay", "drops": 0, "mbit_per_s": 31.0, "latency_ms_p95": 45.0}, True),
    ({"run": "replay", "drops": 1, "mbit_per_s": 31.0, "latency_ms_p95": 45.0}, False),
    ({"run": "replay", "drops": 0, "mbit_per_s": 101.0, "latency_ms_p95": 45.0}, False),
    ({"run": "replay", "drops": 0, "mbit_per_s": 31.0, "latency_ms_p95": 80.5}, False),
    ({"run": "replay", "drops": 0, "mbit_per_s": 31.0, "latency_ms_p95": None}, False),
    ({"run": "live", "drops": 0, "displayed_fps": 25.01, "latency_ms_p95": 60.0}, True),
    # every frame shown, the first-to-last timing a hair under the rate: still all of them
    ({"run": "live", "drops": 0, "displayed_fps": 24.99, "latency_ms_p95": 60.0}, True),
    ({"run": "live", "drops": 0, "displayed_fps": 24.7, "latency_ms_p95": 60.0}, False),
    ({"run": "live", "drops": 2, "displayed_fps": 25.0, "latency_ms_p95": 60.0}, False),
    ({"run": "live", "drops": 0, "displayed_fps": 25.0, "latency_ms_p95": 101.0}, False),
])
def test_each_run_is_judged_against_the_issue_targets(rec: dict[str, object], ok: bool) -> None:
    assert meets_target(rec) is ok


def test_ground_truth_replay_latency_is_named_send_to_display_and_not_judged() -> None:
    rec: dict[str, object] = {"run": "replay_gt", "drops": 0, "mbit_per_s": 30.0,
                              "latency_ms_p50": 20.0, "latency_ms_p95": 30.0,
                              "latency_ms_p99": 35.0}
    name_latency(rec, {"front": "send", "right": "send"})
    assert rec["latency"] == "send -> display"
    assert rec["send_to_display_ms_p95"] == 30.0 and rec["latency_ms_p95"] is None
    assert meets_target(rec) is None
    pipe: dict[str, object] = {"run": "replay", "drops": 0, "mbit_per_s": 30.0,
                               "latency_ms_p95": 70.0}
    name_latency(pipe, {"front": "capture"})
    assert pipe["latency"] == "capture -> display" and pipe["latency_ms_p95"] == 70.0
    assert "send_to_display_ms_p95" not in pipe and meets_target(pipe) is True
    with pytest.raises(RuntimeError, match="different points"):
        name_latency({}, {"front": "capture", "right": "send"})


def test_every_place_counts_and_drops_is_their_sum() -> None:
    at_start = {"dropped_busy": 3, "dropped_stale": 1, "unpaired_left": 2, "send_dropped": 1}
    at_end = {"dropped_busy": 5, "dropped_stale": 1, "unpaired_left": 2, "unpaired_right": 4,
              "dropped_pairs": 1, "errors": 1, "send_dropped": 4}
    client = client_losses(at_end, at_start)
    # camera: 1 pair dropped by the capture queue; pairing: the wider unpaired side grew
    # from 2 to 4 with no camera losing a frame
    assert client == {"camera": 1, "pairing": 2, "gate": 0, "client_busy": 2,
                      "client_stale": 0, "client_error": 1, "send": 3}
    server = server_losses({"losses": {"late": 2, "superseded": 1, "skipped": 0, "other": 1}})
    losses = total(client, server, {"network": 2})
    assert list(losses) == list(PLACES)
    fields = _loss_fields(losses)
    assert fields["drops"] == 3 + 2 + 1 + 3 + 2 + 2 + 1 + 1 == sum(
        fields[f"lost_{p}"] for p in PLACES)
    with pytest.raises(ValueError, match="unknown loss place"):
        total({"gremlins": 1})


def test_frames_a_camera_lost_are_camera_losses_once() -> None:
    # tick 3 dropped by the left camera's queue: the right's frame 3 has no partner
    assert client_losses({"camera_dropped_left": 1, "unpaired_right": 1})["camera"] == 1
    # tick 3 dropped on both sides: nothing unpaired, still one pair lost
    assert client_losses({"camera_dropped_left": 1, "camera_dropped_right": 1})["camera"] == 1
    # left lost tick 3, right lost tick 5: two pairs, each side's frame of the other unpaired
    assert client_losses({"camera_dropped_left": 1, "camera_dropped_right": 1,
                          "unpaired_left": 1, "unpaired_right": 1})["camera"] == 2
    # a take's right frame 5 missing: left frame 5 is unpaired, one pair lost, at the camera
    lost = client_losses({"camera_failed_right": 1, "unpaired_left": 1})
    assert (lost["camera"], lost["pairing"]) == (1, 0)
    # both cameras delivered frame 5 but a time check refused it: a pairing loss
    lost = client_losses({"unpaired_left": 1, "unpaired_right": 1})
    assert (lost["camera"], lost["pairing"]) == (0, 1)
    # the gate held 3 formed pairs back while sync settled
    assert client_losses({"gate_held_back": 3})["gate"] == 3


def test_an_exact_loss_count_is_shared_out_where_the_counters_say() -> None:
    counters = client_losses({"dropped_busy": 6, "dropped_stale": 2})
    assert attribute(8, counters) == {"client_busy": 6, "client_stale": 2}
    # counters that include start-up losses before the run: the exact count wins
    part = attribute(5, counters, {"network": 2})
    assert sum(part.values()) == 5 and part["client_busy"] >= part["client_stale"]
    assert set(part) <= {"client_busy", "client_stale", "network"}
    assert attribute(3, {}) == {"camera": 3}      # nothing named: a capture that never was
    assert attribute(0, counters) == {}


def test_recordings_are_made_by_relief_record_processes_and_kept(tmp_path: Path) -> None:
    """The replay's ground-truth recordings come from ``relief record --depth gt`` run as a
    process per pair (its log kept beside them), and a second call with the same scene,
    frames and depth reuses them (``common.bench.takes``, in the work folder's
    ``recordings/<depth>``)."""
    scene = Path(__file__).resolve().parents[2] / "common" / "scenes" / "four_pairs.toml"
    paths = _record(scene, ["front"], tmp_path, 2, "gt", None)
    assert [p.name for p in paths] == ["front.relrec"]
    assert "recorded 2 ground-truth frames" in (tmp_path / "gt" / "logs" / "front.log"
                                                ).read_text()
    with RecordingReader(paths[0]) as r:
        assert list(r.header.pairs) == ["front"]
        triggers = [m.trigger_index for m in (wire.parse(rec.parts) for rec in r)
                    if isinstance(m, wire.FramePacket)]
    assert triggers == [0, 1]
    stamp = paths[0].stat().st_mtime_ns
    assert _record(scene, ["front"], tmp_path, 2, "gt", None) == paths
    assert paths[0].stat().st_mtime_ns == stamp
