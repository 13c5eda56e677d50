"""Everyday mistakes through the real ``relief`` console script: one line, exit 2, no traceback.

Each case starts the real CLI as a user would and checks that it ends with status 2 and a
single ``relief CMD: error: ...`` line naming the scene key, option or device and the fix:
a port in use and an address this host does not have, for the ingest (``server.address``,
``--bind``), the trigger (``server.trigger_address``) and the network simulator's listen
socket; missing CURVE keys; an off-loopback scene without keys; a missing camera; a full
disk (``/dev/full``, and a 64 KiB tmpfs in a private mount namespace where ``unshare``
may make one). ``192.0.2.1`` (TEST-NET-1) is an address no host has.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from common.app.keys import generate_keys
from common.app.launch import free_port, write_run_scene

pytestmark = pytest.mark.slow

_BIN = Path(sys.executable).parent / "relief"
RELIEF = [str(_BIN)] if _BIN.exists() else [sys.executable, "-m", "common.app.cli"]
NOT_HERE = "192.0.2.1"


def _run(*args: str, timeout: float = 120, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RELIEF, *args], capture_output=True, text=True,  # type: ignore[call-overload]
                          timeout=timeout, **kw)


def _error_line(done: subprocess.CompletedProcess[str], command: str, *needles: str) -> str:
    """The one error line of a run that must have failed cleanly; it holds every needle."""
    out = done.stdout + done.stderr
    assert done.returncode == 2, out
    assert "Traceback" not in out, out
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith(f"relief {command}: error:")]
    assert len(lines) == 1, out
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _scene(tmp_path: Path, *, address: str | None = None, trigger: str | None = None,
           server_lines: str = "", name: str = "scene.toml") -> tuple[Path, int, int]:
    """A one-pair synthetic scene on free loopback ports, with [server] changes."""
    port, tport = free_port(), free_port()
    path = tmp_path / name
    write_run_scene(path, pairs=1, fps=10, size=(64, 64), server_port=port,
                    trigger_port=tport, trigger_mode="hardware")
    text = path.read_text()
    if address is not None:
        text = text.replace(f'address = "tcp://127.0.0.1:{port}"', f'address = "{address}"')
    if trigger is not None:
        text = text.replace(f'trigger_address = "tcp://127.0.0.1:{tport}"',
                            f'trigger_address = "{trigger}"')
    text = text.replace("[server]\n", f"[server]\n{server_lines}")
    path.write_text(text)
    return path, port, tport


def _server(scene: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return _run("server", "--scene", str(scene), "--headless", "--out", str(out),
                "--size", "64x64", "--duration", "2", "--no-video", *extra)


@pytest.fixture()
def held_port() -> object:
    """A loopback port some other program holds."""
    sock = zmq.Context.instance().socket(zmq.PULL)
    sock.setsockopt(zmq.LINGER, 0)
    port = free_port()
    sock.bind(f"tcp://127.0.0.1:{port}")
    yield port
    sock.close()


# ------------------------------------------------------------------- server sockets (gl)

@pytest.mark.gl
def test_ingest_port_in_use(tmp_path: Path, held_port: int) -> None:
    scene, _, _ = _scene(tmp_path, address=f"tcp://127.0.0.1:{held_port}")
    _error_line(_server(scene, tmp_path / "out"), "server", "scene.toml",
                "key 'server.address'", f"port {held_port} is already in use",
                "choose a free port in server.address")


@pytest.mark.gl
def test_bind_option_port_in_use(tmp_path: Path, held_port: int) -> None:
    scene, _, _ = _scene(tmp_path)
    _error_line(_server(scene, tmp_path / "out", "--bind", f"tcp://127.0.0.1:{held_port}"),
                "server", "key '--bind'", "already in use", "with --bind")


@pytest.mark.gl
def test_trigger_port_in_use(tmp_path: Path, held_port: int) -> None:
    scene, _, _ = _scene(tmp_path, trigger=f"tcp://127.0.0.1:{held_port}")
    _error_line(_server(scene, tmp_path / "out"), "server", "scene.toml",
                "key 'server.trigger_address'", f"port {held_port} is already in use")


@pytest.mark.gl
def test_ingest_address_not_on_this_host(tmp_path: Path) -> None:
    generate_keys(tmp_path / "keys", ["front"])
    scene, port, _ = _scene(tmp_path, address=f"tcp://{NOT_HERE}:{free_port()}",
                            server_lines='security = "curve"\nkeys_dir = "keys"\n')
    _error_line(_server(scene, tmp_path / "out"), "server", "key 'server.address'",
                f"{NOT_HERE} is not an address of this host", "ip -brief address")


@pytest.mark.gl
def test_trigger_address_not_on_this_host(tmp_path: Path) -> None:
    scene, _, _ = _scene(tmp_path, trigger=f"tcp://{NOT_HERE}:{free_port()}")
    _error_line(_server(scene, tmp_path / "out"), "server", "key 'server.trigger_address'",
                f"{NOT_HERE} is not an address of this host")


def test_netsim_listen_port_in_use(held_port: int) -> None:
    done = _run("netsim", "--listen", f"tcp://127.0.0.1:{held_port}", "--forward",
                f"tcp://127.0.0.1:{free_port()}", "--net", "delay=1ms", timeout=60)
    _error_line(done, "netsim", "--listen", "Address already in use")


# -------------------------------------------------------------------------------- keys

def test_server_with_missing_keys(tmp_path: Path) -> None:
    (tmp_path / "keys").mkdir()
    scene, _, _ = _scene(tmp_path, server_lines='security = "curve"\nkeys_dir = "keys"\n')
    _error_line(_server(scene, tmp_path / "out"), "server",
                str(tmp_path / "keys" / "server.key_secret"), "server.keys_dir",
                "relief keys")


def test_client_with_missing_keys(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    generate_keys(keys, ["right"])    # the server's keys, but none for pair 'front'
    scene, _, _ = _scene(tmp_path, server_lines='security = "curve"\nkeys_dir = "keys"\n')
    done = _run("client", "--scene", str(scene), "--pair", "front", "--frames", "1")
    _error_line(done, "client", str(keys / "clients" / "front.key_secret"), "relief keys")


def test_off_loopback_scene_without_keys_refuses(tmp_path: Path) -> None:
    scene, _, _ = _scene(tmp_path, address=f"tcp://{NOT_HERE}:5555")
    for done, command in (
            (_server(scene, tmp_path / "out"), "server"),
            (_run("client", "--scene", str(scene), "--pair", "front", "--frames", "1"),
             "client")):
        _error_line(done, command, "scene.toml", "key 'server.keys_dir'", NOT_HERE,
                    "relief keys", 'security = "plain"')


@pytest.mark.gl
def test_explicit_plain_off_loopback_warns_and_runs(tmp_path: Path) -> None:
    port = free_port()
    scene, _, _ = _scene(tmp_path, address=f"tcp://0.0.0.0:{port}",
                         server_lines='security = "plain"\n')
    done = _run("server", "--scene", str(scene), "--headless", "--out", str(tmp_path / "out"),
                "--size", "64x64", "--duration", "0.5", "--no-video", "--no-trigger")
    assert done.returncode == 0, done.stdout + done.stderr
    warned = [ln for ln in done.stderr.splitlines()
              if "WARNING" in ln and 'security = "plain"' in ln]
    assert len(warned) == 1 and f"binds tcp://0.0.0.0:{port}" in warned[0], done.stderr
    # a client of it warns as it starts, before any camera opens
    client = subprocess.Popen([*RELIEF, "client", "--scene", str(scene), "--pair", "front",
                               "--server", f"tcp://{NOT_HERE}:{port}", "--frames", "1"],
                              stderr=subprocess.PIPE, text=True)
    try:
        assert client.stderr is not None
        deadline = time.monotonic() + 60
        line = ""
        while time.monotonic() < deadline:
            line = client.stderr.readline()
            if not line or ('security = "plain"' in line and "WARNING" in line):
                break
        assert f"connects to tcp://{NOT_HERE}:{port}" in line, line
    finally:
        client.kill()
        client.wait(10)


# ------------------------------------------------------------------------------ devices

def test_missing_camera(tmp_path: Path) -> None:
    scene = tmp_path / "cam.toml"
    scene.write_text('[frames]\nwidth = 320\nheight = 240\nfps = 25\n[trigger]\nmode = "free"\n'
                     '[pairs.front]\nleft = "v4l2:///dev/video97?width=320&height=240"\n'
                     'right = "v4l2:///dev/video98?width=320&height=240"\n')
    done = _run("client", "--scene", str(scene), "--pair", "front", "--frames", "1",
                "--server", f"tcp://127.0.0.1:{free_port()}")
    # the left camera is named in the error every run, whichever open failed first in time;
    # the right one's failure is logged too, so the user fixes both in one go
    _error_line(done, "client", "/dev/video97", "does not exist", "v4l2-ctl --list-devices")
    assert "right camera did not start either: V4L2 device /dev/video98" in done.stderr


# --------------------------------------------------------------------------- full disk

def test_record_to_a_full_disk() -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("/dev/full is missing on this host")
    scene = Path(__file__).resolve().parents[2] / "common" / "scenes" / "one_pair.toml"
    done = _run("record", "--scene", str(scene), "--pair", "front", "--out", "/dev/full",
                "--frames", "2", "--size", "64x64")
    _error_line(done, "record", "/dev/full", "No space left on device", "free disk space")


def _on_full_tmpfs(folder: Path, *args: str) -> list[str]:
    """``args`` run in a private mount namespace where ``folder`` is a 64 KiB tmpfs that a
    filler file has filled up."""
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("unshare (util-linux) is not installed: no tiny tmpfs to fill")
    probe = subprocess.run([unshare, "-rm", "sh", "-c",
                            f"mount -t tmpfs -o size=64k none '{folder}'"],
                           capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs in a user namespace here: {probe.stderr.strip()}")
    cmd = " ".join(f"'{a}'" for a in args)
    return [unshare, "-rm", "sh", "-c",
            f"mount -t tmpfs -o size=64k none '{folder}' && "
            f"(head -c 1M /dev/zero > '{folder}/fill' 2>/dev/null; "
            f"test \"$(df --output=avail '{folder}' | tail -1)\" -eq 0) && exec {cmd}"]


@pytest.mark.gl
def test_server_out_on_a_full_disk(tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    scene, _, _ = _scene(tmp_path)
    cmd = _on_full_tmpfs(disk, *RELIEF, "server", "--scene", str(scene), "--headless",
                         "--out", str(disk / "out"), "--size", "64x64", "--duration", "20",
                         "--no-trigger")
    t0 = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    _error_line(done, "server", str(disk / "out"), "the disk is full (0 KiB free)",
                "give --out a folder")
    assert time.monotonic() - t0 < 15      # it stopped when it found the disk full


def test_client_stats_on_a_full_disk(tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    scene, _, _ = _scene(tmp_path)
    cmd = _on_full_tmpfs(disk, *RELIEF, "client", "--scene", str(scene), "--pair", "front",
                         "--frames", "2", "--synthetic-frames", "2", "--workers", "1",
                         "--cache-dir", str(tmp_path / "cache"),
                         "--stats", str(disk / "stats.json"))
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    _error_line(done, "client", "--stats", str(disk / "stats.json"), "the disk is full")
