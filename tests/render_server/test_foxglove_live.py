"""relief server --foxglove: a WebSocket client (``websockets``, speaking the Foxglove
protocol itself, not the SDK) receives the advertised channels and their messages; the
render loop's hand-over never blocks; off loopback needs security = "plain"."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from common.app.launch import free_port, write_run_scene
from common.errors import ConfigError
from common.geometry import StereoRig
from common.protocol.security import SecurityConfig
from render_server.foxglove_live import FoxgloveLiveConfig, check_bind, open_live
from render_server.render import FaceTexture

websockets = pytest.importorskip("websockets")
SUBPROTOCOL = "foxglove.sdk.v1"


def _decoder(channel: dict[str, Any]) -> Any:
    """A protobuf message class from the channel's advertised FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _watch(port: int, seconds: float, *, connect_s: float = 20.0) -> dict[str, Any]:
    """Subscribe to every channel the server advertises; count (and keep the last of)
    each topic's messages for ``seconds``."""
    from websockets.asyncio.client import connect
    deadline = time.monotonic() + connect_s
    while True:
        try:
            ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                               max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    channels: dict[int, dict[str, Any]] = {}
    subs: dict[int, str] = {}
    counts: dict[str, int] = {}
    last: dict[str, bytes] = {}
    first_at = None
    end = time.monotonic() + seconds + connect_s
    async with ws:
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                body = json.loads(msg)
                if body["op"] == "advertise":
                    new = []
                    for ch in body["channels"]:
                        channels[ch["id"]] = ch
                        sid = len(subs) + 1
                        subs[sid] = ch["topic"]
                        new.append({"id": sid, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            op, sid, _ts = struct.unpack_from("<BIQ", msg)
            if op != 1:
                continue
            topic = subs[sid]
            counts[topic] = counts.get(topic, 0) + 1
            last[topic] = msg[13:]
            if first_at is None:
                first_at = time.monotonic()
                end = first_at + seconds
    return {"channels": {c["topic"]: c for c in channels.values()}, "counts": counts,
            "last": last, "seconds": seconds}


def test_bind_rules() -> None:
    assert FoxgloveLiveConfig.parse(None).endpoint == "ws://127.0.0.1:8765"
    assert FoxgloveLiveConfig.parse("0.0.0.0:9000").port == 9000
    assert FoxgloveLiveConfig.parse(":9001").host == "127.0.0.1"
    with pytest.raises(ConfigError, match="--foxglove"):
        FoxgloveLiveConfig.parse("host:port")
    check_bind(FoxgloveLiveConfig.parse("127.0.0.1:9000"), SecurityConfig())
    check_bind(FoxgloveLiveConfig.parse("localhost:9000"), SecurityConfig())
    for mode, keys in ((None, None), ("curve", Path("/keys"))):
        with pytest.raises(ConfigError, match="no CURVE encryption") as exc:
            check_bind(FoxgloveLiveConfig.parse("0.0.0.0:9000"),
                       SecurityConfig(mode=mode, keys_dir=keys))
        assert "\n" not in str(exc.value) and "security = \"plain\"" in str(exc.value)
    check_bind(FoxgloveLiveConfig.parse("0.0.0.0:9000"), SecurityConfig(mode="plain"))


def test_live_view_publishes_every_channel_and_drops_rather_than_queues(
        tmp_path: Path) -> None:
    scene = write_run_scene(tmp_path / "s.toml", pairs=2, fps=25, size=(160, 128),
                            server_port=free_port(), trigger_port=free_port())
    port = free_port()
    live = open_live(scene, f"127.0.0.1:{port}", max_rate_hz=20.0)
    frames = {}
    for p in scene.pairs:
        rig = StereoRig.from_pair(p, scene)
        face = FaceTexture(camera=rig.rect_left, color=np.full((128, 160, 3), 90, np.uint8),
                           alpha=np.ones((128, 160), np.uint8),
                           height01=np.full((128, 160), 0.5, np.float32), face=p.face,
                           box=scene.box)
        frames[p.face] = SimpleNamespace(payload=face, capture_ns=time.time_ns())
    live.start()
    offer_s: list[float] = []
    stop = threading.Event()

    def render_loop() -> None:   # a render loop at 100 fps offering every set it takes
        while not stop.is_set():
            t0 = time.perf_counter()
            live.offer(SimpleNamespace(frames=frames))
            offer_s.append(time.perf_counter() - t0)
            time.sleep(0.01)

    feeder = threading.Thread(target=render_loop, daemon=True)
    feeder.start()
    try:
        seen = asyncio.run(_watch(live.port, 2.0))
    finally:
        stop.set()
        feeder.join(5)
        live.stop()
    topics = {"/tf", "/points"} | {f"/{p.face}/{k}" for p in scene.pairs
                                   for k in ("color", "depth", "calibration")}
    assert set(seen["channels"]) == topics
    assert {t: c["schemaName"] for t, c in seen["channels"].items()}["/points"] == \
        "foxglove.PointCloud"
    assert set(seen["counts"]) == topics and min(seen["counts"].values()) >= 5
    cloud = _decoder(seen["channels"]["/points"]).FromString(seen["last"]["/points"])
    assert cloud.point_stride == 16 and len(cloud.data) == 16 * 2 * 160 * 128
    depth = _decoder(seen["channels"]["/front/depth"]).FromString(seen["last"]["/front/depth"])
    assert depth.encoding == "16UC1" and len(depth.data) == 2 * 160 * 128
    stats = live.stats()
    # at most 20 sets/s published out of ~100 offered: the rest replaced, never queued
    assert stats["dropped_sets"] > stats["published_sets"] > 0 and stats["errors"] == 0
    assert max(offer_s) < 0.005 and float(np.median(offer_s)) < 1e-4


def _server_run(tmp_path: Path, name: str, scene_path: Path, port: int, recs: list[Path],
                foxglove_port: int | None, seconds: float) -> tuple[dict[str, Any],
                                                                  dict[str, Any] | None]:
    out = tmp_path / name
    cmd = [sys.executable, "-m", "common.app.cli", "server", "--scene", str(scene_path),
           "--headless", "--out", str(out), "--no-video", "--save-every", "1000",
           "--duration", str(seconds + 8), "--size", "192x160"]
    if foxglove_port is not None:
        cmd += ["--foxglove", f"127.0.0.1:{foxglove_port}"]
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    replay = subprocess.Popen([sys.executable, "-m", "common.app.cli", "replay", *map(str, recs),
                               "--server", f"tcp://127.0.0.1:{port}", "--loop", "--duration",
                               str(seconds + 8)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    seen = None
    try:
        if foxglove_port is not None:
            seen = asyncio.run(_watch(foxglove_port, seconds, connect_s=40.0))
        assert server.wait(90) == 0, server.stdout.read().decode() if server.stdout else ""
    finally:
        for proc in (server, replay):
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    return json.loads((out / "stats.json").read_text()), seen


@pytest.mark.slow
@pytest.mark.gl
def test_server_keeps_rendering_with_a_live_client(tmp_path: Path) -> None:
    port, tport = free_port(), free_port()
    scene_path = tmp_path / "scene.toml"
    write_run_scene(scene_path, pairs=3, fps=25, size=(160, 128), server_port=port,
                    trigger_port=tport)
    recs = []
    for face in ("front", "right", "back"):
        rec = tmp_path / f"{face}.relrec"
        subprocess.run([sys.executable, "-m", "common.app.cli", "record", "--scene",
                        str(scene_path),
                        "--pair", face, "--out", str(rec), "--frames", "25", "--depth", "gt"],
                       check=True, capture_output=True, timeout=120)
        recs.append(rec)
    base, _ = _server_run(tmp_path, "plain", scene_path, port, recs, None, 6.0)
    fox_port = free_port()
    with_live, seen = _server_run(tmp_path, "live", scene_path, port, recs, fox_port, 6.0)
    assert seen is not None
    rate = {t: n / seen["seconds"] for t, n in seen["counts"].items()}
    print(f"\nrender_fps without --foxglove {base['render_fps']:.1f}, with a live client "
          f"{with_live['render_fps']:.1f}; foxglove messages/s {sum(rate.values()):.1f} "
          f"({rate.get('/points', 0):.1f} clouds/s), {with_live['foxglove']}")
    assert set(seen["counts"]) == set(seen["channels"]) and len(seen["channels"]) == 11
    assert min(seen["counts"].values()) >= 3
    assert with_live["foxglove"]["published_sets"] > 0
    # the render loop keeps its rate (noisy shared host: a generous bound)
    assert with_live["render_fps"] >= 0.6 * base["render_fps"]
    assert with_live["frames_displayed"] >= 0.6 * base["frames_displayed"]


def test_server_refuses_foxglove_off_loopback_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from common.app.cli import main as relief
    scene = tmp_path / "scene.toml"
    write_run_scene(scene, pairs=1, fps=25, size=(96, 80), server_port=free_port(),
                    trigger_port=free_port())
    status = relief(["server", "--scene", str(scene), "--headless", "--out",
                     str(tmp_path / "out"), "--foxglove", "0.0.0.0:8765"])
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1
    assert "--foxglove" in err and "no CURVE encryption" in err
