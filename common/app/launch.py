"""Process launching shared by ``relief demo`` and the end-to-end benchmark.

Everything runs as real processes (``python -m common.app.cli ...``), exactly as a studio
would start them: one render server, optionally the network-simulator proxy in front of
it, and one client (or replay) per pair. A scene is written into the run folder with the
pairs, size, rate and free loopback ports of this run, so every process reads the same
file. Processes are stopped with SIGTERM (then SIGKILL after a grace period) and their
output is kept in ``DIR/logs``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import ConfigError
from common.scene import FACES, SceneConfig, default_scene_path, load_scene


def free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_run_scene(path: Path, *, pairs: int, fps: float, size: tuple[int, int],
                    server_port: int, trigger_port: int, base: Path | None = None,
                    trigger_mode: str = "software", catch_up_ms: float | None = None
                    ) -> SceneConfig:
    """A scene TOML for this run: the first ``pairs`` pairs of the base scene (5-pair scene)."""
    base_scene = load_scene(base or default_scene_path().with_name("five_pairs.toml"))
    if not 1 <= pairs <= len(base_scene.pairs):
        raise ConfigError(f"--pairs must be 1..{len(base_scene.pairs)}, got {pairs}",
                          key="--pairs", hint=f"the base scene has {len(base_scene.pairs)} "
                                              f"pairs; give at most that many")
    order = [p for f in FACES for p in base_scene.pairs if p.face == f][:pairs]
    b = base_scene.box
    lines = [f'name = "run-{pairs}-pairs"', f"seed = {base_scene.seed}", "",
             "[box]", f"centre_m = {list(b.centre_m)}", f"size_m = {list(b.size_m)}", "",
             "[background]", 'key = "auto"',
             f"plate_bgr = {list(base_scene.background.plate_bgr)}", "",
             "[frames]", f"width = {size[0]}", f"height = {size[1]}", f"fps = {fps}", "",
             "[trigger]", f'mode = "{trigger_mode}"',
             f"slop_ms = {min(base_scene.trigger.slop_ms, 400.0 / fps)}", "",
             "[server]", f'address = "tcp://127.0.0.1:{server_port}"',
             f'trigger_address = "tcp://127.0.0.1:{trigger_port}"',
             f"swap_deadline_ms = {base_scene.server.swap_deadline_ms}",
             f"catch_up_ms = {catch_up_ms or base_scene.server.catch_up_ms}", ""]
    for p in order:
        r = p.rig
        assert r is not None
        lines += [f"[pairs.{p.face}]", f'left = "{p.left}"', f'right = "{p.right}"',
                  f"rig = {{ distance_m = {r.distance_m}, azimuth_deg = {r.azimuth_deg}, "
                  f"elevation_deg = {r.elevation_deg}, verge_deg = {r.verge_deg}, "
                  f"fov_deg = {r.fov_deg} }}", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return load_scene(path)


@dataclass
class ProcessGroup:
    """Child processes of one run, with their logs; ``stop()`` ends them all."""

    log_dir: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def start(self, name: str, *args: str, env: dict[str, str] | None = None,
              module: str | None = None) -> subprocess.Popen[bytes]:
        """Run ``relief ARGS`` (or ``python -m MODULE ARGS``) with its output in the log."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        full_env = dict(os.environ)
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        if env:
            full_env.update(env)
        proc = subprocess.Popen([sys.executable, "-m", module or "common.app.cli", *args],
                                stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=full_env)
        self.procs[name] = proc
        return proc

    def wait(self, name: str, timeout_s: float) -> int | None:
        try:
            return self.procs[name].wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, names: list[str] | None = None, grace_s: float = 5.0) -> dict[str, int]:
        chosen = names if names is not None else list(self.procs)
        for n in chosen:
            p = self.procs[n]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes: dict[str, int] = {}
        for n in chosen:
            p = self.procs[n]
            try:
                codes[n] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                codes[n] = p.wait()
        return codes

    def tail(self, name: str, lines: int = 20) -> str:
        path = self.log_dir / f"{name}.log"
        try:
            return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""
