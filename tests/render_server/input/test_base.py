"""ControlState ranges, merging, deadzones and the open_input factory."""

from __future__ import annotations

import asyncio

import pytest

from common.errors import ConfigError
from render_server.input import CombinedInput, NullInput, ScriptedControls, open_input
from render_server.input.base import Action, ControlState, apply_deadzone, merge_states


def test_control_state_clamps_to_documented_ranges() -> None:
    s = ControlState(steering=3.0, throttle=-1.0, brake=2.0, elevation=float("nan"))
    assert (s.steering, s.throttle, s.brake, s.elevation) == (1.0, 0.0, 1.0, 0.0)
    assert isinstance(ControlState(events={Action.RESET}).events, frozenset)


def test_deadzone_is_continuous_and_reaches_full_scale() -> None:
    assert apply_deadzone(0.05, 0.1) == 0.0
    assert apply_deadzone(0.1000001, 0.1) == pytest.approx(0.0, abs=1e-5)
    assert apply_deadzone(-1.0, 0.1) == -1.0
    assert apply_deadzone(0.55, 0.1) == pytest.approx(0.5)


def test_merge_adds_axes_maxes_pedals_unions_events() -> None:
    a = ControlState(steering=0.7, throttle=0.2, zoom_steps=1, events={Action.RESET},
                     timestamp_ns=5)
    b = ControlState(steering=0.6, throttle=0.9, brake=0.1, events={Action.TOGGLE_HUD},
                     timestamp_ns=9)
    m = merge_states([a, b])
    assert (m.steering, m.throttle, m.brake, m.zoom_steps) == (1.0, 0.9, 0.1, 1.0)
    assert m.events == {Action.RESET, Action.TOGGLE_HUD} and m.timestamp_ns == 9


def test_combined_and_null_sources_and_async_poll() -> None:
    clock = lambda: 1.0  # noqa: E731
    src = CombinedInput([NullInput(), ScriptedControls([(0.0, ControlState(steering=-0.5))],
                                                       clock=clock)])
    assert src.poll().steering == -0.5
    assert asyncio.run(src.poll_async()).steering == -0.5
    with NullInput() as n:
        assert n.poll().steering == 0.0 and n.poll().events == frozenset()


def test_open_input_factory() -> None:
    assert isinstance(open_input("none"), NullInput)
    kb = open_input("keyboard", {"drag_deg_per_px": 1.0})
    assert kb.config.drag_deg_per_px == 1.0
    with pytest.raises(ConfigError, match="unknown input kind 'mouse'"):
        open_input("mouse")
    with pytest.raises(ConfigError, match=r"input\.keyboard\.speed.*unknown key"):
        open_input("keyboard", {"speed": 2})
