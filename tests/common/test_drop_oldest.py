"""DropOldest: the one bounded latest-wins hand-over queue both sides use."""

from __future__ import annotations

import threading
import time

import pytest

from common.drop_oldest import DropOldest
from common.errors import ConfigError

END = "END"


def test_a_full_queue_drops_its_oldest_items_and_counts_them() -> None:
    q: DropOldest[int] = DropOldest(3)
    assert [q.put(k) for k in (1, 2, 3)] == [[], [], []]
    assert q.put(4) == [1] and q.put(5) == [2]
    assert q.dropped == 2 and len(q) == 3
    assert [q.pop(), q.pop(), q.pop(), q.pop()] == [3, 4, 5, None]
    assert not q


def test_a_one_slot_mailbox_keeps_only_the_newest() -> None:
    q: DropOldest[str] = DropOldest(1)
    for k in range(5):
        q.put(f"set{k}")
    assert q.dropped == 4 and q.pop() == "set4" and q.pop() is None


def test_an_end_marker_is_never_dropped_and_drops_nothing() -> None:
    q: DropOldest[object] = DropOldest(2, keep=lambda item: item is END)
    q.put(1)
    q.put(2)
    assert q.put(END) == []          # over the bound, but it must reach the consumer
    assert len(q) == 3
    assert q.put(3) == [1, 2]        # room is made from frames only, the marker stays
    assert [q.pop(), q.pop(), q.pop()] == [END, 3, None]
    q.put(END)
    q.put(END)
    assert q.put(4) == [] and len(q) == 3   # nothing droppable: nothing dropped
    assert q.dropped == 2


def test_unbounded_never_drops() -> None:
    q: DropOldest[int] = DropOldest(None)
    for k in range(1000):
        assert q.put(k) == []
    assert len(q) == 1000 and q.dropped == 0


def test_wait_returns_an_item_put_on_another_thread_and_close_wakes_it() -> None:
    q: DropOldest[int] = DropOldest(1)
    threading.Timer(0.05, q.put, args=(7,)).start()
    assert q.wait(5.0) == 7
    assert q.wait(0.01) is None                  # timeout
    t0 = time.monotonic()
    threading.Timer(0.05, q.close).start()
    assert q.wait(5.0) is None and time.monotonic() - t0 < 2.0
    assert q.wait(None) is None                  # closed and empty: at once


def test_concurrent_producers_lose_nothing_but_what_they_count() -> None:
    q: DropOldest[int] = DropOldest(4)
    got: list[int] = []

    def produce(base: int) -> None:
        for k in range(2000):
            q.put(base + k)

    threads = [threading.Thread(target=produce, args=(b,)) for b in (0, 10_000)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads) or q:
        item = q.pop()
        if item is not None:
            got.append(item)
    for t in threads:
        t.join()
    assert len(got) + q.dropped == 4000
    for base in (0, 10_000):   # each producer's items stay in order
        mine = [g for g in got if base <= g < base + 10_000]
        assert mine == sorted(mine)


@pytest.mark.parametrize("maxlen", [0, -1])
def test_a_queue_without_room_is_a_config_error(maxlen: int) -> None:
    with pytest.raises(ConfigError, match="at least 1"):
        DropOldest(maxlen)
