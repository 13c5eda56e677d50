"""Window viewer: a glfw window with an OpenGL 3.3 core context (X11, also under Xvfb).

Frames are drawn into the viewer's offscreen framebuffer exactly as headless, then blitted
to the window and swapped, so window and headless output are the same pixels. Keys: Esc or
Q closes, F12 / P takes a screenshot, H toggles the HUD; every key is also passed on as a
'key' event (the input layer maps them to camera moves). ``glfw_window`` is exposed for the
input layer's keyboard, mouse and joystick handling.
"""

from __future__ import annotations

from typing import Any

import glfw
import moderngl
import numpy as np
from numpy.typing import NDArray

from common.errors import DeviceError
from render_server.viewer.base import Viewer, ViewerConfig, ViewerEvent


class WindowViewer(Viewer):
    def __init__(self, config: ViewerConfig) -> None:
        super().__init__(config)
        if not glfw.init():
            raise DeviceError("glfw could not initialise a display (is DISPLAY set? for a "
                              "machine without a screen use --headless, or run Xvfb)")
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        glfw.window_hint(glfw.RESIZABLE, False)
        win = glfw.create_window(config.width, config.height, config.title, None, None)
        if not win:
            glfw.terminate()
            raise DeviceError("glfw could not open an OpenGL 3.3 core window (driver too old "
                              "or no GLX on this display; use --headless)")
        self.glfw_window: Any = win
        glfw.make_context_current(win)
        glfw.swap_interval(1 if config.vsync else 0)
        self.ctx = moderngl.create_context(require=330)
        self._init_gl()
        #: when set, the back buffer is read after the blit (tests: what the window shows)
        self.capture_screen = False
        self.last_screen_rgb: NDArray[np.uint8] | None = None
        glfw.set_key_callback(win, self._on_key)
        glfw.set_window_close_callback(win, lambda _w: self._events.append(ViewerEvent("close")))

    def _on_key(self, _win: Any, key: int, _scancode: int, action: int, mods: int) -> None:
        if action == glfw.PRESS:
            if key in (glfw.KEY_ESCAPE, glfw.KEY_Q):
                self._events.append(ViewerEvent("close"))
            elif key in (glfw.KEY_F12, glfw.KEY_P):
                self._events.append(ViewerEvent("screenshot"))
            elif key == glfw.KEY_H:
                self._events.append(ViewerEvent("toggle_hud"))
        self._events.append(ViewerEvent("key", key, action, mods))

    @property
    def should_close(self) -> bool:
        return self._closed or bool(glfw.window_should_close(self.glfw_window)) or any(
            e.kind == "close" for e in self._events)

    def _pump(self) -> None:
        glfw.poll_events()

    def _present(self, keep: bool) -> None:
        fw, fh = glfw.get_framebuffer_size(self.glfw_window)
        self.ctx.copy_framebuffer(self.ctx.screen, self.fbo)
        if self.capture_screen:
            data = self.ctx.screen.read(viewport=(0, 0, min(fw, self.width),
                                                  min(fh, self.height)), components=3)
            h, w = min(fh, self.height), min(fw, self.width)
            self.last_screen_rgb = np.ascontiguousarray(
                np.frombuffer(data, np.uint8).reshape(h, w, 3)[::-1])
        glfw.swap_buffers(self.glfw_window)
        glfw.poll_events()

    def _release_context(self) -> None:
        self.ctx.release()
        glfw.destroy_window(self.glfw_window)
        glfw.terminate()
