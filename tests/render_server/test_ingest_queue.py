"""Ingest: one decode in flight per pair and a bounded, ordered queue behind it.

A real PULL socket on loopback; ``on_frame`` blocks on the first frame so the following
ones pile up behind its decode, as during a stall of the host.
"""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import zmq
import zmq.asyncio

from common.protocol import wire
from render_server.ingest import IngestConfig, IngestedFrame, ZmqFrameReceiver
from render_server.stats import ServerStats

PENDING = 2


def _packet(pair: str, trigger: int) -> wire.FramePacket:
    h, w = 24, 32
    mask = np.zeros((h, w), bool)
    mask[4:20, 8:24] = True
    return wire.FramePacket.from_images(
        pair=pair, trigger_index=trigger, capture_ns=trigger, send_ns=time.time_ns(),
        calibration_id="c", bgr=np.full((h, w, 3), 90, np.uint8), mask=mask,
        height01=np.full((h, w), 0.5, np.float32))


async def _until(cond, timeout_s: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            return False
        await asyncio.sleep(0.005)
    return True


def _run_stalled(triggers: list[tuple[str, int]], expect_before: int, expect_delivered: int,
                 pending: list[tuple[str, int, bool]] | None = None
                 ) -> tuple[list[IngestedFrame], list[IngestedFrame], ServerStats]:
    """Send ``triggers`` while the delivery of the first 'front' frame blocks; then release
    it. Returns (frames delivered while it blocked, all frames delivered, the stats)."""
    release = threading.Event()
    entered = threading.Event()
    got: list[IngestedFrame] = []
    lock = threading.Lock()

    def on_frame(frame: IngestedFrame) -> None:
        # the stalled pair is 'front': with two decode threads another pair's first frame
        # may be decoded first, and it must not be the one that blocks
        if frame.pair == "front" and not entered.is_set():
            entered.set()
            assert release.wait(5.0), "test never released the first frame"
        with lock:
            got.append(frame)

    before: list[IngestedFrame] = []

    async def run() -> ServerStats:
        ctx = zmq.asyncio.Context()
        stats = ServerStats(sorted({p for p, _ in triggers}))
        rx = ZmqFrameReceiver(IngestConfig(bind="tcp://127.0.0.1:*", pending_per_pair=PENDING),
                              stats, on_frame, context=ctx,
                              on_pending=None if pending is None else
                              lambda pair, k, coming: pending.append((pair, k, coming)))
        await rx.start()
        assert rx.bound_endpoint is not None
        push = ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(rx.bound_endpoint)
        try:
            for pair, k in triggers:
                await push.send_multipart(_packet(pair, k).serialize())
            total = len(triggers)
            assert await _until(lambda: entered.is_set() and len(got) >= expect_before and sum(
                s.received for s in stats.pairs.values()) == total), stats.snapshot()
            await asyncio.sleep(0.05)   # a frame of the blocked pair would show up by now
            with lock:
                before.extend(got)
            release.set()
            assert await _until(lambda: len(got) >= expect_delivered), len(got)
            await asyncio.sleep(0.05)   # nothing more arrives after that
        finally:
            release.set()
            push.close(0)
            await rx.stop()
            ctx.term()
        return stats

    stats = asyncio.run(run())
    return before, got, stats


def test_a_stall_of_up_to_the_queue_length_delivers_every_frame_in_order() -> None:
    n = 1 + PENDING
    before, got, stats = _run_stalled([("front", k) for k in range(1, n + 1)], 0, n)
    assert before == []   # the others wait behind the blocked first frame
    assert [f.trigger_index for f in got] == list(range(1, n + 1))
    snap = stats.snapshot()
    assert snap["dropped_superseded"] == 0 and snap["dropped_late"] == 0
    assert snap["pairs"]["front"]["decoded"] == n


def test_a_longer_stall_drops_exactly_the_oldest_queued_frames() -> None:
    n = 1 + PENDING + 3
    pending: list[tuple[str, int, bool]] = []
    before, got, stats = _run_stalled([("front", k) for k in range(1, n + 1)], 0, 1 + PENDING,
                                      pending)
    assert before == []
    # every frame taken is announced to the dual buffer, the superseded ones withdrawn
    assert [k for _, k, coming in pending if coming] == list(range(1, n + 1))
    assert [k for _, k, coming in pending if not coming] == list(range(2, n - PENDING + 1))
    # the one in flight, then the newest PENDING; 2..n-PENDING were superseded in the queue
    assert [f.trigger_index for f in got] == [1, *range(n - PENDING + 1, n + 1)]
    snap = stats.snapshot()
    assert snap["dropped_superseded"] == n - 1 - PENDING
    assert snap["pairs"]["front"]["dropped_superseded"] == n - 1 - PENDING
    assert snap["pairs"]["front"]["received"] == n
    assert snap["pairs"]["front"]["decoded"] == 1 + PENDING
    assert snap["dropped_late"] == 0


def test_queues_are_per_pair() -> None:
    """A stall of 'front' (its first frame blocks) does not cost 'right' its frames, and a
    replayed trigger index is dropped as late, not queued."""
    sends = [("front", 1), ("front", 2), ("right", 1), ("right", 2), ("right", 2),
             ("front", 3)]
    before, got, stats = _run_stalled(sends, 2, 5)
    # 'right' is decoded and delivered while 'front' is still stuck on its first frame
    assert [(f.pair, f.trigger_index) for f in before] == [("right", 1), ("right", 2)]
    by_pair = {p: [f.trigger_index for f in got if f.pair == p] for p in ("front", "right")}
    assert by_pair["front"] == [1, 2, 3]
    assert by_pair["right"] == [1, 2]
    snap = stats.snapshot()
    assert snap["pairs"]["right"]["dropped_late"] == 1
    assert snap["dropped_superseded"] == 0
