"""Server loss accounting: every received frame is displayed, lost at a named place, or
outside the run (before the start gate, still on its way at the end); drops sum the losses."""

from __future__ import annotations

import pytest

from render_server.dual_buffer import DualBuffer
from render_server.stats import SERVER_LOSSES, ServerStats


def _check_sums(snap: dict[str, object]) -> None:
    for name, p in snap["pairs"].items():  # type: ignore[attr-defined]
        lost = sum(p[f"dropped_{k}"] for k in SERVER_LOSSES)
        assert p["drops"] == lost, name
        assert p["received"] == p["before_start"] + p["after_end"] + p["displayed"] + lost, name
    assert snap["drops"] == sum(snap["losses"].values())  # type: ignore[attr-defined]


def test_losses_sum_to_drops_and_outside_frames_are_not_drops() -> None:
    stats = ServerStats(["front", "right"])
    buf = DualBuffer(["front", "right"], 1.0, start_gate=True, on_drop=stats.dropped,
                     catch_up_s=10.0)

    def arrive(pair: str, k: int) -> bool:
        stats.received(pair, 100, 0, k)
        return buf.put(pair, k, k, 0)

    stats.received("right", 100, 0, 1)   # undecodable: received, never delivered
    for k in range(1, 4):            # right is still starting: before_start, not a drop
        arrive("front", k)
    arrive("right", 3)               # the gate opens, set 3 is complete
    assert not arrive("right", 2)    # behind the front: late
    fs = buf.wait_next(-1, timeout_s=0)
    assert fs is not None and fs.trigger_index == 3
    for name, pf in fs.frames.items():
        stats.displayed(name, pf.capture_ns, 1, stale=False, trigger_index=pf.trigger_index)
    assert not arrive("front", 3)    # duplicate -> late
    arrive("front", 5)
    arrive("front", 4)               # behind the open set 5 but after the front: kept
    arrive("right", 5)               # set 5 complete, set 4 superseded
    stats.received("front", 100, 0, 6)
    stats.dropped("front", "superseded")   # as the ingest's full decode queue reports it
    arrive("front", 7)               # still on its way when the run ends
    snap = stats.snapshot()
    front = snap["pairs"]["front"]
    assert front["before_start"] == 2
    assert front["dropped_late"] == 1
    assert front["dropped_superseded"] == 2   # set 4 and the queue drop
    assert front["displayed"] == 1
    assert front["after_end"] == 2            # frames 5 (swapped, not rendered) and 7
    assert front["dropped_other"] == 0
    right = snap["pairs"]["right"]
    assert (right["dropped_late"], right["after_end"], right["dropped_other"]) == (1, 1, 1)
    _check_sums(snap)
    assert snap["frames_before_start"] == 2
    assert snap["losses"] == {"late": 2, "superseded": 2, "skipped": 0, "other": 1}
    assert snap["drops"] == 5


def test_unknown_drop_reason_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown drop reason"):
        ServerStats(["front"]).dropped("front", "because")


def test_trigger_indices_missing_from_the_run_are_upstream_gaps() -> None:
    stats = ServerStats(["front", "right"])
    for k in range(0, 5):
        stats.received("front", 10, 0, k)
    stats.run_started(3)                  # frames 3 and 4 already here count for the run
    for k in (5, 7, 8, 11, 10):           # 6 and 9 never arrive; 10 arrives after 11 (the
        stats.received("front", 10, 0, k)  # ingest drops it as late: a server loss)
    for k in (3, 4, 5):
        stats.received("right", 10, 0, k)
    snap = stats.snapshot()
    assert snap["pairs"]["front"]["upstream_gaps"] == 2
    assert snap["pairs"]["right"]["upstream_gaps"] == 0
    assert snap["upstream_gaps"] == 2
    assert ServerStats(["front"]).snapshot()["upstream_gaps"] == 0   # no run yet
