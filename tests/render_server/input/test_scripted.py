"""ScriptedPath and ScriptedControls: deterministic camera paths and timed controls."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import ConfigError
from render_server.input.base import Action, ControlState
from render_server.input.orbit import OrbitConfig, OrbitController
from render_server.input.scripted import ScriptedControls, ScriptedPath, ScriptedPathConfig


def test_path_orbits_at_given_speed_elevation_radius() -> None:
    path = ScriptedPath(ScriptedPathConfig(start_azimuth_deg=-45, azimuth_speed_deg_s=30,
                                           elevation_deg=15, radius_m=3.0), target_m=(0, 1, 0))
    assert path.pose_at(0.0).azimuth_deg == -45.0
    p = path.pose_for_frame(75, 25.0)           # 3 s
    assert (p.azimuth_deg, p.elevation_deg, p.radius_m) == (pytest.approx(45.0), 15.0, 3.0)
    assert path.pose_at(9.0).azimuth_deg == pytest.approx(-135.0)  # 225 wraps to -135
    cam = path.camera_at(4.5, 32, 24)         # azimuth 90: on the +x side
    el = math.radians(15)
    np.testing.assert_allclose(cam.centre_m, [3 * math.cos(el), 1 + 3 * math.sin(el), 0],
                               atol=1e-9)
    # deterministic: a second path built from the same config gives the same camera
    again = ScriptedPath(ScriptedPathConfig(start_azimuth_deg=-45, azimuth_speed_deg_s=30,
                                            elevation_deg=15, radius_m=3.0),
                         target_m=(0, 1, 0)).camera_at(4.5, 32, 24)
    np.testing.assert_array_equal(cam.R, again.R)
    np.testing.assert_array_equal(cam.t, again.t)
    assert len(path.cameras(5, 25.0, 32, 24)) == 5


def test_sway_moves_elevation_sinusoidally() -> None:
    path = ScriptedPath(ScriptedPathConfig(elevation_deg=10, sway_deg=5, sway_period_s=4))
    assert path.pose_at(1.0).elevation_deg == pytest.approx(15.0)
    assert path.pose_at(3.0).elevation_deg == pytest.approx(5.0)


def test_path_config_validation() -> None:
    with pytest.raises(ConfigError, match=r"input\.scripted\.elevation_deg"):
        ScriptedPathConfig(elevation_deg=80, sway_deg=15)
    with pytest.raises(ConfigError, match=r"input\.scripted\.speed.*unknown.*azimuth_speed"):
        ScriptedPathConfig.from_mapping({"speed": 3})
    assert ScriptedPathConfig.from_mapping({"radius_m": 2}).radius_m == 2.0


def test_scripted_controls_replay_once_and_drive_the_controller() -> None:
    now = [0.0]
    src = ScriptedControls([
        (0.5, ControlState(steering=1.0)),
        (1.0, ControlState(steering=1.0, zoom_steps=1, events={Action.ELEVATION_UP})),
        (2.0, ControlState(events={Action.RESET})),
    ], clock=lambda: now[0])
    assert src.poll().steering == 0.0
    now[0] = 0.6
    assert src.poll().steering == 1.0
    now[0] = 1.2
    s = src.poll()
    assert s.events == {Action.ELEVATION_UP} and s.zoom_steps == 1.0
    s = src.poll()
    assert s.events == frozenset() and s.zoom_steps == 0.0 and s.steering == 1.0
    now[0] = 5.0
    assert src.poll().events == {Action.RESET} and src.finished
    with pytest.raises(ValueError, match="sorted"):
        ScriptedControls([(1.0, ControlState()), (0.5, ControlState())])


def test_controller_follows_scripted_path_exactly() -> None:
    """After set_pose the controller's camera is the path's camera, and both are where the
    orbit's geometry puts them (computed here, not by the code under test): at t = 2 s,
    azimuth 90 deg (+x side), elevation 20 deg, radius 3.5 m, looking at the target."""
    target = np.array([0.0, 1.0, 0.0])
    path = ScriptedPath(ScriptedPathConfig(azimuth_speed_deg_s=45, elevation_deg=20),
                        target_m=target)
    ctl = OrbitController(OrbitConfig(fov_deg=path.config.fov_deg), target_m=target,
                          width=32, height=24)
    ctl.set_pose(path.pose_at(2.0))
    el = math.radians(20)
    eye = target + 3.5 * np.array([math.cos(el), math.sin(el), 0.0])
    for cam in (ctl.camera(), path.camera_at(2.0, 32, 24)):
        np.testing.assert_allclose(cam.centre_m, eye, atol=1e-9)
        # the optical axis points from the eye at the target, which lands on the image centre
        axis = cam.R[2]
        np.testing.assert_allclose(axis, (target - eye) / np.linalg.norm(target - eye),
                                   atol=1e-9)
        uv, z = cam.project(target)
        np.testing.assert_allclose(uv, [15.5, 11.5], atol=1e-6)
        assert z == pytest.approx(3.5)
        # upright: world up projects upwards in the image (smaller v)
        above, _ = cam.project(target + [0.0, 0.1, 0.0])
        assert above[1] < uv[1]
    np.testing.assert_allclose(ctl.camera().R, path.camera_at(2.0, 32, 24).R, atol=1e-12)
    np.testing.assert_allclose(ctl.camera().K, path.camera_at(2.0, 32, 24).K)
