"""Replay timing and latency naming: pipeline recordings keep each frame's capture -> send
interval and are replayed in trigger step; ground-truth recordings are named send -> display;
frames missing from a recording are counted as recorded gaps."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
import zmq

from capture_client.recording import record_ground_truth
from capture_client.replay import Replayer, load_track
from common.app.launch import free_port, write_run_scene
from common.errors import ConfigError
from common.protocol import wire
from common.protocol.recording import RecordingWriter

PERIOD_NS = 40_000_000


def _packet(pair: str, k: int, interval_ms: float, t0_ns: int = 10**18) -> wire.FramePacket:
    img = np.full((16, 16, 3), 100, np.uint8)
    capture = t0_ns + k * PERIOD_NS
    return wire.FramePacket.from_images(
        pair=pair, trigger_index=k, capture_ns=capture, send_ns=capture + int(interval_ms * 1e6),
        calibration_id="c", bgr=img, mask=np.ones((16, 16), bool),
        height01=np.full((16, 16), 0.5, np.float32))


def _pipeline_recording(path: Path, pair: str, frames: dict[int, float]) -> Path:
    """A recording as the client writes it: records stamped when sent, no fps in the header,
    the client's counters appended last."""
    with RecordingWriter(path, pairs=[pair]) as w:
        for k, interval_ms in frames.items():
            pkt = _packet(pair, k, interval_ms)
            w.write(pkt.serialize(), timestamp_ns=pkt.send_ns)
        w.write(wire.ClientStats(pair=pair, sent_ns=0,
                                 counters={"pairs_in": 6, "dropped_busy": 1}).serialize())
    return path


def test_pipeline_recording_keeps_its_intervals_and_names_capture(tmp_path: Path) -> None:
    track = load_track(_pipeline_recording(tmp_path / "f.relrec", "front",
                                           {0: 90.0, 1: 120.0, 2: 80.0, 4: 100.0}))
    assert track.latency_from == "capture"
    assert track.period_ns == PERIOD_NS          # from the capture instants
    assert track.client_counters == {"pairs_in": 6, "dropped_busy": 1}
    rep = Replayer([track], "tcp://127.0.0.1:1")
    plans, span, pass_ns = rep.schedule()
    dues = [d for d, i in plans[0] if track.entries[i].trigger is not None]
    # captured on its tick, sent its recorded interval later; frame 2 overtakes frame 1
    assert dues == [90_000_000, 2 * PERIOD_NS + 80_000_000, PERIOD_NS + 120_000_000,
                    4 * PERIOD_NS + 100_000_000]
    assert (span, pass_ns) == (5, 5 * PERIOD_NS)
    # the stats record goes right after the frame before it
    assert plans[0][-1] == (4 * PERIOD_NS + 100_000_000, len(track.entries) - 1)


def test_ground_truth_recording_is_named_send_to_display(tmp_path: Path) -> None:
    scene = write_run_scene(tmp_path / "s.toml", pairs=1, fps=25, size=(48, 48),
                            server_port=free_port(), trigger_port=free_port())
    path = tmp_path / "gt.relrec"
    record_ground_truth(scene, "front", path, 3, progress=False)
    track = load_track(path)
    assert track.latency_from == "send" and track.period_ns == PERIOD_NS
    assert track.client_counters is None


def test_replay_restamps_capture_by_the_interval_and_counts_gaps(tmp_path: Path) -> None:
    front = load_track(_pipeline_recording(tmp_path / "f.relrec", "front",
                                           {0: 60.0, 1: 60.0, 2: 60.0, 3: 60.0}))
    right = load_track(_pipeline_recording(tmp_path / "r.relrec", "right",
                                           {0: 30.0, 2: 30.0, 3: 30.0}))
    port = free_port()
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.PULL)
    sock.bind(f"tcp://127.0.0.1:{port}")
    try:
        rep = Replayer([front, right], f"tcp://127.0.0.1:{port}", context=ctx)
        stats = asyncio.run(rep.run())
        got = []
        while sock.poll(500):
            msg = wire.parse(sock.recv_multipart())
            if isinstance(msg, wire.FramePacket):
                got.append((msg.pair, msg.trigger_index, msg.send_ns - msg.capture_ns))
    finally:
        sock.close(linger=0)
    assert sorted(got) == [("front", k, 60_000_000) for k in range(4)] + \
        [("right", k, 30_000_000) for k in (0, 2, 3)]
    assert stats.recorded_gaps == {"front": 0, "right": 1}
    assert stats.latency_from == {"front": "capture", "right": "capture"}
    assert stats.as_dict()["frames_sent"] == 7 + 2   # and the two stats records


def test_recordings_of_different_rates_are_refused(tmp_path: Path) -> None:
    scene = write_run_scene(tmp_path / "s.toml", pairs=2, fps=10, size=(48, 48),
                            server_port=free_port(), trigger_port=free_port())
    record_ground_truth(scene, "front", tmp_path / "gt.relrec", 2, progress=False)
    other = load_track(_pipeline_recording(tmp_path / "r.relrec", "right", {0: 1.0, 1: 1.0}))
    with pytest.raises(ConfigError, match="different frame rates"):
        Replayer([load_track(tmp_path / "gt.relrec"), other], "tcp://127.0.0.1:1")
