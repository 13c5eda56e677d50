"""Deterministic camera paths and scripted controls for demos, benchmarks and tests.

A :class:`ScriptedPath` is a pure function of time (or frame index): an orbit at a fixed
azimuth speed, elevation and radius, optionally with a gentle elevation sway, so a headless
demo or ``relief bench render`` sees exactly the same viewpoints on every run and machine. It
gives poses and cameras directly (``camera_at``) or feeds an OrbitController through
``OrbitController.set_pose``. :class:`ScriptedControls` is an InputSource that replays a
timed list of ControlStates through the same seam the wheel uses, to exercise the
controller/viewer loop without hardware.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from render_server.input.base import Action, ConfigTable, ControlState, InputSource
from render_server.input.orbit import OrbitPose


@dataclass(frozen=True)
class ScriptedPathConfig:
    """``[input.scripted]``: azimuth(t) = start + speed * t; elevation(t) = elevation +
    sway * sin(2 pi t / sway_period_s)."""

    start_azimuth_deg: float = 0.0
    azimuth_speed_deg_s: float = 30.0
    elevation_deg: float = 10.0
    radius_m: float = 3.5
    sway_deg: float = 0.0
    sway_period_s: float = 8.0
    fov_deg: float = 40.0

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ConfigError(f"must be positive, got {self.radius_m}",
                              key="input.scripted.radius_m")
        if not abs(self.elevation_deg) + abs(self.sway_deg) < 90.0:
            raise ConfigError(f"elevation {self.elevation_deg} +- sway {self.sway_deg} deg "
                              f"must stay inside +-90", key="input.scripted.elevation_deg")
        if not self.sway_period_s > 0:
            raise ConfigError(f"must be positive, got {self.sway_period_s}",
                              key="input.scripted.sway_period_s")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise ConfigError(f"must be within 1..170, got {self.fov_deg}",
                              key="input.scripted.fov_deg")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, file: str | None = None,
                     where: str = "input.scripted") -> ScriptedPathConfig:
        t = ConfigTable(data, where, file)
        d = cls()
        values = {name: t.number(name, getattr(d, name)) for name in cls.__dataclass_fields__}
        t.finish()
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(str(exc), file=file) from None


class ScriptedPath:
    """A deterministic orbit around ``target_m``."""

    def __init__(self, config: ScriptedPathConfig | None = None, *,
                 target_m: tuple[float, float, float] | NDArray[np.floating] = (0.0, 1.0, 0.0)
                 ) -> None:
        self.config = config or ScriptedPathConfig()
        self.target_m = np.asarray(target_m, dtype=np.float64).reshape(3)

    def pose_at(self, t_s: float) -> OrbitPose:
        c = self.config
        az = c.start_azimuth_deg + c.azimuth_speed_deg_s * t_s
        az = (az + 180.0) % 360.0 - 180.0
        el = c.elevation_deg + c.sway_deg * math.sin(2.0 * math.pi * t_s / c.sway_period_s)
        return OrbitPose(az, el, c.radius_m)

    def pose_for_frame(self, index: int, fps: float) -> OrbitPose:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        return self.pose_at(index / fps)

    def camera_at(self, t_s: float, width: int, height: int) -> PinholeCamera:
        return self.pose_at(t_s).camera(self.target_m, width, height, self.config.fov_deg)

    def cameras(self, n: int, fps: float, width: int, height: int) -> list[PinholeCamera]:
        """The first ``n`` frames' cameras at ``fps``."""
        return [self.camera_at(i / fps, width, height) for i in range(n)]


class ScriptedControls(InputSource):
    """Replays ``steps``: (time_s, ControlState) pairs sorted by time; ``poll`` returns the
    latest step at or before the current time (neutral before the first), and each step's
    events exactly once. ``clock`` (seconds, default monotonic from construction) is a seam
    for tests and for frame-locked headless runs."""

    name = "scripted"

    def __init__(self, steps: Sequence[tuple[float, ControlState]], *,
                 clock: Callable[[], float] | None = None) -> None:
        times = [t for t, _ in steps]
        if times != sorted(times):
            raise ValueError("ScriptedControls steps must be sorted by time")
        self.steps = tuple(steps)
        t0 = time.monotonic()
        self.clock = clock or (lambda: time.monotonic() - t0)
        self._next = 0
        self._current = ControlState()

    def poll(self) -> ControlState:
        now = self.clock()
        events: set[Action] = set()
        zoom = d_az = d_el = 0.0  # impulses: delivered once, when their step is reached
        while self._next < len(self.steps) and self.steps[self._next][0] <= now:
            self._current = c = self.steps[self._next][1]
            events |= c.events
            zoom += c.zoom_steps
            d_az += c.azimuth_delta_deg
            d_el += c.elevation_delta_deg
            self._next += 1
        c = self._current
        return ControlState(steering=c.steering, throttle=c.throttle, brake=c.brake,
                            elevation=c.elevation, zoom_steps=zoom, azimuth_delta_deg=d_az,
                            elevation_delta_deg=d_el, events=frozenset(events),
                            timestamp_ns=time.monotonic_ns())

    @property
    def finished(self) -> bool:
        return self._next >= len(self.steps)
