"""CURVE: `relief keys` layout, scene keys_dir, allowlisted clients accepted, others counted."""

from __future__ import annotations

import asyncio
import stat
from pathlib import Path

import numpy as np
import pytest
import zmq
import zmq.asyncio
import zmq.auth

from capture_client.sender import SenderConfig, ZmqFrameSender
from common import wire
from common.cli import main as relief_main
from common.errors import ConfigError
from common.keys import generate_keys
from common.scene import parse_scene
from common.security import SecurityConfig, configure_client_socket
from render_server.ingest import IngestConfig, IngestedFrame, ZmqFrameReceiver
from render_server.stats import ServerStats

SCENE = {"pairs": {"front": {"left": "synthetic://front/left",
                             "right": "synthetic://front/right"}}}


def _packet(trigger: int) -> wire.FramePacket:
    bgr = np.full((24, 32, 3), 90, np.uint8)
    mask = np.zeros((24, 32), bool)
    mask[4:20, 8:24] = True
    return wire.FramePacket.from_images(pair="front", trigger_index=trigger, capture_ns=1,
                                        send_ns=1, calibration_id="c", bgr=bgr, mask=mask,
                                        height01=np.full((24, 32), 0.5, np.float32))


def test_relief_keys_cli_writes_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "keys"
    assert relief_main(["keys", "--out", str(out), "--clients", "front,right"]) == 0
    for rel in ("server.key", "server.key_secret", "clients/front.key",
                "clients/front.key_secret", "clients/right.key", "clients/right.key_secret"):
        assert (out / rel).is_file(), rel
    assert stat.S_IMODE((out / "clients/front.key_secret").stat().st_mode) == 0o600
    pub, sec = zmq.auth.load_certificate(out / "clients/front.key_secret")
    assert pub is not None and sec is not None and len(pub) == 40 and len(sec) == 40
    # no silent overwrite of a studio's keys; names that are paths are refused
    assert relief_main(["keys", "--out", str(out), "--clients", "front"]) == 2
    assert relief_main(["keys", "--out", str(out), "--clients", "../evil"]) == 2
    assert "must be 1-64 letters" in capsys.readouterr().err


def test_scene_keys_dir_and_curve_needs_it(tmp_path: Path) -> None:
    scene = parse_scene({**SCENE, "server": {"security": "curve", "keys_dir": "keys"}},
                        file=str(tmp_path / "s.toml"), base_dir=tmp_path)
    assert scene.server.keys_dir == tmp_path / "keys"
    sec = SecurityConfig.from_scene(scene)
    assert sec.curve and sec.client_secret("front") == tmp_path / "keys/clients/front.key_secret"
    # a curve scene without keys loads (deploy templates), but no socket starts from it
    with pytest.raises(ConfigError, match="server.keys_dir"):
        SecurityConfig.from_scene(parse_scene({**SCENE, "server": {"security": "curve"}}))
    with pytest.raises(ConfigError, match="server.keys_dirr"):
        parse_scene({**SCENE, "server": {"keys_dirr": "x"}})
    assert not SecurityConfig.from_scene(parse_scene(SCENE)).curve   # plain by default


def test_missing_key_file_names_it(tmp_path: Path) -> None:
    sec = SecurityConfig("curve", tmp_path / "nokeys")
    sock = zmq.Context.instance().socket(zmq.PUSH)
    try:
        with pytest.raises(ConfigError, match="front.key_secret"):
            configure_client_socket(sock, sec, "front")
    finally:
        sock.close(0)


async def _stream(sender: ZmqFrameSender, first: int, n: int) -> None:
    hello = wire.ClientHello(pair="front", client_id="t", calibration_id="c", width=32,
                             height=24, fps=25.0)
    await sender.send_when_connected(hello.serialize(), timeout_s=0.5)
    for i in range(n):
        await sender.send(_packet(first + i))
        await asyncio.sleep(0.02)


def test_curve_accepts_allowlisted_client_and_counts_unknown(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    generate_keys(keys, ["front"])
    rogue = tmp_path / "rogue"
    generate_keys(rogue, ["front"])   # a well-formed key pair the server does not list
    # ... who knows the server's public key (it is public)
    (rogue / "server.key").write_bytes((keys / "server.key").read_bytes())
    sec = SecurityConfig("curve", keys)

    async def run() -> tuple[ServerStats, list[IngestedFrame], int]:
        ctx = zmq.asyncio.Context()
        stats = ServerStats(["front"])
        got: list[IngestedFrame] = []
        rx = ZmqFrameReceiver(IngestConfig(bind="tcp://127.0.0.1:*", security=sec), stats,
                              got.append, context=ctx)
        await rx.start()
        assert rx.bound_endpoint is not None
        senders = {
            "rogue": ZmqFrameSender(SenderConfig(server=rx.bound_endpoint,
                                                 security=SecurityConfig("curve", rogue),
                                                 key_name="front"), context=ctx),
            "plain": ZmqFrameSender(SenderConfig(server=rx.bound_endpoint), context=ctx),
            "known": ZmqFrameSender(SenderConfig(server=rx.bound_endpoint, security=sec,
                                                 key_name="front"), context=ctx)}
        await _stream(senders["rogue"], 1000, 10)
        await _stream(senders["plain"], 2000, 10)
        rogue_frames = len(got)
        await _stream(senders["known"], 1, 10)
        await asyncio.sleep(0.3)
        for s in senders.values():
            s.stop()
        await rx.stop()
        ctx.term()
        return stats, got, rogue_frames

    stats, got, rogue_frames = asyncio.run(run())
    snap = stats.snapshot()
    assert rogue_frames == 0
    assert [f.trigger_index for f in got] == list(range(1, 11))   # known key: every frame
    reasons = snap["reject_reasons"]
    assert reasons.get("auth_unknown_key", 0) >= 1, reasons          # refused by the allowlist
    assert sum(v for k, v in reasons.items() if k.startswith("handshake")) >= 1, reasons  # plain
    assert "127.0.0.1" in snap["rejects_by_peer"]
    assert snap["pairs"]["front"]["received"] == 10
