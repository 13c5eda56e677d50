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
from common.app.cli import main as relief_main
from common.app.keys import generate_keys
from common.errors import ConfigError
from common.protocol import wire
from common.protocol.security import SecurityConfig, configure_client_socket
from common.scene import parse_scene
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
    # curve by default: with keys_dir alone a scene is curve; with neither, loopback only
    keyed = parse_scene({**SCENE, "server": {"keys_dir": "keys"}}, base_dir=tmp_path)
    assert keyed.server.security == "curve" and SecurityConfig.from_scene(keyed).curve
    silent = SecurityConfig.from_scene(parse_scene(SCENE))
    assert silent.mode is None and not silent.curve
    silent.check_endpoint("tcp://127.0.0.1:5555", role="server")      # loopback: runs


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


def _packet_for(pair: str, trigger: int, size: tuple[int, int] = (32, 24)) -> wire.FramePacket:
    w, h = size
    return wire.FramePacket.from_images(
        pair=pair, trigger_index=trigger, capture_ns=1, send_ns=1, calibration_id="c",
        bgr=np.full((h, w, 3), 90, np.uint8), mask=np.ones((h, w), bool),
        height01=np.full((h, w), 0.5, np.float32))


def test_curve_key_is_tied_to_its_pair(tmp_path: Path) -> None:
    """An allowlisted key speaks for its own pair only: 'right''s key claiming 'front' is
    refused (frames, hello and stats), counted as pair_key_mismatch with the key's name."""
    keys = tmp_path / "keys"
    generate_keys(keys, ["front", "right"])
    sec = SecurityConfig("curve", keys)

    async def run() -> tuple[ServerStats, list[IngestedFrame], ZmqFrameReceiver]:
        ctx = zmq.asyncio.Context()
        stats = ServerStats(["front", "right"])
        got: list[IngestedFrame] = []
        rx = ZmqFrameReceiver(IngestConfig(bind="tcp://127.0.0.1:*", security=sec), stats,
                              got.append, context=ctx)
        await rx.start()
        assert rx.bound_endpoint is not None
        # a deep send queue: this test is about who may send, not about a busy socket
        liar = ZmqFrameSender(SenderConfig(server=rx.bound_endpoint, security=sec,
                                           key_name="right", sndhwm=64), context=ctx)
        honest = ZmqFrameSender(SenderConfig(server=rx.bound_endpoint, security=sec,
                                             key_name="front", sndhwm=64), context=ctx)
        hello = wire.ClientHello(pair="front", client_id="liar", calibration_id="c",
                                 width=32, height=24, fps=25.0)
        assert await liar.send_when_connected(hello.serialize(), timeout_s=0.5)
        await asyncio.sleep(0.1)
        await liar.send_parts(wire.ClientStats(pair="front", sent_ns=1,
                                               counters={"sent": 99}).serialize())
        for i in range(5):
            await liar.send(_packet_for("front", 100 + i))      # claims another pair
            await liar.send(_packet_for("right", 1 + i))        # its own pair: accepted
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.2)
        assert await honest.send_when_connected(_packet_for("front", 1).serialize(), 0.5)
        for i in range(1, 5):
            await honest.send(_packet_for("front", 1 + i))
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.3)
        assert liar.stats.dropped_busy == honest.stats.dropped_busy == 0
        liar.stop()
        honest.stop()
        await rx.stop()
        ctx.term()
        return stats, got, rx

    stats, got, rx = asyncio.run(run())
    snap = stats.snapshot()
    assert snap["pairs"]["right"]["received"] == 5, snap
    assert [f.trigger_index for f in got if f.pair == "right"] == [1, 2, 3, 4, 5]
    # the honest key's frames all arrive (its first may be superseded by the second, latest
    # wins); none of the liar's 'front' frames (100..104) does
    front = [f.trigger_index for f in got if f.pair == "front"]
    assert front[-4:] == [2, 3, 4, 5] and snap["pairs"]["front"]["received"] == 5
    assert snap["reject_reasons"].get("pair_key_mismatch") == 5 + 2   # frames + hello + stats
    assert snap["rejects_by_peer"].get("right") == 7
    assert "front" not in rx.clients and "front" not in rx.client_stats


def test_frames_larger_than_the_scene_are_refused_before_decoding(tmp_path: Path) -> None:
    from common.protocol.codecs import CodecLimits
    from render_server.ingest import limits_for_scene
    scene = parse_scene({**SCENE, "frames": {"width": 64, "height": 48}})
    lim = limits_for_scene(scene)
    assert (lim.max_width_px, lim.max_height_px) == (96, 76)
    cfg = IngestConfig.for_scene(scene, "tcp://127.0.0.1:*")
    assert cfg.limits == lim and not cfg.security.curve
    assert limits_for_scene(parse_scene(SCENE)) == CodecLimits(916, 736)   # 720x576 default

    async def run() -> tuple[ServerStats, list[IngestedFrame]]:
        ctx = zmq.asyncio.Context()
        stats = ServerStats(["front"])
        got: list[IngestedFrame] = []
        rx = ZmqFrameReceiver(cfg, stats, got.append, context=ctx)
        await rx.start()
        assert rx.bound_endpoint is not None
        tx = ZmqFrameSender(SenderConfig(server=rx.bound_endpoint, sndhwm=64), context=ctx)
        tx.start()
        await asyncio.sleep(0.2)
        await asyncio.sleep(0.05)
        await tx.send(_packet_for("front", 1, (64, 48)))
        await asyncio.sleep(0.05)
        await tx.send(_packet_for("front", 2, (200, 48)))     # wider than the scene allows
        await asyncio.sleep(0.05)
        await tx.send(_packet_for("front", 3, (64, 400)))     # taller
        await asyncio.sleep(0.05)
        await tx.send(_packet_for("front", 4, (80, 60)))      # within the slack
        await asyncio.sleep(0.4)
        tx.stop()
        await rx.stop()
        ctx.term()
        return stats, got

    stats, got = asyncio.run(run())
    assert [f.trigger_index for f in got] == [1, 4]
    snap = stats.snapshot()
    assert snap["reject_reasons"].get("size") == 2
    assert snap["pairs"]["front"]["received"] == 2


@pytest.mark.parametrize(("endpoint", "local"), [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.8.9.10:1", True), ("tcp://localhost:5555", True),
    ("tcp://[::1]:5555", True), ("ipc:///tmp/relief.sock", True), ("inproc://x", True),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://192.168.10.1:5555", False),
    ("tcp://render-host:5555", False), ("tcp://127.0.0.1;192.168.10.1:5555", False),
    ("tcp://192.168.10.11;127.0.0.1:5555", True), ("epgm://eth0;239.1.1.1:5555", False),
])
def test_loopback_endpoints(endpoint: str, local: bool) -> None:
    from common.protocol.security import is_loopback
    assert is_loopback(endpoint) is local


@pytest.mark.parametrize("name", ["one_pair", "four_pairs", "five_pairs"])
def test_loopback_scenes_run_without_keys_and_refuse_off_loopback(name: str) -> None:
    """common/scenes (the demo's base) run out of the box on loopback; the same scene
    bound on every interface (--bind tcp://0.0.0.0:P) or sent to another host refuses."""
    from common.scene import default_scene_path, load_scene
    scene = load_scene(default_scene_path().with_name(f"{name}.toml"))
    sec = SecurityConfig.from_scene(scene)
    assert sec.mode is None and not scene.server.security_explicit
    sec.check_endpoint(scene.server.address, role="server")
    sec.check_endpoint(scene.server.address, role="client")
    with pytest.raises(ConfigError, match=rf"{name}\.toml: key 'server\.keys_dir'.*relief keys"):
        ZmqFrameReceiver(IngestConfig.for_scene(scene, "tcp://0.0.0.0:5555"),
                         ServerStats([p.face for p in scene.pairs]), lambda frame: None)
    with pytest.raises(ConfigError, match="server.keys_dir"):
        ZmqFrameSender(SenderConfig(server="tcp://192.168.10.1:5555", security=sec))
