"""Keyboard and mouse control of the viewer window through glfw callbacks.

The same controls as the wheel, for a desk without one: left/right arrows orbit (steering
-1/+1 while held, A/D too), up/down arrows raise/lower the camera (W/S are taken by
screenshot, so only arrows), Page Up / Page Down zoom in / out while held (like the pedals),
the mouse wheel zooms in clicks, a left-button drag orbits directly, R resets, H toggles the
HUD, F12 or S takes a screenshot. glfw calls our callbacks from ``glfw.poll_events()`` on the
render thread; :meth:`KeyboardMouse.poll` then hands out the held keys as axes and the
presses / scrolls / drags since the last poll. Losing focus releases every key, so a key
held while the window loses focus does not keep the camera spinning.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import glfw

from common.errors import ConfigError
from render_server.input.base import Action, ControlState, InputSource

_ACTION_KEYS: dict[int, Action] = {
    glfw.KEY_R: Action.RESET,
    glfw.KEY_H: Action.TOGGLE_HUD,
    glfw.KEY_F12: Action.SCREENSHOT,
    glfw.KEY_S: Action.SCREENSHOT,
}
_LEFT = (glfw.KEY_LEFT, glfw.KEY_A)
_RIGHT = (glfw.KEY_RIGHT, glfw.KEY_D)
_UP = (glfw.KEY_UP,)
_DOWN = (glfw.KEY_DOWN,)
_ZOOM_IN = (glfw.KEY_PAGE_UP,)
_ZOOM_OUT = (glfw.KEY_PAGE_DOWN,)


@dataclass(frozen=True)
class KeyboardConfig:
    """``[input.keyboard]``: how far a mouse drag turns the view."""

    drag_deg_per_px: float = 0.3
    scroll_steps_per_click: float = 1.0

    def __post_init__(self) -> None:
        if not self.drag_deg_per_px >= 0:
            raise ConfigError(f"must be >= 0, got {self.drag_deg_per_px}",
                              key="input.keyboard.drag_deg_per_px")
        if not self.scroll_steps_per_click >= 0:
            raise ConfigError(f"must be >= 0, got {self.scroll_steps_per_click}",
                              key="input.keyboard.scroll_steps_per_click")


class KeyboardMouse(InputSource):
    """Keyboard + mouse InputSource. Pass the glfw window to install the callbacks (or call
    :meth:`attach` later); the ``on_*`` methods are the callbacks themselves, with glfw's
    signatures, so they can also be chained from a viewer's own callbacks."""

    name = "keyboard"

    def __init__(self, window: Any = None, config: KeyboardConfig | None = None) -> None:
        self.config = config or KeyboardConfig()
        self._lock = threading.Lock()
        self._held: set[int] = set()
        self._events: set[Action] = set()
        self._scroll = 0.0
        self._drag_px = [0.0, 0.0]
        self._dragging = False
        self._cursor: tuple[float, float] | None = None
        self.window = None
        if window is not None:
            self.attach(window)

    def attach(self, window: Any) -> None:
        """Install this source's callbacks on a glfw window."""
        self.window = window
        glfw.set_key_callback(window, self.on_key)
        glfw.set_scroll_callback(window, self.on_scroll)
        glfw.set_mouse_button_callback(window, self.on_mouse_button)
        glfw.set_cursor_pos_callback(window, self.on_cursor_pos)
        glfw.set_window_focus_callback(window, self.on_focus)

    # -- glfw callbacks

    def on_key(self, window: Any, key: int, scancode: int, action: int, mods: int) -> None:
        with self._lock:
            if action == glfw.PRESS:
                self._held.add(key)
                if key in _ACTION_KEYS:
                    self._events.add(_ACTION_KEYS[key])
            elif action == glfw.RELEASE:
                self._held.discard(key)
            # glfw.REPEAT: auto-repeat must not re-trigger actions; held keys stay held

    def on_scroll(self, window: Any, dx: float, dy: float) -> None:
        with self._lock:
            self._scroll += dy * self.config.scroll_steps_per_click

    def on_mouse_button(self, window: Any, button: int, action: int, mods: int) -> None:
        if button != glfw.MOUSE_BUTTON_LEFT:
            return
        with self._lock:
            self._dragging = action == glfw.PRESS
            self._cursor = None

    def on_cursor_pos(self, window: Any, x: float, y: float) -> None:
        with self._lock:
            if self._dragging and self._cursor is not None:
                self._drag_px[0] += x - self._cursor[0]
                self._drag_px[1] += y - self._cursor[1]
            self._cursor = (x, y)

    def on_focus(self, window: Any, focused: int) -> None:
        if not focused:
            with self._lock:
                self._held.clear()
                self._dragging = False
                self._cursor = None

    # -- InputSource

    def poll(self) -> ControlState:
        with self._lock:
            held = set(self._held)
            events = frozenset(self._events)
            self._events.clear()
            scroll, self._scroll = self._scroll, 0.0
            (dx, dy), self._drag_px = self._drag_px, [0.0, 0.0]

        def axis(neg: tuple[int, ...], pos: tuple[int, ...]) -> float:
            return float(any(k in held for k in pos)) - float(any(k in held for k in neg))

        g = self.config.drag_deg_per_px
        return ControlState(
            steering=axis(_LEFT, _RIGHT), elevation=axis(_DOWN, _UP),
            throttle=float(any(k in held for k in _ZOOM_IN)),
            brake=float(any(k in held for k in _ZOOM_OUT)),
            zoom_steps=scroll,
            # dragging right pulls the scene right, i.e. the camera orbits left
            azimuth_delta_deg=-dx * g, elevation_delta_deg=dy * g,
            events=events, timestamp_ns=time.monotonic_ns())

    def close(self) -> None:
        if self.window is not None:
            for setter in (glfw.set_key_callback, glfw.set_scroll_callback,
                           glfw.set_mouse_button_callback, glfw.set_cursor_pos_callback,
                           glfw.set_window_focus_callback):
                try:
                    setter(self.window, None)
                except Exception:  # noqa: BLE001 - the window may already be destroyed
                    pass
            self.window = None
