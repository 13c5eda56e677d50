"""Shared test fixtures: scenes, the hardware opt-in switch."""

from __future__ import annotations

from collections.abc import Iterator

import moderngl
import pytest

from common.scene import SceneConfig, default_scene_path, load_scene


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hw", action="store_true", help="run tests that need real hardware")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hw"):
        return
    skip = pytest.mark.skip(reason="needs real hardware (camera / FireWire / wheel): use --hw")
    for item in items:
        if "hw" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def gl_ctx() -> Iterator[moderngl.Context]:
    """One headless OpenGL context (Mesa llvmpipe through EGL here) for every GL test."""
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # noqa: BLE001 - any EGL failure means: no GL here
        pytest.skip(f"no EGL OpenGL context available ({exc}); install Mesa EGL (libegl1)")
    yield ctx
    ctx.release()


@pytest.fixture(scope="session")
def four_pair_scene() -> SceneConfig:
    return load_scene(default_scene_path())
