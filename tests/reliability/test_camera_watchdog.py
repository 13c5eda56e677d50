"""A camera that hangs or fails mid-stream: the StereoCapture watchdog reports it, restarts
it with backoff, and pairs flow again while the other camera went on being read."""

from __future__ import annotations

import asyncio
import time

import pytest
from faultlib import ClockCamera

from capture_client.sync import StereoCapture, SyncGate, TriggerPairer, WatchdogConfig

FPS = 50.0


async def _run(right: ClockCamera, seconds: float) -> tuple[list[tuple[float, int]], StereoCapture]:
    left = ClockCamera("front.left", fps=FPS)
    pairer = TriggerPairer("hardware", 5_000_000)
    cap = StereoCapture(left, right, pairer, gate=SyncGate(pairer, stable_pairs=3),
                        watchdog=WatchdogConfig(stall_s=0.3, backoff_s=0.1, max_backoff_s=0.4))
    got: list[tuple[float, int]] = []
    await cap.start()
    t_end = time.monotonic() + seconds
    try:
        while time.monotonic() < t_end:
            try:
                pair = await asyncio.wait_for(cap.recv(), 0.2)
            except TimeoutError:
                continue
            got.append((time.monotonic(), pair.trigger_index))
    finally:
        right.release.set()
        await cap.stop()
    assert left.opens == 1            # the healthy camera was never touched
    return got, cap


@pytest.mark.parametrize("fault", ["stall", "raise"])
def test_faulty_camera_is_restarted_and_pairs_resume(fault: str) -> None:
    right = ClockCamera("front.right", fps=FPS, fault=fault, after=15,
                        open_failures=1 if fault == "raise" else 0)
    got, cap = asyncio.run(_run(right, 2.2))
    assert right.fault_at is not None
    health = cap.stats.health
    assert health is not None
    h = health["right"]
    assert health["left"].stalls == health["left"].errors == health["left"].restarts == 0
    if fault == "stall":
        assert (h.stalls, h.errors, h.restarts, h.restart_failures) == (1, 0, 1, 0)
    else:   # the first reopening fails too: backoff 0.1 s, then 0.2 s
        assert (h.stalls, h.errors, h.restarts, h.restart_failures) == (0, 1, 1, 1)
    assert not h.down and h.last_recovery_s is not None
    before = [t for t, k in got if k <= right.fault_k]
    after = [(t, k) for t, k in got if k > right.fault_k]
    # nothing of the fault's time is invented: the first pair after it is a fresh capture
    assert after[0][1] > right.fault_k + int(0.1 * FPS)
    assert len(before) >= 8 and len(after) >= 20, (len(before), len(after))
    ks = [k for _, k in got]
    assert ks == sorted(ks) and len(set(ks)) == len(ks)   # in order, never twice
    gap_s = after[0][0] - right.fault_at                   # fault -> first pair again
    # detection (stall 0.3 s; an error at once) + backoff + reopen + 3 pairs to re-sync
    bound = (0.3 + 0.1 if fault == "stall" else 0.1 + 0.2) + 0.5
    assert gap_s < bound, (gap_s, bound)
    counters = cap.stats.camera_counters()
    assert counters["camera_restarts"] == 1 and counters["cameras_down"] == 0
    assert counters["camera_recovery_ms_last"] == pytest.approx(h.last_recovery_s * 1e3, abs=0.1)
    print(f"\n{fault}: fault -> pairs again {gap_s * 1e3:.0f} ms (watchdog recovery "
          f"{h.last_recovery_s * 1e3:.0f} ms), pairs before {len(before)}, after {len(after)}")


def test_backoff_doubles_and_caps_while_camera_stays_away() -> None:
    right = ClockCamera("front.right", fps=FPS, fault="raise", after=5, open_failures=100)

    async def run() -> tuple[StereoCapture, list[float]]:
        left = ClockCamera("front.left", fps=FPS)
        pairer = TriggerPairer("hardware", 5_000_000)
        cap = StereoCapture(left, right, pairer, watchdog=WatchdogConfig(
            stall_s=0.3, backoff_s=0.05, max_backoff_s=0.2))
        await cap.start()
        await asyncio.sleep(1.3)
        down = cap.stats.health
        await cap.stop()
        assert down is not None and down["right"].down
        return cap, []

    cap, _ = asyncio.run(run())
    h = cap.stats.health["right"]   # type: ignore[index]
    # 0.05 + 0.1 + 0.2 + 0.2 + 0.2 ... in ~1.2 s after the fault: 6 or 7 tries, not 24
    assert 4 <= h.restart_failures <= 8, h
    assert h.restarts == 0 and h.errors == 1


def test_watchdog_defaults_follow_the_frame_rate() -> None:
    assert WatchdogConfig.for_fps(25.0).stall_s == 1.0
    assert WatchdogConfig.for_fps(5.0).stall_s == 2.0
    assert WatchdogConfig().backoff_s == 0.5 and WatchdogConfig().max_backoff_s == 10.0
