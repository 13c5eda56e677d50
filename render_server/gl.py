"""OpenGL plumbing the relief renderer and the viewers share, none of it about relief.

A headless EGL context (the headless viewer's, when it is given none), an offscreen RGBA8 +
float depth framebuffer (headless rendering, the renderer's warm-up, the benches and GL
tests) and ``GilFreeFinish``, the ``glFinish`` that waits for the GPU with the GIL released
(the render loop and the headless viewer's read-back, so the decode threads keep running).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

import moderngl

from common.errors import DeviceError


def headless_context() -> moderngl.Context:
    """A standalone OpenGL context through EGL (no window, no display server needed)."""
    try:
        return moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # noqa: BLE001 - moderngl raises plain Exception
        raise DeviceError(f"cannot create a headless EGL OpenGL context ({exc})") from exc


def offscreen_target(ctx: moderngl.Context, width: int, height: int) -> moderngl.Framebuffer:
    """An RGBA8 + float depth framebuffer for headless rendering and tests."""
    return ctx.framebuffer(color_attachments=[ctx.renderbuffer((width, height), 4)],
                           depth_attachment=ctx.depth_renderbuffer((width, height)))


def release_target(fbo: moderngl.Framebuffer) -> None:
    """Release a framebuffer together with its attachments (``offscreen_target``'s)."""
    for obj in (*fbo.color_attachments, fbo.depth_attachment, fbo):
        if obj is not None:
            obj.release()


class GilFreeFinish:
    """``glFinish`` called through ctypes, which releases the GIL while the GPU (or Mesa's
    llvmpipe threads) completes the frame — moderngl's ``ctx.finish()`` holds the GIL, which
    starves the server's decode threads for the whole render time. Falls back to
    ``ctx.finish()`` where no GL library can be loaded this way."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        self._fn: Callable[[], object] | None = None
        for name in ("libOpenGL.so.0", "libGL.so.1"):
            try:
                self._fn = ctypes.CDLL(name).glFinish
                break
            except (OSError, AttributeError):
                continue

    def __call__(self) -> None:
        if self._fn is not None:
            self._fn()
        else:
            self.ctx.finish()
