"""``synthetic://PAIR/SIDE``: the ground-truth walker as a live camera, at the scene's rate.

Renders the scene's synthetic figure through the pair's *physical* (unrectified) camera, so
the client rectifies, mattes and matches it exactly as it would a real camera's frames.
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
from common.groundtruth import walker_for
from common.scene import SceneConfig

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
        walker = walker_for(self.scene)
        out = np.empty((2, n, h, w, 3), np.uint8)
        log.info("rendering %d synthetic frames of pair '%s' at %dx%d", n, self.face, w, h)
        for i in range(n):
            t = i / self.fps
            for side, cam in enumerate((self.rig.left, self.rig.right)):
                out[side, i] = walker.render(cam, t, hard_case=self.config.hard_case,
                                             anchor_camera=self.rig.left).colour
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
                 trigger: TriggerTickListener | None = None) -> SyntheticSource:
        """``synthetic://FACE/SIDE[?frames=N]``; pass the pair's shared ``cycle`` if made."""
        u = SourceUri.parse(uri)
        u.check_params({"frames"})
        face, _, side = u.location.strip("/").partition("/")
        if cycle is None:
            cfg = cycle_config or SyntheticCycleConfig()
            n = u.get_int("frames", cfg.frames)
            cfg = SyntheticCycleConfig(frames=n or cfg.frames, width=cfg.width,
                                       height=cfg.height, hard_case=cfg.hard_case,
                                       cache_dir=cfg.cache_dir)
            cycle = SyntheticCycle(scene, face, cfg)
        elif cycle.face != face:
            raise ConfigError(f"synthetic source '{uri}' is for pair '{face}', not "
                              f"'{cycle.face}'", key="source")
        return cls(SourceConfig(name=f"{face}.{side}", fps=scene.frames.fps, pace=pace),
                   cycle, side or "left", max_frames=max_frames, trigger=trigger)

    def open_device(self) -> None:
        self.cycle.frames()   # render (or load) before the first frame is due

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        if self.max_frames is not None and self._index >= self.max_frames:
            raise SourceEnded(f"source '{self.name}' delivered its {self.max_frames} frames")
        stack = self.cycle.frames()[0 if self.side == "left" else 1]
        if self._trigger is not None:
            # triggered by the server's clock: both cameras of every pair fire on each tick
            while True:
                tick = self._trigger.wait_after(self._last_tick, timeout_s=0.5)
                if tick is not None:
                    break
                if self._stop_event.is_set():
                    raise SourceEnded(f"source '{self.name}' was stopped")
            self._last_tick = tick.index
            self._index += 1
            image = np.ascontiguousarray(stack[tick.index % len(stack)])
            return image, tick.local_ns, tick.index
        due = self._pacer.wait(self._index, self._stop_event)
        image = np.ascontiguousarray(stack[self._index % len(stack)])
        index = self._index
        self._index += 1
        return image, due, index
