"""Orbit camera controller: integrates the operator's controls over time into the virtual
camera the relief renderer draws from.

The camera always looks at the box centre from a point on a sphere: azimuth 0 deg is the +z
side (where the 'front' pair stands), 90 deg the +x side ('right'), elevation positive is
above, radius in metres. Each frame the viewer calls :meth:`OrbitController.update` with the
latest :class:`ControlState` and the frame time and gets a ``PinholeCamera`` built with
``PinholeCamera.looking_at``.

Steering mode. Default ``rate``: the wheel angle sets the azimuth *rate* (centre = hold
still, full lock = ``max_azimuth_rate_deg_s``, with an expo curve for fine control near the
centre). We chose it for a live show because a wheel only turns so far (900 deg lock, and a
force-feedback wheel springs back to centre when let go): with rate control the operator can
circle the performer any number of times, the view stays put when the wheel is released,
and the motion is smooth, camera-dolly-like. The ``angle`` mode (wheel angle -> azimuth
offset from home, ``angle_range_deg`` at full lock) suits a wheel without centring spring
and a presenter who wants "wheel position = viewpoint"; in it a released self-centring
device returns the view to home. Pedals zoom multiplicatively (throttle in, brake out) within
[min_radius_m, max_radius_m]; buttons step the elevation (clamped below +-90 deg so the
view never flips over the pole) or reset to the home pose.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.errors import ConfigError
from render_server.input.base import Action, ConfigTable, ControlState

STEERING_MODES = ("rate", "angle")


@dataclass(frozen=True)
class OrbitPose:
    """Where the virtual camera sits around the target."""

    azimuth_deg: float = 0.0
    elevation_deg: float = 10.0
    radius_m: float = 3.5

    def eye_m(self, target_m: NDArray[np.floating] | tuple[float, float, float]) -> NDArray[
            np.float64]:
        """Camera centre in world metres (azimuth 0 -> +z, 90 -> +x, elevation up = +y)."""
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        offset = np.array([math.cos(el) * math.sin(az), math.sin(el),
                           math.cos(el) * math.cos(az)])
        return np.asarray(target_m, dtype=np.float64) + self.radius_m * offset

    def camera(self, target_m: NDArray[np.floating] | tuple[float, float, float], width: int,
               height: int, fov_deg: float) -> PinholeCamera:
        return PinholeCamera.looking_at(self.eye_m(target_m), np.asarray(target_m, float),
                                        width, height, fov_deg)


@dataclass(frozen=True)
class OrbitConfig:
    """``[input.orbit]`` of the scene: the home pose, limits and how fast controls act."""

    home_azimuth_deg: float = 0.0
    home_elevation_deg: float = 10.0
    home_radius_m: float = 3.5
    min_radius_m: float = 1.5
    max_radius_m: float = 8.0
    min_elevation_deg: float = -20.0
    max_elevation_deg: float = 80.0
    steering_mode: str = "rate"
    max_azimuth_rate_deg_s: float = 90.0
    steering_expo: float = 1.5
    angle_range_deg: float = 180.0
    zoom_rate_per_s: float = 1.0
    zoom_step: float = 1.1
    elevation_rate_deg_s: float = 45.0
    elevation_step_deg: float = 10.0
    smoothing_s: float = 0.1
    fov_deg: float = 40.0

    def __post_init__(self) -> None:
        def bad(name: str, msg: str) -> ConfigError:
            return ConfigError(msg, key=f"input.orbit.{name}")
        if self.steering_mode not in STEERING_MODES:
            raise bad("steering_mode", f"must be one of {', '.join(STEERING_MODES)}, got "
                                       f"'{self.steering_mode}'")
        if not 0 < self.min_radius_m <= self.max_radius_m:
            raise bad("min_radius_m", f"need 0 < min_radius_m <= max_radius_m, got "
                                      f"{self.min_radius_m} and {self.max_radius_m}")
        if not self.min_radius_m <= self.home_radius_m <= self.max_radius_m:
            raise bad("home_radius_m", f"must lie within {self.min_radius_m}.."
                                       f"{self.max_radius_m}, got {self.home_radius_m}")
        if not -89.0 <= self.min_elevation_deg <= self.max_elevation_deg <= 89.0:
            raise bad("max_elevation_deg", "need -89 <= min_elevation_deg <= max_elevation_deg "
                                           f"<= 89 (the view flips at the pole), got "
                                           f"{self.min_elevation_deg} and "
                                           f"{self.max_elevation_deg}")
        if not self.min_elevation_deg <= self.home_elevation_deg <= self.max_elevation_deg:
            raise bad("home_elevation_deg", f"must lie within {self.min_elevation_deg}.."
                                            f"{self.max_elevation_deg}, got "
                                            f"{self.home_elevation_deg}")
        for name in ("max_azimuth_rate_deg_s", "zoom_rate_per_s", "elevation_rate_deg_s",
                     "angle_range_deg"):
            if not getattr(self, name) >= 0:
                raise bad(name, f"must be >= 0, got {getattr(self, name)}")
        if not self.steering_expo >= 1.0:
            raise bad("steering_expo", f"must be >= 1 (1 = linear), got {self.steering_expo}")
        if not self.zoom_step >= 1.0:
            raise bad("zoom_step", f"must be >= 1 (radius factor per wheel click), got "
                                   f"{self.zoom_step}")
        if not self.smoothing_s >= 0:
            raise bad("smoothing_s", f"must be >= 0, got {self.smoothing_s}")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise bad("fov_deg", f"must be within 1..170, got {self.fov_deg}")

    @property
    def home(self) -> OrbitPose:
        return OrbitPose(self.home_azimuth_deg, self.home_elevation_deg, self.home_radius_m)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, file: str | None = None,
                     where: str = "input.orbit") -> OrbitConfig:
        t = ConfigTable(data, where, file)
        d = cls()
        values: dict[str, Any] = {}
        for name in cls.__dataclass_fields__:
            default = getattr(d, name)
            if isinstance(default, str):
                values[name] = t.get(name, str, default)
            else:
                values[name] = t.number(name, default)
        t.finish()
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(str(exc), file=file) from None


class OrbitController:
    """Integrates ControlStates into an orbit pose around ``target_m`` (the box centre) and
    renders it as a ``width`` x ``height`` PinholeCamera."""

    def __init__(self, config: OrbitConfig | None = None, *,
                 target_m: tuple[float, float, float] | NDArray[np.floating] = (0.0, 1.0, 0.0),
                 width: int = 720, height: int = 576) -> None:
        self.config = config or OrbitConfig()
        self.target_m = np.asarray(target_m, dtype=np.float64).reshape(3)
        self.width = int(width)
        self.height = int(height)
        self.pose = self.config.home
        self._azimuth_rate = 0.0  # smoothed deg/s
        self._angle_base_deg = self.config.home_azimuth_deg

    def reset(self) -> None:
        """Back to the home pose, motion stopped."""
        self.pose = self.config.home
        self._azimuth_rate = 0.0
        self._angle_base_deg = self.config.home_azimuth_deg

    def set_pose(self, pose: OrbitPose) -> None:
        """Jump to ``pose`` (clamped to the limits), e.g. from a ScriptedPath."""
        self.pose = self._clamp(pose)
        self._angle_base_deg = self.pose.azimuth_deg

    def steering_curve(self, steering: float) -> float:
        """Expo curve: fine control near centre, full rate at full lock (odd, monotonic)."""
        s = max(-1.0, min(1.0, steering))
        return math.copysign(abs(s) ** self.config.steering_expo, s)

    def update(self, state: ControlState, dt_s: float) -> PinholeCamera:
        """Advance by ``dt_s`` seconds of ``state`` and return the camera for this frame."""
        cfg = self.config
        dt = max(0.0, float(dt_s))
        if Action.RESET in state.events:
            self.reset()
        pose = self.pose
        az = pose.azimuth_deg
        if cfg.steering_mode == "rate":
            target_rate = cfg.max_azimuth_rate_deg_s * self.steering_curve(state.steering)
            if cfg.smoothing_s > 0 and dt > 0:
                a = 1.0 - math.exp(-dt / cfg.smoothing_s)
                self._azimuth_rate += a * (target_rate - self._azimuth_rate)
            else:
                self._azimuth_rate = target_rate
            az += self._azimuth_rate * dt
        else:
            self._angle_base_deg += state.azimuth_delta_deg
            az = self._angle_base_deg + cfg.angle_range_deg * self.steering_curve(
                state.steering)
        if cfg.steering_mode == "rate":
            az += state.azimuth_delta_deg

        el = pose.elevation_deg + cfg.elevation_rate_deg_s * state.elevation * dt
        el += state.elevation_delta_deg
        if Action.ELEVATION_UP in state.events:
            el += cfg.elevation_step_deg
        if Action.ELEVATION_DOWN in state.events:
            el -= cfg.elevation_step_deg

        # multiplicative zoom feels the same near and far: throttle in, brake out
        log_r = math.log(pose.radius_m)
        log_r -= cfg.zoom_rate_per_s * (state.throttle - state.brake) * dt
        log_r -= state.zoom_steps * math.log(cfg.zoom_step)
        self.pose = self._clamp(OrbitPose(az, el, math.exp(log_r)))
        return self.camera()

    def _clamp(self, pose: OrbitPose) -> OrbitPose:
        cfg = self.config
        az = (pose.azimuth_deg + 180.0) % 360.0 - 180.0  # keep it in [-180, 180)
        return replace(pose, azimuth_deg=az,
                       elevation_deg=min(cfg.max_elevation_deg,
                                         max(cfg.min_elevation_deg, pose.elevation_deg)),
                       radius_m=min(cfg.max_radius_m, max(cfg.min_radius_m, pose.radius_m)))

    def camera(self) -> PinholeCamera:
        """The camera for the current pose."""
        return self.pose.camera(self.target_m, self.width, self.height, self.config.fov_deg)
