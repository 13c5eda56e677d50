"""Shared fixtures of the render-server tests: one standalone EGL context per session."""

from __future__ import annotations

from collections.abc import Iterator

import moderngl
import pytest


@pytest.fixture(scope="session")
def gl_ctx() -> Iterator[moderngl.Context]:
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # noqa: BLE001 - any EGL failure means: no GL here
        pytest.skip(f"no EGL OpenGL context available ({exc}); install Mesa EGL (libegl1)")
    yield ctx
    ctx.release()
