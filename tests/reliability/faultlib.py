"""Helpers of the real-process reliability tests and the soak script: start a headless
server and synthetic clients as real ``relief`` processes, flood a port with garbage, read
the server's ``stats.json`` / ``timeline.json`` and sample a process's memory."""

from __future__ import annotations

import json
import os
import random
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq
from numpy.typing import NDArray

from capture_client.sources.base import SourceConfig, ThreadedFrameSource
from common.app.launch import ProcessGroup, free_port, write_run_scene
from common.errors import DeviceError


@dataclass
class Rig:
    """One test studio: a scene file, its ports and the processes started for it."""

    root: Path
    scene: Path
    port: int
    trigger_port: int
    group: ProcessGroup

    @classmethod
    def make(cls, root: Path, *, pairs: int, fps: float = 10.0, size: tuple[int, int] = (96, 80),
             trigger_mode: str = "software", extra_server: str = "") -> Rig:
        port, tport = free_port(), free_port()
        scene = root / "scene.toml"
        write_run_scene(scene, pairs=pairs, fps=fps, size=size, server_port=port,
                        trigger_port=tport, trigger_mode=trigger_mode)
        if extra_server:
            text = scene.read_text().replace("[server]\n", "[server]\n" + extra_server + "\n")
            scene.write_text(text)
        return cls(root, scene, port, tport, ProcessGroup(root / "logs"))

    def server(self, name: str, out: Path, *, duration_s: float = 120.0,
               view: str = "96x80") -> None:
        self.group.start(name, "server", "--scene", str(self.scene), "--headless", "--out",
                         str(out), "--duration", str(duration_s), "--size", view, "--no-video",
                         "--save-every", "1000000", "--display-fps", "25")
        wait_for_log(self.group, name, "server listening", 60)

    def client(self, name: str, face: str, *, frames: int | None = None,
               env: dict[str, str] | None = None) -> None:
        args = ["client", "--scene", str(self.scene), "--pair", face, "--synthetic-frames", "4",
                "--cache-dir", str(self.root.parent / "synth-cache"), "--workers", "1"]
        if frames is not None:
            args += ["--frames", str(frames)]
        self.group.start(name, *args, env=env)

    def kill(self, name: str) -> None:
        proc = self.group.procs[name]
        proc.kill()
        proc.wait(10)


def wait_for_log(group: ProcessGroup, name: str, text: str, timeout_s: float) -> float:
    """Seconds until ``text`` appears in process ``name``'s log (AssertionError on timeout)."""
    t0 = time.monotonic()
    path = group.log_dir / f"{name}.log"
    while time.monotonic() - t0 < timeout_s:
        if path.exists() and text in path.read_text(errors="replace"):
            return time.monotonic() - t0
        if group.procs[name].poll() is not None:
            # it may have written the line just before it ended: one last look
            if path.exists() and text in path.read_text(errors="replace"):
                return time.monotonic() - t0
            break
        time.sleep(0.05)
    raise AssertionError(f"'{text}' not in {name}'s log after {time.monotonic() - t0:.1f} s:\n"
                         + group.tail(name, 40))


def read_stats(out: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    stats = json.loads((out / "stats.json").read_text())
    timeline = json.loads((out / "timeline.json").read_text())
    return stats, timeline


def flood(port: int, *, messages: int = 400, raw_connections: int = 20, seed: int = 0
          ) -> dict[str, int]:
    """Garbage on the server's port: random multipart messages over a real ZeroMQ PUSH
    (bytes, msgpack with wrong versions / fields, oversized headers) and raw TCP connections
    that write random bytes instead of a ZMTP greeting. Returns what was sent."""
    rng = random.Random(seed)
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.PUSH)
    sock.setsockopt(zmq.LINGER, 2000)
    sock.setsockopt(zmq.SNDHWM, messages + 10)
    sock.connect(f"tcp://127.0.0.1:{port}")
    sent = 0
    for i in range(messages):
        kind = i % 4
        if kind == 0:
            parts = [rng.randbytes(rng.randint(0, 300)) for _ in range(rng.randint(1, 6))]
        elif kind == 1:
            parts = [msgpack.packb({"v": [rng.randint(0, 9), 0], "type": "frame",
                                    "pair": "front"})]
        elif kind == 2:
            parts = [msgpack.packb({"v": [1, 0], "type": rng.choice(["frame", "hello", "x"]),
                                    "pair": rng.choice(["front", "../etc", "top"]),
                                    "width": rng.randint(-5, 10**9)}), b"RP" + rng.randbytes(40),
                     b"", rng.randbytes(10)]
        else:
            parts = [b"\xdf" + rng.randbytes(5000)]
        sock.send_multipart(parts)
        sent += 1
    time.sleep(0.3)
    sock.close()
    raw = 0
    for _ in range(raw_connections):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0) as s:
                s.sendall(rng.randbytes(rng.randint(1, 2048)))
                raw += 1
                time.sleep(0.01)
        except OSError:
            pass
    return {"messages": sent, "raw_connections": raw}


def rss_kib(pid: int) -> int:
    """Resident memory of a process (Linux /proc), KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def receive_times(timeline: dict[str, Any], face: str) -> list[float]:
    """Server-relative receive times (s) of a pair's frames (timeline.json, either the
    per-pair list or the per-pair {'received': [...], 'latency': [...]} form)."""
    rows = timeline.get(face, [])
    if isinstance(rows, dict):
        rows = rows.get("received", [])
    return [float(row[0]) for row in rows]


def env_without_display() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    return env


class ClockCamera(ThreadedFrameSource):
    """A triggered camera: frame k fires at k periods of CLOCK_MONOTONIC, id k, so both
    cameras of a pair agree across restarts. ``fault`` after ``after`` frames of the first
    opening: 'stall' hangs in the driver until released, 'raise' raises DeviceError;
    ``open_failures`` reopenings fail before one succeeds."""

    def __init__(self, name: str, *, fps: float, fault: str | None = None, after: int = 10,
                 open_failures: int = 0, size: tuple[int, int] = (8, 8)) -> None:
        super().__init__(SourceConfig(name=name, fps=fps))
        self.period_ns = int(1e9 / fps)
        self.size = size
        self.fault, self.after, self.open_failures = fault, after, open_failures
        self.opens = 0
        self.read = 0
        self.release = threading.Event()
        self.fault_at: float | None = None
        self.last_k = -1
        self.fault_k = -1

    def open_device(self) -> None:
        self.opens += 1
        if self.opens > 1 and self.open_failures > 0:
            self.open_failures -= 1
            raise DeviceError(f"camera {self.name} not found (still unplugged)")

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        if self.opens == 1 and self.fault and self.read >= self.after:
            if self.fault_at is None:
                self.fault_at, self.fault_k = time.monotonic(), self.last_k
            if self.fault == "stall":
                self.release.wait(10)       # a hung driver call
            else:
                raise DeviceError(f"camera {self.name}: read failed (device vanished)")
        self.read += 1
        k = time.monotonic_ns() // self.period_ns + 1
        time.sleep(max(0.0, (k * self.period_ns - time.monotonic_ns()) / 1e9))
        self.last_k = int(k)
        w, h = self.size
        image = np.random.default_rng(int(k)).integers(0, 255, (h, w, 3), np.uint8)
        return image, k * self.period_ns, int(k)
