"""Trigger pairing at the slop's edge, in every sync mode: a frame exactly at the slop pairs,
a frame 1 ns beyond it never does, and the frames around it keep pairing.

test_sync.py drives the pairer with realistic jitter (+-4 ms against a 12 ms slop), which
never puts a frame near the boundary: a pairer that accepted twice the slop, or refused
the slop itself, passed there. These streams are exact: frames on a 25 fps grid, one side
shifted by a chosen skew, so the outcome of every frame is known.
"""

from __future__ import annotations

import numpy as np
import pytest

from capture_client.sources.base import Frame
from capture_client.sync import TickTimeline, TriggerPairer

PERIOD_NS = 40_000_000  # 25 fps
SLOP_NS = 12_000_000
N = 12
_IMAGE = np.zeros((1, 1, 3), np.uint8)
T0_NS = 7_000_000_000


def _frame(side: str, i: int, skew_ns: int = 0, *, counter: bool) -> Frame:
    return Frame(image=_IMAGE, timestamp_ns=T0_NS + i * PERIOD_NS + skew_ns, sequence=i,
                 trigger_id=i if counter else None, source=side)


def _run(pairer: TriggerPairer, skews_ns: dict[int, int], *, counter: bool) -> list:
    """Instants 0..N-1; the right frame of instant i is ``skews_ns.get(i, 0)`` late (early
    when negative). Each instant's left frame arrives first, then its right frame."""
    pairs = []
    for i in range(N):
        pairs += pairer.push("left", _frame("left", i, counter=counter))
        pairs += pairer.push("right", _frame("right", i, skews_ns.get(i, 0), counter=counter))
    return pairs + pairer.flush()


def _instants(pairs: list) -> list[int]:
    out = []
    for p in pairs:
        i = (p.left.timestamp_ns - T0_NS) // PERIOD_NS
        assert p.left.sequence == p.right.sequence == i, "frames of two instants paired"
        out.append(int(i))
    return out


def _pairer(mode: str) -> TriggerPairer:
    if mode != "software":
        return TriggerPairer(mode, SLOP_NS)
    ticks = TickTimeline()
    for i in range(-2, N + 2):
        ticks.add(1000 + i, T0_NS + i * PERIOD_NS)
    return TriggerPairer(mode, SLOP_NS, ticks=ticks)


@pytest.mark.parametrize("mode", ["hardware", "software", "free"])
@pytest.mark.parametrize("sign", [1, -1])
def test_a_frame_exactly_at_the_slop_pairs(mode: str, sign: int) -> None:
    pairer = _pairer(mode)
    pairs = _run(pairer, {5: sign * SLOP_NS}, counter=mode == "hardware")
    assert _instants(pairs) == list(range(N))
    assert [p.skew_ns for p in pairs if p.left.sequence == 5] == [sign * SLOP_NS]
    s = pairer.stats
    assert (s.pairs, s.unpaired_left, s.unpaired_right, s.rejected_time, s.untagged) == \
        (N, 0, 0, 0, 0)
    assert s.skew_ns_max_abs == SLOP_NS


@pytest.mark.parametrize("mode", ["hardware", "software", "free"])
@pytest.mark.parametrize("sign", [1, -1])
def test_a_frame_just_beyond_the_slop_never_pairs(mode: str, sign: int) -> None:
    """The right frame of instant 5 is 1 ns beyond the slop: that instant forms no pair, in
    hardware mode because the time check refuses the counter match, in software mode
    because no tick is within the slop of the frame, in free mode because no frame is."""
    pairer = _pairer(mode)
    pairs = _run(pairer, {5: sign * (SLOP_NS + 1)}, counter=mode == "hardware")
    assert _instants(pairs) == [i for i in range(N) if i != 5]
    assert all(p.skew_ns == 0 for p in pairs)
    s = pairer.stats
    assert (s.pairs, s.unpaired_left, s.unpaired_right) == (N - 1, 1, 1)
    assert s.pending_left == s.pending_right == 0
    assert s.rejected_time == (1 if mode == "hardware" else 0)
    assert s.untagged == (1 if mode == "software" else 0)


@pytest.mark.parametrize("skew_ns", [SLOP_NS + 1, 2 * SLOP_NS - 1, PERIOD_NS // 2 - 1])
def test_free_mode_refuses_every_instant_of_a_stream_beyond_the_slop(skew_ns: int) -> None:
    """Every right frame ``skew_ns`` late (up to just under half the period, where the
    next instant's left frame is still farther): nothing pairs, every frame is counted."""
    pairer = TriggerPairer("free", SLOP_NS)
    pairs = _run(pairer, dict.fromkeys(range(N), skew_ns), counter=False)
    assert pairs == []
    s = pairer.stats
    assert (s.pairs, s.unpaired_left, s.unpaired_right) == (0, N, N)


def test_software_mode_pairs_frames_up_to_a_slop_either_side_of_their_tick() -> None:
    """Each frame is stamped with the tick within the slop: the left frame a slop before its
    tick and the right one a slop after are 2 slop apart and still the same instant; a right
    frame 1 ns further has no tick and counts as untagged."""
    for extra_ns, want_pairs in ((0, N), (1, N - 1)):
        pairer = _pairer("software")
        pairs = []
        for i in range(N):
            pairs += pairer.push("left", _frame("left", i, -SLOP_NS, counter=False))
            late = SLOP_NS + (extra_ns if i == 7 else 0)
            pairs += pairer.push("right", _frame("right", i, late, counter=False))
        pairs += pairer.flush()
        assert len(pairs) == want_pairs, extra_ns
        assert [p.trigger_index for p in pairs] == [1000 + i for i in range(N)
                                                    if want_pairs == N or i != 7]
        assert all(p.skew_ns == 2 * SLOP_NS for p in pairs)
        assert pairer.stats.untagged == N - want_pairs


def test_free_mode_waits_for_a_nearer_frame_from_the_faster_camera() -> None:
    """Left at 50 fps, right at 25 fps, each right frame 11 ms after a left frame and 9 ms
    before the next one: each right frame pairs with the nearer, later left frame, which the
    pairer must wait for (a pair forms only when each frame is the other's best match)."""
    pairer = TriggerPairer("free", SLOP_NS)
    arrivals = [(k * 20_000_000, "left", k) for k in range(2 * N)]
    arrivals += [(j * PERIOD_NS + 11_000_000, "right", j) for j in range(N)]
    pairs = []
    for ts, side, seq in sorted(arrivals):
        frame = Frame(image=_IMAGE, timestamp_ns=T0_NS + ts, sequence=seq, trigger_id=None,
                      source=side)
        pairs += pairer.push(side, frame)   # type: ignore[arg-type]
    pairs += pairer.flush()
    assert [(p.left.sequence, p.right.sequence) for p in pairs] == \
        [(2 * j + 1, j) for j in range(N)]
    assert all(p.skew_ns == -9_000_000 for p in pairs)
    s = pairer.stats
    assert (s.pairs, s.unpaired_left, s.unpaired_right) == (N, N, 0)


def test_index_mode_pairs_by_trigger_id_whatever_the_timestamps() -> None:
    """Frame-locked sources (``trigger=index``) pair by id alone: the right frame of
    instant 5 stamped three periods late (a file's media time) still pairs with its left
    frame, and a frame whose partner never comes is counted, not paired with a neighbour."""
    pairer = TriggerPairer("index", SLOP_NS)
    pairs = []
    for i in range(N):
        pairs += pairer.push("left", _frame("left", i, counter=True))
        if i != 8:
            skew = 3 * PERIOD_NS if i == 5 else 0
            pairs += pairer.push("right", _frame("right", i, skew, counter=True))
    pairs += pairer.flush()
    assert [p.trigger_index for p in pairs] == [i for i in range(N) if i != 8]
    assert all(p.left.trigger_id == p.right.trigger_id for p in pairs)
    assert [p.skew_ns for p in pairs if p.trigger_index == 5] == [3 * PERIOD_NS]
    s = pairer.stats
    assert (s.pairs, s.unpaired_left, s.unpaired_right, s.rejected_time) == (N - 1, 1, 0, 0)
