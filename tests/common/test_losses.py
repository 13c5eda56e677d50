"""Loss counting (common/losses.py) value by value: parts summed place by place, an exact
count shared out without losing a frame to rounding, the server's every loss reported,
a client's losses between two snapshots of its counters."""

from __future__ import annotations

import pytest

from common.losses import PLACES, attribute, client_losses, drops, server_losses, total


def test_total_sums_every_part_place_by_place() -> None:
    out = total({"camera": 1, "send": 2}, {"camera": 3, "network": 4}, {"send": 5})
    assert list(out) == list(PLACES)
    assert (out["camera"], out["send"], out["network"]) == (4, 7, 4)
    assert sum(out.values()) == drops(out) == 15
    with pytest.raises(ValueError, match="unknown loss place 'disk'"):
        total({"disk": 1})


@pytest.mark.parametrize(("lost", "counts"), [
    (7, {"camera": 1, "send": 1, "network": 1}),     # 7 / 3: every share has a remainder
    (10, {"camera": 3, "send": 1}),
    (1, {"camera": 5, "send": 5}),
])
def test_an_exact_count_is_shared_out_in_proportion_and_whole(lost: int,
                                                              counts: dict[str, int]) -> None:
    out = attribute(lost, counts)
    assert sum(out.values()) == lost
    whole = sum(counts.values())
    for place, n in out.items():
        assert abs(n - lost * counts[place] / whole) < 1.0, (place, out)


def test_frames_lost_with_no_counter_are_camera_losses() -> None:
    assert attribute(3, {}) == {"camera": 3}
    assert attribute(0, {"send": 4}) == {}


def test_every_server_loss_is_reported() -> None:
    stats = {"losses": {"late": 1, "superseded": 2, "skipped": 3, "other": 4}}
    assert server_losses(stats) == {"server_late": 1, "server_superseded": 2,
                                    "server_skipped": 3, "server_other": 4}


def test_a_client_counts_only_what_it_lost_between_its_snapshots() -> None:
    start = {"dropped_busy": 2, "send_dropped": 1, "errors": 0}
    end = {"dropped_busy": 5, "send_dropped": 1, "errors": 2}
    out = client_losses(end, start)
    assert (out["client_busy"], out["send"], out["client_error"]) == (3, 0, 2)
    assert client_losses(end)["client_busy"] == 5
