"""End to end with real processes: client -> ZeroMQ -> receiver, replay timing, the demo."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from common.app.launch import free_port, write_run_scene
from common.protocol import wire
from common.synthetic.groundtruth import stereo_sample

pytestmark = pytest.mark.slow


def _relief(*args: str, **kw: object) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "common.app.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)  # type: ignore[call-overload]


def _pull(port: int) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.PULL)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind(f"tcp://127.0.0.1:{port}")
    return sock


def test_client_process_streams_decodable_frames(tmp_path: Path) -> None:
    port = free_port()
    scene_path = tmp_path / "scene.toml"
    scene = write_run_scene(scene_path, pairs=1, fps=10, size=(160, 128), server_port=port,
                            trigger_port=free_port(), trigger_mode="hardware")
    sock = _pull(port)
    proc = _relief("client", "--scene", str(scene_path), "--pair", "front", "--frames", "12",
                   "--synthetic-frames", "4", "--cache-dir", str(tmp_path / "cache"),
                   "--workers", "1")
    frames: list[wire.FramePacket] = []
    others: list[object] = []
    try:
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        deadline = time.monotonic() + 90
        while len(frames) < 5 and time.monotonic() < deadline:
            if poller.poll(500):
                msg = wire.parse(sock.recv_multipart())
                (frames if isinstance(msg, wire.FramePacket) else others).append(msg)
        assert proc.wait(60) == 0, proc.stdout.read().decode() if proc.stdout else ""
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert len(frames) >= 5
    assert any(isinstance(m, wire.ClientHello) for m in others)
    indices = [f.trigger_index for f in frames]
    assert indices == sorted(indices) and len(set(indices)) == len(indices)
    for pkt in frames[:3]:
        assert pkt.pair == "front" and (pkt.width, pkt.height) == (160, 128)
        assert pkt.capture_ns <= pkt.send_ns
        img = pkt.decode()
        # the synthetic camera loops over 4 rendered instants: frame i shows time (i % 4) / fps
        gt = stereo_sample(scene, "front", (pkt.trigger_index % 4) / scene.frames.fps,
                           noise=False)
        inter = (img.mask & gt.silhouette).sum()
        union = (img.mask | gt.silhouette).sum()
        assert inter / union > 0.85   # raw camera -> remap -> matte vs exact rectified render
        core = img.mask & gt.silhouette
        err = np.abs(img.bgr.astype(int) - gt.left.astype(int))[core].mean()
        assert err < 12.0
        valid = np.isfinite(img.height01) & gt.silhouette
        assert valid.sum() > 0.3 * gt.silhouette.sum()
        assert np.median(np.abs(img.height01[valid] - gt.height01[valid])) < 0.05


def test_replay_keeps_the_recorded_timing(tmp_path: Path) -> None:
    scene_path = tmp_path / "scene.toml"
    port = free_port()
    write_run_scene(scene_path, pairs=1, fps=25, size=(96, 96), server_port=port,
                    trigger_port=free_port())
    rec = tmp_path / "front.relrec"
    assert subprocess.run([sys.executable, "-m", "common.app.cli", "record", "--scene",
                           str(scene_path), "--pair", "front", "--out", str(rec), "--frames",
                           "30", "--depth", "gt"], capture_output=True, timeout=120).returncode == 0
    sock = _pull(port)
    proc = _relief("replay", str(rec), "--server", f"tcp://127.0.0.1:{port}")
    arrivals: list[int] = []
    triggers: list[int] = []
    try:
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        deadline = time.monotonic() + 30
        while len(arrivals) < 30 and time.monotonic() < deadline:
            if poller.poll(200):
                msg = wire.parse(sock.recv_multipart())
                arrivals.append(time.monotonic_ns())
                assert isinstance(msg, wire.FramePacket)
                triggers.append(msg.trigger_index)
                # re-stamped: latency is measured from now, not from the recording day
                assert abs(time.time_ns() - msg.send_ns) < 1e9
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert triggers == list(range(30))
    gaps_ms = np.diff(arrivals) / 1e6
    assert abs(np.median(gaps_ms) - 40.0) < 2.0


def test_demo_headless_real_processes(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "demo", "--headless", "--pairs", "2",
         "--frames", "8", "--size", "128x128", "--view-size", "192x160", "--fps", "8",
         "--loop-frames", "4", "--out", str(out), "--timeout", "150"],
        capture_output=True, text=True, timeout=200)
    assert result.returncode == 0, result.stdout + result.stderr
    stats = json.loads((out / "server" / "stats.json").read_text())
    assert stats["frame_sets"] >= 8
    for face in ("front", "right"):
        assert stats["pairs"][face]["displayed"] > 0
    assert len(list((out / "server" / "frames").glob("*.png"))) >= 8
    summary = json.loads((out / "stats.json").read_text())["summary"]
    assert summary["exit_codes"]["server"] == 0


def test_server_window_mode_under_xvfb_shows_replayed_frames(tmp_path: Path) -> None:
    import os
    import shutil
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (apt install xvfb)")
    display = f":{50 + free_port() % 40}"
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "800x600x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        port = free_port()
        scene_path = tmp_path / "scene.toml"
        write_run_scene(scene_path, pairs=1, fps=25, size=(128, 96), server_port=port,
                        trigger_port=free_port(), trigger_mode="hardware")
        rec = tmp_path / "front.relrec"
        subprocess.run([sys.executable, "-m", "common.app.cli", "record", "--scene",
                        str(scene_path), "--pair", "front", "--out", str(rec), "--frames", "10",
                        "--depth", "gt"], check=True, capture_output=True, timeout=120)
        env = dict(os.environ, DISPLAY=display)
        server = _relief("server", "--scene", str(scene_path), "--out", str(tmp_path / "win"),
                         "--duration", "5", "--size", "256x192", "--control", "keyboard",
                         "--no-trigger", env=env)
        time.sleep(2.0)
        replay = _relief("replay", str(rec), "--server", f"tcp://127.0.0.1:{port}", "--loop",
                         "--duration", "2")
        assert replay.wait(30) == 0
        assert server.wait(30) == 0, server.stdout.read().decode() if server.stdout else ""
    finally:
        xvfb.terminate()
        xvfb.wait(5)
    stats = json.loads((tmp_path / "win" / "stats.json").read_text())
    assert stats["pairs"]["front"]["displayed"] > 10
    assert stats["render_fps"] > 5
