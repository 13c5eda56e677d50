"""Trigger clock: ticks stamped with their due instants, missed instants published after a
stall (bounded), and the camera side (``wait_after``) firing on every kept tick in order.

A real PUB socket on loopback, read by a real ``TriggerTickListener``; the stall is the
event loop blocked in a synchronous sleep, as when the host freezes the server.
"""

from __future__ import annotations

import asyncio
import time

import pytest

from capture_client.sync import TriggerTickListener, serialize_tick
from common import clock
from common.app.launch import free_port
from render_server.trigger import TriggerClock

FPS = 50.0
PERIOD_NS = int(1e9 / FPS)


async def _run_clock(clock_: TriggerClock, listener: TriggerTickListener, *,
                     stall_s: float) -> None:
    await clock_.start()
    try:
        end = time.monotonic() + 5.0
        while listener.current() is None:   # a PUB/SUB pair needs a moment to connect
            assert time.monotonic() < end, "no tick reached the listener"
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        time.sleep(stall_s)          # the loop stalls: no tick can go out meanwhile
        await asyncio.sleep(0.15)
    finally:
        await clock_.stop()


def _collect(stall_s: float, max_catch_up: int) -> tuple[TriggerClock, list[tuple[int, int]]]:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    clock_ = TriggerClock(endpoint, FPS, max_catch_up=max_catch_up)
    seen: list[tuple[int, int]] = []
    listener = TriggerTickListener(endpoint)
    original = listener.handle

    def handle(parts: list[bytes], received_ns: int) -> None:
        original(parts, received_ns)
        tick = listener.current()
        assert tick is not None
        seen.append((tick.index, tick.server_ns))

    listener.handle = handle  # type: ignore[method-assign]
    with listener:
        asyncio.run(_run_clock(clock_, listener, stall_s=stall_s))
    return clock_, seen


def test_a_short_stall_delays_ticks_but_loses_none() -> None:
    # 5 periods missed; the bound leaves room for a stall of the host on top
    clock_, seen = _collect(stall_s=0.1, max_catch_up=60)
    indices = [i for i, _ in seen]
    assert indices == list(range(indices[0], indices[0] + len(indices))), indices
    assert clock_.late_ticks >= 3 and clock_.skipped_ticks == 0
    # each tick carries its own due instant: one period apart, through the stall too
    stamps = [ns for _, ns in seen]
    steps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert max(abs(s - PERIOD_NS) for s in steps) < 0.2 * PERIOD_NS, steps


def test_a_long_stall_publishes_the_newest_max_catch_up_and_skips_the_rest() -> None:
    clock_, seen = _collect(stall_s=0.3, max_catch_up=4)   # ~15 periods missed
    indices = [i for i, _ in seen]
    gaps = [b - a for a, b in zip(indices, indices[1:], strict=False)]
    assert sorted(set(gaps))[0] == 1 and max(gaps) > 1
    assert clock_.skipped_ticks == sum(g - 1 for g in gaps)
    assert clock_.skipped_ticks >= 8
    # after the gap, the kept instants follow each other again, published in one burst
    after = gaps.index(max(gaps)) + 1
    assert indices[after:after + 4] == list(range(indices[after], indices[after] + 4))


def test_max_catch_up_must_be_positive() -> None:
    with pytest.raises(ValueError, match="max_catch_up"):
        TriggerClock("tcp://127.0.0.1:1", FPS, max_catch_up=0)


def test_wait_after_hands_every_kept_tick_in_order_to_a_camera_that_fell_behind() -> None:
    listener = TriggerTickListener("tcp://127.0.0.1:1")
    for index in range(100, 112):   # 12 ticks while the camera was frozen; the ring keeps 8
        listener.handle(serialize_tick(index, index * PERIOD_NS), index * PERIOD_NS + 1000)
    got, last = [], 99
    while (tick := listener.wait_after(last, timeout_s=0.01)) is not None:
        got.append(tick.index)
        last = tick.index
    assert got == list(range(112 - TriggerTickListener.RING, 112))


def test_mono_to_wall_uses_the_offset_of_the_moment(monkeypatch: pytest.MonkeyPatch) -> None:
    mono = time.monotonic_ns()
    offset = [1_000_000_000]
    monkeypatch.setattr(clock.time, "monotonic_ns", lambda: mono)
    monkeypatch.setattr(clock.time, "time_ns", lambda: mono + offset[0])
    assert clock.mono_to_wall_ns(mono - 40_000_000) == mono + offset[0] - 40_000_000
    offset[0] += 5_000_000   # the wall clock was slewed by time sync
    assert clock.mono_to_wall_ns(mono) == mono + offset[0]
    assert clock.wall_to_mono_ns(mono + offset[0]) == mono
