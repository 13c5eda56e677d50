"""Dual buffer: a set waits (up to hold_s) for frames the ingest already received.

After a host stall the swap deadline has counted the stall, and a set's frames arrive in a
burst: the pairs whose frames are received but still decoding must not be swapped out as
late. A fake clock drives the deadline; ``expect``/``forget`` are what the ingest calls.
"""

from __future__ import annotations

import pytest

from common.errors import ConfigError
from render_server.dual_buffer import DualBuffer

PAIRS = ("front", "right", "back")
MS = 1_000_000


class FakeClock:
    def __init__(self) -> None:
        self.now = 0

    def __call__(self) -> int:
        return self.now


def _buffer(clock: FakeClock) -> DualBuffer:
    return DualBuffer(PAIRS, 0.06, hold_s=0.24, clock_ns=clock)


def test_a_set_waits_past_the_deadline_for_frames_being_decoded() -> None:
    clock = FakeClock()
    buf = _buffer(clock)
    for p in PAIRS:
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
    buf = _buffer(clock)
    buf.expect("front", 3)
    buf.expect("right", 3)
    buf.put("front", 3, "f3", 0)
    buf.put("right", 3, "r3", 0)   # back sent nothing for 3
    clock.now = 61 * MS
    fs = buf.front()
    assert fs is not None and fs.by_deadline and fs.missing == {"back"}


def test_the_hold_is_bounded_and_forget_releases_it() -> None:
    clock = FakeClock()
    buf = _buffer(clock)
    for p in PAIRS:
        buf.expect(p, 1)
    buf.put("front", 1, "f1", 0)
    buf.put("right", 1, "r1", 0)
    clock.now = 239 * MS
    assert buf.front() is None
    clock.now = 241 * MS           # back's frame never came (its decode failed silently)
    fs = buf.front()
    assert fs is not None and fs.by_deadline and fs.missing == {"back"}
    # the ingest says a frame will not come: the deadline applies again at once
    for p in PAIRS:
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
    buf = _buffer(clock)
    buf.expect("nobody", 1)          # a pair the scene does not have cannot hold a set
    for p in PAIRS:
        buf.put(p, 1, p, 0)
    buf.expect("back", 1)            # already shown
    buf.put("front", 2, "f2", 0)
    buf.put("right", 2, "r2", 0)
    clock.now = 61 * MS
    fs = buf.front()
    assert fs is not None and fs.trigger_index == 2 and fs.by_deadline


def test_a_hold_shorter_than_the_deadline_is_refused() -> None:
    with pytest.raises(ConfigError, match="hold"):
        DualBuffer(PAIRS, 0.06, hold_s=0.03)
