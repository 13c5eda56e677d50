"""Frame-locked files (``trigger=index``) pair by index alone, and a pair of files that can
wait reaches the pipeline whole: the pairer never compares their timestamps or realigns
them, a frame without a partner is counted, and ``StereoCapture`` over two real file
sources loses nothing however slowly the consumer takes the pairs."""

from __future__ import annotations

import asyncio
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_client.sources import SourceConfig, open_source
from capture_client.sources.base import Frame
from capture_client.sync import StereoCapture, TriggerPairer
from common.errors import SourceEnded
from common.losses import client_losses

_IMAGE = np.zeros((4, 4, 3), np.uint8)


def _frame(side: str, index: int, t_ms: float) -> Frame:
    return Frame(_IMAGE, int(t_ms * 1e6), index, index, f"front.{side}")


def test_index_pairs_by_index_whatever_the_timestamps_say() -> None:
    pairer = TriggerPairer("index", 10_000_000)
    out = []
    # the right file started 135 ms later and drifts: far outside any slop
    for i in range(6):
        out += pairer.push("left", _frame("left", i, 40.0 * i))
        out += pairer.push("right", _frame("right", i, 135.0 + 47.0 * i))
    assert [p.trigger_index for p in out] == list(range(6))
    assert all(p.left.trigger_id == p.right.trigger_id for p in out)
    s = pairer.stats
    assert (s.rejected_time, s.realignments, s.unpaired_left, s.unpaired_right) == (0, 0, 0, 0)


def test_index_counts_a_frame_without_partner_and_never_shifts_the_rest() -> None:
    pairer = TriggerPairer("index", 10_000_000)
    out = []
    for i in range(8):
        out += pairer.push("left", _frame("left", i, 40.0 * i))
        if i != 3:                     # right frame 3 is missing from its file
            # ... and the right file's clock says its frame i+1 is at the left's i
            out += pairer.push("right", _frame("right", i, 40.0 * (i - 1)))
    out += pairer.flush()
    assert [p.trigger_index for p in out] == [0, 1, 2, 4, 5, 6, 7]
    assert pairer.stats.unpaired_left == 1 and pairer.stats.unpaired_right == 0
    assert pairer.stats.realignments == 0


def test_hardware_mode_realigns_where_index_mode_must_not() -> None:
    # the same right-file clock one frame early: hardware mode takes it for a counter offset
    hardware = TriggerPairer("hardware", 10_000_000)
    for i in range(4):
        hardware.push("left", _frame("left", i, 40.0 * i))
        hardware.push("right", _frame("right", i + 1, 40.0 * i))
    assert hardware.stats.realignments >= 1


@pytest.mark.parametrize("slow_ms", [0.0, 30.0])
def test_two_files_that_can_wait_reach_the_consumer_whole(tmp_path: Path, slow_ms: float) -> None:
    n = 20
    for side in ("left", "right"):
        for i in range(n):
            img = np.full((16, 16, 3), i, np.uint8)
            cv2.imwrite(str(tmp_path / f"{side}_{i:03d}.png"), img)

    async def run() -> tuple[list[int], StereoCapture]:
        sources = [open_source(f"file://{tmp_path}/{side}_%03d.png?trigger=index&pace=0",
                               SourceConfig(name=f"front.{side}", queue_frames=2))
                   for side in ("left", "right")]
        assert all(s.can_wait and s.frame_locked for s in sources)
        cap = StereoCapture(sources[0], sources[1], TriggerPairer("index", 10_000_000),
                            queue_pairs=2)
        got = []
        try:
            while True:
                pair = await cap.recv()
                assert int(pair.left.image[0, 0, 0]) == int(pair.right.image[0, 0, 0])
                got.append(pair.trigger_index)
                await asyncio.sleep(slow_ms / 1e3)   # a consumer slower than the files
        except SourceEnded:
            pass
        finally:
            await cap.stop()
        return got, cap

    got, cap = asyncio.run(run())
    assert got == list(range(n))
    assert cap.lossless and cap.stats.dropped_pairs == 0
    assert sum(client_losses({**cap.stats.camera_counters(),
                              "unpaired_left": cap.stats.sync.unpaired_left,
                              "unpaired_right": cap.stats.sync.unpaired_right}).values()) == 0
