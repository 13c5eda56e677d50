"""GlfwJoystick mapping with injected axis/button arrays (glfw behind the JoystickApi seam)."""

from __future__ import annotations

import pytest

from common.errors import ConfigError, DeviceError
from render_server.input.base import Action
from render_server.input.joystick import AxisCalibration, GlfwJoystick, JoystickConfig


class FakeJoysticks:
    def __init__(self, axes: list[float], buttons: list[int], jid: int = 0) -> None:
        self.jid, self.axes_v, self.buttons_v, self.connected = jid, axes, buttons, True

    def present(self, jid: int) -> bool:
        return self.connected and jid == self.jid

    def name(self, jid: int) -> str:
        return "Fake Wheel"

    def axes(self, jid: int) -> list[float]:
        return list(self.axes_v)

    def buttons(self, jid: int) -> list[int]:
        return list(self.buttons_v)


WHEEL = JoystickConfig(
    steering=AxisCalibration(0, min=-0.8, centre=0.1, max=0.9, deadzone=0.05),
    throttle=AxisCalibration(2, min=1.0, max=-1.0),       # rests at +1, pressed -1
    brake=AxisCalibration(1, min=-1.0, max=1.0, deadzone=0.1),
    elevation=None,
    buttons=((Action.RESET, (0,)), (Action.ELEVATION_UP, (3, 4))))


def test_axis_map_and_calibration() -> None:
    api = FakeJoysticks([0.5, -1.0, 1.0], [0, 0, 0, 0, 0])
    js = GlfwJoystick(WHEEL, api=api)
    s = js.poll()
    # (0.5 - 0.1) / (0.9 - 0.1) = 0.5, then 5% deadzone rescale
    assert s.steering == pytest.approx((0.5 - 0.05) / 0.95)
    assert s.throttle == 0.0 and s.brake == 0.0
    api.axes_v = [-0.35, 0.0, 0.0]
    s = js.poll()
    assert s.steering == pytest.approx(-(0.5 - 0.05) / 0.95)  # (-0.45) / 0.9 = -0.5
    assert s.throttle == pytest.approx(0.5)
    assert s.brake == pytest.approx((0.5 - 0.1) / 0.9)
    api.axes_v = [0.13, -0.95, -1.0]
    s = js.poll()
    assert s.steering == 0.0          # 0.0375 is inside the deadzone
    assert s.brake == 0.0 and s.throttle == 1.0


def test_buttons_are_edges() -> None:
    api = FakeJoysticks([0.1, -1.0, 1.0], [1, 0, 0, 0, 0])
    js = GlfwJoystick(WHEEL, api=api)
    assert js.poll().events == {Action.RESET}
    assert js.poll().events == frozenset()
    api.buttons_v = [0, 0, 0, 0, 1]
    assert js.poll().events == {Action.ELEVATION_UP}
    api.buttons_v = [0, 0, 0, 1, 1]   # the other binding of the same action: still held
    assert js.poll().events == frozenset()


def test_missing_joystick_axis_and_disconnect() -> None:
    api = FakeJoysticks([0.0], [], jid=2)
    with pytest.raises(DeviceError, match=r"slot 0.*2: Fake Wheel"):
        GlfwJoystick(WHEEL, api=api)
    js = GlfwJoystick(JoystickConfig(joystick_id=2), api=api)
    with pytest.raises(DeviceError, match=r"has 1 axes.*input\.joystick\.elevation\.index is 3"):
        js.poll()
    api.connected = False
    with pytest.raises(DeviceError, match="disconnected"):
        js.poll()


def test_joystick_config_from_mapping() -> None:
    cfg = JoystickConfig.from_mapping({
        "joystick_id": 1, "steering": {"index": 0, "deadzone": 0.02},
        "throttle": {"index": 2, "min": 1.0, "max": -1.0}, "brake": False,
        "buttons": {"reset": 9, "toggle_hud": [1, 2]}})
    assert cfg.joystick_id == 1 and cfg.brake is None
    assert cfg.throttle == AxisCalibration(2, min=1.0, max=-1.0, deadzone=0.03)
    assert cfg.buttons == ((Action.RESET, (9,)), (Action.TOGGLE_HUD, (1, 2)))
    with pytest.raises(ConfigError, match=r"input\.joystick\.steering.*min < centre < max"):
        JoystickConfig.from_mapping({"steering": {"index": 0, "min": 0.5, "max": -0.5}})
    with pytest.raises(ConfigError, match=r"input\.joystick\.buttons\.fire.*unknown action"):
        JoystickConfig.from_mapping({"buttons": {"fire": 1}})
    with pytest.raises(ConfigError, match=r"input\.joystick\.throttle\.idx.*unknown key"):
        JoystickConfig.from_mapping({"throttle": {"idx": 1}})
