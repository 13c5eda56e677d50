"""The real glfw paths under Xvfb: callbacks installed on a real window, joystick slots read."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def glfw_display():  # noqa: ANN201
    """A private Xvfb display with glfw initialised on it."""
    import glfw

    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("Xvfb is not installed")
    r, w = os.pipe()
    proc = subprocess.Popen([xvfb, "-displayfd", str(w), "-screen", "0", "320x240x24",
                             "-nolisten", "tcp"], pass_fds=(w,), stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = f":{number}"
    try:
        if not glfw.init():
            pytest.skip("glfw cannot initialise on Xvfb")
        yield glfw
    finally:
        glfw.terminate()
        if old is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = old
        proc.terminate()
        proc.wait(timeout=5)


def test_keyboard_attaches_real_callbacks(glfw_display) -> None:
    from render_server.input.keyboard import KeyboardMouse

    glfw = glfw_display
    glfw.window_hint(glfw.VISIBLE, glfw.FALSE)
    # no GL context: input needs none, and a GLX context in a process that already made an
    # EGL context current (the session's GL tests) makes the X server abort the process
    glfw.window_hint(glfw.CLIENT_API, glfw.NO_API)
    window = glfw.create_window(64, 48, "relief input test", None, None)
    assert window
    try:
        kb = KeyboardMouse(window)
        # glfw returns the callback it replaces: ours must be the installed one
        assert glfw.set_key_callback(window, kb.on_key) == kb.on_key
        assert glfw.set_scroll_callback(window, kb.on_scroll) == kb.on_scroll
        kb.on_key(window, glfw.KEY_RIGHT, 0, glfw.PRESS, 0)
        glfw.poll_events()
        assert kb.poll().steering == 1.0
        kb.close()
        assert glfw.set_key_callback(window, None) is None
    finally:
        glfw.destroy_window(window)


def test_real_glfw_joystick_api_reports_empty_slot(glfw_display) -> None:
    from common.errors import DeviceError
    from render_server.input.joystick import GlfwJoystick, GlfwJoystickApi, JoystickConfig

    api = GlfwJoystickApi()
    if api.present(15):
        pytest.skip("a real joystick sits in glfw slot 15")
    assert api.axes(15) == [] and api.buttons(15) == []
    with pytest.raises(DeviceError, match="no joystick in glfw slot 15"):
        GlfwJoystick(JoystickConfig(joystick_id=15), api=api)
