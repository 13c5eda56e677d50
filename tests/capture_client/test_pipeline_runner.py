"""PipelineRunner: two workers on real PairProcessors send in trigger order (a frame that
finishes first waits for the older one instead of getting it dropped as stale), a failing
frame does not hold the others back, and a source that cannot wait loses frames only as
busy (latest wins)."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import numpy as np

from capture_client.matting import BlueScreenMatte
from capture_client.pipeline import PairProcessor, PipelineConfig, ProcessedPair
from capture_client.runner import PipelineRunner
from capture_client.stream_state import StreamState
from common.geometry import StereoRig
from common.scene import MatteConfig, load_scene
from common.synthetic.groundtruth import walker_for

SCENE = Path(__file__).resolve().parents[2] / "common" / "scenes" / "one_pair.toml"
SIZE = (160, 128)


class HeldProcessor(PairProcessor):
    """The real chain, with the frames in ``hold`` kept back until ``release`` is set (as a
    host stall or a harder frame would)."""

    def __init__(self, *args: object, hold: set[int], release: threading.Event,
                 **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.hold, self.release = hold, release

    def process(self, left_raw, right_raw, *, trigger_index, capture_ns, index=None):  # type: ignore[no-untyped-def,override]
        if trigger_index in self.hold:
            assert self.release.wait(10.0)
        return super().process(left_raw, right_raw, trigger_index=trigger_index,
                               capture_ns=capture_ns, index=index)


def _frames() -> tuple[StereoRig, list[tuple[np.ndarray, np.ndarray]]]:
    scene = load_scene(SCENE)
    rig = StereoRig.from_pair(scene.pair("front"), scene, size=SIZE)
    w = walker_for(scene)
    return rig, [(w.render(rig.left, t, anchor_camera=rig.left).color,
                  w.render(rig.right, t, anchor_camera=rig.left).color) for t in (0.0, 0.2)]


def _held_workers(rig: StereoRig, frames: list[tuple[np.ndarray, np.ndarray]],
                  hold: set[int], release: threading.Event) -> list[HeldProcessor]:
    """Two workers on one stream whose frames never wait for each other: its key is given
    (no frame waits for frame 0's fit) and a frame's row offset is the one measured 8 frames
    before it (these streams are shorter)."""
    key = BlueScreenMatte().fit(rig.rectify(*frames[0])[0])
    config = PipelineConfig(preset="fast", matte=MatteConfig(key=key), align_lag_frames=8)
    stream = StreamState(config.matte, config.align_lag_frames)
    return [HeldProcessor(rig, config, stream=stream, hold=hold, release=release)
            for _ in range(2)]


def test_frames_are_sent_in_order_and_failures_do_not_block() -> None:
    rig, frames = _frames()
    release = threading.Event()
    procs = _held_workers(rig, frames, {0}, release)
    sent: list[int] = []
    sent_at: dict[int, float] = {}

    async def send(out: ProcessedPair) -> None:
        sent.append(out.packet.trigger_index)
        sent_at[out.packet.trigger_index] = time.perf_counter()

    async def run() -> PipelineRunner:
        runner = PipelineRunner(procs, send)
        (l0, r0), (l1, r1) = frames
        await runner.submit_wait(l0, r0, 0, 0)          # held back
        await runner.submit_wait(l1, r1, 1, 0)          # finishes first, must wait for 0
        await asyncio.sleep(0.5)
        assert sent == []                               # 1 is done but waits for 0
        assert runner._inflight == 1                    # its worker is free again
        bad = np.zeros((SIZE[1] + 8, SIZE[0], 3), np.uint8)
        await runner.submit_wait(bad, bad, 2, 0)        # fails (camera of another size)
        await runner.submit_wait(l1, r1, 3, 0)
        release.set()
        await runner.drain()
        return runner

    runner = asyncio.run(run())
    try:
        assert sent == [0, 1, 3]
        assert runner.stats.processed == 3 and runner.stats.errors == 1
        assert runner.stats.dropped_stale == 0 and runner.stats.dropped_busy == 0
        assert sent_at[0] <= sent_at[1] <= sent_at[3]
    finally:
        runner.close()


def test_a_source_that_cannot_wait_loses_frames_as_busy_only() -> None:
    rig, frames = _frames()
    release = threading.Event()
    procs = _held_workers(rig, frames, {0, 1}, release)
    sent: list[int] = []

    async def send(out: ProcessedPair) -> None:
        sent.append(out.packet.trigger_index)

    async def run() -> PipelineRunner:
        runner = PipelineRunner(procs, send)
        for k in range(6):                  # 0, 1 in flight; 2..5 arrive while both busy
            left, right = frames[k % 2]
            runner.submit(left, right, k, 0)
        release.set()
        await runner.drain()
        return runner

    runner = asyncio.run(run())
    try:
        assert sent == [0, 1, 5]            # the newest waiting pair wins
        assert runner.stats.pairs_in == 6 and runner.stats.dropped_busy == 3
        assert runner.stats.dropped_stale == 0
    finally:
        runner.close()


def test_warm_up_leaves_nothing_behind() -> None:
    """Warming a processor up before the cameras start fits no key and changes no result:
    its first real frame gives the packet a cold processor gives."""
    rig, frames = _frames()
    warm = PairProcessor(rig, PipelineConfig())
    cold = PairProcessor(rig, PipelineConfig())
    try:
        warm.warm_up()
        assert warm.matte.key_bgr is None            # 'auto' still waits for a real frame
        (left, right), _ = frames
        a = warm.process(left, right, trigger_index=0, capture_ns=0)
        b = cold.process(left, right, trigger_index=0, capture_ns=0)
        assert a.silhouette_px > 300
        assert (a.packet.color, a.packet.mask, a.packet.depth) == \
            (b.packet.color, b.packet.mask, b.packet.depth)
    finally:
        warm.close()
        cold.close()
