"""Dual buffer catch-up bound: after a stall the renderer skips sets older than catch_up_s."""

from __future__ import annotations

import time

from render_server.dual_buffer import DualBuffer


def test_old_sets_are_skipped_when_a_newer_one_waits_and_counted() -> None:
    buf = DualBuffer(["front"], 1.0, backlog=4, catch_up_s=0.1)
    now = time.time_ns()
    # sets 1-3 were captured 300, 200 and 50 ms ago (a stall held them), set 4 just now
    for k, age_ms in ((1, 300), (2, 200), (3, 50), (4, 0)):
        assert buf.put("front", k, f"f{k}", now - age_ms * 1_000_000)
    first = buf.wait_next(-1, timeout_s=0.0)
    assert first is not None and first.trigger_index == 3   # the oldest one still fresh
    assert buf.stats.skipped_sets == 2
    second = buf.wait_next(first.sequence, timeout_s=0.0)
    assert second is not None and second.trigger_index == 4
    assert buf.wait_next(second.sequence, timeout_s=0.0) is None
    assert buf.stats.skipped_sets == 2


def test_the_newest_set_is_shown_however_old() -> None:
    buf = DualBuffer(["front"], 1.0, catch_up_s=0.1)
    buf.put("front", 1, "f1", time.time_ns() - 2_000_000_000)   # 2 s old, nothing newer
    fs = buf.wait_next(-1, timeout_s=0.0)
    assert fs is not None and fs.trigger_index == 1
    assert buf.stats.skipped_sets == 0


def test_sets_beyond_the_backlog_count_as_skipped() -> None:
    buf = DualBuffer(["front"], 1.0, backlog=2, catch_up_s=10.0)
    for k in range(1, 6):
        buf.put("front", k, f"f{k}", time.time_ns())
    fs = buf.wait_next(-1, timeout_s=0.0)
    assert fs is not None and fs.trigger_index == 4   # 1-3 fell out of a backlog of 2
    assert buf.stats.skipped_sets == 3
    assert buf.stats.as_dict()["skipped_sets"] == 3
