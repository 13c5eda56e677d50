"""Dual buffer ``wait_next``: every frame set in order from the backlog, bounded lag."""

from __future__ import annotations

import threading
import time

import pytest

from common.errors import ConfigError
from render_server.dual_buffer import DualBuffer, FrameSet


class FakeClock:
    def __init__(self) -> None:
        self.now = 0

    def __call__(self) -> int:
        return self.now


def _complete_sets(buf: DualBuffer, triggers: range) -> None:
    """One complete set per trigger index (the buffer has the single pair 'front'), captured
    now on the wall clock (fresh sets: the reader is only behind, not late)."""
    for k in triggers:
        assert buf.put("front", k, f"f{k}", time.time_ns())


def _drain(buf: DualBuffer, seq: int) -> list[FrameSet]:
    out = []
    while (fs := buf.wait_next(seq, timeout_s=0.0)) is not None:
        out.append(fs)
        seq = fs.sequence
    return out


def test_sets_within_the_backlog_come_oldest_first_one_by_one() -> None:
    buf = DualBuffer(["front"], 1.0, clock_ns=FakeClock())
    _complete_sets(buf, range(1, 4))   # three sets swapped before the reader asks
    got = _drain(buf, -1)
    assert [fs.sequence for fs in got] == [0, 1, 2]
    assert [fs.trigger_index for fs in got] == [1, 2, 3]
    assert [fs.frames["front"].payload for fs in got] == ["f1", "f2", "f3"]
    # caught up: the next call waits for a set that does not come
    assert buf.wait_next(2, timeout_s=0.0) is None
    _complete_sets(buf, range(4, 5))
    nxt = buf.wait_next(2, timeout_s=0.0)
    assert nxt is not None and (nxt.sequence, nxt.trigger_index) == (3, 4)


def test_exactly_backlog_sets_are_all_shown() -> None:
    buf = DualBuffer(["front"], 1.0, backlog=4, clock_ns=FakeClock())
    _complete_sets(buf, range(10, 14))
    assert [fs.trigger_index for fs in _drain(buf, -1)] == [10, 11, 12, 13]


def test_reader_far_behind_skips_to_the_oldest_kept_and_never_repeats() -> None:
    buf = DualBuffer(["front"], 1.0, backlog=4, clock_ns=FakeClock())
    _complete_sets(buf, range(1, 8))   # sequences 0..6: 0..2 fell out of the backlog
    first = buf.wait_next(-1, timeout_s=0.0)
    assert first is not None and (first.sequence, first.trigger_index) == (3, 4)
    # five more sets while the reader renders sequence 3: 4..7 are skipped, 8..11 kept
    _complete_sets(buf, range(8, 13))
    rest = _drain(buf, first.sequence)
    assert [fs.sequence for fs in rest] == [8, 9, 10, 11]
    assert [fs.trigger_index for fs in rest] == [9, 10, 11, 12]
    seen = [first.sequence] + [fs.sequence for fs in rest]
    assert seen == sorted(set(seen))   # strictly increasing: no set twice


def test_backlog_of_one_is_latest_wins() -> None:
    buf = DualBuffer(["front"], 1.0, backlog=1, clock_ns=FakeClock())
    _complete_sets(buf, range(1, 4))
    assert [fs.sequence for fs in _drain(buf, -1)] == [2]


def test_backlog_must_be_positive() -> None:
    with pytest.raises(ConfigError, match="backlog"):
        DualBuffer(["front"], 1.0, backlog=0)


def test_wait_newer_still_jumps_to_the_newest() -> None:
    buf = DualBuffer(["front"], 1.0, clock_ns=FakeClock())
    _complete_sets(buf, range(1, 4))
    fs = buf.wait_newer(-1, timeout_s=0.0)
    assert fs is not None and (fs.sequence, fs.trigger_index) == (2, 3)
    assert buf.wait_newer(2, timeout_s=0.0) is None
    # wait_next does not care what wait_newer handed out
    assert buf.wait_next(0, timeout_s=0.0).sequence == 1  # type: ignore[union-attr]


def test_wait_next_times_out_with_none() -> None:
    buf = DualBuffer(["front"], 0.02)
    t0 = time.monotonic()
    assert buf.wait_next(-1, timeout_s=0.06) is None
    assert 0.05 <= time.monotonic() - t0 < 1.0


def test_wait_next_wakes_on_a_put_from_another_thread() -> None:
    buf = DualBuffer(["front", "right"], 1.0)
    got: list[FrameSet | None] = []
    reader = threading.Thread(target=lambda: got.append(buf.wait_next(-1, timeout_s=5.0)))
    reader.start()
    time.sleep(0.03)
    buf.put("front", 7, "f", time.time_ns())
    buf.put("right", 7, "r", time.time_ns())
    reader.join(5.0)
    assert not reader.is_alive()
    assert len(got) == 1 and got[0] is not None
    assert got[0].trigger_index == 7 and got[0].complete


def test_deadline_swaps_after_a_stall_are_all_handed_out_in_order() -> None:
    """'right' stalls while 'front' delivers three sets: once the deadline passes, the
    reader gets each of the three (by deadline, 'right' missing) oldest first."""
    clock = FakeClock()
    buf = DualBuffer(["front", "right"], 0.05, dead_after_misses=10, clock_ns=clock)
    for k in (1, 2, 3):
        buf.put("front", k, f"f{k}", time.time_ns())
    assert buf.wait_next(-1, timeout_s=0.0) is None
    clock.now = 60_000_000
    got = _drain(buf, -1)
    assert [fs.trigger_index for fs in got] == [1, 2, 3]
    assert [fs.sequence for fs in got] == [0, 1, 2]
    assert all(fs.by_deadline and fs.missing == {"right"} for fs in got)
    assert [fs.frames["front"].payload for fs in got] == ["f1", "f2", "f3"]


def test_swapped_wall_ns_is_the_wall_clock_of_the_swap() -> None:
    clock = FakeClock()
    clock.now = 123   # the injected monotonic clock stamps swapped_ns, not the wall clock
    buf = DualBuffer(["front"], 1.0, clock_ns=clock)
    before = time.time_ns()
    buf.put("front", 1, "f1", before)
    after = time.time_ns()
    fs = buf.front()
    assert fs is not None
    assert fs.swapped_ns == 123
    assert before <= fs.swapped_wall_ns <= after
