"""The client chain's per-frame stages, one pair-frame at a time: raw pair -> wire packet.

``PairProcessor.process`` is the pure, synchronous part (one call per synchronised pair, safe
to run on worker threads; OpenCV and the compiled stereo kernels release the GIL). It walks
the stages in order, each its own module, and never returns to one it left:

1. ``capture_client.rectify`` — rectify the left frame on the precomputed maps (only the
   object region's window; the rectified borders' wedges are never foreground);
2. ``capture_client.matting`` — blue-screen matte of the left (reference) camera with the
   stream's key (``capture_client.stream_state``): the silhouette and its box;
3. ``capture_client.rectify`` — the right frame, over the silhouette's rows and the columns
   its disparities reach;
4. ``capture_client.stereo`` — the filter-bank matcher inside the silhouette over the
   scene's disparity range, with the stream's row offset;
5. ``capture_client.stereo.postprocess`` — error removal, hole filling, smoothing;
6. ``capture_client.relief`` — disparity -> relief height of the pair's face;
7. ``common.protocol.wire`` — encode the frame packet.

``capture_client.runner.PipelineRunner`` runs it on the workers; :func:`make_runner` builds
the worker setup ``relief client`` runs.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.matting import BlueScreenMatte
from capture_client.rectify import WindowRectifier, object_region, silhouette_box
from capture_client.relief import ReliefMapper
from capture_client.runner import PipelineRunner
from capture_client.stereo import FilterBankMatcher, make_config
from capture_client.stereo.postprocess import DisparityPostprocessor, PostprocessConfig
from capture_client.stereo.row_alignment import AlignmentStep, RowAlignment
from capture_client.stream_state import StreamState
from common.geometry import StereoRig
from common.protocol import wire
from common.scene import MatteConfig


@dataclass(frozen=True)
class PipelineConfig:
    """Options of a pair's processing chain."""

    #: the stereo core's default preset (scene TOMLs say "default" too)
    preset: str = "default"
    jpeg_quality: int = 85
    workers: int = 2
    #: threads each matcher splits its rows over (OpenCV releases the GIL); with two
    #: workers on two cores, one each measured best (relief bench e2e, live run)
    stereo_threads: int = 1
    postprocess: PostprocessConfig = field(default_factory=PostprocessConfig)
    disparity_margin_px: int = 1
    #: pixels beside the rectification's border wedges also left out of the silhouette
    border_erode_px: int = 1
    #: only the box's projection (+ this margin) is matted, for an object that keeps to its
    #: box; None (default) keys the whole frame, so an object that leaves it (touching the
    #: frame border) is still streamed
    box_margin_px: int | None = None
    #: rectify only the windows the chain reads (the object region, the right columns the
    #: silhouette's disparities reach, + this context for the filters); 0: whole frames
    rectify_context_px: int = 32
    #: the blue-screen key: the scene's ``[background]`` (``SceneConfig.background.matte``)
    matte: MatteConfig = field(default_factory=MatteConfig)
    #: a frame uses the row offset measured this many frames before it (row_alignment.py):
    #: the stream is the same for any number of workers
    align_lag_frames: int = 4


@dataclass(frozen=True)
class ProcessedPair:
    """What one pair-frame turned into, with the time each stage took."""

    packet: wire.FramePacket
    stage_ms: dict[str, float]
    valid_px: int
    silhouette_px: int
    #: (H, W) float32 disparity the packet's relief was made from (NaN = none)
    disparity: NDArray[np.float32] | None = None


class PairProcessor:
    """Synchronous chain for one camera pair (one per client; reusable across frames)."""

    def __init__(self, rig: StereoRig, config: PipelineConfig, *,
                 stream: StreamState | None = None) -> None:
        self.rig = rig
        self.config = config
        # what the stream learns is shared with the other workers' processors
        self.stream = stream if stream is not None else StreamState(config.matte,
                                                                    config.align_lag_frames)
        # the rectified borders hold no camera data and the object stays inside the box:
        # nothing else is ever foreground (built once per calibration)
        self.valid = object_region(rig, config.border_erode_px, config.box_margin_px)
        self.matte = BlueScreenMatte(config.matte, valid=self.valid)
        self.matcher = FilterBankMatcher(make_config(config.preset,
                                                     threads=max(1, config.stereo_threads)),
                                         alignment=self.stream.alignment)
        self.postprocessor = DisparityPostprocessor(config.postprocess)
        self.dmin, self.dmax = rig.disparity_range_px(config.disparity_margin_px)
        self.rectify = WindowRectifier(rig, self.valid, self.dmin, self.dmax,
                                       config.rectify_context_px)
        self.relief = ReliefMapper(rig)

    def close(self) -> None:
        self.matcher.close()

    def warm_up(self) -> None:
        """Run stereo, post-processing, relief and encoding once on a made-up textured pair
        (an object-sized ellipse at the middle of the range) so that first-call costs —
        compiled kernels loading, buffers, thread pools — are paid before the cameras
        start, not as dropped frames. The stream's state is left alone (the key is fitted
        on the first real frame, the row offset measured there)."""
        h, w = self.rig.left.height, self.rig.left.width
        rng = np.random.default_rng(0)
        texture = cv2.GaussianBlur(rng.integers(0, 256, (h, w + 64), dtype=np.uint8), (3, 3), 0)
        shift = int(np.clip((self.dmin + self.dmax) // 2, -32, 32))
        left = cv2.cvtColor(np.ascontiguousarray(texture[:, 32:32 + w]), cv2.COLOR_GRAY2BGR)
        right = cv2.cvtColor(np.ascontiguousarray(texture[:, 32 + shift:32 + shift + w]),
                             cv2.COLOR_GRAY2BGR)
        mask = np.zeros((h, w), np.uint8)
        cv2.ellipse(mask, (w // 2, h // 2), (max(1, w // 10), max(1, h // 3)), 0, 0, 360, 1, -1)
        sil = mask.astype(bool)
        scratch = RowAlignment().begin(0)   # a throwaway place: the stream's stays as it is
        result = self.matcher.match_full(left, right, self.dmin, self.dmax, mask=sil,
                                         step=scratch)
        disparity = self.postprocessor(result.disparity, sil).disparity
        height = self.relief(disparity, sil)
        wire.FramePacket.from_images(
            pair=self.rig.face, trigger_index=0, capture_ns=0, send_ns=0,
            calibration_id=self.rig.calibration_id, bgr=left, mask=sil, height01=height,
            quality=self.config.jpeg_quality).serialize()

    def process(self, left_raw: NDArray[np.uint8], right_raw: NDArray[np.uint8], *,
                trigger_index: int, capture_ns: int, index: int | None = None
                ) -> ProcessedPair:
        """One pair-frame through the chain. ``index``: its place in the stream (the
        runner's numbering); None: the frame after the last one this stream saw."""
        if index is None:
            index = self.stream.next_index()
        step = self.stream.alignment.begin(index)   # may wait for an earlier measurement
        try:
            return self._process(left_raw, right_raw, trigger_index, capture_ns, index, step)
        finally:
            step.close()

    def _process(self, left_raw: NDArray[np.uint8], right_raw: NDArray[np.uint8],
                 trigger_index: int, capture_ns: int, index: int,
                 step: AlignmentStep) -> ProcessedPair:
        ms: dict[str, float] = {}
        t = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal t
            now = time.perf_counter()
            ms[name] = ms.get(name, 0.0) + (now - t) * 1e3
            t = now

        # the 'auto' key is the median of the whole first frame's border strip
        self.matte.key_bgr = self.stream.matte_key(
            index, lambda: self.matte.fit(self.rig.rectify(left_raw, right_raw)[0]))
        left = self.rectify.left(left_raw)
        lap("rectify")
        matte = self.matte.apply(left)
        sil = np.asarray(matte.silhouette, dtype=bool)
        box = silhouette_box(sil)   # the region of interest, once, for the stages after
        lap("matte")
        right = self.rectify.right(right_raw, box)
        lap("rectify")   # both halves of the rectification count as one stage
        result = self.matcher.match_full(left, right, self.dmin, self.dmax, mask=sil, step=step)
        lap("stereo")
        disparity = self.postprocessor(result.disparity, sil).disparity
        lap("postprocess")
        height = self.relief(disparity, sil, box)
        lap("relief")
        packet = wire.FramePacket.from_images(
            pair=self.rig.face, trigger_index=trigger_index, capture_ns=capture_ns,
            send_ns=time.time_ns(), calibration_id=self.rig.calibration_id,
            bgr=np.ascontiguousarray(matte.object_bgr), mask=sil, height01=height,
            quality=self.config.jpeg_quality)
        lap("encode")
        return ProcessedPair(packet=packet, stage_ms=ms, valid_px=int(np.isfinite(height).sum()),
                             silhouette_px=int(sil.sum()), disparity=disparity)


def make_runner(rig: StereoRig, config: PipelineConfig,
                send: Callable[[ProcessedPair], Awaitable[None]]) -> PipelineRunner:
    """The worker setup ``relief client`` runs: one :class:`PairProcessor` per worker (each
    with its own matcher and matte buffers, all sharing the stream's one
    :class:`StreamState`), ``config.workers`` pairs in flight."""
    stream = StreamState(config.matte, config.align_lag_frames)
    return PipelineRunner([PairProcessor(rig, config, stream=stream)
                           for _ in range(max(1, config.workers))], send)
