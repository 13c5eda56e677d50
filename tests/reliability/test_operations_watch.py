"""The state machines behind the operations lines (issue 26), driven by a clock.

``HandshakeWatch`` turns a client socket's monitor events into "connected ... (accepted)",
"not reachable" every few seconds, and a refusal naming the key files; ``PairWatch`` turns
the server's receive times into "stale", "back" and "has not appeared". The process-level
tests (tests/integration/test_operations.py) show them through the CLI; these pin the
transitions and the thresholds exactly.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import zmq

from capture_client.sender import ClientRejected, HandshakeWatch
from common.protocol.security import SecurityConfig
from render_server.stats import LiveStatusConfig, PairWatch, write_json_atomic

EP = "tcp://10.0.0.1:5555"


def _watch(tmp_path: Path, mode: str = "curve") -> tuple[HandshakeWatch, list[ClientRejected]]:
    got: list[ClientRejected] = []
    sec = SecurityConfig(mode, tmp_path / "keys" if mode == "curve" else None)
    return HandshakeWatch(EP, sec, "front", on_rejected=got.append), got


def test_wrong_server_key_needs_three_failures_in_a_row(tmp_path: Path) -> None:
    w, got = _watch(tmp_path)
    for _ in range(2):
        w.event(zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, 32, now=1.0)
    w.event(zmq.EVENT_HANDSHAKE_SUCCEEDED, 0, now=1.1)       # a transient failure: reset
    for _ in range(2):
        w.event(zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, 32, now=1.2)
    assert got == [] and w.accepted
    w.event(zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, 32, now=1.3)
    assert len(got) == 1 and got[0] is w.rejection
    assert str(tmp_path / "keys" / "server.key") in str(got[0])
    assert "key 'server.keys_dir'" in str(got[0])
    w.event(zmq.EVENT_HANDSHAKE_FAILED_AUTH, 400, now=1.4)   # told once only
    assert len(got) == 1


def test_refusals_name_the_key_files(tmp_path: Path) -> None:
    w, got = _watch(tmp_path)
    w.event(zmq.EVENT_HANDSHAKE_FAILED_AUTH, 400, now=0.0)
    assert len(got) == 1 and "not in the server's allowlist" in str(got[0])
    assert str(tmp_path / "keys" / "clients" / "front.key_secret") in str(got[0])
    w, got = _watch(tmp_path)
    w.event(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH,
            now=0.0)
    assert len(got) == 1 and "speaks plain text, this client uses CURVE" in str(got[0])
    w, got = _watch(tmp_path, "plain")
    w.event(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL, zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH,
            now=0.0)
    assert len(got) == 1 and "requires CURVE keys" in str(got[0])
    assert "KEYS_DIR/clients/front.key_secret" in str(got[0])
    # plain text: failures without detail are garbage on the port, never a refusal
    w, got = _watch(tmp_path, "plain")
    for _ in range(10):
        w.event(zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, 32, now=0.0)
    assert got == []


def test_waiting_lines_every_few_seconds_then_connected_once(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="capture_client.sender")
    w, _ = _watch(tmp_path)
    t0 = w._waiting_since
    assert t0 is not None
    for dt in (0.5, 1.9, 2.1, 3.0, 6.9, 7.2, 12.3):
        w.event(zmq.EVENT_CONNECT_RETRIED, 100, now=t0 + dt)
    waits = [r.getMessage() for r in caplog.records if "not reachable" in r.getMessage()]
    # 2 s after the start, then every 5 s: at 2.1, 7.2 and 12.3
    assert [m.split(" for ")[1].split(" s")[0] for m in waits] == ["2", "7", "12"]
    assert all("not a camera fault" in m for m in waits)
    caplog.clear()
    w.event(zmq.EVENT_HANDSHAKE_SUCCEEDED, 0, now=t0 + 13)
    w.event(zmq.EVENT_DISCONNECTED, 0, now=t0 + 20)
    w.tick(now=t0 + 22.5)
    w.event(zmq.EVENT_HANDSHAKE_SUCCEEDED, 0, now=t0 + 24)
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        f"connected to {EP} as 'front' (accepted)",
        f"lost the connection to {EP} (server stopped or unreachable); waiting for it to come "
        "back, frames are dropped meanwhile",
        f"server {EP} not reachable for 2 s since the connection was lost; still waiting for "
        "it (frames are dropped meanwhile; not a camera fault)",
        f"connected to {EP} again as 'front' (accepted) after 4.0 s"]


def test_pair_watch_stale_back_and_absent() -> None:
    w = PairWatch(["front", "right", "back"], LiveStatusConfig(stale_s=2.0, absent_s=10.0),
                  start_s=100.0)
    assert w.check(101.0, {"front": 100.5, "right": None, "back": None}, set()) == []
    assert w.check(102.4, {"front": 100.5, "right": None, "back": None}, set()) == []
    stale = w.check(102.6, {"front": 100.5, "right": None, "back": None}, set())
    assert stale == [(logging.WARNING, "pair 'front' stale: no frame for 2.1 s (its last frame "
                                       "stays on screen; is its client or network down?)")]
    assert w.check(103.0, {"front": 100.5}, set()) == []         # told once
    back = w.check(105.0, {"front": 104.9, "right": None, "back": None}, set())
    assert back == [(logging.INFO, "pair 'front' back after 4.4 s without frames")]
    absent = w.check(110.0, {"front": 109.9, "right": None, "back": None}, {"back"})
    assert [line for _, line in absent] == [
        "pair 'right' has not appeared 10 s after start: no hello and no frame from its "
        "client (is relief-client@right running, and can it reach this server?)",
        "pair 'back' has not appeared 10 s after start: its client said hello but no frame "
        "came (its cameras or trigger?)"]
    assert w.check(120.0, {"front": 119.9, "right": None, "back": None}, set()) == []
    # every pair delivers, yet nothing was shown: said once, at the same mark
    w = PairWatch(["front", "right"], LiveStatusConfig(absent_s=10.0), start_s=0.0)
    assert w.check(9.9, {"front": 9.8, "right": 9.8}, set(), sets_displayed=0) == []
    (level, line), = w.check(10.0, {"front": 9.9, "right": 9.9}, set(), sets_displayed=0)
    assert level == logging.WARNING and "no frame set was displayed 10 s after start" in line
    assert w.check(30.0, {"front": 29.9, "right": 29.9}, set(), sets_displayed=0) == []
    w = PairWatch(["front"], LiveStatusConfig(absent_s=10.0), start_s=0.0)
    assert w.check(10.0, {"front": 9.9}, set(), sets_displayed=12) == []


def test_write_json_atomic_replaces_in_one_step(tmp_path: Path) -> None:
    path = tmp_path / "stats.json"
    write_json_atomic(path, {"a": 1})
    write_json_atomic(path, {"a": 2, "p": Path("x")})
    assert json.loads(path.read_text()) == {"a": 2, "p": "x"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stats.json"]
    with pytest.raises(TypeError):     # a snapshot that cannot be written
        write_json_atomic(path, {1j: 0})
    assert json.loads(path.read_text()) == {"a": 2, "p": "x"}   # the old file stays whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stats.json"]
