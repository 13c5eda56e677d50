"""HidWheel through the real pyusb code path on a fake backend, fed real report bytes."""

from __future__ import annotations

import time

import pytest

from common.errors import ConfigError, DeviceError
from render_server.input.base import Action
from render_server.input.wheel import (
    BUILTIN_PROFILES,
    HidWheel,
    WheelConfig,
    decode_report,
)

# G29 (046d:c24f) native reports, 12 bytes: b0 hat|buttons, b1-b3 buttons, b4-5 wheel
# uint16 LE, b6 gas, b7 brake, b8 clutch (255 = released), b9-10 shifter, b11 flags.
G29_CENTRE = bytes([0x08, 0x00, 0x00, 0x00, 0x00, 0x80, 0xFF, 0xFF, 0xFF, 0x80, 0x80, 0x00])
G29_FULL_RIGHT_GAS_HALF = bytes([0x08, 0, 0, 0, 0xFF, 0xFF, 0x7F, 0xFF, 0xFF, 0x80, 0x80, 0])
G29_FULL_LEFT_BRAKE = bytes([0x08, 0, 0, 0, 0x00, 0x00, 0xFF, 0x00, 0xFF, 0x80, 0x80, 0])
G29_HALF_RIGHT = bytes([0x08, 0, 0, 0, 0x00, 0xC0, 0xFF, 0xFF, 0xFF, 0x80, 0x80, 0])
G29_OPTIONS = bytes([0x08, 0x20, 0, 0, 0x00, 0x80, 0xFF, 0xFF, 0xFF, 0x80, 0x80, 0])
G29_HAT_UP_CROSS = bytes([0x10, 0, 0, 0, 0x00, 0x80, 0xFF, 0xFF, 0xFF, 0x80, 0x80, 0])

# G27 (046d:c29b), 11 bytes: wheel = 14 bits in bits 2-15 of b3|b4<<8 (b3 bits 0-1 = L4,
# L5), b5 gas, b6 brake, b7 clutch, b8-9 shifter x/y, b10 flags.
G27_CENTRE = bytes([0x08, 0, 0, 0x00, 0x80, 0xFF, 0xFF, 0xFF, 0x80, 0x80, 0x10])
G27_QUARTER_LEFT_L4 = bytes([0x08, 0, 0, 0x01, 0x40, 0xFF, 0xFF, 0xFF, 0x80, 0x80, 0x10])
G27_FULL_RIGHT_PEDALS = bytes([0x08, 0, 0, 0xFC, 0xFF, 0x00, 0x80, 0x40, 0x80, 0x80, 0x10])
G27_START_HAT_DOWN = bytes([0x04, 0x20, 0, 0x00, 0x80, 0xFF, 0xFF, 0xFF, 0x80, 0x80, 0x10])


def _open(make_backend, dev, profile: str = "auto", **kw) -> HidWheel:
    cfg = WheelConfig(profile=profile, steering_deadzone=0.0, pedal_deadzone=0.0)
    return HidWheel(cfg, backend=make_backend(dev), threaded=False, **kw)


def test_g29_reports_give_documented_axis_values(make_backend, g29) -> None:
    wheel = _open(make_backend, g29)
    try:
        assert wheel.profile.name == "g29"
        assert ("detach", 0) in g29.calls and ("claim", 0) in g29.calls
        g29.push(G29_CENTRE)
        s = wheel.poll()
        r = wheel.reading()
        assert r is not None and r.steering_raw == 32768 and r.throttle_raw == 255
        assert (s.steering, s.throttle, s.brake) == (0.0, 0.0, 0.0)
        assert r.clutch == 0.0 and r.hat == 8 and r.buttons == frozenset()

        g29.push(G29_FULL_RIGHT_GAS_HALF)
        s = wheel.poll()
        assert s.steering == 1.0
        assert s.throttle == pytest.approx(1 - 127 / 255)  # 0.502: half-pressed
        assert s.brake == 0.0

        g29.push(G29_FULL_LEFT_BRAKE)
        s = wheel.poll()
        assert s.steering == -1.0 and s.brake == 1.0 and s.throttle == 0.0

        g29.push(G29_HALF_RIGHT)
        s = wheel.poll()
        assert wheel.reading().steering_raw == 0xC000
        assert s.steering == pytest.approx((0xC000 - 32768) / 32767)  # +0.5 = 225 deg right
    finally:
        wheel.close()
    assert g29.kernel_driver, "close() must give the wheel back to the kernel driver"
    assert ("release", 0) in g29.calls


def test_g29_buttons_are_edge_triggered_actions(make_backend, g29) -> None:
    wheel = _open(make_backend, g29)
    with wheel:
        g29.push(G29_OPTIONS)
        g29.push(G29_OPTIONS)       # still held: no second press
        assert wheel.poll().events == frozenset({Action.RESET})
        g29.push(G29_OPTIONS)
        assert wheel.poll().events == frozenset()
        g29.push(G29_CENTRE)        # released
        g29.push(G29_HAT_UP_CROSS)
        s = wheel.poll()
        assert s.events == frozenset({Action.ELEVATION_UP})
        assert wheel.reading().buttons == frozenset({"hat_up", "cross"})


def test_g27_reports_give_documented_axis_values(make_backend, g27) -> None:
    wheel = _open(make_backend, g27, profile="g27")
    with wheel:
        g27.push(G27_CENTRE)
        s = wheel.poll()
        assert wheel.reading().steering_raw == 8192
        assert (s.steering, s.throttle, s.brake) == (0.0, 0.0, 0.0)

        g27.push(G27_QUARTER_LEFT_L4)
        s = wheel.poll()
        r = wheel.reading()
        assert r.steering_raw == 4096 and s.steering == -0.5   # 225 deg left of 900
        assert "l4" in r.buttons

        g27.push(G27_FULL_RIGHT_PEDALS)
        s = wheel.poll()
        r = wheel.reading()
        assert r.steering_raw == 16383 and s.steering == 1.0
        assert s.throttle == 1.0
        assert s.brake == pytest.approx(1 - 128 / 255)
        assert r.clutch == pytest.approx(1 - 64 / 255)

        g27.push(G27_START_HAT_DOWN)
        s = wheel.poll()
        assert s.events == frozenset({Action.RESET, Action.ELEVATION_DOWN})


def test_short_reports_are_counted_and_skipped(make_backend, g27) -> None:
    with _open(make_backend, g27) as wheel:
        g27.push(G27_CENTRE[:5])
        g27.push(G27_QUARTER_LEFT_L4)
        s = wheel.poll()
        assert wheel.rejected == 1 and wheel.reports == 1 and s.steering == -0.5


def test_threaded_reader_delivers_reports(make_backend, g29) -> None:
    cfg = WheelConfig(profile="g29", read_timeout_ms=5, steering_deadzone=0.0)
    wheel = HidWheel(cfg, backend=make_backend(g29))
    try:
        g29.push(G29_FULL_RIGHT_GAS_HALF)
        g29.push(G29_OPTIONS)
        deadline = time.monotonic() + 2.0
        while wheel.reports < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        s = wheel.poll()
        assert wheel.reports == 2
        assert s.steering == 0.0 and s.events == frozenset({Action.RESET})
    finally:
        wheel.close()
        wheel.close()  # idempotent
    assert wheel._thread is not None and not wheel._thread.is_alive()


def test_missing_wheel_names_vendor_and_product(make_backend, g27) -> None:
    with pytest.raises(DeviceError, match="046d:c24f") as info:
        HidWheel(WheelConfig(profile="g29"), backend=make_backend(g27), threaded=False)
    assert "lsusb" in str(info.value)
    with pytest.raises(DeviceError, match="046d:c29b.*046d:c294"):
        HidWheel(WheelConfig(profile="auto"), backend=make_backend(), threaded=False)


def test_compatibility_mode_wheel_is_hinted(make_backend, fake_wheel_cls) -> None:
    compat = fake_wheel_cls(0x046D, 0xC294, 0x1350)
    with pytest.raises(DeviceError, match="compatibility mode"):
        HidWheel(WheelConfig(profile="g29"), backend=make_backend(compat), threaded=False)
    with HidWheel(WheelConfig(profile="auto"), backend=make_backend(compat),
                  threaded=False) as wheel:
        assert wheel.profile.name == "df"


def test_permission_denied_names_udev_rule_and_group(make_backend, g29) -> None:
    g29.deny_detach = True
    with pytest.raises(DeviceError) as info:
        HidWheel(WheelConfig(), backend=make_backend(g29), threaded=False)
    msg = str(info.value)
    assert "deploy/udev/99-relief-wheel.rules" in msg and "plugdev" in msg
    assert "046d:c24f" in msg


def test_busy_interface_is_reported(make_backend, g29) -> None:
    g29.kernel_driver = False
    g29.busy = True
    with pytest.raises(DeviceError, match="busy"):
        HidWheel(WheelConfig(), backend=make_backend(g29), threaded=False)


def test_no_detach_when_disabled_leaves_kernel_driver(make_backend, g29) -> None:
    with pytest.raises(DeviceError, match="busy"):
        HidWheel(WheelConfig(detach_kernel_driver=False), backend=make_backend(g29),
                 threaded=False)
    assert g29.kernel_driver and ("detach", 0) not in g29.calls


def test_dfp_and_df_layouts_decode() -> None:
    # DFP: 14-bit wheel in b0-1 bits 0-13; cross at bit 14; hat in b3 bits 4-7; gas b5
    dfp = BUILTIN_PROFILES["dfp"]
    r = decode_report(dfp, bytes([0x00, 0x60, 0x00, 0x80, 0x7F, 0x00, 0xFF, 0x00]))
    assert r.steering_raw == 0x2000 and r.steering == 0.0
    assert r.buttons == frozenset({"cross"}) and r.hat == 8
    assert r.throttle == 1.0 and r.brake == 0.0
    # DF: 10-bit wheel, full right = 1023
    df = BUILTIN_PROFILES["df"]
    r = decode_report(df, bytes([0xFF, 0x03, 0x00, 0x7F, 0x08, 0xFF, 0xFF]))
    assert r.steering_raw == 1023 and r.steering == 1.0


GENERIC = {
    "profile": "generic", "vendor_id": 0x1234, "product_id": "abcd",
    "generic": {
        "report_length": 6,
        "steering": {"byte": 0, "bits": 16, "endian": "big", "min": 0, "max": 4000,
                     "centre": 2000},
        "throttle": {"byte": 2, "bits": 8, "invert": False},
        "brake": {"byte": 3, "bits": 8},
        "buttons": {"a": [4, 0], "b": [4, 1]},
    },
    "actions": {"reset": ["a"], "toggle_hud": "b"},
}


def test_generic_profile_from_config(make_backend, fake_wheel_cls) -> None:
    cfg = WheelConfig.from_mapping(GENERIC, file="scene.toml")
    p = cfg.candidates()[0]
    assert (p.vendor_id, p.product_id) == (0x1234, 0xABCD)
    r = decode_report(p, bytes([0x0B, 0xB8, 0x33, 0xFF, 0x01, 0x00]))  # 3000 big-endian
    assert r.steering == 0.5 and r.throttle == pytest.approx(0x33 / 255) and r.brake == 0.0
    dev = fake_wheel_cls(0x1234, 0xABCD, 0x0100)
    with HidWheel(cfg, backend=make_backend(dev), threaded=False) as wheel:
        dev.push(bytes([0x0B, 0xB8, 0x00, 0xFF, 0x03, 0x00]))
        s = wheel.poll()
        assert s.events == frozenset({Action.RESET, Action.TOGGLE_HUD})
        assert s.steering == pytest.approx((0.5 - 0.01) / 0.99)  # default 1% deadzone


@pytest.mark.parametrize("path, value, match", [
    (("generic", "steering", "bits"), 40, r"input\.wheel\.generic\.steering\.bits"),
    (("generic", "steering", "byte"), 5, r"generic\.steering\.byte.*past report_length"),
    (("generic", "steering", "centre"), 5000, r"generic\.steering\.centre.*strictly"),
    (("generic", "brake", "endian"), "middle", r"generic\.brake\.endian"),
    (("generic", "throttle", "offset"), 1, r"generic\.throttle\.offset.*unknown"),
    (("generic", "buttons", "a"), [9, 0], r"generic\.buttons\.a"),
    (("actions", "reset"), ["zz"], r"actions\.reset.*no button 'zz'"),
    (("actions", "jump"), ["a"], r"unknown action 'jump'"),
    (("product_id",), "xyz", r"input\.wheel\.product_id"),
])
def test_generic_config_errors_name_the_field(path, value, match) -> None:
    import copy
    data = copy.deepcopy(GENERIC)
    d = data
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value
    with pytest.raises(ConfigError, match=match) as info:
        WheelConfig.from_mapping(data, file="scene.toml")
    assert "scene.toml" in str(info.value)


def test_unknown_profile_is_rejected() -> None:
    with pytest.raises(ConfigError, match="g92"):
        WheelConfig.from_mapping({"profile": "g92"})


@pytest.mark.parametrize("key, value", [
    ("steering_deadzone", 0.495), ("pedal_deadzone", 0.5), ("steering_gain", 0.005),
    ("steering_gain", 101.0), ("interface", 256), ("read_timeout_ms", 0),
])
def test_config_built_in_code_obeys_the_scene_bounds(key, value) -> None:
    # one set of bounds: a WheelConfig made in code fails exactly as the scene table does
    with pytest.raises(ConfigError) as in_code:
        WheelConfig(**{key: value})
    with pytest.raises(ConfigError) as in_scene:
        WheelConfig.from_mapping({key: value}, file="scene.toml")
    assert str(in_scene.value) == f"scene.toml: {in_code.value}"
    assert f"input.wheel.{key}" in str(in_code.value)
