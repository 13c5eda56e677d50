"""``synthetic://PAIR/SIDE``: the ground-truth walker as a live camera, at the scene's rate.

Renders the scene's synthetic figure through the pair's *physical* (unrectified) camera, so
the client rectifies, mattes and matches it exactly as it would a real camera's frames.
``?look=NAME`` dresses the figure in a named look (common.synthetic.looks) and
``?camera=ideal|dv|dv_progressive`` picks the camera model (default: dv with a look,
ideal without), through the same function the ground truth uses
(common.synthetic.groundtruth.camera_frames); both cameras of a pair must name the same.
Ray-casting a frame costs more than a frame period on a small CPU, so one walking cycle is
rendered once (shared by both cameras of the pair, cached on disk by scene, pair, size and
length) and then played in a loop at the scene's fps; every frame carries its trigger id
(the global frame index), like a hardware-triggered camera.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from capture_client.sources.base import Pacer, SourceConfig, SourceUri, ThreadedFrameSource
from common.errors import ConfigError, SourceEnded

if TYPE_CHECKING:
    from capture_client.sync import TriggerTickListener
from common.geometry import StereoRig
from common.scene import SceneConfig
from common.synthetic.groundtruth import camera_frames, resolve_camera
from common.synthetic.looks import check_look

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "relief" / "synthetic"


@dataclass(frozen=True)
class SyntheticCycleConfig:
    """How many frames one rendered loop holds, at which size, and where it is cached."""

    frames: int = 50
    width: int | None = None
    height: int | None = None
    hard_case: str | None = None
    cache_dir: Path | None = None
    #: None: the ``look`` / ``camera`` parameters of the pair's source URIs
    look: str | None = None
    camera: str | None = None


def _uri_look(scene: SceneConfig, face: str) -> tuple[str | None, str | None]:
    """(look, camera) named by the pair's two ``synthetic://`` URIs (they must agree)."""
    pair = scene.pair(face)
    found = []
    for uri in (pair.left, pair.right):
        u = SourceUri.parse(uri)
        found.append((u.params.get("look"), u.params.get("camera")))
    if found[0] != found[1]:
        raise ConfigError(f"the two cameras of pair '{face}' name different looks/cameras "
                          f"({pair.left} vs {pair.right})", key=f"pairs.{face}",
                          hint="give both URIs the same ?look=...&camera=...")
    return found[0]


class SyntheticCycle:
    """One pair's rendered loop of raw left/right frames, shared by its two sources."""

    def __init__(self, scene: SceneConfig, face: str, config: SyntheticCycleConfig) -> None:
        size = None
        if config.width and config.height:
            size = (config.width, config.height)
        self.scene = scene
        self.face = face
        self.config = config
        self.rig = StereoRig.from_pair(scene.pair(face), scene, size=size)
        uri_look, uri_camera = _uri_look(scene, face)
        self.look = config.look if config.look is not None else uri_look
        if self.look is not None:
            check_look(self.look, key=f"pairs.{face}.left")
        self.camera, _model = resolve_camera(
            self.look, config.camera if config.camera is not None else uri_camera)
        self._lock = threading.Lock()
        self._frames: tuple[NDArray[np.uint8], NDArray[np.uint8]] | None = None

    @property
    def fps(self) -> float:
        return self.scene.frames.fps

    def _cache_path(self) -> Path | None:
        if self.config.cache_dir is None:
            return None
        key = f"{self.scene.scene_id}-{self.scene.seed}-{self.face}-{self.rig.left.width}x" \
              f"{self.rig.left.height}-{self.config.frames}-{self.config.hard_case}-v1"
        if self.look is not None or self.camera != "ideal":
            key += f"-{self.look}-{self.camera}-v1"
        return self.config.cache_dir / (hashlib.sha1(key.encode()).hexdigest()[:16] + ".npy")

    def frames(self) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """(left, right) stacks, (N, H, W, 3) uint8; rendered on first use (thread-safe)."""
        with self._lock:
            if self._frames is None:
                self._frames = self._load_or_render()
            return self._frames

    def _load_or_render(self) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        path = self._cache_path()
        n, w, h = self.config.frames, self.rig.left.width, self.rig.left.height
        if path is not None and path.exists():
            try:
                data = np.load(path, mmap_mode="r")
                if data.shape == (2, n, h, w, 3):
                    return data[0], data[1]
            except (OSError, ValueError):
                log.warning("synthetic cache %s is unreadable; rendering again", path)
        out = np.empty((2, n, h, w, 3), np.uint8)
        log.info("rendering %d synthetic frames of pair '%s' at %dx%d (look %s, camera %s)",
                 n, self.face, w, h, self.look or "default", self.camera)
        for i in range(n):
            out[0, i], out[1, i] = camera_frames(
                self.scene, self.face, i / self.fps, size=(w, h),
                hard_case=self.config.hard_case, look=self.look, camera=self.camera)
            if (i + 1) % 10 == 0 or i + 1 == n:
                log.info("pair '%s': rendered %d/%d synthetic frames", self.face, i + 1, n)
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".tmp{os.getpid()}")
                with open(tmp, "wb") as fh:
                    np.save(fh, out)
                tmp.replace(path)
            except OSError as exc:  # a read-only cache only costs time, never correctness
                log.warning("cannot cache synthetic frames in %s: %s", path.parent, exc)
        return out[0], out[1]


class SyntheticSource(ThreadedFrameSource):
    """One camera (left or right) of a synthetic pair, delivering the loop at the fps."""

    trust_monotonic_timestamps = True

    def __init__(self, config: SourceConfig, cycle: SyntheticCycle, side: str, *,
                 max_frames: int | None = None,
                 trigger: TriggerTickListener | None = None) -> None:
        super().__init__(config, backpressure=not config.pace)
        if side not in ("left", "right"):
            raise ConfigError(f"synthetic source side must be 'left' or 'right', got '{side}'",
                              key="source")
        self.cycle = cycle
        self.side = side
        self.max_frames = max_frames
        self._index = 0
        self._last_tick = -1
        self._trigger = trigger
        self._pacer = Pacer(cycle.fps if config.pace else None)

    @classmethod
    def from_uri(cls, uri: str, scene: SceneConfig, *, cycle: SyntheticCycle | None = None,
                 pace: bool = True, max_frames: int | None = None,
                 cycle_config: SyntheticCycleConfig | None = None,
                 trigger: TriggerTickListener | None = None) -> ThreadedFrameSource:
        """``synthetic://FACE/SIDE[?frames=N]``; pass the pair's shared ``cycle`` if made.
        ``?board=charuco`` is the calibration walk instead of the walker
        (``capture_client.sources.synthetic_board``)."""
        u = SourceUri.parse(uri)
        if "board" in u.params:
            from capture_client.sources.synthetic_board import SyntheticBoardSource
            return SyntheticBoardSource.from_uri(uri, scene, pace=pace, trigger=trigger)
        u.check_params({"frames", "look", "camera"})
        face, _, side = u.location.strip("/").partition("/")
        if cycle is None:
            cfg = cycle_config or SyntheticCycleConfig()
            n = u.get_int("frames", cfg.frames)
            cfg = SyntheticCycleConfig(frames=n or cfg.frames, width=cfg.width,
                                       height=cfg.height, hard_case=cfg.hard_case,
                                       cache_dir=cfg.cache_dir, look=cfg.look,
                                       camera=cfg.camera)
            cycle = SyntheticCycle(scene, face, cfg)
        elif cycle.face != face:
            raise ConfigError(f"synthetic source '{uri}' is for pair '{face}', not "
                              f"'{cycle.face}'", key="source")
        return cls(SourceConfig(name=f"{face}.{side}", fps=scene.frames.fps, pace=pace),
                   cycle, side or "left", max_frames=max_frames, trigger=trigger)

    def open_device(self) -> None:
        self.cycle.frames()   # render (or load) before the first frame is due
        if self._trigger is not None:
            # a triggered camera streams from the first trigger after it is switched on:
            # the ticks its listener kept from before (the client warming up, the cycle
            # rendering) are not frames it took
            tick = self._trigger.current()
            if tick is not None:
                self._last_tick = max(self._last_tick, tick.index)

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        if self.max_frames is not None and self._index >= self.max_frames:
            raise SourceEnded(f"source '{self.name}' delivered its {self.max_frames} frames")
        stack = self.cycle.frames()[0 if self.side == "left" else 1]
        if self._trigger is not None:
            # triggered by the server's clock: both cameras of every pair fire on each tick
            tick = self._trigger.next_tick(self._last_tick, self._stop_event, self.name)
            self._last_tick = tick.index
            self._index += 1
            image = np.ascontiguousarray(stack[tick.index % len(stack)])
            return image, tick.local_ns, tick.index
        due = self._pacer.wait(self._index, self._stop_event)
        image = np.ascontiguousarray(stack[self._index % len(stack)])
        index = self._index
        self._index += 1
        return image, due, index
