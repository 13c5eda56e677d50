"""deploy/scenes: every studio scene streams over CURVE, shown on real ZeroMQ sockets.

Each file is loaded as shipped: it must write ``security = "curve"`` and a ``keys_dir``, and
with that folder empty neither a server nor a client of it starts. The same file with its
security lines taken out refuses to start off loopback (naming ``server.keys_dir`` and
``relief keys``), and with ``security = "plain"`` written out it warns. Then keys for its
pairs are made with ``relief keys``' own code in a temporary ``keys_dir``, the scene is
pointed there, and a real CURVE ingest (bound on loopback in place of the studio address,
which this host does not have) receives a hello and a frame from a real CURVE sender for
every pair, while a well-formed key outside the allowlist gets nothing through.
"""

from __future__ import annotations

import asyncio
import logging
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq.asyncio

from capture_client.sender import SenderConfig, ZmqFrameSender
from common.app.keys import generate_keys
from common.errors import ConfigError
from common.protocol import wire
from common.protocol.security import SecurityConfig, is_loopback
from common.scene import SceneConfig, load_scene, parse_scene
from render_server.ingest import IngestConfig, IngestedFrame, ZmqFrameReceiver
from render_server.stats import ServerStats

ROOT = Path(__file__).resolve().parents[2]
SCENES = sorted((ROOT / "deploy" / "scenes").glob("*.toml"))


def _with_keys(scene: SceneConfig, keys_dir: Path) -> SceneConfig:
    return replace(scene, server=replace(scene.server, keys_dir=keys_dir))


def _receiver(scene: SceneConfig, bind: str, got: list[IngestedFrame] | None = None,
              ctx: zmq.asyncio.Context | None = None) -> ZmqFrameReceiver:
    stats = ServerStats([p.face for p in scene.pairs])
    sink: list[IngestedFrame] = got if got is not None else []
    return ZmqFrameReceiver(IngestConfig.for_scene(scene, bind), stats, sink.append,
                            context=ctx)


def _packet(pair: str, trigger: int) -> wire.FramePacket:
    h, w = 24, 32
    return wire.FramePacket.from_images(
        pair=pair, trigger_index=trigger, capture_ns=1, send_ns=1, calibration_id="c",
        bgr=np.full((h, w, 3), 90, np.uint8), mask=np.ones((h, w), bool),
        height01=np.full((h, w), 0.5, np.float32))


def _toml(path: Path) -> dict[str, Any]:
    return tomllib.loads(path.read_text(encoding="utf-8"))


def test_there_are_studio_scenes() -> None:
    assert len(SCENES) >= 3, SCENES


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_studio_scene_is_curve_and_needs_its_keys(path: Path, tmp_path: Path) -> None:
    scene = load_scene(path)
    assert scene.server.security == "curve" and scene.server.security_explicit, path.name
    assert scene.server.keys_dir is not None, path.name
    assert not is_loopback(scene.server.address)   # a studio network: the case that matters
    # an empty keys folder (the shipped /etc/relief/keys may exist on a studio host)
    empty = _with_keys(scene, tmp_path / "no-keys")
    security = SecurityConfig.from_scene(empty)
    assert security.curve
    with pytest.raises(ConfigError, match=r"server\.key_secret.*relief keys"):
        _receiver(empty, "tcp://127.0.0.1:*")
    pair = scene.pairs[0].face
    with pytest.raises(ConfigError, match=rf"clients/{pair}\.key_secret.*relief keys"):
        ZmqFrameSender(SenderConfig(server=scene.server.address, security=security,
                                    key_name=pair))


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_studio_scene_without_security_lines_refuses_and_plain_warns(
        path: Path, caplog: pytest.LogCaptureFixture) -> None:
    data = _toml(path)
    del data["server"]["security"], data["server"]["keys_dir"]
    silent = parse_scene(data, file=str(path), base_dir=path.parent)
    assert SecurityConfig.from_scene(silent).mode is None
    for make in (lambda: _receiver(silent, silent.server.address),
                 lambda: ZmqFrameSender(SenderConfig(
                     server=silent.server.address, security=SecurityConfig.from_scene(silent),
                     key_name=silent.pairs[0].face))):
        with pytest.raises(ConfigError) as err:
            make()
        text = str(err.value)
        assert "server.keys_dir" in text and "relief keys" in text and "\n" not in text
        assert path.name in text
    data["server"]["security"] = "plain"
    plain = parse_scene(data, file=str(path), base_dir=path.parent)
    with caplog.at_level(logging.WARNING, logger="common.protocol.security"):
        ZmqFrameSender(SenderConfig(server=plain.server.address,
                                    security=SecurityConfig.from_scene(plain)))
        _receiver(plain, "tcp://0.0.0.0:*")   # built, not bound: the warning comes first
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2 and all('security = "plain"' in w for w in warnings), warnings
    assert "client connects to" in warnings[0] and "server binds" in warnings[1]


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_studio_scene_streams_over_curve_sockets(path: Path, tmp_path: Path) -> None:
    shipped = load_scene(path)
    pairs = [p.face for p in shipped.pairs]
    keys = tmp_path / "keys"
    generate_keys(keys, pairs)
    scene = _with_keys(shipped, keys)
    rogue = tmp_path / "rogue"
    generate_keys(rogue, [pairs[0]])
    (rogue / "server.key").write_bytes((keys / "server.key").read_bytes())

    async def run() -> tuple[ZmqFrameReceiver, list[IngestedFrame]]:
        ctx = zmq.asyncio.Context()
        got: list[IngestedFrame] = []
        rx = _receiver(scene, "tcp://127.0.0.1:*", got, ctx)
        assert rx.config.security.curve
        await rx.start()
        assert rx.bound_endpoint is not None
        security = SecurityConfig.from_scene(scene)
        senders = [ZmqFrameSender(SenderConfig(server=rx.bound_endpoint, security=security,
                                               key_name=pair, sndhwm=16), context=ctx)
                   for pair in pairs]
        intruder = ZmqFrameSender(SenderConfig(
            server=rx.bound_endpoint, security=SecurityConfig("curve", rogue),
            key_name=pairs[0], sndhwm=16), context=ctx)
        for pair, sender in [*zip(pairs, senders, strict=True), (pairs[0], intruder)]:
            hello = wire.ClientHello(pair=pair, client_id=f"test-{pair}", calibration_id="c",
                                     width=32, height=24, fps=25.0)
            await sender.send_when_connected(hello.serialize(), timeout_s=1.0)
            await sender.send(_packet(pair, 1000 if sender is intruder else 1))
        for _ in range(100):
            if len(got) >= len(pairs):
                break
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)   # time for an intruder's frame to arrive if it could
        for sender in [*senders, intruder]:
            sender.stop()
        await rx.stop()
        ctx.term()
        return rx, got

    rx, got = asyncio.run(run())
    assert sorted(f.pair for f in got) == sorted(pairs)
    assert all(f.trigger_index == 1 for f in got)     # nothing of the intruder's
    assert sorted(rx.clients) == sorted(pairs)
    assert all(h.client_id == f"test-{p}" for p, h in rx.clients.items())
    assert rx.stats.snapshot()["reject_reasons"].get("auth_unknown_key", 0) >= 1
