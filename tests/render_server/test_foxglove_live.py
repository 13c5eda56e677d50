"""relief server --foxglove: WebSocket clients receive the advertised channels and messages
that decode to the frames' values: a Python client (``websockets``, speaking the Foxglove
protocol itself, not the SDK) with either subprotocol, and the official npm client library
where node is present; the render loop's hand-over never blocks; what is not subscribed is
not encoded; a 720x576 pair fits a laptop's link; off loopback needs security = "plain"."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import shutil
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.app.launch import free_port, write_run_scene
from common.errors import ConfigError
from common.geometry import StereoRig
from common.points import depth_image_mm, pair_points
from common.protocol.security import SecurityConfig
from common.scene import SceneConfig, default_scene_path
from render_server.foxglove_live import (
    SUBPROTOCOL_SDK,
    SUBPROTOCOL_WS,
    FoxgloveLiveConfig,
    check_bind,
    open_live,
)
from render_server.render import FaceTexture

websockets = pytest.importorskip("websockets")
W, H = 160, 128
#: the npm packages the official-client test installs (pinned: the library the issue names)
NPM_PACKAGES = ["@foxglove/ws-protocol@0.8.0", "ws@8"]


def _decoder(channel: dict[str, Any]) -> Any:
    """A protobuf message class from the channel's advertised FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _watch(port: int, seconds: float, *, connect_s: float = 20.0,
                 subprotocol: str = SUBPROTOCOL_SDK,
                 topics: set[str] | None = None) -> dict[str, Any]:
    """Subscribe to every channel the server advertises (or to ``topics``); count (and keep
    the last of) each topic's messages and bytes for ``seconds`` after the first one."""
    from websockets.asyncio.client import connect
    deadline = time.monotonic() + connect_s
    while True:
        try:
            ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol],
                               max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    channels: dict[int, dict[str, Any]] = {}
    subs: dict[int, str] = {}
    counts: dict[str, int] = {}
    sizes: dict[str, int] = {}
    last: dict[str, bytes] = {}
    first_at = None
    end = time.monotonic() + seconds + connect_s
    async with ws:
        chosen = ws.subprotocol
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
                        if topics is not None and ch["topic"] not in topics:
                            continue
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
            sizes[topic] = sizes.get(topic, 0) + len(msg)
            last[topic] = msg[13:]
            if first_at is None:
                first_at = time.monotonic()
                end = first_at + seconds
    return {"channels": {c["topic"]: c for c in channels.values()}, "counts": counts,
            "bytes": sizes, "last": last, "seconds": seconds, "subprotocol": chosen}


def _tilted_scene(path: Path, pairs: int, size: tuple[int, int] = (W, H)) -> SceneConfig:
    """A run scene whose cameras sit 15 degrees above the box centre (a level camera's
    rotation is a half turn, symmetric: its pose reads the same transposed)."""
    base = path.with_name("tilted_pairs.toml")
    base.write_text(default_scene_path().with_name("five_pairs.toml").read_text().replace(
        "elevation_deg = 0,", "elevation_deg = 15,"))
    return write_run_scene(path, pairs=pairs, fps=25, size=size, server_port=free_port(),
                           trigger_port=free_port(), base=base)


def _frames(scene: SceneConfig) -> dict[str, Any]:
    """A frame set of textured faces: colors vary per pixel, an elliptic silhouette, a
    height ramp across it."""
    ys, xs = np.mgrid[0:H, 0:W]
    color = np.stack([xs * 255 // W, ys * 255 // H, (xs + 2 * ys) % 256], -1).astype(np.uint8)
    alpha = ((xs - W / 2) / (0.4 * W)) ** 2 + ((ys - H / 2) / (0.45 * H)) ** 2 <= 1
    height = (0.3 + 0.4 * xs / W).astype(np.float32)
    frames = {}
    for p in scene.pairs:
        rig = StereoRig.from_pair(p, scene)
        face = FaceTexture(camera=rig.rect_left, color=color, alpha=alpha.astype(np.uint8),
                           height01=height, face=p.face, box=scene.box)
        frames[p.face] = SimpleNamespace(payload=face, capture_ns=time.time_ns())
    return frames


class _Feeder:
    """A render loop at 100 fps offering every set it takes; times each offer."""

    def __init__(self, live: Any, frames: dict[str, Any]) -> None:
        self.offer_s: list[float] = []
        self._stop = threading.Event()

        def loop() -> None:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                live.offer(SimpleNamespace(frames=frames))
                self.offer_s.append(time.perf_counter() - t0)
                time.sleep(0.01)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _live_run(scene: SceneConfig, frames: dict[str, Any], watch: Any, **kw: Any
              ) -> tuple[Any, dict[str, Any], list[float]]:
    live = open_live(scene, f"127.0.0.1:{free_port()}", **kw)
    live.start()
    feeder = _Feeder(live, frames)
    try:
        seen = watch(live.port)
    finally:
        feeder.stop()
        live.stop()
    return live, seen, feeder.offer_s


def _check_values(seen: dict[str, Any], scene: SceneConfig, frames: dict[str, Any],
                  max_points: int) -> None:
    """Depth, /tf, calibration and /points of the last messages against the frames."""
    tf = _decoder(seen["channels"]["/tf"]).FromString(seen["last"]["/tf"])
    poses = {t.child_frame_id: t for t in tf.transforms}
    cloud = _decoder(seen["channels"]["/points"]).FromString(seen["last"]["/points"])
    assert cloud.point_stride == 16
    rec = np.frombuffer(cloud.data, np.dtype([("p", "<f4", 3), ("c", "u1", 4)]))
    every = {}
    for pair, f in frames.items():
        face = f.payload
        pts = pair_points(face.camera, face.color, face.alpha != 0, face.height01, scene.box,
                          pair)
        every.update({p.tobytes(): c for p, c in zip(pts.points_m, pts.colors_rgb,
                                                      strict=True)})
        # depth: a 16-bit PNG of the millimetres, lossless
        depth = _decoder(seen["channels"][f"/{pair}/depth"]).FromString(
            seen["last"][f"/{pair}/depth"])
        assert depth.format == "png"
        mm = cv2.imdecode(np.frombuffer(depth.data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16 and np.array_equal(mm, depth_image_mm(pts, W, H))
        assert int((mm > 0).sum()) == len(pts) > 1000
        calib = _decoder(seen["channels"][f"/{pair}/calibration"]).FromString(
            seen["last"][f"/{pair}/calibration"])
        K = np.array(calib.K).reshape(3, 3)
        assert np.allclose(K, face.camera.K)
        # a pixel back-projected through K and /tf lands on the frame's point
        t = poses[f"{pair}_camera"]
        q, c = t.rotation, t.translation
        R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        z = mm[pts.pixels[:, 1], pts.pixels[:, 0]] / 1000.0
        rays = np.stack([pts.pixels[:, 0], pts.pixels[:, 1], np.ones(len(pts))], -1) @ \
            np.linalg.inv(K).T
        world = np.array([c.x, c.y, c.z]) + (rays * z[:, None]) @ R.T
        err = np.linalg.norm(world - pts.points_m, axis=1)
        assert err.max() < 0.6e-3        # whole millimetres along the ray
    # /points: frames' own points with their colors, within the per-pair budget
    assert len(frames) * max_points >= len(rec) >= len(frames) * max_points // 4
    got = [every.get(p.tobytes()) for p in rec["p"]]
    assert all(g is not None for g in got)
    assert np.array_equal(np.array(got), rec["c"][:, :3]) and np.all(rec["c"][:, 3] == 255)


def test_bind_rules_and_options() -> None:
    assert FoxgloveLiveConfig.parse(None).endpoint == "ws://127.0.0.1:8765"
    assert FoxgloveLiveConfig.parse("0.0.0.0:9000").port == 9000
    assert FoxgloveLiveConfig.parse(":9001").host == "127.0.0.1"
    cfg = FoxgloveLiveConfig.parse("127.0.0.1:9002,rate=5,points=2000")
    assert (cfg.port, cfg.max_rate_hz, cfg.max_points_per_pair) == (9002, 5.0, 2000)
    assert FoxgloveLiveConfig.parse(",rate=2").endpoint == "ws://127.0.0.1:8765"
    with pytest.raises(ConfigError, match="--foxglove"):
        FoxgloveLiveConfig.parse("host:port")
    with pytest.raises(ConfigError, match="did you mean 'rate"):
        FoxgloveLiveConfig.parse("127.0.0.1:9000,rat=5")
    with pytest.raises(ConfigError, match="points must be above 0"):
        FoxgloveLiveConfig.parse("127.0.0.1:9000,points=0")
    check_bind(FoxgloveLiveConfig.parse("127.0.0.1:9000"), SecurityConfig())
    check_bind(FoxgloveLiveConfig.parse("localhost:9000"), SecurityConfig())
    for mode, keys in ((None, None), ("curve", Path("/keys"))):
        with pytest.raises(ConfigError, match="no CURVE encryption") as exc:
            check_bind(FoxgloveLiveConfig.parse("0.0.0.0:9000"),
                       SecurityConfig(mode=mode, keys_dir=keys))
        assert "\n" not in str(exc.value) and "security = \"plain\"" in str(exc.value)
    check_bind(FoxgloveLiveConfig.parse("0.0.0.0:9000"), SecurityConfig(mode="plain"))


def test_live_view_sends_the_frames_values_and_drops_rather_than_queues(
        tmp_path: Path) -> None:
    scene = _tilted_scene(tmp_path / "s.toml", pairs=2)
    frames = _frames(scene)
    live, seen, offer_s = _live_run(scene, frames,
                                    lambda port: asyncio.run(_watch(port, 2.0)),
                                    max_rate_hz=20.0)
    assert seen["subprotocol"] == SUBPROTOCOL_SDK
    topics = {"/tf", "/points"} | {f"/{p.face}/{k}" for p in scene.pairs
                                   for k in ("color", "depth", "calibration")}
    assert set(seen["channels"]) == topics
    schemas = {t: c["schemaName"] for t, c in seen["channels"].items()}
    assert schemas["/points"] == "foxglove.PointCloud"
    assert schemas["/front/depth"] == schemas["/front/color"] == "foxglove.CompressedImage"
    assert set(seen["counts"]) == topics and min(seen["counts"].values()) >= 5
    _check_values(seen, scene, frames, FoxgloveLiveConfig().max_points_per_pair)
    stats = live.stats()
    assert stats["clients"] == {SUBPROTOCOL_SDK: 1, SUBPROTOCOL_WS: 0}
    # at most 20 sets/s published out of ~100 offered: the rest replaced, never queued
    assert stats["dropped_sets"] > stats["published_sets"] > 0 and stats["errors"] == 0
    assert max(offer_s) < 0.005 and float(np.median(offer_s)) < 1e-4


def test_a_foxglove_websocket_v1_client_gets_the_same_view(tmp_path: Path) -> None:
    """The subprotocol's older name (@foxglove/ws-protocol, older Foxglove and Lichtblick
    apps) is accepted and answered with that name; the messages are the same."""
    scene = _tilted_scene(tmp_path / "s.toml", pairs=1)
    frames = _frames(scene)
    live, seen, _ = _live_run(scene, frames, lambda port: asyncio.run(
        _watch(port, 1.0, subprotocol=SUBPROTOCOL_WS)), max_rate_hz=20.0, max_points_per_pair=500)
    assert seen["subprotocol"] == SUBPROTOCOL_WS
    assert min(seen["counts"].values()) >= 3 and len(seen["counts"]) == 5
    _check_values(seen, scene, frames, 500)
    assert live.stats()["clients"] == {SUBPROTOCOL_SDK: 0, SUBPROTOCOL_WS: 1}


def test_a_client_offering_neither_subprotocol_is_told_which_to_use(tmp_path: Path) -> None:
    scene = _tilted_scene(tmp_path / "s.toml", pairs=1)
    live = open_live(scene, f"127.0.0.1:{free_port()}")
    live.start()

    async def ask(protocol_header: str) -> bytes:
        reader, writer = await asyncio.open_connection("127.0.0.1", live.port)
        writer.write(("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                      "Connection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
                      "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                      f"{protocol_header}\r\n").encode())
        await writer.drain()
        answer = await asyncio.wait_for(reader.read(), 10)
        writer.close()
        return answer

    try:
        for header in ("", "Sec-WebSocket-Protocol: ros.bridge.v2\r\n"):
            answer = asyncio.run(ask(header)).decode()
            assert answer.startswith("HTTP/1.1 400")
            assert SUBPROTOCOL_SDK in answer and SUBPROTOCOL_WS in answer
        assert "ros.bridge.v2" in answer
        assert live.stats()["clients_refused"] == 2
    finally:
        live.stop()


def test_channels_nobody_subscribed_are_not_encoded(tmp_path: Path) -> None:
    scene = _tilted_scene(tmp_path / "s.toml", pairs=2)
    live, seen, _ = _live_run(scene, _frames(scene), lambda port: asyncio.run(
        _watch(port, 1.0, topics={"/front/color"})), max_rate_hz=20.0)
    assert set(seen["counts"]) == {"/front/color"} and seen["counts"]["/front/color"] >= 5
    stats = live.stats()
    # one message a published set: the color the client asked for, nothing else encoded
    assert stats["messages"] == stats["published_sets"] >= seen["counts"]["/front/color"]


def _npm_client(cache: Path) -> Path | None:
    """node_modules holding the pinned npm client packages (installed once into pytest's
    cache), or None when node / npm or the registry is not there."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        return None
    modules = cache / "node_modules"
    if not (modules / "@foxglove" / "ws-protocol" / "package.json").is_file():
        try:   # offline: fail fast rather than retry for minutes
            done = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--no-save",
                                   "--fetch-retries=1", "--fetch-timeout=20000",
                                   "--prefix", str(cache), *NPM_PACKAGES],
                                  capture_output=True, text=True, timeout=90, check=False)
        except subprocess.TimeoutExpired:
            return None
        if done.returncode != 0:
            return None
    return modules


@pytest.mark.slow
def test_the_official_npm_client_library_receives_every_channel(
        tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """FoxgloveClient of @foxglove/ws-protocol 0.8 (subprotocol foxglove.websocket.v1), the
    library Foxglove's own and many third-party clients are built on."""
    modules = _npm_client(Path(request.config.cache.mkdir("npm-foxglove-client")))
    if modules is None:
        pytest.skip("node and npm, or the npm registry, are not available: cannot install "
                    f"{' '.join(NPM_PACKAGES)}")
    scene = _tilted_scene(tmp_path / "s.toml", pairs=2)
    script = Path(__file__).with_name("foxglove_ws_client.js")

    def watch(port: int) -> dict[str, Any]:
        done = subprocess.run(["node", str(script), str(port), "2"], capture_output=True,
                              text=True, timeout=60, check=False,
                              env={**os.environ, "NODE_PATH": str(modules)})
        assert done.returncode == 0, done.stdout + done.stderr
        return dict(json.loads(done.stdout.strip().splitlines()[-1]))

    live, seen, _ = _live_run(scene, _frames(scene), watch, max_rate_hz=10.0)
    print(f"\n@foxglove/ws-protocol FoxgloveClient over {seen['subprotocol']}: messages "
          f"per channel in 2 s {json.dumps(dict(sorted(seen['counts'].items())))}")
    assert seen["subprotocol"] == SUBPROTOCOL_WS
    topics = {"/tf", "/points"} | {f"/{p.face}/{k}" for p in scene.pairs
                                   for k in ("color", "depth", "calibration")}
    assert set(seen["schemas"]) == set(seen["counts"]) == topics
    assert min(seen["counts"].values()) >= 10      # 10 sets/s for 2 s, less start-up
    assert live.stats()["clients"][SUBPROTOCOL_WS] == 1


@pytest.mark.slow
def test_a_720x576_pair_fits_a_laptop_link(tmp_path: Path) -> None:
    """The defaults (10 sets/s, PNG depth, 4000 points a pair, JPEG 80) on ground-truth
    frames of the walker at 720x576: Mbit/s per pair as a subscribed client receives it."""
    from common.app.cli import main as relief
    from common.export.take import Take
    from render_server.render.face import face_from_decoded
    scene = _tilted_scene(tmp_path / "s.toml", pairs=2, size=(720, 576))
    recs = []
    for p in scene.pairs:
        rec = tmp_path / f"{p.face}.relrec"
        assert relief(["record", "--scene", str(tmp_path / "s.toml"), "--pair", p.face,
                       "--out", str(rec), "--frames", "2", "--depth", "gt"]) == 0
        recs.append(rec)
    fs = next(Take(recs, scene).frame_sets(1, 2))
    frames = {pair: SimpleNamespace(payload=face_from_decoded(f.camera, f.image, pair,
                                                              scene.box),
                                    capture_ns=time.time_ns())
              for pair, f in fs.frames.items()}
    live, seen, _ = _live_run(scene, frames, lambda port: asyncio.run(_watch(port, 3.0)))
    mbit = sum(seen["bytes"].values()) * 8 / seen["seconds"] / 1e6 / len(frames)
    kb = {t: round(b / seen["counts"][t] / 1e3, 1) for t, b in sorted(seen["bytes"].items())}
    print(f"\nlive view at the defaults, 720x576: {mbit:.2f} Mbit/s per pair; kB per "
          f"message {kb}; {live.stats()}")
    assert len(seen["counts"]) == 8 and min(seen["counts"].values()) >= 20
    # measured 7.1-7.8 Mbit/s per pair (target 10); bound +15 %
    assert mbit <= 9.0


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
