"""A real client process whose cameras fail mid-stream (one raises DeviceError, later the
other hangs) streams to a test PULL socket: frames resume after each recovery, the
ClientStats counters say what happened, and the recovery times are measured."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from common.app.launch import free_port, write_run_scene
from common.protocol import wire

pytestmark = pytest.mark.slow

HERE = Path(__file__).parent
FPS = 10.0


def test_client_process_recovers_from_failing_and_hanging_cameras(tmp_path: Path) -> None:
    port = free_port()
    scene = tmp_path / "scene.toml"
    write_run_scene(scene, pairs=1, fps=FPS, size=(96, 80), server_port=port,
                    trigger_port=free_port(), trigger_mode="hardware")
    ctx = zmq.Context.instance()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    pull.bind(f"tcp://127.0.0.1:{port}")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(HERE), os.environ.get("PYTHONPATH", "")])}
    # right raises after 20 frames (~2 s), left hangs after 45 (~4.5 s)
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "faulty_client.py"), "right:raise:20,left:stall:45", "--",
         "--scene", str(scene), "--pair", "front", "--workers", "1"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    frames: list[tuple[float, int]] = []
    last_stats: dict[str, int | float] = {}
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 60:
            if not pull.poll(200):
                if proc.poll() is not None:
                    break
                continue
            msg = wire.parse(pull.recv_multipart())
            if isinstance(msg, wire.FramePacket):
                frames.append((time.monotonic(), msg.trigger_index))
            elif isinstance(msg, wire.ClientStats):
                last_stats = dict(msg.counters)
            if frames and time.monotonic() - frames[0][0] > 9.0:
                break
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        pull.close(0)
    assert proc.returncode == 0, err[-3000:]
    assert frames, err[-3000:]
    ks = [k for _, k in frames]
    gaps = sorted(((b[0] - a[0], a[1], b[1]) for a, b in zip(frames, frames[1:], strict=False)),
                  reverse=True)
    big = [g for g in gaps if g[0] > 0.6]
    # two outages (one per fault), each closed by a restart: detection (1 s stall, an
    # error at once) + 0.5 s backoff + reopen + re-sync, well under 3 s each
    assert len(big) == 2, (gaps[:4], err[-2000:])
    assert all(g < 3.0 for g, _, _ in big), big
    after_last = [k for k in ks if k > max(b for _, _, b in big) - 1]
    assert len(after_last) >= 15, "frames did not resume after the second fault"
    assert ks == sorted(ks)
    c = last_stats
    assert c["camera_errors"] == 1 and c["camera_stalls"] == 1, c
    assert c["camera_restarts"] == 2 and c["cameras_down"] == 0, c
    assert 0 < c["camera_recovery_ms_max"] < 3000, c
    outages = ", ".join(f"{g:.2f} s (frames {a} -> {b})"
                        for g, a, b in sorted(big, key=lambda x: x[1]))
    print(f"\nclient process: {len(frames)} frames; outages {outages}"
          + f"; watchdog recovery last {c['camera_recovery_ms_last']:.0f} ms, "
            f"max {c['camera_recovery_ms_max']:.0f} ms")
