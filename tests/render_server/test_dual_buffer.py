"""Dual buffer: swap rules, drops, staleness, the hold for frames already received, and a
concurrent stress test."""

from __future__ import annotations

import asyncio
import random
import threading
import time

import pytest

from common.errors import ConfigError
from render_server.dual_buffer import DualBuffer, FrameSet

PAIRS = ("front", "right", "back", "left", "top")


class FakeClock:
    def __init__(self) -> None:
        self.now = 0

    def __call__(self) -> int:
        return self.now


def test_swaps_when_every_pair_delivered_the_same_index() -> None:
    clock = FakeClock()
    buf = DualBuffer(PAIRS[:3], 0.05, clock_ns=clock)
    assert buf.put("front", 1, "f1", 0)
    assert buf.put("right", 1, "r1", 0)
    assert buf.front() is None
    assert buf.put("back", 1, "b1", 0)
    fs = buf.front()
    assert fs is not None and fs.complete and fs.trigger_index == 1 and fs.sequence == 0
    assert {p: f.payload for p, f in fs.frames.items()} == {"front": "f1", "right": "r1",
                                                            "back": "b1"}
    with pytest.raises(TypeError):
        fs.frames["front"] = fs.frames["right"]  # type: ignore[index]


def test_deadline_keeps_late_pair_frame_and_flags_it_stale() -> None:
    clock = FakeClock()
    buf = DualBuffer(PAIRS[:2], 0.05, clock_ns=clock)
    buf.put("front", 1, "f1", 0)
    buf.put("right", 1, "r1", 0)
    buf.put("front", 2, "f2", 0)
    clock.now = 40_000_000
    assert buf.front().trigger_index == 1  # type: ignore[union-attr]
    clock.now = 51_000_000
    fs = buf.front()
    assert fs is not None and fs.trigger_index == 2 and fs.by_deadline
    assert fs.stale == {"right"} and fs.frames["right"].payload == "r1"
    assert fs.frames["front"].payload == "f2"
    # the late frame of index 2 now arrives: dropped, never shown after the newer set
    assert not buf.put("right", 2, "r2", 0)
    assert buf.stats.pairs["right"].dropped_late == 1
    assert buf.front().frames["right"].payload == "r1"  # type: ignore[union-attr]


def test_newer_complete_set_supersedes_older_open_set() -> None:
    clock = FakeClock()
    buf = DualBuffer(PAIRS[:2], 1.0, clock_ns=clock)
    buf.put("front", 5, "f5", 0)
    buf.put("front", 6, "f6", 0)
    buf.put("right", 6, "r6", 0)
    fs = buf.front()
    assert fs is not None and fs.trigger_index == 6 and fs.complete
    assert buf.stats.pairs["front"].dropped_superseded == 1
    assert buf.open_indices == []
    assert not buf.put("right", 5, "r5", 0)
    assert not buf.put("front", 6, "again", 0)


def test_dead_pair_stops_being_waited_for_and_revives() -> None:
    clock = FakeClock()
    buf = DualBuffer(PAIRS[:2], 0.01, dead_after_misses=2, clock_ns=clock)
    for k in range(1, 4):
        buf.put("front", k, k, 0)
        clock.now += 20_000_000
        buf.front()
    assert buf.live_pairs == ("front",)
    before = buf.stats.deadline_swaps
    buf.put("front", 10, 10, 0)        # no wait: right is not live
    fs = buf.front()
    assert fs is not None and fs.trigger_index == 10 and not fs.by_deadline
    assert buf.stats.deadline_swaps == before
    assert fs.missing == frozenset()  # not live -> not missing
    buf.put("right", 11, "r", 0)       # revives
    assert buf.live_pairs == ("front", "right")
    assert buf.front().trigger_index == 10  # type: ignore[union-attr]


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ConfigError, match="duplicate"):
        DualBuffer(["a", "a"], 0.1)
    with pytest.raises(ConfigError, match="deadline"):
        DualBuffer(["a"], 0)
    with pytest.raises(ConfigError, match="unknown pair 'x'"):
        DualBuffer(["a"], 0.1).put("x", 0, None, 0)


def _check(fs: FrameSet, last: dict[str, int], last_seq: int, last_index: int) -> None:
    assert fs.sequence > last_seq and fs.trigger_index > last_index
    for p, f in fs.frames.items():
        # payload is written by the producer as (pair, index): any tearing shows here
        assert f.payload == (p, f.trigger_index)
        if p in fs.stale:
            assert f.trigger_index < fs.trigger_index
        else:
            assert f.trigger_index == fs.trigger_index
        assert f.trigger_index >= last.get(p, -1), "an older frame shown after a newer one"
        last[p] = f.trigger_index


@pytest.mark.parametrize("deadline_s", [5.0, 0.002])
def test_stress_concurrent_writers_never_expose_a_mixed_set(deadline_s: float) -> None:
    buf = DualBuffer(PAIRS, deadline_s)
    n_frames = 300
    stop = threading.Event()
    errors: list[BaseException] = []
    seen: list[FrameSet] = []

    def writer(pair: str, seed: int) -> None:
        rng = random.Random(seed)
        for k in range(n_frames):
            if deadline_s < 1 and rng.random() < 0.1:
                continue                     # a lost frame
            buf.put(pair, k, (pair, k), time.monotonic_ns())
            if rng.random() < 0.3:
                time.sleep(rng.random() * 0.001)

    def reader() -> None:
        last: dict[str, int] = {}
        last_seq, last_index = -1, -1
        try:
            while not stop.is_set():
                fs = buf.front()
                if fs is None or fs.sequence == last_seq:
                    continue
                _check(fs, last, last_seq, last_index)
                if deadline_s > 1:
                    assert fs.complete and set(fs.frames) == set(PAIRS)
                last_seq, last_index = fs.sequence, fs.trigger_index
                seen.append(fs)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(p, i)) for i, p in enumerate(PAIRS)]
    readers = [threading.Thread(target=reader) for _ in range(2)]
    for t in readers + threads:
        t.start()
    for t in threads:
        t.join()
    time.sleep(0.01)
    stop.set()
    for t in readers:
        t.join()
    assert not errors, errors[0]
    assert len(seen) > 20
    s = buf.stats
    if deadline_s > 1:
        assert s.deadline_swaps == 0 and s.swaps == n_frames
        # nobody hands fronts out (front() only peeks): beyond UNREAD_LIMIT they count skipped
        assert all(p.displayed + p.dropped_skipped == n_frames for p in s.pairs.values())
        assert all(p.displayed == DualBuffer.UNREAD_LIMIT for p in s.pairs.values())
    else:
        received = sum(p.received for p in s.pairs.values())
        accounted = sum(p.displayed + p.dropped_skipped + p.dropped_late + p.dropped_duplicate
                        + p.dropped_superseded
                        for p in s.pairs.values())
        open_frames = sum(len(v) for v in buf._open.values())
        assert received == accounted + open_frames


def test_asyncio_reader_gets_each_new_set() -> None:
    buf = DualBuffer(PAIRS[:2], 1.0)

    async def main() -> list[int]:
        loop = asyncio.get_running_loop()

        def produce() -> None:
            for k in range(5):
                time.sleep(0.005)
                buf.put("front", k, k, 0)
                buf.put("right", k, k, 0)

        task = loop.run_in_executor(None, produce)
        got: list[int] = []
        seq = -1
        while len(got) < 5:
            fs = await asyncio.wait_for(buf.wait_newer_async(seq), 2.0)
            got.append(fs.trigger_index)
            seq = fs.sequence
            if fs.trigger_index == 4:
                break
        await task
        return got

    got = asyncio.run(main())
    assert got == sorted(got) and got[-1] == 4
    assert buf.wait_newer(buf.front().sequence, timeout_s=0.01) is None  # type: ignore[union-attr]


# -- the hold: a set waits (up to hold_s) for frames the ingest already received -------------
# After a host stall the swap deadline has counted the stall and a set's frames arrive in a
# burst: pairs whose frames are received but still decoding must not be swapped out as late.
# ``expect``/``forget`` are what the ingest calls.

HELD_PAIRS = PAIRS[:3]
MS = 1_000_000


def _held_buffer(clock: FakeClock) -> DualBuffer:
    """Three pairs, a 60 ms deadline, a 240 ms hold for frames already received."""
    return DualBuffer(HELD_PAIRS, 0.06, hold_s=0.24, clock_ns=clock)


def test_a_set_waits_past_the_deadline_for_frames_being_decoded() -> None:
    clock = FakeClock()
    buf = _held_buffer(clock)
    for p in HELD_PAIRS:
        buf.expect(p, 7)
    buf.put("front", 7, "f7", 0)
    clock.now = 150 * MS            # the host stalled: far past the 60 ms deadline
    assert buf.front() is None
    buf.put("right", 7, "r7", 0)
    buf.put("back", 7, "b7", 0)
    fs = buf.front()
    assert fs is not None and fs.complete and not fs.by_deadline and fs.trigger_index == 7
    assert buf.stats.deadline_swaps == 0
    assert sum(s.dropped_late for s in buf.stats.pairs.values()) == 0


def test_a_pair_with_nothing_received_still_misses_the_deadline() -> None:
    clock = FakeClock()
    buf = _held_buffer(clock)
    buf.expect("front", 3)
    buf.expect("right", 3)
    buf.put("front", 3, "f3", 0)
    buf.put("right", 3, "r3", 0)   # back sent nothing for 3
    clock.now = 61 * MS
    fs = buf.front()
    assert fs is not None and fs.by_deadline and fs.missing == {"back"}


def test_the_hold_is_bounded_and_forget_releases_it() -> None:
    clock = FakeClock()
    buf = _held_buffer(clock)
    for p in HELD_PAIRS:
        buf.expect(p, 1)
    buf.put("front", 1, "f1", 0)
    buf.put("right", 1, "r1", 0)
    clock.now = 239 * MS
    assert buf.front() is None
    clock.now = 241 * MS           # back's frame never came (its decode failed silently)
    fs = buf.front()
    assert fs is not None and fs.by_deadline and fs.missing == {"back"}
    # the ingest says a frame will not come: the deadline applies again at once
    for p in HELD_PAIRS:
        buf.expect(p, 2)
    buf.put("front", 2, "f2", 0)
    buf.put("right", 2, "r2", 0)
    clock.now += 100 * MS
    assert buf.front().trigger_index == 1  # type: ignore[union-attr]
    buf.forget("back", 2)
    fs = buf.front()
    assert fs is not None and fs.trigger_index == 2 and fs.by_deadline


def test_expectations_for_unknown_pairs_or_shown_sets_are_ignored() -> None:
    clock = FakeClock()
    buf = _held_buffer(clock)
    buf.expect("nobody", 1)          # a pair the scene does not have cannot hold a set
    for p in HELD_PAIRS:
        buf.put(p, 1, p, 0)
    buf.expect("back", 1)            # already shown
    buf.put("front", 2, "f2", 0)
    buf.put("right", 2, "r2", 0)
    clock.now = 61 * MS
    fs = buf.front()
    assert fs is not None and fs.trigger_index == 2 and fs.by_deadline


def test_a_hold_shorter_than_the_deadline_is_refused() -> None:
    with pytest.raises(ConfigError, match="hold"):
        DualBuffer(HELD_PAIRS, 0.06, hold_s=0.03)


# ---------------------------------------------------------------- start gate and drop reports
def _gated(pairs: tuple[str, ...], clock: FakeClock, drops: list[tuple[str, str]],
           **kw: object) -> DualBuffer:
    return DualBuffer(pairs, 0.05, start_gate=True, clock_ns=clock,
                      on_drop=lambda p, why: drops.append((p, why)), **kw)  # type: ignore[arg-type]


def test_no_front_before_every_pair_delivered_even_past_deadlines() -> None:
    clock, drops = FakeClock(), []
    buf = _gated(PAIRS[:3], clock, drops)
    for k in range(1, 6):   # front and right stream, back is still starting
        buf.put("front", k, f"f{k}", 0)
        buf.put("right", k, f"r{k}", 0)
        clock.now += 100_000_000   # two deadlines per frame
        assert buf.front() is None
        assert buf.wait_next(-1, timeout_s=0) is None
    assert buf.waiting_for() == ("back",) and not buf.started
    # each pair kept only its newest frame while waiting: the rest reported as before_start
    assert drops.count(("front", "before_start")) == 4
    assert drops.count(("right", "before_start")) == 4
    assert buf.put("back", 6, "b6", 0)
    assert buf.started and buf.waiting_for() == ()
    # the sets before the last pair's first frame are gone; set 6 waits for the others
    assert drops.count(("front", "before_start")) == 5
    assert buf.front() is None
    buf.put("front", 6, "f6", 0)
    buf.put("right", 6, "r6", 0)
    fs = buf.wait_next(-1, timeout_s=0)
    assert fs is not None and fs.complete and fs.sequence == 0 and fs.trigger_index == 6
    assert {p: f.payload for p, f in fs.frames.items()} == {"front": "f6", "right": "r6",
                                                            "back": "b6"}
    assert buf.stats.pairs["front"].before_start == 5
    assert buf.stats.gate_missing == ()


def test_on_start_is_called_once_when_the_gate_opens() -> None:
    clock, drops, started = FakeClock(), [], []
    buf = _gated(PAIRS[:2], clock, drops, on_start=started.append)
    buf.put("front", 1, "f1", 0)
    assert started == []
    buf.put("right", 1, "r1", 0)
    buf.put("front", 2, "f2", 0)
    buf.put("right", 2, "r2", 0)
    assert started == [1] and buf.started   # once, with the run's first trigger index


def test_a_pair_that_pauses_while_starting_has_not_arrived_yet() -> None:
    clock, drops = FakeClock(), []
    buf = _gated(PAIRS[:2], clock, drops, start_settle_frames=3, start_settle_gap_s=0.5)
    ms = 1_000_000
    for k in range(0, 40):           # front streams steadily, 40 ms apart
        buf.put("front", k, f"f{k}", k * 40 * ms)
    buf.put("right", 0, "r0", 0)     # right's first two frames, then a 1.2 s warm-up pause
    buf.put("right", 1, "r1", 40 * ms)
    buf.put("right", 31, "r31", 31 * 40 * ms)
    buf.put("right", 33, "r33", 33 * 40 * ms)   # slower than the rate is fine: no pause
    assert buf.waiting_for() == ("right",)
    buf.put("right", 36, "r36", 36 * 40 * ms)   # three without a pause: arrived
    assert buf.started
    buf.put("front", 36, "f36", 36 * 40 * ms)   # (front kept only its newest, 39, meanwhile)
    fs = buf.wait_next(-1, timeout_s=0)
    assert fs is not None and fs.trigger_index == 36 and fs.complete
    with pytest.raises(ConfigError, match="settle"):
        DualBuffer(PAIRS[:1], 0.05, start_gate=True, start_settle_frames=0)


def test_first_set_deadline_counts_from_the_gate() -> None:
    clock, drops = FakeClock(), []
    buf = _gated(PAIRS[:2], clock, drops)
    buf.put("front", 3, "f3", 0)
    clock.now += 500_000_000
    buf.put("right", 3, "r3", 0)   # front's frame 3 waited 0.5 s: the set is complete anyway
    assert buf.front() is not None and buf.front().complete  # type: ignore[union-attr]
    buf.put("front", 4, "f4", 0)
    clock.now += 40_000_000
    assert buf.front().trigger_index == 3  # type: ignore[union-attr]


def test_gate_opens_without_a_pair_that_never_comes() -> None:
    clock, drops = FakeClock(), []
    buf = _gated(PAIRS[:2], clock, drops, start_timeout_s=1.0)
    buf.put("front", 1, "f1", 0)
    clock.now = 900_000_000
    assert buf.front() is None
    clock.now = 1_000_000_000
    buf.put("front", 2, "f2", 0)   # the timeout opened the gate: front alone is live
    fs = buf.front()
    assert fs is not None and fs.trigger_index == 2 and set(fs.frames) == {"front"}
    assert buf.live_pairs == ("front",)
    assert buf.stats.gate_missing == ("right",)
    assert drops == [("front", "before_start")]


def test_every_frame_not_handed_on_is_reported_once_with_its_reason() -> None:
    clock, drops = FakeClock(), []
    buf = DualBuffer(PAIRS[:2], 1.0, backlog=2, catch_up_s=10.0, clock_ns=clock,
                     on_drop=lambda p, why: drops.append((p, why)))
    buf.put("front", 1, "f1", 0)
    buf.put("front", 2, "f2", 0)
    buf.put("right", 2, "r2", 0)         # set 2 supersedes the open set 1
    assert drops == [("front", "superseded")]
    assert not buf.put("right", 2, "again", 0)
    assert not buf.put("right", 1, "old", 0)
    assert drops[1:] == [("right", "late"), ("right", "late")]
    drops.clear()
    now = time.time_ns()
    for k in (3, 4, 5):                  # three sets, backlog 2: the renderer skips set 2, 3
        buf.put("front", k, k, now)
        buf.put("right", k, k, now)
    fs = buf.wait_next(-1, timeout_s=0)
    assert fs is not None and fs.trigger_index == 4   # oldest in the backlog
    assert sorted(drops) == [("front", "skipped"), ("front", "skipped"),
                             ("right", "skipped"), ("right", "skipped")]
    drops.clear()
    assert buf.wait_next(fs.sequence, timeout_s=0).trigger_index == 5  # type: ignore[union-attr]
    assert drops == []
    assert buf.stats.pairs["front"].dropped_skipped == 2
    # the renderer got sets 4 and 5: those frames are displayed, the skipped ones are not
    assert [buf.stats.pairs[p].displayed for p in PAIRS[:2]] == [2, 2]
    assert buf.stats.as_dict()["pairs"]["right"] == {
        "received": 6, "displayed": 2, "before_start": 0, "dropped_late": 2,
        "dropped_duplicate": 0, "dropped_superseded": 0, "dropped_skipped": 2, "stale_swaps": 0}
