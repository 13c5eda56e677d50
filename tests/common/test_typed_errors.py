"""Typed errors outside the stereo core: the network-simulator spec (NetSpecError, a
ConfigError), a network link used in the wrong state (UsageError, still a RuntimeError),
the trigger clock's and the run launcher's option checks (ConfigError naming the key). Each
stays the builtin it replaced, so callers catching ValueError / RuntimeError keep working."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from common.app.launch import write_run_scene
from common.errors import ConfigError, NetSpecError, ReliefError, UsageError
from common.netsim import Bottleneck, NetSpec, NetworkLink, load_mahimahi_trace
from render_server.trigger import TriggerClock


@pytest.mark.parametrize("text, key", [
    ("rate=fast", "rate"), ("color=1", "color"), ("delay", "delay"),
    ("loss=ge:p=1%", "loss"), ("rate=1mbit,trace=x.trace", "trace"),
])
def test_net_spec_errors_are_typed_and_still_value_errors(text: str, key: str) -> None:
    with pytest.raises(ValueError) as info:
        NetSpec.parse(text)
    exc = info.value
    assert isinstance(exc, NetSpecError) and isinstance(exc, ConfigError)
    assert isinstance(exc, ReliefError)
    assert exc.key == key, str(exc)
    assert any(w in str(exc) for w in ("expected", "keep one", "give an existing file")), str(exc)


def test_trace_and_bottleneck_errors_are_net_spec_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.trace"
    bad.write_text("1\nten\n")
    with pytest.raises(NetSpecError, match="line 2 'ten'") as info:
        load_mahimahi_trace(bad)
    assert info.value.file == str(bad) and info.value.key == "trace"
    with pytest.raises(NetSpecError, match="cannot read") as info:
        load_mahimahi_trace(tmp_path / "missing.trace")
    with pytest.raises(NetSpecError, match="only rate, burst, queue and trace"):
        Bottleneck("delay=5ms")


def test_link_misuse_is_a_usage_error_and_still_a_runtime_error() -> None:
    async def run() -> None:
        link = NetworkLink("", name="up")
        link.close()
        with pytest.raises(RuntimeError) as info:
            link.send_nowait([b"x"])
        assert isinstance(info.value, UsageError) and isinstance(info.value, ReliefError)
        assert "'up'" in str(info.value) and "hint:" in str(info.value)
        pushed = NetworkLink("", name="cb", on_deliver=lambda parts: None)
        with pytest.raises(UsageError, match="without on_deliver"):
            await pushed.recv()
        pushed.close()
    asyncio.run(run())


def test_trigger_clock_options_are_config_errors() -> None:
    with pytest.raises(ValueError) as info:
        TriggerClock("tcp://127.0.0.1:1", 25.0, max_catch_up=0, file="scene.toml")
    assert isinstance(info.value, ConfigError)
    assert info.value.key == "max_catch_up" and info.value.file == "scene.toml"
    with pytest.raises(ConfigError, match="fps must be > 0") as info:
        TriggerClock("tcp://127.0.0.1:1", 0.0)
    assert info.value.key == "frames.fps"


def test_run_scene_pairs_out_of_range_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError) as info:
        write_run_scene(tmp_path / "s.toml", pairs=99, fps=25, size=(96, 80),
                        server_port=1, trigger_port=2)
    assert isinstance(info.value, ConfigError) and info.value.key == "--pairs"
    assert "1..5, got 99" in str(info.value) and "hint:" in str(info.value)
    assert not (tmp_path / "s.toml").exists()
