"""OrbitController: controls integrated over time into a known orbit camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import ConfigError
from render_server.input.base import Action, ControlState
from render_server.input.orbit import OrbitConfig, OrbitController, OrbitPose

TARGET = (0.0, 1.0, 0.0)


def _ctl(**kw) -> OrbitController:
    base = dict(home_azimuth_deg=0.0, home_elevation_deg=0.0, home_radius_m=4.0,
                smoothing_s=0.0, steering_expo=1.0)
    base.update(kw)
    return OrbitController(OrbitConfig(**base), target_m=TARGET, width=64, height=48)


def test_pose_convention_front_right_above() -> None:
    np.testing.assert_allclose(OrbitPose(0, 0, 3).eye_m(TARGET), [0, 1, 3], atol=1e-12)
    np.testing.assert_allclose(OrbitPose(90, 0, 3).eye_m(TARGET), [3, 1, 0], atol=1e-12)
    np.testing.assert_allclose(OrbitPose(0, 30, 2).eye_m(TARGET),
                               [0, 1 + 2 * 0.5, 2 * math.cos(math.radians(30))], atol=1e-12)


def test_home_camera_looks_at_box_centre() -> None:
    c = _ctl()
    cam = c.update(ControlState(), 0.04)
    np.testing.assert_allclose(cam.centre_m, [0, 1, 4], atol=1e-12)
    np.testing.assert_allclose(cam.R[2], [0, 0, -1], atol=1e-12)  # looking towards -z
    uv, z = cam.project(np.array(TARGET))
    np.testing.assert_allclose(uv, [31.5, 23.5], atol=1e-9)
    assert z == pytest.approx(4.0)
    assert (cam.width, cam.height) == (64, 48)
    assert cam.focal_px == pytest.approx(32 / math.tan(math.radians(20)))


def test_rate_mode_integrates_steering_into_azimuth() -> None:
    c = _ctl(max_azimuth_rate_deg_s=90.0)
    for _ in range(25):
        c.update(ControlState(steering=0.5), 0.04)   # 1 s at 45 deg/s
    assert c.pose.azimuth_deg == pytest.approx(45.0)
    # steering right moves the camera towards +x ('right' pair)
    assert c.camera().centre_m[0] == pytest.approx(4 * math.sin(math.radians(45)))
    c.update(ControlState(), 1.0)                   # centred wheel: hold still
    assert c.pose.azimuth_deg == pytest.approx(45.0)
    c.update(ControlState(steering=-1.0), 2.5)      # 45 - 225 = -180 (wraps into [-180, 180))
    assert c.pose.azimuth_deg == pytest.approx(-180.0)


def test_expo_curve_softens_small_angles() -> None:
    c = _ctl(max_azimuth_rate_deg_s=100.0, steering_expo=2.0)
    c.update(ControlState(steering=-0.5), 1.0)
    assert c.pose.azimuth_deg == pytest.approx(-25.0)
    assert c.steering_curve(1.0) == 1.0 and c.steering_curve(-1.0) == -1.0


def test_smoothing_lags_then_converges() -> None:
    c = _ctl(max_azimuth_rate_deg_s=90.0, smoothing_s=0.1)
    c.update(ControlState(steering=1.0), 0.1)
    assert c.pose.azimuth_deg == pytest.approx(90 * (1 - math.exp(-1)) * 0.1)
    for _ in range(100):
        c.update(ControlState(steering=1.0), 0.01)
    assert c._azimuth_rate == pytest.approx(90.0, rel=1e-3)


def test_angle_mode_maps_wheel_angle_to_azimuth() -> None:
    c = _ctl(steering_mode="angle", angle_range_deg=180.0, home_azimuth_deg=10.0)
    c.update(ControlState(steering=0.5), 0.04)
    assert c.pose.azimuth_deg == pytest.approx(100.0)
    c.update(ControlState(steering=0.0), 0.04)      # released wheel: back to home
    assert c.pose.azimuth_deg == pytest.approx(10.0)


def test_pedals_zoom_multiplicatively_within_limits() -> None:
    c = _ctl(zoom_rate_per_s=0.5, min_radius_m=1.5, max_radius_m=8.0)
    c.update(ControlState(throttle=1.0), 1.0)
    assert c.pose.radius_m == pytest.approx(4.0 * math.exp(-0.5))
    c.update(ControlState(brake=1.0), 1.0)
    assert c.pose.radius_m == pytest.approx(4.0)
    c.update(ControlState(brake=1.0), 10.0)
    assert c.pose.radius_m == 8.0
    c.update(ControlState(throttle=1.0), 100.0)
    assert c.pose.radius_m == 1.5
    c.reset()
    c.update(ControlState(zoom_steps=2), 0.0)        # two mouse-wheel clicks in
    assert c.pose.radius_m == pytest.approx(4.0 / 1.1 ** 2)


def test_buttons_step_elevation_clamp_and_reset() -> None:
    c = _ctl(elevation_step_deg=10.0, max_elevation_deg=25.0, min_elevation_deg=-5.0)
    c.update(ControlState(events={Action.ELEVATION_UP}), 0.04)
    assert c.pose.elevation_deg == pytest.approx(10.0)
    assert c.camera().centre_m[1] == pytest.approx(1 + 4 * math.sin(math.radians(10)))
    for _ in range(3):
        c.update(ControlState(events={Action.ELEVATION_UP}), 0.04)
    assert c.pose.elevation_deg == 25.0
    c.update(ControlState(events={Action.ELEVATION_DOWN}, elevation=-1.0), 1.0)
    assert c.pose.elevation_deg == -5.0   # 25 - 45 - 10, clamped
    c.update(ControlState(steering=1.0, throttle=1.0), 0.5)
    c.update(ControlState(events={Action.RESET}), 0.0)
    assert c.pose == OrbitPose(0.0, 0.0, 4.0)


def test_mouse_drag_nudges_pose() -> None:
    c = _ctl()
    c.update(ControlState(azimuth_delta_deg=-30.0, elevation_delta_deg=12.0), 0.0)
    assert c.pose.azimuth_deg == pytest.approx(-30.0)
    assert c.pose.elevation_deg == pytest.approx(12.0)


def test_set_pose_is_clamped() -> None:
    c = _ctl(max_radius_m=5.0)
    c.set_pose(OrbitPose(370.0, 85.0, 9.0))
    assert c.pose == OrbitPose(pytest.approx(10.0), 80.0, 5.0)


@pytest.mark.parametrize("data, match", [
    ({"min_radius_m": 9.0}, r"input\.orbit\.min_radius_m"),
    ({"max_elevation_deg": 90.0}, r"input\.orbit\.max_elevation_deg.*pole"),
    ({"steering_mode": "spin"}, r"input\.orbit\.steering_mode.*rate, angle"),
    ({"fovv": 40}, r"input\.orbit\.fovv.*unknown key.*fov_deg"),
    ({"fov_deg": "wide"}, r"input\.orbit\.fov_deg.*must be a number"),
])
def test_config_errors_name_the_key(data, match) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        OrbitConfig.from_mapping(data, file="s.toml")
    assert str(info.value).startswith("s.toml")


def test_config_from_mapping_reads_values() -> None:
    cfg = OrbitConfig.from_mapping({"steering_mode": "angle", "home_radius_m": 5,
                                    "fov_deg": 55.5})
    assert (cfg.steering_mode, cfg.home_radius_m, cfg.fov_deg) == ("angle", 5.0, 55.5)


@pytest.mark.parametrize("face_az_el", [(0.0, 0.0), (90.0, 0.0), (180.0, 0.0), (270.0, 15.0)])
def test_orbit_pose_reproduces_the_pair_camera_at_its_azimuth(face_az_el) -> None:
    from common.geometry import simple_rig_cameras
    from common.scene import BoxConfig, SimpleRig

    az, el = face_az_el
    box = BoxConfig()
    rig = SimpleRig(distance_m=3.5, azimuth_deg=az, elevation_deg=el, fov_deg=50.0)
    left, _ = simple_rig_cameras(rig, box, 64, 48)
    cam = OrbitPose(az, el, 3.5).camera(box.centre_m, 64, 48, 50.0)
    np.testing.assert_allclose(cam.centre_m, left.centre_m, atol=1e-9)
    np.testing.assert_allclose(cam.R, left.R, atol=1e-9)
    np.testing.assert_allclose(cam.K, left.K, atol=1e-9)
