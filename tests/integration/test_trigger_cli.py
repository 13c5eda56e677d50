"""``relief trigger``: the scene's trigger ticks without a renderer, through the real CLI.

A client PC is tested on its own this way: the ticks arrive on a real SUB socket at the
scene's rate with rising frame indices, a real ``relief client`` process processes the
camera pairs they trigger (its frames have nobody to go to and are counted as send drops),
and a trigger port already in use ends in one line naming the key, exit status 2.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from common.app.launch import free_port, write_run_scene
from common.losses import client_losses
from common.protocol import wire

pytestmark = pytest.mark.slow

_BIN = Path(sys.executable).parent / "relief"
RELIEF = [str(_BIN)] if _BIN.exists() else [sys.executable, "-m", "common.app.cli"]


def _scene(tmp_path: Path, fps: float = 10) -> tuple[Path, int]:
    tport = free_port()
    path = tmp_path / "scene.toml"
    write_run_scene(path, pairs=1, fps=fps, size=(64, 64), server_port=free_port(),
                    trigger_port=tport, trigger_mode="software")
    return path, tport


def test_ticks_arrive_at_the_scene_rate(tmp_path: Path) -> None:
    scene, tport = _scene(tmp_path, fps=20)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(f"tcp://127.0.0.1:{tport}")
    proc = subprocess.Popen([*RELIEF, "trigger", "--scene", str(scene), "--duration", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ticks, t_end = [], time.monotonic() + 6
        while time.monotonic() < t_end and len(ticks) < 30:
            if sub.poll(200):
                msg = wire.parse(sub.recv_multipart())
                assert isinstance(msg, wire.TriggerTick)
                ticks.append((time.monotonic(), msg.frame_index))
        _, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
        sub.close()
    assert proc.returncode == 0, err
    assert len(ticks) >= 20, err
    idx = [i for _, i in ticks]
    assert idx == list(range(idx[0], idx[0] + len(idx)))          # consecutive, none lost
    rate = (len(ticks) - 1) / (ticks[-1][0] - ticks[0][0])
    assert 17 < rate < 23                                          # the scene's 20 fps
    assert "published" in err


def test_a_client_keeps_up_with_the_ticks_alone(tmp_path: Path) -> None:
    scene, _ = _scene(tmp_path, fps=10)
    trig = subprocess.Popen([*RELIEF, "trigger", "--scene", str(scene), "--duration", "40"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        stats = tmp_path / "client.json"
        done = subprocess.run([*RELIEF, "client", "--scene", str(scene), "--pair", "front",
                               "--frames", "20", "--stats", str(stats),
                               "--cache-dir", str(tmp_path / "cache")],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        s = json.loads(stats.read_text())
        # the ticks drove both cameras 20 times; a tick that formed no pair is counted as a
        # camera or pairing loss (a fresh cache renders the synthetic cycle first, and the
        # ticks kept meanwhile arrive in a burst that can overflow a camera's hand-over queue)
        assert s["camera_captured"] == 2 * 20, s
        for side in ("left", "right"):
            assert s["sync"][f"{side}_frames"] + s[f"camera_dropped_{side}"] == 20, s
        lost = client_losses(s)
        assert lost["camera"] + lost["pairing"] == 20 - s["sync_pairs"], s
        # measured: 20 pairs formed, 18 processed (the sync gate holds the first ones until
        # sync holds), at a load of 8 on 2 cores with a fresh cache; 2 pairs of margin each
        assert s["sync_pairs"] >= 18 and s["processed"] >= 16, s
        assert s["stereo_row_shift_px"] == 0.0, s                  # an aligned rig
        assert s["processed"] + s["dropped_busy"] + s["dropped_stale"] == s["pairs_in"], s
        assert s["sent"] == 0 and s["send_dropped"] >= s["processed"], s   # nobody to send to
    finally:
        trig.kill()
        trig.communicate(timeout=10)


def test_a_trigger_port_in_use_is_one_line(tmp_path: Path) -> None:
    scene, tport = _scene(tmp_path)
    held = zmq.Context.instance().socket(zmq.PUB)
    held.setsockopt(zmq.LINGER, 0)
    held.bind(f"tcp://127.0.0.1:{tport}")
    try:
        done = subprocess.run([*RELIEF, "trigger", "--scene", str(scene), "--duration", "1"],
                              capture_output=True, text=True, timeout=60)
    finally:
        held.close()
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("relief trigger: error:")]
    assert len(lines) == 1, done.stderr
    assert "server.trigger_address" in lines[0] and f"port {tport}" in lines[0], lines[0]
