"""Operator input for the render server: wheel, joystick, keyboard/mouse and scripted paths.

Every backend is an :class:`InputSource` whose ``poll()`` returns a normalised
:class:`ControlState`; :class:`OrbitController` integrates those into the virtual camera
orbiting the box. Backends are imported lazily by :func:`open_input` so a headless server
never touches USB or glfw it does not use.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from common.errors import ConfigError
from render_server.input.base import (
    NEUTRAL,
    Action,
    CombinedInput,
    ControlState,
    InputSource,
    NullInput,
    merge_states,
)
from render_server.input.orbit import OrbitConfig, OrbitController, OrbitPose
from render_server.input.scripted import ScriptedControls, ScriptedPath, ScriptedPathConfig

INPUT_KINDS = ("wheel", "joystick", "keyboard", "none")

__all__ = [
    "NEUTRAL", "Action", "CombinedInput", "ControlState", "InputSource", "NullInput",
    "merge_states", "OrbitConfig", "OrbitController", "OrbitPose", "ScriptedControls",
    "ScriptedPath", "ScriptedPathConfig", "INPUT_KINDS", "open_input",
]


def open_input(kind: str, section: Mapping[str, Any] | None = None, *, file: str | None = None,
               window: Any = None, backend: Any = None) -> InputSource:
    """Open one input backend from its ``[input.<kind>]`` table (``section``).

    ``window``: the glfw window for ``keyboard``; ``backend``: a pyusb backend for ``wheel``.
    """
    section = section or {}
    if kind == "wheel":
        from render_server.input.wheel import HidWheel, WheelConfig
        return HidWheel(WheelConfig.from_mapping(section, file=file), backend=backend)
    if kind == "joystick":
        from render_server.input.joystick import GlfwJoystick, JoystickConfig
        return GlfwJoystick(JoystickConfig.from_mapping(section, file=file))
    if kind == "keyboard":
        from render_server.input.base import ConfigTable
        from render_server.input.keyboard import KeyboardConfig, KeyboardMouse
        t = ConfigTable(section, "input.keyboard", file)
        cfg = KeyboardConfig(drag_deg_per_px=t.number("drag_deg_per_px", 0.3, 0.0),
                             scroll_steps_per_click=t.number("scroll_steps_per_click", 1.0, 0.0))
        t.finish()
        return KeyboardMouse(window, cfg)
    if kind == "none":
        return NullInput()
    raise ConfigError(f"unknown input kind '{kind}'", file=file, key="input",
                      hint=f"one of {', '.join(INPUT_KINDS)}")
