"""The per-pair processing chain: raw pair -> rectified, matted, matched, encoded frame.

``PairProcessor`` is the pure, synchronous part (one call per synchronised pair, safe to run
on worker threads; OpenCV releases the GIL): rectify on the precomputed maps, blue-screen
matte of the left (reference) camera, filter-bank stereo inside the silhouette over the
scene's disparity range, post-processing, disparity -> relief height of the pair's face,
and encoding into a wire ``FramePacket``. ``PipelineRunner`` overlaps it with capture and
sending: at most ``workers`` pairs are in flight; a newer pair replaces one still waiting
(latest wins, counted), so a slow stage drops frames instead of queueing without bound,
and frames are sent in trigger order (an older one finishing late is dropped).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.matting import BlueScreenMatte, MatteConfig
from capture_client.stereo import FilterBankMatcher, make_config
from capture_client.stereo.postprocess import DisparityPostprocessor, PostprocessConfig
from common import wire
from common.geometry import StereoRig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineConfig:
    """Options of a pair's processing chain."""

    preset: str = "fast"
    jpeg_quality: int = 85
    workers: int = 2
    #: threads each matcher splits its rows over (OpenCV releases the GIL); with two
    #: workers on two cores, one each measured best (relief bench e2e, live run)
    stereo_threads: int = 1
    postprocess: PostprocessConfig = field(default_factory=PostprocessConfig)
    disparity_margin_px: int = 1
    #: pixels beside the rectification's border wedges also left out of the silhouette
    border_erode_px: int = 1


@dataclass(frozen=True)
class ProcessedPair:
    """What one pair-frame turned into, with the time each stage took."""

    packet: wire.FramePacket
    stage_ms: dict[str, float]
    valid_px: int
    silhouette_px: int


def rectified_valid_mask(rig: StereoRig, erode_px: int = 1) -> NDArray[np.bool_]:
    """(H, W) bool: the rectified left pixels that hold camera data, from the rig's maps.

    A ones image remapped with the same maps (bilinear, constant 0 outside) is below one
    wherever a pixel takes any of its value from outside the camera image: the black wedges
    along the borders of a verged pair's rectified frame, and the darkened pixel or so along
    their edge. ``erode_px`` more pixels go for margin. The frame's own edge is not eroded.
    """
    (l1, l2), _ = rig.maps
    ones = np.full((rig.left.height, rig.left.width), 255, np.uint8)
    covered = cv2.remap(ones, l1, l2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=0)
    valid = np.where(covered == 255, 255, 0).astype(np.uint8)
    if erode_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * erode_px + 1, 2 * erode_px + 1))
        valid = cv2.erode(valid, k, borderType=cv2.BORDER_CONSTANT, borderValue=255)
    return valid > 0


class PairProcessor:
    """Synchronous chain for one camera pair (one per client; reusable across frames)."""

    def __init__(self, rig: StereoRig, config: PipelineConfig, *,
                 matte_config: MatteConfig | None = None) -> None:
        self.rig = rig
        self.config = config
        # the rectified borders hold no camera data: never foreground (built once)
        self.valid = rectified_valid_mask(rig, config.border_erode_px)
        self.matte = BlueScreenMatte(matte_config, valid=self.valid)
        self._fitted = False
        self.matcher = FilterBankMatcher(make_config(config.preset,
                                                     threads=max(1, config.stereo_threads)))
        self.postprocessor = DisparityPostprocessor(config.postprocess)
        self.dmin, self.dmax = rig.disparity_range_px(config.disparity_margin_px)

    def close(self) -> None:
        self.matcher.close()

    def process(self, left_raw: NDArray[np.uint8], right_raw: NDArray[np.uint8], *,
                trigger_index: int, capture_ns: int) -> ProcessedPair:
        ms: dict[str, float] = {}
        t = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal t
            now = time.perf_counter()
            ms[name] = (now - t) * 1e3
            t = now

        left, right = self.rig.rectify(left_raw, right_raw)
        lap("rectify")
        if not self._fitted:
            self.matte.fit(left)
            self._fitted = True
        matte = self.matte.apply(left)
        sil = np.asarray(matte.silhouette, dtype=bool)
        lap("matte")
        result = self.matcher.match_full(left, right, self.dmin, self.dmax, mask=sil)
        lap("stereo")
        disparity = self.postprocessor(result.disparity, sil).disparity
        lap("postprocess")
        height = self.rig.disparity_to_height(disparity)
        height[~sil] = np.nan
        lap("relief")
        packet = wire.FramePacket.from_images(
            pair=self.rig.face, trigger_index=trigger_index, capture_ns=capture_ns,
            send_ns=time.time_ns(), calibration_id=self.rig.calibration_id,
            bgr=np.ascontiguousarray(matte.object_bgr), mask=sil, height01=height,
            quality=self.config.jpeg_quality)
        lap("encode")
        return ProcessedPair(packet=packet, stage_ms=ms, valid_px=int(np.isfinite(height).sum()),
                             silhouette_px=int(sil.sum()))


@dataclass
class RunnerStats:
    pairs_in: int = 0
    processed: int = 0
    dropped_busy: int = 0
    dropped_stale: int = 0
    errors: int = 0
    stage_ms: dict[str, float] = field(default_factory=dict)

    def add_stages(self, ms: dict[str, float]) -> None:
        for k, v in ms.items():   # exponential moving average: what the HUD wants
            self.stage_ms[k] = v if k not in self.stage_ms else 0.9 * self.stage_ms[k] + 0.1 * v


class PipelineRunner:
    """Overlaps processing of consecutive pairs on ``workers`` threads, latest wins."""

    def __init__(self, processors: list[PairProcessor],
                 send: Callable[[ProcessedPair], Awaitable[None]]) -> None:
        if not processors:
            raise ValueError("PipelineRunner needs at least one PairProcessor")
        # one processor per worker: matchers and mattes keep per-frame scratch state
        self._free = list(processors)
        self.processors = list(processors)
        self.send = send
        self.workers = len(processors)
        self.stats = RunnerStats()
        self._inflight = 0
        self._pending: tuple[NDArray[np.uint8], NDArray[np.uint8], int, int] | None = None
        self._last_sent = -1
        self._tasks: set[asyncio.Task[None]] = set()
        self._idle = asyncio.Event()
        self._idle.set()

    def submit(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
               capture_ns: int) -> None:
        """Hand over one synchronised pair (called on the event loop; never blocks)."""
        self.stats.pairs_in += 1
        if self._inflight >= self.workers:
            if self._pending is not None:
                self.stats.dropped_busy += 1
            self._pending = (left, right, trigger_index, capture_ns)
            return
        self._launch(left, right, trigger_index, capture_ns)

    def _launch(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
                capture_ns: int) -> None:
        self._inflight += 1
        self._idle.clear()
        task = asyncio.create_task(self._work(left, right, trigger_index, capture_ns))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _work(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
                    capture_ns: int) -> None:
        loop = asyncio.get_running_loop()
        proc = self._free.pop()
        try:
            try:
                out = await loop.run_in_executor(
                    None, lambda: proc.process(left, right, trigger_index=trigger_index,
                                               capture_ns=capture_ns))
            finally:
                self._free.append(proc)
            if trigger_index <= self._last_sent:
                self.stats.dropped_stale += 1
            else:
                self._last_sent = trigger_index
                self.stats.processed += 1
                self.stats.add_stages(out.stage_ms)
                await self.send(out)
        except asyncio.CancelledError:
            raise
        except Exception:
            self.stats.errors += 1
            log.exception("pair frame %d failed in the pipeline", trigger_index)
        finally:
            self._inflight -= 1
            if self._pending is not None:
                pending, self._pending = self._pending, None
                self._launch(*pending)
            elif self._inflight == 0:
                self._idle.set()

    async def drain(self) -> None:
        """Wait until every submitted pair has been processed or dropped."""
        while self._inflight or self._pending is not None:
            await self._idle.wait()
            await asyncio.sleep(0)

    async def cancel(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    def close(self) -> None:
        for proc in self.processors:
            proc.close()
