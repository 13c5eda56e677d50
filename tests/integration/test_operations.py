"""Operations that tell the truth (issue 26), through the real ``relief`` CLI on loopback.

Each fault a studio crew meets is staged with real processes and real ZeroMQ sockets, and
the test reads what the crew would: the log line, the exit status, the counters
(``--stats``, the server's ``stats.json``). A client the server refuses exits 2 naming its
key files; a replay into a CURVE server uses the scene's keys; a failing ``--record``
stops the recording, not the stream; a headless server rewrites ``stats.json`` while it
runs and says when a pair is stale, back, or never appeared; missing trigger ticks and an
absent server are named as such, not as camera faults; an unreadable key file says
"permission denied"; a damaged record costs that record only.
"""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zmq
from reliability.faultlib import wait_for_log

from common.app.keys import generate_keys
from common.app.launch import ProcessGroup, free_port, write_run_scene
from common.protocol.recording import RECORD_HEADER, RecordingReader

pytestmark = pytest.mark.slow

SIZE = "96x80"


def _log(group: ProcessGroup, name: str) -> str:
    return (group.log_dir / f"{name}.log").read_text(errors="replace")


def _error_lines(text: str, prog: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(f"relief {prog}: error:")]


@dataclass
class Studio:
    """A loopback studio: a scene (optionally CURVE), its ports and its processes."""

    root: Path
    scene: Path
    port: int
    group: ProcessGroup
    cache: Path

    @classmethod
    def make(cls, root: Path, cache: Path, *, pairs: int = 1, trigger: str = "hardware",
             keys: Path | None = None) -> Studio:
        port = free_port()
        scene = root / "scene.toml"
        write_run_scene(scene, pairs=pairs, fps=10.0, size=(96, 80), server_port=port,
                        trigger_port=free_port(), trigger_mode=trigger)
        if keys is not None:
            _set_keys(scene, scene, keys)
        return cls(root, scene, port, ProcessGroup(root / "logs"), cache)

    def server(self, out: Path, *extra: str, name: str = "server") -> None:
        self.group.start(name, "server", "--scene", str(self.scene), "--headless", "--out",
                         str(out), "--duration", "120", "--size", SIZE, "--no-video",
                         "--save-every", "1000000", "--display-fps", "25", *extra)
        wait_for_log(self.group, name, "server listening", 60)

    def client_args(self, scene: Path, *extra: str) -> list[str]:
        return ["client", "--scene", str(scene), "--pair", "front", "--synthetic-frames", "4",
                "--cache-dir", str(self.cache), "--workers", "1", *extra]


def _set_keys(src: Path, dst: Path, keys: Path | None) -> None:
    """``dst``: scene ``src`` with ``keys_dir = keys`` in [server] (None: no keys)."""
    lines = [line for line in src.read_text().splitlines()
             if not line.startswith("keys_dir")]
    text = "\n".join(lines) + "\n"
    if keys is not None:
        text = text.replace("[server]\n", f'[server]\nkeys_dir = "{keys}"\n')
    dst.write_text(text)


def _client_keys(root: Path, server_key_from: Path, client_key_from: Path) -> Path:
    """A client host's keys folder: server.key and clients/front.key_secret from elsewhere."""
    (root / "clients").mkdir(parents=True)
    shutil.copy(server_key_from / "server.key", root / "server.key")
    shutil.copy(client_key_from / "clients" / "front.key_secret",
                root / "clients" / "front.key_secret")
    return root


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("synth-cache")


@pytest.fixture
def keys(tmp_path: Path) -> tuple[Path, Path]:
    """The studio's keys and a second, foreign set (another studio's)."""
    studio, other = tmp_path / "keys", tmp_path / "other-keys"
    generate_keys(studio, ["front"])
    generate_keys(other, ["front"])
    return studio, other


@pytest.fixture
def studio_stopper() -> Iterator[list[Studio]]:
    studios: list[Studio] = []
    yield studios
    for s in studios:
        s.group.stop(grace_s=10)


@pytest.fixture(scope="module")
def front_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 ground-truth frames of pair 'front' at 96x80 (relief record), shared read-only:
    the pair's rig is the same in every scene these tests write."""
    root = tmp_path_factory.mktemp("rec")
    scene = root / "scene.toml"
    write_run_scene(scene, pairs=1, fps=10.0, size=(96, 80), server_port=free_port(),
                    trigger_port=free_port(), trigger_mode="hardware")
    out = root / "front.relrec"
    subprocess.run([sys.executable, "-m", "common.app.cli", "record", "--scene", str(scene),
                    "--pair", "front", "--out", str(out), "--frames", "20", "--depth", "gt"],
                   check=True, capture_output=True, timeout=120)
    return out


def _received(out: Path, pair: str = "front") -> int:
    return int(json.loads((out / "stats.json").read_text())["pairs"][pair]["received"])


def test_refused_clients_exit_2_and_replay_uses_the_scene_keys(
        tmp_path: Path, cache: Path, keys: tuple[Path, Path], front_recording: Path,
        studio_stopper: list[Studio]) -> None:
    studio_keys, other = keys
    st = Studio.make(tmp_path, cache, keys=studio_keys)
    studio_stopper.append(st)
    rec = front_recording
    out = tmp_path / "out"
    st.server(out, "--status-every", "0.5")
    cases = {
        # a valid key pair, but not the one in the server's allowlist
        "unknown": (_client_keys(tmp_path / "c-unknown", studio_keys, other),
                    ["refused the key of 'front'", "not in the server's allowlist"],
                    "c-unknown/clients/front.key_secret"),
        # the client's own key is allowed, but it holds another server's public key
        "wrong_server": (_client_keys(tmp_path / "c-server", other, studio_keys),
                         ["fails every CURVE handshake", "is not that server's public key"],
                         "c-server/server.key"),
        # no keys at all against a CURVE server
        "plain": (None, ["requires CURVE keys", "connects in plain text"],
                  "clients/front.key_secret"),
    }
    for name, (folder, _, _) in cases.items():
        scene = tmp_path / f"scene-{name}.toml"
        _set_keys(st.scene, scene, folder)
        st.group.start(name, *st.client_args(scene))
    t0 = time.monotonic()
    for name, (_, phrases, key_file) in cases.items():
        rc = st.group.wait(name, 60)
        log = _log(st.group, name)
        assert rc == 2, f"{name}: exit {rc}\n{st.group.tail(name, 20)}"
        errors = _error_lines(log, "client")
        assert len(errors) == 1, log
        for phrase in phrases:
            assert phrase in errors[0], errors[0]
        assert key_file in errors[0], errors[0]
        assert "connected to" not in log
        print(f"\n{name}: exit {rc} within {time.monotonic() - t0:.1f} s: {errors[0]}")
    # relief replay: without the scene it is refused and says to pass it; with it, every
    # frame goes in under the pair's own key
    server = f"tcp://127.0.0.1:{st.port}"
    st.group.start("bare", "replay", str(rec), "--server", server)
    assert st.group.wait("bare", 60) == 2, st.group.tail("bare", 20)
    errors = _error_lines(_log(st.group, "bare"), "replay")
    assert len(errors) == 1 and "requires CURVE keys" in errors[0] and "--scene" in errors[0]
    before = _received(out)
    st.group.start("keyed", "replay", str(rec), "--scene", str(st.scene), "--speed", "4", "--stats",
                   str(tmp_path / "replay.json"))
    assert st.group.wait("keyed", 60) == 0, st.group.tail("keyed", 20)
    assert "as pair 'front' (replay) (accepted)" in _log(st.group, "keyed")
    sent = json.loads((tmp_path / "replay.json").read_text())
    assert sent["sent"]["front"] == 20 and sent["dropped_busy"]["front"] == 0
    deadline = time.monotonic() + 10   # the server's live stats.json shows them arrive
    while time.monotonic() < deadline and _received(out) < before + 20:
        time.sleep(0.2)
    assert _received(out) == before + 20


def test_server_rewrites_stats_json_and_names_stale_back_and_absent_pairs(
        tmp_path: Path, cache: Path, front_recording: Path,
        studio_stopper: list[Studio]) -> None:
    st = Studio.make(tmp_path, cache, pairs=2)          # front and right; right never comes
    studio_stopper.append(st)
    rec = front_recording
    out = tmp_path / "out"
    st.server(out, "--status-every", "0.5", "--absent-after", "2")
    st.group.start("replay", "replay", str(rec), "--server", f"tcp://127.0.0.1:{st.port}",
                   "--loop")
    wait_for_log(st.group, "server", "pair 'right' has not appeared 2 s after start: no hello "
                                  "and no frame", 30)
    replay = st.group.procs["replay"]
    replay.send_signal(signal.SIGSTOP)                   # the pair's sender freezes
    stale_s = wait_for_log(st.group, "server", "pair 'front' stale: no frame for", 30)
    replay.send_signal(signal.SIGCONT)
    wait_for_log(st.group, "server", "pair 'front' back after", 30)
    live = json.loads((out / "stats.json").read_text())
    assert live["running"] is True and live["pairs"]["front"]["received"] > 0
    assert live["pairs"]["right"]["received"] == 0
    first = live["pairs"]["front"]["received"]
    time.sleep(1.5)                                      # rewritten while it runs
    later = json.loads((out / "stats.json").read_text())["pairs"]["front"]["received"]
    assert later > first
    server = st.group.procs["server"]
    server.kill()                                        # kill -9: no final write
    server.wait(10)
    kept = json.loads((out / "stats.json").read_text())
    assert kept["running"] is True and kept["pairs"]["front"]["received"] >= later
    assert not list(out.glob(".*.tmp"))
    log = _log(st.group, "server")
    assert log.count("pair 'front' stale") == 1 and log.count("pair 'right' has not") == 1
    print(f"\nstale reported {stale_s:.1f} s after SIGSTOP; stats.json kept "
          f"{kept['frames_received']} frames after kill -9")


def _fsize_limit(limit: int) -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


def _tiny_disk(folder: Path, args: list[str]) -> list[str] | None:
    """``args`` run where ``folder`` is a 64 KiB tmpfs (a private mount namespace), or None
    where no such mount can be made here."""
    unshare = shutil.which("unshare")
    if unshare is None:
        return None
    probe = subprocess.run([unshare, "-rm", "sh", "-c",
                            f"mount -t tmpfs -o size=64k none '{folder}'"],
                           capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        return None
    cmd = " ".join(f"'{a}'" for a in args)
    return [unshare, "-rm", "sh", "-c", f"mount -t tmpfs -o size=64k none '{folder}' && "
                                        f"exec {cmd}"]


def _count_log(group: ProcessGroup, name: str, text: str, n: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while _log(group, name).count(text) < n:
        assert time.monotonic() < deadline, f"'{text}' not {n}x in:\n{group.tail(name, 30)}"
        time.sleep(0.05)


def test_absent_server_and_failing_recording_are_named_and_the_stream_goes_on(
        tmp_path: Path, cache: Path, keys: tuple[Path, Path],
        studio_stopper: list[Studio]) -> None:
    st = Studio.make(tmp_path, cache, trigger="software", keys=keys[0])
    studio_stopper.append(st)
    stats = tmp_path / "client.json"
    disk = tmp_path / "disk"
    disk.mkdir()
    rec = disk / "front.relrec"
    args = [sys.executable, "-m", "common.app.cli",
            *st.client_args(st.scene, "--record", str(rec), "--stats", str(stats))]
    # the recording's disk fills up after ~20 frames: a 64 KiB tmpfs of its own (a private
    # mount namespace), or where that cannot be mounted a 40 kB file size limit
    full = _tiny_disk(disk, args)
    st.group.log_dir.mkdir(parents=True, exist_ok=True)
    with open(st.group.log_dir / "client.log", "wb") as log_file:
        client = subprocess.Popen(
            full or args, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            preexec_fn=None if full else (lambda: _fsize_limit(40_000)))
    st.group.procs["client"] = client
    endpoint = f"tcp://127.0.0.1:{st.port}"
    # no server yet: the client says so, and the missing ticks are no camera fault
    wait_for_log(st.group, "client", f"server {endpoint} not reachable for", 30)
    wait_for_log(st.group, "client", "no trigger ticks from", 30)
    out = tmp_path / "out"
    st.server(out, "--status-every", "0.5")
    wait_for_log(st.group, "client", f"connected to {endpoint} as 'front' (accepted)", 30)
    wait_for_log(st.group, "client", "recording stopped, live streaming goes on", 60)
    recorded = int(re.findall(r"the (\d+) earlier records are kept", _log(st.group, "client"))[0])
    deadline = time.monotonic() + 30                    # the stream goes on after it
    while _received(out) < recorded + 15:
        assert time.monotonic() < deadline, st.group.tail("client", 20)
        time.sleep(0.2)
    server = st.group.procs["server"]
    server.kill()                                       # kill -9 of the render server
    server.wait(10)
    wait_for_log(st.group, "client", f"lost the connection to {endpoint}", 30)
    _count_log(st.group, "client", "no trigger ticks from", 2, 30)
    client.send_signal(signal.SIGTERM)
    assert client.wait(60) == 2, st.group.tail("client", 30)
    log = _log(st.group, "client")
    assert "Traceback" not in log and "stalled" not in log and "driver hung" not in log
    assert log.count("recording stopped") == 1 and log.count("connected to") == 1
    errors = _error_lines(log, "client")
    assert len(errors) == 1 and str(rec) in errors[0] and "live streaming went on" in errors[0]
    c = json.loads(stats.read_text())
    assert c["record_failed"] is True
    assert ("ENOSPC" if full else "EFBIG") in c["record_error"], c["record_error"]
    assert c["record_frames"] == recorded > 0
    assert c["frames_sent"] >= recorded + 15
    # neither the absent server nor its kill -9 is taken for a camera fault
    assert c["camera_restarts"] == 0 and c["camera_stalls"] == 0
    # accepted once, not connected at the end (the server is gone)
    assert (c["server_connections"], c["server_accepted"]) == (1, 0)
    print(f"\nrecording failed after {recorded} frames; {c['frames_sent']} sent live; "
          f"camera restarts {c['camera_restarts']}")


def _can_drop_file_access() -> list[str] | None:
    """A command prefix that makes a key file unreadable to the child, or None."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        return None
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


def test_unreadable_key_and_unworkable_trigger_are_refused_at_start(
        tmp_path: Path, keys: tuple[Path, Path]) -> None:
    prefix = _can_drop_file_access()
    if prefix is None:
        pytest.skip("running as root without setpriv: every file is readable")
    studio_keys, _ = keys
    port = free_port()
    scene = tmp_path / "scene.toml"
    write_run_scene(scene, pairs=1, fps=10.0, size=(96, 80), server_port=port,
                    trigger_port=free_port())
    _set_keys(scene, scene, studio_keys)
    secret = studio_keys / "clients" / "front.key_secret"
    secret.chmod(0)
    try:
        run = subprocess.run([*prefix, sys.executable, "-m", "common.app.cli", "client",
                              "--scene", str(scene), "--pair", "front"],
                             capture_output=True, text=True, timeout=60)
    finally:
        secret.chmod(0o600)
    assert run.returncode == 2, run.stderr
    errors = _error_lines(run.stderr, "client")
    assert len(errors) == 1 and str(secret) in errors[0]
    assert "cannot read key file: permission denied" in errors[0]
    assert "make it readable by the service user" in errors[0]
    # synthetic sources under a hardware trigger in a scene of several pairs cannot work
    multi = tmp_path / "multi.toml"
    write_run_scene(multi, pairs=2, fps=10.0, size=(96, 80), server_port=port,
                    trigger_port=free_port(), trigger_mode="hardware")
    run = subprocess.run([sys.executable, "-m", "common.app.cli", "client", "--scene",
                          str(multi), "--pair", "front"], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2, run.stderr
    errors = _error_lines(run.stderr, "client")
    assert len(errors) == 1 and "key 'trigger.mode'" in errors[0]
    assert "mode = \"software\"" in errors[0]


def test_a_damaged_record_costs_that_record_only(tmp_path: Path, front_recording: Path) -> None:
    port = free_port()
    scene = tmp_path / "scene.toml"
    write_run_scene(scene, pairs=1, fps=10.0, size=(96, 80), server_port=port,
                    trigger_port=free_port(), trigger_mode="hardware")
    rec = tmp_path / "front.relrec"
    shutil.copy(front_recording, rec)
    with RecordingReader(rec) as reader:
        offsets = [r.offset for r in reader]
    data = bytearray(rec.read_bytes())
    hit = offsets[8] + RECORD_HEADER.size + 40          # 5 bytes inside frame 8's body
    for k in range(5):
        data[hit + 7 * k] ^= 0xA5
    rec.write_bytes(bytes(data))
    out = tmp_path / "ply"
    run = subprocess.run([sys.executable, "-m", "common.app.cli", "export", str(rec),
                          "--scene", str(scene), "--format", "ply", "--out", str(out),
                          "--no-progress"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["partial"] is True and summary["frame_sets"] == 19
    assert f"CRC mismatch at byte {offsets[8]}" in summary["damaged"][str(rec)]
    assert len(list(out.glob("frame_*.ply"))) == 19
    # a replay into a port nobody listens on says so (it used to exit 0, all dropped)
    run = subprocess.run([sys.executable, "-m", "common.app.cli", "replay", str(rec),
                          "--server", f"tcp://127.0.0.1:{port}", "--speed", "8"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    errors = _error_lines(run.stderr, "replay")
    assert len(errors) == 1 and f"tcp://127.0.0.1:{port} never answered pair(s) front: 0 " \
        f"frames sent, 19 dropped" in errors[0], errors
    # a replay plays the 19 intact frames (the records after the damage included)
    ctx = zmq.Context.instance()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    pull.bind(f"tcp://127.0.0.1:{port}")
    try:
        run = subprocess.run([sys.executable, "-m", "common.app.cli", "replay", str(rec),
                              "--server", f"tcp://127.0.0.1:{port}", "--speed", "4"],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        assert "bytes skipped to the next valid record" in run.stderr
        got = 0
        while pull.poll(500):
            pull.recv_multipart()
            got += 1
    finally:
        pull.close()
    assert json.loads(run.stdout.strip().splitlines()[-1])["frames_sent"] == 19
    assert got == 19
