"""KeyboardMouse: glfw key / scroll / mouse callbacks turned into ControlStates."""

from __future__ import annotations

import glfw
import pytest

from render_server.input.base import Action
from render_server.input.keyboard import KeyboardConfig, KeyboardMouse


def _key(kb: KeyboardMouse, key: int, action: int) -> None:
    kb.on_key(None, key, 0, action, 0)


def test_arrows_and_page_keys_are_held_axes() -> None:
    kb = KeyboardMouse()
    _key(kb, glfw.KEY_RIGHT, glfw.PRESS)
    _key(kb, glfw.KEY_UP, glfw.PRESS)
    _key(kb, glfw.KEY_PAGE_UP, glfw.PRESS)
    s = kb.poll()
    assert (s.steering, s.elevation, s.throttle, s.brake) == (1.0, 1.0, 1.0, 0.0)
    _key(kb, glfw.KEY_RIGHT, glfw.REPEAT)
    assert kb.poll().steering == 1.0          # still held across polls
    _key(kb, glfw.KEY_LEFT, glfw.PRESS)        # both: cancel out
    assert kb.poll().steering == 0.0
    _key(kb, glfw.KEY_RIGHT, glfw.RELEASE)
    _key(kb, glfw.KEY_UP, glfw.RELEASE)
    _key(kb, glfw.KEY_DOWN, glfw.PRESS)
    _key(kb, glfw.KEY_PAGE_UP, glfw.RELEASE)
    _key(kb, glfw.KEY_PAGE_DOWN, glfw.PRESS)
    s = kb.poll()
    assert (s.steering, s.elevation, s.throttle, s.brake) == (-1.0, -1.0, 0.0, 1.0)


def test_action_keys_fire_once_per_press() -> None:
    kb = KeyboardMouse()
    _key(kb, glfw.KEY_R, glfw.PRESS)
    _key(kb, glfw.KEY_R, glfw.REPEAT)
    _key(kb, glfw.KEY_H, glfw.PRESS)
    assert kb.poll().events == {Action.RESET, Action.TOGGLE_HUD}
    assert kb.poll().events == frozenset()
    _key(kb, glfw.KEY_F12, glfw.PRESS)
    assert kb.poll().events == {Action.SCREENSHOT}
    _key(kb, glfw.KEY_S, glfw.PRESS)
    assert kb.poll().events == {Action.SCREENSHOT}


def test_scroll_and_drag() -> None:
    kb = KeyboardMouse(config=KeyboardConfig(drag_deg_per_px=0.5))
    kb.on_scroll(None, 0.0, 1.0)
    kb.on_scroll(None, 0.0, 2.0)
    kb.on_cursor_pos(None, 10.0, 10.0)       # moving without a button: no drag
    kb.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
    kb.on_cursor_pos(None, 100.0, 50.0)
    kb.on_cursor_pos(None, 120.0, 40.0)
    s = kb.poll()
    assert s.zoom_steps == 3.0
    assert s.azimuth_delta_deg == pytest.approx(-0.5 * 20.0)
    assert s.elevation_delta_deg == pytest.approx(0.5 * -10.0)
    kb.on_mouse_button(None, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
    kb.on_cursor_pos(None, 300.0, 300.0)
    s = kb.poll()
    assert (s.zoom_steps, s.azimuth_delta_deg, s.elevation_delta_deg) == (0.0, 0.0, 0.0)


def test_focus_loss_releases_keys() -> None:
    kb = KeyboardMouse()
    _key(kb, glfw.KEY_LEFT, glfw.PRESS)
    kb.on_focus(None, 0)
    assert kb.poll().steering == 0.0
