"""The render server's long-lived services, built once by the composition root (``main``).

``ServerOptions`` is one run's command line; ``ServerServices`` runs the asyncio side (trigger
clock and ZeroMQ ingest) on its own thread with a start/stop pair and hands every decoded
frame, as a relief face built by ``FaceCache`` on the decode thread, to the dual buffer;
``ViewControl`` places the virtual camera (scripted orbit or live inputs); ``load_plate``
and ``check_out_space`` are the scene's background and the ``--out`` disk check. None of
them touches OpenGL: the render loop (``render_loop.RenderLoop``) draws what they deliver.
"""

from __future__ import annotations

import asyncio
import logging
import math
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.camera import PinholeCamera
from common.errors import ConfigError, DiskFullError, ReliefError
from common.geometry import StereoRig
from common.scene import SceneConfig
from render_server.dual_buffer import DualBuffer
from render_server.ingest import (
    IngestConfig,
    IngestedFrame,
    ViewInterest,
    ZmqFrameReceiver,
    decode_reduction,
    decoded_camera,
)
from render_server.render import FaceTexture
from render_server.render.face import face_from_decoded
from render_server.stats import ServerStats
from render_server.trigger import TriggerClock

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class ServerOptions:
    """Command-line options of one server run."""

    bind: str
    headless: bool
    out: Path | None
    frames: int | None
    duration_s: float | None
    width: int
    height: int
    display_fps: float
    save_every: int
    orbit_deg_per_s: float
    trigger: bool
    control: str = "scripted"
    video: bool = True
    render_scale: float = 1.0
    #: --decode-reduction: frames decoded at 1/this of their size (None: what the view
    #: drawn at ``render_scale`` needs, ``ingest.decode_reduction``)
    decode_reduction: int | None = None
    #: --uniform-decode: every pair at ``decode_reduction``, whatever the view sees of it
    uniform_decode: bool = False
    #: --foxglove HOST:PORT: the live Foxglove view (render_server.foxglove_live), or None
    foxglove: str | None = None
    #: --status-every: stats.json rewritten this often while running (s)
    status_every_s: float = 2.0
    #: --absent-after: a pair with no frame this long after start is reported (s)
    absent_after_s: float = 10.0


def load_plate(scene: SceneConfig) -> tuple[int, int, int] | np.ndarray:
    """The background that replaces the blue screen: the scene's plate image, or its color."""
    path = scene.background.plate_image
    if path is None:
        return scene.background.plate_bgr
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError("cannot read the plate image", file=str(path),
                          key="background.plate_image", hint="give a PNG or JPEG file")
    return img

class ServerServices:
    """The asyncio side (trigger clock + ingest) on its own thread; start/stop pair."""

    def __init__(self, scene: SceneConfig, opts: ServerOptions, buffer: DualBuffer,
                 stats: ServerStats, faces: FaceCache) -> None:
        self.scene = scene
        self.faces = faces
        self.opts = opts
        self.buffer = buffer
        self.stats = stats
        reduction = opts.decode_reduction or decode_reduction(
            opts.render_scale, (opts.width, opts.height),
            (scene.frames.width, scene.frames.height))
        # pairs the view sees obliquely or not at all decoded coarser (ingest.ViewInterest)
        self.interest = None if opts.uniform_decode else ViewInterest(
            {p.face: faces.rig(p.face, scene.frames.width, scene.frames.height)
             .rect_left.centre_m for p in scene.pairs}, np.asarray(scene.box.centre_m),
            reduction=reduction)
        self.receiver = ZmqFrameReceiver(
            IngestConfig.for_scene(scene, opts.bind, reduction=reduction), stats,
            self._on_frame, on_pending=self._on_pending, interest=self.interest)
        self.clock = TriggerClock(scene.server.trigger_address, scene.frames.fps,
                                  file=str(scene.source_path) if scene.source_path else None) \
            if opts.trigger else None
        # the loop last: a scene the receiver refuses (keys missing) leaves no loop open
        # behind it for the interpreter to close at exit
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="server-loop",
                                        daemon=True)
        self.started = threading.Event()
        self._stopped = False

    def _on_pending(self, pair: str, trigger_index: int, coming: bool) -> None:
        if coming:
            self.buffer.expect(pair, trigger_index)
        else:
            self.buffer.forget(pair, trigger_index)

    def _on_frame(self, frame: IngestedFrame) -> None:
        # runs on a decode thread: the relief face and its texels are built here, so the GL
        # thread only copies them into textures
        if frame.pair not in self.buffer.pairs:
            self.stats.reject("unknown pair")
            return
        face = self.faces.face(frame)
        face.crop_texels  # noqa: B018 - computed (and cached) off the GL thread
        self.stats.stage("decode", time.time_ns() - frame.receive_ns)
        self.buffer.put(frame.pair, frame.trigger_index, face, frame.capture_ns,  # drops: on_drop
                        receive_wall_ns=frame.receive_ns)

    async def _start(self) -> None:
        await self.receiver.start()
        if self.clock is not None:
            await self.clock.start()

    async def _stop(self) -> None:
        if self.clock is not None:
            await self.clock.stop()
        await self.receiver.stop()

    def start(self) -> None:
        """Bind the ingest and the trigger socket; on failure (a BindError naming the scene
        key) whatever did start is stopped again before the error goes on."""
        self._thread.start()
        try:
            asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(10)
        except BaseException:
            self.stop()
            raise
        log.info("server listening on %s (trigger ticks on %s)", self.receiver.bound_endpoint,
                 self.scene.server.trigger_address if self.clock else "off")

    def stop(self) -> None:
        if self._stopped or not self._thread.is_alive():
            return
        self._stopped = True
        try:
            asyncio.run_coroutine_threadsafe(self._stop(), self.loop).result(10)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5)
            if not self._thread.is_alive():
                self.loop.close()


class FaceCache:
    """Turns decoded pair frames into renderer faces, one rig per pair and frame size."""

    def __init__(self, scene: SceneConfig) -> None:
        self.scene = scene
        self._rigs: dict[tuple[str, int, int], StereoRig] = {}

    def rig(self, pair: str, width: int, height: int) -> StereoRig:
        key = (pair, width, height)
        rig = self._rigs.get(key)
        if rig is None:   # decode threads may race here: both build the same rig, one wins
            rig = StereoRig.from_pair(self.scene.pair(pair), self.scene, size=(width, height))
            _ = rig.rect_left
            self._rigs[key] = rig
        return rig

    def placeholder_faces(self) -> list[FaceTexture]:
        """One face per pair at the scene's frame size (a full silhouette at mid height):
        what the renderer warms its programs up with before the first frame arrives."""
        w, h = self.scene.frames.width, self.scene.frames.height
        faces = []
        for pair in self.scene.pairs:
            rig = self.rig(pair.face, w, h)
            faces.append(FaceTexture(camera=rig.rect_left, color=np.zeros((h, w, 3), np.uint8),
                                     alpha=np.ones((h, w), np.uint8),
                                     height01=np.full((h, w), 0.5, np.float32),
                                     face=pair.face, box=self.scene.box))
        return faces

    def face(self, frame: IngestedFrame) -> FaceTexture:
        img = frame.image
        w, h = img.frame_size
        camera = decoded_camera(self.rig(frame.pair, w, h).rect_left, img)
        return face_from_decoded(camera, img, frame.pair, self.scene.box)


class ViewControl:
    """Where the virtual camera is: scripted orbit (headless, demos) or live inputs."""

    def __init__(self, scene: SceneConfig, opts: ServerOptions, window: Any = None) -> None:
        from render_server.input import CombinedInput, open_input
        from render_server.input.orbit import OrbitConfig, OrbitController, OrbitPose
        self.scene = scene
        self.opts = opts
        self._pose_cls = OrbitPose
        azimuths = []
        for p in scene.pairs:
            if p.rig is not None and p.rig.elevation_deg < 80:
                azimuths.append(p.rig.azimuth_deg)
        self.home_az = azimuths[0] if azimuths else 0.0
        # pairs all around: orbit; one or two pairs: swing in front of them
        self.full_orbit = len(azimuths) >= 3
        self.inputs = None
        self.orbit = None
        if opts.control != "scripted":
            table = dict(scene.input)
            orbit_cfg = OrbitConfig.from_mapping(table.get("orbit", {}))
            self.orbit = OrbitController(orbit_cfg, target_m=scene.box.centre_m,
                                         width=opts.width, height=opts.height)
            sources = []
            for kind in opts.control.split("+"):
                try:
                    sources.append(open_input(kind, table.get(kind, {}), window=window))
                except ReliefError as exc:   # a missing wheel must not stop the show
                    log.warning("input '%s' unavailable: %s", kind, exc)
            self.inputs = CombinedInput(sources) if sources else None

    def camera(self, t_s: float, dt_s: float) -> PinholeCamera:
        if self.orbit is not None and self.inputs is not None:
            return self.orbit.update(self.inputs.poll(), dt_s)
        if self.full_orbit:
            az = self.home_az + self.opts.orbit_deg_per_s * t_s
        else:
            az = self.home_az + 35.0 * math.sin(2 * math.pi * t_s * self.opts.orbit_deg_per_s
                                                / 360.0)
        pose = self._pose_cls(azimuth_deg=az, elevation_deg=10.0, radius_m=4.0)
        return pose.camera(self.scene.box.centre_m, self.opts.width, self.opts.height, 45.0)

    def close(self) -> None:
        if self.inputs is not None:
            self.inputs.close()

def check_out_space(out: Path, need_bytes: int) -> None:
    """DiskFullError when ``--out``'s disk has no room for ``need_bytes`` (the next frame):
    a headless run that can no longer save what it renders stops and says so."""
    try:
        free = shutil.disk_usage(out).free
    except OSError:
        return
    if free < need_bytes:
        raise DiskFullError(str(out), option="--out", free_bytes=free)
