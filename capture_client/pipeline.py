"""The per-pair processing chain: raw pair -> rectified, matted, matched, encoded frame.

``PairProcessor`` is the pure, synchronous part (one call per synchronised pair, safe to run
on worker threads; OpenCV and the compiled stereo kernels release the GIL): rectify on the
precomputed maps (only the windows the chain reads: :class:`WindowRectifier`), blue-screen
matte of the left (reference) camera, where pixels the maps take from outside the camera
image are never foreground (:func:`rectified_valid_mask`, built once: the black wedges of a
verged pair's rectified frame used to join the silhouette and stretch its box over the
frame), filter-bank stereo inside the silhouette over the scene's disparity range,
post-processing, disparity -> relief height of the pair's face (:class:`ReliefMapper`), and
encoding into a wire ``FramePacket``. ``PipelineRunner`` overlaps it with capture and
sending: at most ``workers`` pairs are in flight; a newer pair replaces one still waiting
(latest wins, counted), so a slow stage drops frames instead of queueing without bound,
and frames are sent in trigger order (a frame that finishes first waits for the older one
still being processed rather than getting it dropped).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.matting import BlueScreenMatte
from capture_client.stereo import FilterBankMatcher, make_config
from capture_client.stereo.postprocess import DisparityPostprocessor, PostprocessConfig
from capture_client.stereo.row_alignment import AlignmentStep, RowAlignment
from common.drop_oldest import DropOldest
from common.errors import ConfigError
from common.geometry import StereoRig
from common.protocol import wire
from common.scene import MatteConfig

log = logging.getLogger(__name__)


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
    align_lag_frames: int = 2


class StreamState:
    """What one pair's stream learns, held once and shared by every worker's
    :class:`PairProcessor`: the matte's key and the rig's row offset.

    Each is a function of the frames' places in the stream (0, 1, 2 ... as submitted), not of
    which worker took which frame, so one worker and two give the same stream. The 'auto' key
    is fitted on frame 0 (the other frames wait for it); an explicit key is used as it is.
    """

    def __init__(self, matte: MatteConfig, align_lag_frames: int = 2) -> None:
        self.alignment = RowAlignment(lag=align_lag_frames)
        self._key: tuple[int, int, int] | None = (
            None if matte.key == "auto" else (int(matte.key[0]), int(matte.key[1]),
                                              int(matte.key[2])))
        self._fit_failed = False
        self._cond = threading.Condition()
        self._next_index = 0

    def next_index(self) -> int:
        """The next place in the stream, for a caller that processes frames in order."""
        with self._cond:
            n = self._next_index
            self._next_index += 1
            return n

    def claim(self, index: int) -> None:
        """Frame ``index`` is taken (a runner numbers its frames itself)."""
        with self._cond:
            self._next_index = max(self._next_index, index + 1)

    def matte_key(self, index: int, fit: Callable[[], tuple[int, int, int]]
                  ) -> tuple[int, int, int]:
        """The stream's key; frame 0 fits it with ``fit()`` ('auto'), later frames wait for
        that (or fit their own if frame 0 could not)."""
        with self._cond:
            while self._key is None and index != 0 and not self._fit_failed:
                self._cond.wait()
            if self._key is not None:
                return self._key
        try:
            key = fit()
        except BaseException:
            with self._cond:
                self._fit_failed = True
                self._cond.notify_all()
            raise
        with self._cond:
            if self._key is None and index == 0:
                self._key = key
                self._cond.notify_all()
            return key if self._key is None else self._key


@dataclass(frozen=True)
class ProcessedPair:
    """What one pair-frame turned into, with the time each stage took."""

    packet: wire.FramePacket
    stage_ms: dict[str, float]
    valid_px: int
    silhouette_px: int
    #: (H, W) float32 disparity the packet's relief was made from (NaN = none)
    disparity: NDArray[np.float32] | None = None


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


def object_region(rig: StereoRig, config: PipelineConfig) -> NDArray[np.bool_]:
    """(H, W) bool: where the object can be in the rectified left image — the pixels that
    hold camera data (:func:`rectified_valid_mask`), inside the box's projection unless
    ``config.box_margin_px`` is None. Nothing outside it is ever foreground."""
    region = rectified_valid_mask(rig, config.border_erode_px)
    if config.box_margin_px is not None:
        x, y, w, h = rig.box_roi_px(config.box_margin_px)
        inside = np.zeros_like(region)
        inside[y:y + h, x:x + w] = True
        region &= inside
    return region


@dataclass(frozen=True)
class Window:
    """A rectangle of the rectified frame: rows y0:y1, columns x0:x1."""

    y0: int
    y1: int
    x0: int
    x1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y1), slice(self.x0, self.x1)

    @property
    def empty(self) -> bool:
        return self.y1 <= self.y0 or self.x1 <= self.x0


def check_camera_frame(rig: StereoRig, side: str, img: NDArray[np.uint8]) -> None:
    """A clear error for a camera frame the pair's calibration does not fit: not BGR
    (H, W, 3), or another size than the rig's."""
    want = (rig.left.height, rig.left.width)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ConfigError(f"the {side} camera delivers frames of shape {img.shape}, the chain "
                          "needs BGR (H, W, 3)", key=f"pairs.{rig.face}")
    if img.shape[:2] != want:
        raise ConfigError(
            f"the {side} camera delivers {img.shape[1]}x{img.shape[0]} frames, the pair is "
            f"calibrated for {want[1]}x{want[0]}", key=f"pairs.{rig.face}",
            hint="set the scene's frames.width/height (or --size) to the camera's size, or "
                 "calibrate at this size")


class WindowRectifier:
    """Rectifies a raw pair on the rig's precomputed maps, only where the chain reads.

    The maps are per output pixel, so remapping a window of them gives that window of the
    rectified frame exactly. The left frame is rectified over the object region's bounding
    box (where the matte may find the object) plus ``context_px``; the right one, once the
    silhouette is known, over the silhouette's rows and the columns its disparities reach
    (x_right = x_left - d for d in [dmin, dmax]), plus ``context_px`` for the matcher's
    filters. The rest of both frames is black. The frames returned are this object's
    buffers, overwritten by the next call (one rectifier per worker).
    """

    def __init__(self, rig: StereoRig, region: NDArray[np.bool_], dmin: int, dmax: int,
                 context_px: int) -> None:
        self.rig = rig
        self.dmin, self.dmax = dmin, dmax
        self.context_px = context_px
        h, w = rig.left.height, rig.left.width
        self.full = Window(0, h, 0, w)
        x, y, bw, bh = cv2.boundingRect(region.astype(np.uint8))
        self.left_window = self._grown(Window(y, y + bh, x, x + bw), 0, 0)
        (l1, l2), (r1, r2) = rig.maps
        win = self.left_window.slices
        self._left_maps = (np.ascontiguousarray(l1[win]), np.ascontiguousarray(l2[win]))
        self._right_maps = (r1, r2)
        self._left = np.zeros((h, w, 3), np.uint8)
        self._right = np.zeros((h, w, 3), np.uint8)
        self._right_written = Window(0, 0, 0, 0)

    def _grown(self, win: Window, left_px: int, right_px: int) -> Window:
        """``win`` widened by ``left_px`` / ``right_px`` columns and the context, clipped."""
        if self.context_px <= 0:
            return self.full
        c, f = self.context_px, self.full
        return Window(max(0, win.y0 - c), min(f.y1, win.y1 + c),
                      max(0, win.x0 - left_px - c), min(f.x1, win.x1 + right_px + c))

    def left(self, raw: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The rectified left frame (H, W, 3) uint8 over the object region's window."""
        check_camera_frame(self.rig, "left", raw)
        win = self.left_window
        if not win.empty:
            self._left[win.slices] = cv2.remap(raw, *self._left_maps, cv2.INTER_LINEAR)
        return self._left

    def right_window(self, silhouette: NDArray[np.bool_]) -> Window:
        """The right frame's window the matcher reads for ``silhouette`` (empty if none)."""
        x, y, bw, bh = cv2.boundingRect(silhouette.view(np.uint8))
        if bw == 0 or bh == 0:
            return Window(0, 0, 0, 0)
        return self._grown(Window(y, y + bh, x, x + bw), self.dmax, -self.dmin)

    def right(self, raw: NDArray[np.uint8], silhouette: NDArray[np.bool_]) -> NDArray[np.uint8]:
        """The rectified right frame (H, W, 3) uint8 over ``silhouette``'s window."""
        check_camera_frame(self.rig, "right", raw)
        win = self.right_window(silhouette)
        if win.empty:
            return self._right
        old = self._right_written
        if not old.empty and win != old:   # what the last frame wrote is not this frame's
            self._right[old.slices] = 0
        r1, r2 = self._right_maps
        ys, xs = win.slices
        self._right[ys, xs] = cv2.remap(raw, r1[ys, xs], r2[ys, xs], cv2.INTER_LINEAR)
        self._right_written = win
        return self._right


class ReliefMapper:
    """Disparity -> relief height of the rig's face, with its per-pixel factor built once.

    The same conversion as ``StereoRig.disparity_to_height`` (back-project at the depth of
    the disparity, height along the face normal, clipped to [0, 1]) in closed form: a
    rectified-left pixel (u, v) at depth z = f B / (d - d_inf) lies at
    C + z R^T K^-1 (u, v, 1), so its height is alpha + beta g(u, v) / (d - d_inf) with g
    linear in (u, v). Computed over the silhouette's box only, in float32.
    """

    def __init__(self, rig: StereoRig) -> None:
        cam = rig.rect_left
        n = rig.face_normal
        e = rig.face_half_extent_m
        grad = np.linalg.inv(cam.K).T @ (cam.R @ n)      # g(u, v) = (u, v, 1) . grad
        a = float((cam.center_m - np.asarray(rig.box.centre_m)) @ n)
        self.alpha = np.float32((a + e) / (2 * e))
        self.beta = cam.focal_px * rig.baseline_m / (2 * e)
        self.offset = np.float32(rig.disparity_offset_px)
        h, w = rig.left.height, rig.left.width
        u = np.arange(w, dtype=np.float64)[None, :]
        v = np.arange(h, dtype=np.float64)[:, None]
        self._g = ((u * grad[0] + v * grad[1] + grad[2]) * self.beta).astype(np.float32)

    def __call__(self, disparity: NDArray[np.float32], mask: NDArray[np.bool_]
                 ) -> NDArray[np.float32]:
        """(H, W) float32 height in [0, 1]; NaN outside ``mask``, where the disparity is NaN
        or at/beyond infinity."""
        out = np.full(disparity.shape, np.nan, dtype=np.float32)
        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
        if w == 0 or h == 0:
            return out
        win = slice(y, y + h), slice(x, x + w)
        q = disparity[win] - self.offset
        with np.errstate(divide="ignore", invalid="ignore"):
            hgt = self.alpha + self._g[win] / q
        np.clip(hgt, 0.0, 1.0, out=hgt)
        keep = mask[win] & (q > 0)      # NaN compares false: no estimate stays NaN
        out[win] = np.where(keep, hgt, np.float32(np.nan))
        return out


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
        self.valid = object_region(rig, config)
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
        lap("matte")
        right = self.rectify.right(right_raw, sil)
        lap("rectify")   # both halves of the rectification count as one stage
        result = self.matcher.match_full(left, right, self.dmin, self.dmax, mask=sil, step=step)
        lap("stereo")
        disparity = self.postprocessor(result.disparity, sil).disparity
        lap("postprocess")
        height = self.relief(disparity, sil)
        lap("relief")
        packet = wire.FramePacket.from_images(
            pair=self.rig.face, trigger_index=trigger_index, capture_ns=capture_ns,
            send_ns=time.time_ns(), calibration_id=self.rig.calibration_id,
            bgr=np.ascontiguousarray(matte.object_bgr), mask=sil, height01=height,
            quality=self.config.jpeg_quality)
        lap("encode")
        return ProcessedPair(packet=packet, stage_ms=ms, valid_px=int(np.isfinite(height).sum()),
                             silhouette_px=int(sil.sum()), disparity=disparity)


#: frames whose capture -> send latency the runner keeps for its percentiles
LATENCY_WINDOW = 2048


@dataclass
class RunnerStats:
    pairs_in: int = 0
    processed: int = 0
    dropped_busy: int = 0
    dropped_stale: int = 0
    errors: int = 0
    stage_ms: dict[str, float] = field(default_factory=dict)
    #: ms from each sent frame's capture instant to the moment it was handed to the sender
    #: (the last LATENCY_WINDOW frames)
    capture_to_send_ms: deque[float] = field(
        default_factory=lambda: deque(maxlen=LATENCY_WINDOW))

    def add_stages(self, ms: dict[str, float]) -> None:
        for k, v in ms.items():   # exponential moving average: what the HUD wants
            self.stage_ms[k] = v if k not in self.stage_ms else 0.9 * self.stage_ms[k] + 0.1 * v

    def latency_counters(self) -> dict[str, float]:
        """``ms_capture_to_send_p50`` / ``_p95`` / ``_max`` over the recent frames (-1 before
        the first frame is sent)."""
        lat = np.asarray(self.capture_to_send_ms, dtype=np.float64)
        if lat.size == 0:
            return {"ms_capture_to_send_p50": -1.0, "ms_capture_to_send_p95": -1.0,
                    "ms_capture_to_send_max": -1.0}
        p50, p95 = np.percentile(lat, [50, 95])
        return {"ms_capture_to_send_p50": round(float(p50), 2),
                "ms_capture_to_send_p95": round(float(p95), 2),
                "ms_capture_to_send_max": round(float(lat.max()), 2)}


def make_runner(rig: StereoRig, config: PipelineConfig,
                send: Callable[[ProcessedPair], Awaitable[None]]) -> PipelineRunner:
    """The worker setup ``relief client`` runs: one :class:`PairProcessor` per worker (each
    with its own matcher and matte buffers, all sharing the stream's one
    :class:`StreamState`), ``config.workers`` pairs in flight."""
    stream = StreamState(config.matte, config.align_lag_frames)
    return PipelineRunner([PairProcessor(rig, config, stream=stream)
                           for _ in range(max(1, config.workers))], send)


class PipelineRunner:
    """Overlaps processing of consecutive pairs on ``workers`` threads, latest wins, and
    sends what they make in trigger order.

    Each worker takes a whole pair-frame, so with two workers frame n+1 is matched while
    frame n is still in post-processing or encoding. A frame that finishes before an older
    one still in flight waits for it (a reorder step, at most one frame's processing time)
    instead of overtaking it and getting the older one dropped as stale; the worker itself
    is free again as soon as its frame is processed.
    """

    def __init__(self, processors: list[PairProcessor],
                 send: Callable[[ProcessedPair], Awaitable[None]]) -> None:
        if not processors:
            raise ValueError("PipelineRunner needs at least one PairProcessor")
        if any(p.stream is not processors[0].stream for p in processors):
            raise ValueError("a PipelineRunner's processors must share one StreamState "
                             "(make_runner builds them so)")
        # one processor per worker: matchers and mattes keep per-frame scratch state
        self._free = list(processors)
        self.processors = list(processors)
        self.send = send
        self.workers = len(processors)
        self.stats = RunnerStats()
        self._inflight = 0
        # the one pair waiting for a worker: a newer one replaces it (dropped_busy)
        self._pending: DropOldest[tuple[NDArray[np.uint8], NDArray[np.uint8], int, int]] = \
            DropOldest(1)
        self._last_sent = -1
        self._next_index = 0            # each launched frame's place in the stream
        self._order: deque[int] = deque()                      # launched, not yet sent
        self._done: dict[int, ProcessedPair | None] = {}        # processed (None: failed)
        self._send_lock = asyncio.Lock()
        self._tasks: set[asyncio.Task[None]] = set()
        self._idle = asyncio.Event()
        self._idle.set()
        self._slot = asyncio.Event()   # set whenever a worker may have come free

    async def warm_up(self) -> None:
        """Every processor's :meth:`PairProcessor.warm_up`, on the workers, in parallel."""
        loop = asyncio.get_running_loop()
        await asyncio.gather(*(loop.run_in_executor(None, p.warm_up) for p in self.processors))

    def submit(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
               capture_ns: int) -> None:
        """Hand over one synchronised pair (called on the event loop; never blocks)."""
        self.stats.pairs_in += 1
        if self._inflight >= self.workers:
            self.stats.dropped_busy += len(self._pending.put(
                (left, right, trigger_index, capture_ns)))
            return
        self._launch(left, right, trigger_index, capture_ns)

    async def submit_wait(self, left: NDArray[np.uint8], right: NDArray[np.uint8],
                          trigger_index: int, capture_ns: int) -> None:
        """Hand over one pair as soon as a worker is free, never dropping it as busy: for a
        source that can wait (frames in memory, a file), e.g. ``relief bench client``."""
        while self._inflight >= self.workers or self._pending:
            self._slot.clear()
            await self._slot.wait()
        self.stats.pairs_in += 1
        self._launch(left, right, trigger_index, capture_ns)

    def _launch(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
                capture_ns: int) -> None:
        self._inflight += 1
        self._idle.clear()
        self._order.append(trigger_index)
        index, self._next_index = self._next_index, self._next_index + 1
        task = asyncio.create_task(self._work(left, right, trigger_index, capture_ns, index))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _work(self, left: NDArray[np.uint8], right: NDArray[np.uint8], trigger_index: int,
                    capture_ns: int, index: int) -> None:
        loop = asyncio.get_running_loop()
        proc = self._free.pop()
        out: ProcessedPair | None = None
        try:
            out = await loop.run_in_executor(
                None, lambda: proc.process(left, right, trigger_index=trigger_index,
                                           capture_ns=capture_ns, index=index))
        except asyncio.CancelledError:
            self._done[trigger_index] = None
            raise
        except Exception:
            self.stats.errors += 1
            log.exception("pair frame %d failed in the pipeline", trigger_index)
        finally:
            self._free.append(proc)
            self._inflight -= 1
            pending = self._pending.pop()
            if pending is not None:
                self._launch(*pending)
            self._slot.set()
        self._done[trigger_index] = out
        try:
            await self._send_in_order()
        finally:
            if self._inflight == 0 and not self._order:
                self._idle.set()

    async def _send_in_order(self) -> None:
        """Send every processed frame whose older ones are all sent (or failed)."""
        async with self._send_lock:
            while self._order and self._order[0] in self._done:
                k = self._order.popleft()
                out = self._done.pop(k)
                if out is None:
                    continue
                if k <= self._last_sent:   # submitted out of order by the caller
                    self.stats.dropped_stale += 1
                    continue
                self._last_sent = k
                self.stats.processed += 1
                self.stats.add_stages(out.stage_ms)
                self.stats.capture_to_send_ms.append(
                    (time.time_ns() - out.packet.capture_ns) / 1e6)
                try:
                    await self.send(out)
                except asyncio.CancelledError:
                    raise
                except Exception:
                    self.stats.errors += 1
                    log.exception("pair frame %d could not be sent", k)

    async def drain(self) -> None:
        """Wait until every submitted pair has been processed and sent, or dropped."""
        while self._inflight or self._pending or self._order:
            await self._idle.wait()
            await asyncio.sleep(0)

    async def cancel(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    def close(self) -> None:
        for proc in self.processors:
            proc.close()
