"""Joystick / gamepad / kernel-driven wheel input through glfw's joystick API.

Where the wheel is left to the operating system's joystick driver (or the operator brings a
gamepad), glfw reports raw axes in [-1, 1] and buttons as 0/1. :class:`GlfwJoystick` maps them
to the same :class:`ControlState` as the USB wheel, with a configurable axis map, per-axis
calibration (raw min / centre / max — a pedal's ``min`` is its *released* reading, so a pedal
that rests at +1 has ``min = 1, max = -1``) and deadzones. glfw is reached through a tiny
:class:`JoystickApi` seam so the mapping is tested with injected axis arrays; the real
:class:`GlfwJoystickApi` needs ``glfw.init()`` (the viewer has done it; we do it otherwise).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from common.errors import ConfigError, DeviceError
from render_server.input.base import (
    Action,
    ConfigTable,
    ControlState,
    InputSource,
    apply_deadzone,
)


class JoystickApi(Protocol):
    """The four glfw calls GlfwJoystick needs."""

    def present(self, jid: int) -> bool: ...
    def name(self, jid: int) -> str: ...
    def axes(self, jid: int) -> Sequence[float]: ...
    def buttons(self, jid: int) -> Sequence[int]: ...


class GlfwJoystickApi:
    """JoystickApi on the real glfw library."""

    def __init__(self) -> None:
        import glfw
        if not glfw.init():
            raise DeviceError("glfw could not initialise, so joysticks cannot be read: run "
                              "under a display (or Xvfb) or use input.wheel (pyusb) instead")
        self._glfw = glfw

    def present(self, jid: int) -> bool:
        return bool(self._glfw.joystick_present(jid))

    def name(self, jid: int) -> str:
        raw = self._glfw.get_joystick_name(jid)
        return raw.decode("utf-8", "replace") if isinstance(raw, bytes) else str(raw or "")

    def axes(self, jid: int) -> Sequence[float]:
        ptr, n = self._glfw.get_joystick_axes(jid)
        return [float(ptr[i]) for i in range(n)] if ptr else []

    def buttons(self, jid: int) -> Sequence[int]:
        ptr, n = self._glfw.get_joystick_buttons(jid)
        return [int(ptr[i]) for i in range(n)] if ptr else []


@dataclass(frozen=True)
class AxisCalibration:
    """One mapped axis: glfw axis ``index`` and its raw readings at min / centre / max."""

    index: int
    min: float = -1.0
    centre: float = 0.0
    max: float = 1.0
    deadzone: float = 0.0
    invert: bool = False

    def steering(self, raw: float) -> float:
        """min / centre / max -> -1 / 0 / +1, each side scaled on its own, then deadzone."""
        c = self.centre
        span = (self.max - c) if raw >= c else (c - self.min)
        x = (raw - c) / span if span != 0 else 0.0
        x = max(-1.0, min(1.0, x))
        return apply_deadzone(-x if self.invert else x, self.deadzone)

    def pedal(self, raw: float) -> float:
        """min (released) -> 0 .. max (pressed) -> 1, deadzone at the released end."""
        p = (raw - self.min) / (self.max - self.min)
        p = max(0.0, min(1.0, p))
        p = 1.0 - p if self.invert else p
        return apply_deadzone(p, self.deadzone)


@dataclass(frozen=True)
class JoystickConfig:
    """``[input.joystick]``. Defaults fit an XInput-style gamepad under glfw: left stick x
    steers, right/left triggers (resting at -1) are throttle/brake, right stick y tilts."""

    joystick_id: int = 0
    steering: AxisCalibration = AxisCalibration(0, deadzone=0.05)
    throttle: AxisCalibration | None = AxisCalibration(5, min=-1.0, max=1.0, deadzone=0.03)
    brake: AxisCalibration | None = AxisCalibration(4, min=-1.0, max=1.0, deadzone=0.03)
    elevation: AxisCalibration | None = AxisCalibration(3, deadzone=0.1, invert=True)
    buttons: tuple[tuple[Action, tuple[int, ...]], ...] = (
        (Action.RESET, (7,)), (Action.TOGGLE_HUD, (6,)), (Action.SCREENSHOT, (2,)),
        (Action.ELEVATION_UP, (5,)), (Action.ELEVATION_DOWN, (4,)))

    def __post_init__(self) -> None:
        if not 0 <= self.joystick_id <= 15:
            raise ConfigError(f"must be 0..15 (glfw joystick slots), got {self.joystick_id}",
                              key="input.joystick.joystick_id")
        for name in ("steering", "throttle", "brake", "elevation"):
            a = getattr(self, name)
            if a is None:
                continue
            key = f"input.joystick.{name}"
            if a.index < 0:
                raise ConfigError(f"axis index must be >= 0, got {a.index}", key=key)
            if a.min == a.max:
                raise ConfigError(f"calibration min and max are both {a.min}", key=key)
            if not 0.0 <= a.deadzone < 0.9:
                raise ConfigError(f"deadzone must be within 0..0.9, got {a.deadzone}", key=key)
            if name in ("steering", "elevation") and not a.min < a.centre < a.max:
                raise ConfigError(f"calibration needs min < centre < max, got {a.min}, "
                                  f"{a.centre}, {a.max} (use invert = true to flip)", key=key)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, file: str | None = None,
                     where: str = "input.joystick") -> JoystickConfig:
        t = ConfigTable(data, where, file)
        d = cls()
        values: dict[str, Any] = {"joystick_id": t.integer("joystick_id", 0, 0, 15)}
        for name in ("steering", "throttle", "brake", "elevation"):
            default = getattr(d, name)
            if not t.has(name):
                values[name] = default
                t.used.add(name)
                continue
            raw = t.get(name, (dict, bool))
            if raw is False:  # `brake = false` unmaps an axis
                values[name] = None
                continue
            if raw is True:
                raise t.error(name, "give a table like {index = 2} or false to unmap it")
            at = t.table(name)
            base = default or AxisCalibration(0)
            values[name] = AxisCalibration(
                index=at.integer("index", base.index, 0, 63),
                min=at.number("min", base.min), centre=at.number("centre", base.centre),
                max=at.number("max", base.max),
                deadzone=at.number("deadzone", base.deadzone, 0.0, 0.89),
                invert=at.get("invert", bool, base.invert))
            at.finish()
        if t.has("buttons"):
            bt = t.table("buttons")
            bindings = []
            for key in list(bt.data):
                action = Action.parse(key, file=file, key=bt.key(key))
                raw_b = bt.get(key, (list, int))
                idx = [raw_b] if isinstance(raw_b, int) else raw_b
                if not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < 128
                           for i in idx):
                    raise bt.error(key, f"must be button indices 0..127, got {raw_b!r}")
                bindings.append((action, tuple(idx)))
            bt.finish()
            values["buttons"] = tuple(bindings)
        t.finish()
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(str(exc), file=file) from None


class GlfwJoystick(InputSource):
    """A glfw joystick mapped to ControlStates. Button presses are detected on each poll, so
    presses shorter than one frame can be missed (glfw keeps no event queue for joysticks)."""

    name = "joystick"

    def __init__(self, config: JoystickConfig | None = None, *,
                 api: JoystickApi | None = None) -> None:
        self.config = config or JoystickConfig()
        self.api: JoystickApi = api if api is not None else GlfwJoystickApi()
        jid = self.config.joystick_id
        if not self.api.present(jid):
            present = [f"{i}: {self.api.name(i)}" for i in range(16) if self.api.present(i)]
            raise DeviceError(f"no joystick in glfw slot {jid} (connected: "
                              f"{'; '.join(present) or 'none'}); plug it in or set "
                              f"input.joystick.joystick_id")
        self.device_name = self.api.name(jid)
        self._active: frozenset[Action] = frozenset()

    def _axis(self, axes: Sequence[float], name: str) -> AxisCalibration | None:
        a: AxisCalibration | None = getattr(self.config, name)
        if a is not None and a.index >= len(axes):
            raise DeviceError(f"joystick '{self.device_name}' has {len(axes)} axes, but "
                              f"input.joystick.{name}.index is {a.index}; fix the axis map")
        return a

    def poll(self) -> ControlState:
        jid = self.config.joystick_id
        if not self.api.present(jid):
            raise DeviceError(f"joystick '{self.device_name}' (glfw slot {jid}) was "
                              f"disconnected; reconnect it and restart the viewer")
        axes = self.api.axes(jid)
        buttons = self.api.buttons(jid)
        values: dict[str, float] = {}
        for name in ("steering", "elevation"):
            a = self._axis(axes, name)
            values[name] = a.steering(axes[a.index]) if a else 0.0
        for name in ("throttle", "brake"):
            a = self._axis(axes, name)
            values[name] = a.pedal(axes[a.index]) if a else 0.0
        active = frozenset(act for act, idx in self.config.buttons
                           if any(0 <= i < len(buttons) and buttons[i] for i in idx))
        events = active - self._active
        self._active = active
        return ControlState(events=events, timestamp_ns=time.monotonic_ns(), **values)
