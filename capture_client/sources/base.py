"""The frame-source seam: one ``async recv() -> Frame`` for every camera backend.

Capture is the first pipeline stage. Every backend (V4L2, DV over FireWire, IIDC, files,
the synthetic scene) hands the client a :class:`Frame` through :meth:`FrameSource.recv`;
a finished source raises :class:`common.errors.SourceEnded`. Blocking drivers subclass
:class:`ThreadedFrameSource`: their ``read_frame`` runs on a reader thread that hands each
frame to the event loop with ``loop.call_soon_threadsafe`` into a bounded queue which drops
the OLDEST frame (live sources: latest wins, drops are counted) or, for replayed files,
applies back-pressure so nothing is lost. Driver timestamps are put on this process's
CLOCK_MONOTONIC timeline once, in :class:`MonotonicRebaser`, so both cameras of a pair
(and the trigger-sync layer) compare like with like.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import numpy as np
from numpy.typing import NDArray

from common.drop_oldest import DropOldest
from common.errors import ConfigError, SourceEnded

log = logging.getLogger(__name__)

#: A driver clock within this distance of CLOCK_MONOTONIC is taken to *be* CLOCK_MONOTONIC.
MONOTONIC_TRUST_NS = 2_000_000_000


@dataclass(frozen=True)
class Frame:
    """One captured image.

    image: BGR uint8 (H, W, 3). timestamp_ns: capture instant on this process's
    CLOCK_MONOTONIC (``time.monotonic_ns``). sequence: 0, 1, 2 ... per source as delivered
    by the driver (gaps mean the driver or queue dropped frames). trigger_id: the hardware
    trigger counter (or the replayed frame index) when the backend knows it, else None.
    source: the name of the source (e.g. ``front.left``).
    """

    image: NDArray[np.uint8]
    timestamp_ns: int
    sequence: int
    trigger_id: int | None
    source: str


@dataclass(frozen=True)
class SourceConfig:
    """What the scene says about one camera; URI query parameters refine it per backend.

    name: label carried by every frame. width/height/fps: the requested mode (None = the
    device default). queue_frames: depth of the hand-over queue (live sources drop the oldest
    frame beyond it). pace: replayed sources (files, DV files) deliver at ``fps`` when True,
    as fast as the consumer takes them when False. epoch_ns: replayed sources only, the
    CLOCK_MONOTONIC instant of media time 0; give both sources of a pair the same value so
    their timestamps compare (otherwise each is rebased at its own first frame).
    """

    name: str = "camera"
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    queue_frames: int = 4
    pace: bool = True
    epoch_ns: int | None = None

    def __post_init__(self) -> None:
        if self.queue_frames < 1:
            raise ConfigError(f"queue_frames must be >= 1, got {self.queue_frames}",
                              key="queue_frames")
        if self.fps is not None and self.fps <= 0:
            raise ConfigError(f"fps must be > 0, got {self.fps}", key="fps")
        for key in ("width", "height"):
            value = getattr(self, key)
            if value is not None and value <= 0:
                raise ConfigError(f"{key} must be > 0, got {value}", key=key)


@dataclass(frozen=True)
class SourceUri:
    """A parsed source URI ``scheme://netloc/path?key=value``; query keys are consumed by name.

    ``file://dir/x.png`` (netloc 'dir') and ``file:///abs/x.png`` both name a path: see
    :attr:`location`.
    """

    text: str
    scheme: str
    netloc: str
    path: str
    params: Mapping[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, uri: str) -> SourceUri:
        parts = urlsplit(uri)
        if not parts.scheme:
            raise ConfigError(f"source URI '{uri}' has no scheme", key="source",
                              hint="write e.g. v4l2:///dev/video0 or file://take/left_%04d.png")
        params: dict[str, str] = {}
        for key, value in parse_qsl(parts.query, keep_blank_values=True, strict_parsing=False):
            if key in params:
                raise ConfigError(f"source URI '{uri}' repeats parameter '{key}'", key="source")
            params[key] = value
        return cls(text=uri, scheme=parts.scheme.lower(), netloc=parts.netloc,
                   path=parts.path, params=params)

    @property
    def location(self) -> str:
        """netloc + path: the file/device path for path-like schemes."""
        return self.netloc + self.path

    def check_params(self, allowed: set[str]) -> None:
        """Reject unknown query keys by name (``Invalid field 'fpss'``)."""
        unknown = sorted(set(self.params) - allowed)
        if unknown:
            raise ConfigError(f"source URI '{self.text}': invalid parameter '{unknown[0]}'",
                              key="source",
                              hint="allowed: " + (", ".join(sorted(allowed)) or "none"))

    def get_int(self, key: str, default: int | None = None) -> int | None:
        if key not in self.params:
            return default
        try:
            return int(self.params[key])
        except ValueError:
            raise ConfigError(f"source URI '{self.text}': '{key}' must be an integer, "
                              f"got '{self.params[key]}'", key="source") from None

    def get_float(self, key: str, default: float | None = None) -> float | None:
        if key not in self.params:
            return default
        try:
            return float(self.params[key])
        except ValueError:
            raise ConfigError(f"source URI '{self.text}': '{key}' must be a number, "
                              f"got '{self.params[key]}'", key="source") from None

    def get_bool(self, key: str, default: bool) -> bool:
        if key not in self.params:
            return default
        value = self.params[key].strip().lower()
        if value in ("1", "true", "yes", "on", ""):
            return True
        if value in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"source URI '{self.text}': '{key}' must be 0/1/true/false, "
                          f"got '{self.params[key]}'", key="source")


class MonotonicRebaser:
    """Puts one driver's timestamps on this process's CLOCK_MONOTONIC, fixing the offset once.

    A driver clock that already is CLOCK_MONOTONIC (V4L2 buffer timestamps) is kept as is; any
    other clock (a file's media time, a camera's own counter, wall-clock microseconds) is
    shifted by the offset between its first timestamp and ``now_ns()`` at that moment, so later
    frames keep the driver's exact spacing. A missing timestamp (None) becomes ``now_ns()``.
    """

    def __init__(self, *, trust_monotonic: bool = True, now_ns: Any = time.monotonic_ns,
                 offset_ns: int | None = None) -> None:
        self._trust = trust_monotonic
        self._now_ns = now_ns
        self._offset_ns: int | None = offset_ns

    @property
    def offset_ns(self) -> int | None:
        return self._offset_ns

    def __call__(self, driver_ns: int | None) -> int:
        if driver_ns is None:
            return int(self._now_ns())
        if self._offset_ns is None:
            now = int(self._now_ns())
            if self._trust and abs(now - driver_ns) < MONOTONIC_TRUST_NS:
                self._offset_ns = 0
            else:
                self._offset_ns = now - int(driver_ns)
        return int(driver_ns) + self._offset_ns


class Pacer:
    """Sleeps a reader thread until frame ``i``'s deadline at ``fps`` (no sleep when fps is None).

    Deadlines are absolute (start + i / fps), so a slow frame does not shift every later one.
    """

    def __init__(self, fps: float | None, start_ns: int | None = None) -> None:
        self.period_ns = None if not fps else int(round(1e9 / fps))
        self._start_ns: int | None = start_ns

    def deadline_ns(self, index: int) -> int:
        if self._start_ns is None:
            self._start_ns = time.monotonic_ns()
        return self._start_ns + index * (self.period_ns or 0)

    def wait(self, index: int, stop: threading.Event) -> int:
        """Block until frame ``index`` is due (or ``stop`` is set); returns the deadline (ns)."""
        due = self.deadline_ns(index)
        if self.period_ns:
            delay = (due - time.monotonic_ns()) / 1e9
            if delay > 0:
                stop.wait(delay)
        return due


@dataclass(frozen=True)
class SourceStats:
    """Counters of one source: frames the driver delivered, handed to the consumer, dropped
    by the hand-over queue, and frames it could not read at all (a missing or corrupt file
    of a take: ``failed``, each named in ``problems``)."""

    captured: int
    delivered: int
    dropped: int
    failed: int = 0
    problems: tuple[str, ...] = ()


class FrameSource:
    """Base of every backend: ``await recv()`` the next frame; ``start()`` / ``stop()``.

    ``recv`` starts the source on first use; after ``stop`` (idempotent) or the end of the
    stream it raises :class:`SourceEnded`. Sources are async context managers.
    """

    def __init__(self, config: SourceConfig) -> None:
        self.config = config

    @property
    def name(self) -> str:
        return self.config.name

    @property
    def can_wait(self) -> bool:
        """Whether the source can wait for its consumer (a file or a take read with
        ``pace=0``): then nothing it delivers may be dropped downstream as busy or stale,
        the chain applies back-pressure instead. Live cameras cannot wait."""
        return False

    @property
    def length(self) -> int | None:
        """Frames the source will deliver, where it knows (a file, once open); else None."""
        return None

    @property
    def frame_locked(self) -> bool:
        """Whether every frame's ``trigger_id`` is its index in a file whose partner file
        is locked to it frame by frame (``trigger=index``, a raw take): such frames pair by
        index alone, never by timestamps."""
        return False

    async def start(self) -> None:
        """Open the device; raises DeviceError / ConfigError with what to do."""

    async def stop(self) -> None:
        """Release the device; safe to call more than once."""

    async def restart(self) -> None:
        """Reopen after a fault (stall, DeviceError): the capture watchdog calls this.

        The default stops and starts again; a source that cannot reopen raises SourceEnded
        (it is then treated as ended) or DeviceError (retried with backoff)."""
        await self.stop()
        await self.start()

    async def recv(self) -> Frame:
        raise NotImplementedError

    @property
    def stats(self) -> SourceStats:
        return SourceStats(captured=0, delivered=0, dropped=0)

    async def __aenter__(self) -> FrameSource:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


_END = object()


class ThreadedFrameSource(FrameSource):
    """A source whose driver blocks: ``read_frame`` runs on a reader thread.

    Subclasses implement ``open_device()`` (called on the reader thread before the first
    read; raise DeviceError there), ``read_frame() -> (image, driver_ns | None,
    trigger_id | None)`` (raise SourceEnded at the end) and ``close_device()``. Frames reach
    the loop through ``call_soon_threadsafe``; a full queue drops its oldest frame and counts
    it, unless ``backpressure`` is set (replayed files), when the reader waits instead.
    """

    #: how the driver clock relates to CLOCK_MONOTONIC (see MonotonicRebaser)
    trust_monotonic_timestamps = True

    @property
    def can_wait(self) -> bool:
        return self._backpressure

    def __init__(self, config: SourceConfig, *, backpressure: bool = False) -> None:
        super().__init__(config)
        self._backpressure = backpressure
        self._queue: DropOldest[Any] | None = None
        self._ready: asyncio.Event | None = None   # set on every put (on the loop)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._space = threading.Semaphore(config.queue_frames)
        self._opened = threading.Event()
        self._open_error: BaseException | None = None
        self._rebase = MonotonicRebaser(
            trust_monotonic=self.trust_monotonic_timestamps,
            offset_ns=None if self.trust_monotonic_timestamps else config.epoch_ns)
        self._captured = 0
        self._delivered = 0
        self._dropped = 0
        self._failed = 0               # frames the driver could not read (reader thread)
        self._problems: list[str] = []   # ... what each time, by name
        self._ended = False
        self._stopped = False
        self._generation = 0
        self.restarts = 0

    # -- driver hooks -------------------------------------------------------------------
    def open_device(self) -> None:
        """Open the driver (runs on the reader thread)."""

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        raise NotImplementedError

    def close_device(self) -> None:
        """Close the driver (runs on the reader thread, also after errors)."""

    # -- lifecycle ----------------------------------------------------------------------
    async def start(self) -> None:
        if self._thread is not None:
            return
        if self._stopped:
            raise SourceEnded(f"source '{self.name}' was stopped")
        self._loop = asyncio.get_running_loop()
        self._queue = self._new_queue()
        self._ready = asyncio.Event()
        self._thread = threading.Thread(target=self._run, name=f"source-{self.name}",
                                        args=(self._generation,), daemon=True)
        self._thread.start()
        # open errors (missing device, permissions) surface from start(), not later
        await self._loop.run_in_executor(None, self._opened.wait)
        if self._open_error is not None:
            await self.stop()
            raise self._open_error

    async def stop(self) -> None:
        self._stopped = True
        await self._halt(5.0)

    async def _halt(self, join_s: float) -> None:
        """Stop the reader thread (waiting up to ``join_s``) and wake a blocked consumer."""
        self._stop_event.set()
        self._space.release()  # wake a reader waiting for queue space
        if self._queue is not None:
            self._put(_END)  # wake a consumer blocked in recv()
        thread, self._thread = self._thread, None
        if thread is not None and thread.is_alive():
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(None, thread.join, join_s)
            if thread.is_alive():
                log.warning("source %s: reader thread did not stop within %.1f s (driver "
                            "hung); it is abandoned", self.name, join_s)

    async def restart(self, *, join_s: float = 0.2) -> None:
        """Reopen the device on a fresh reader thread (after a stall or a DeviceError).

        A reader stuck in a hung driver call is abandoned after ``join_s``: it belongs to an
        old generation, so whatever it returns later is discarded and it does not close the
        reopened device. Open errors of the new device are raised (DeviceError: retry)."""
        if self._stopped:
            raise SourceEnded(f"source '{self.name}' was stopped")
        await self._halt(join_s)
        self._generation += 1
        self.restarts += 1
        self._stop_event = threading.Event()
        self._space = threading.Semaphore(self.config.queue_frames)
        self._opened = threading.Event()
        self._open_error = None
        self._ended = False
        self._queue = None
        if not self.trust_monotonic_timestamps and self.config.epoch_ns is None:
            self._rebase = MonotonicRebaser(trust_monotonic=False)  # the driver clock restarts
        try:
            await self.start()
        except Exception:
            self._stopped = False   # start() stopped us on the open error: still retryable
            raise

    async def recv(self) -> Frame:
        if self._thread is None and not self._stopped:
            await self.start()
        if self._queue is None or self._stopped:
            raise SourceEnded(f"source '{self.name}' is stopped")
        queue, ready = self._queue, self._ready
        assert ready is not None
        if self._ended and not queue:
            raise SourceEnded(f"source '{self.name}' has no more frames")
        while not queue:   # this start's queue: a restart() meanwhile ends it with _END
            ready.clear()
            await ready.wait()
        item = queue.pop()
        if item is _END:
            self._ended = True
            queue.put(_END)  # later recv() calls end too
            raise SourceEnded(f"source '{self.name}' has no more frames")
        if isinstance(item, BaseException):
            self._ended = True
            queue.put(_END)
            raise item
        if self._backpressure:
            self._space.release()
        self._delivered += 1
        return item  # type: ignore[no-any-return]

    @property
    def stats(self) -> SourceStats:
        return SourceStats(captured=self._captured, delivered=self._delivered,
                           dropped=self._dropped, failed=self._failed,
                           problems=tuple(self._problems))

    def skip_unreadable(self, what: str, frames: int = 1) -> None:
        """For ``read_frame``: ``frames`` frames of the stream cannot be read (a missing or
        corrupt file inside a take, a video cut short); logged once, naming them, and
        counted as failed, and the reader goes on with the next one."""
        self._failed += frames
        self._problems.append(what)
        log.error("source %s: %s; skipped (the rest of the take goes on)", self.name, what)

    # -- reader thread --------------------------------------------------------------------
    def _post(self, item: Any, generation: int | None = None) -> None:
        assert self._loop is not None
        try:
            self._loop.call_soon_threadsafe(self._enqueue, item, generation)
        except RuntimeError:  # loop closed under us: nobody is listening any more
            self._stop_event.set()

    def _enqueue(self, item: Any, generation: int | None = None) -> None:
        """Runs on the event loop: bounded put that drops the oldest frame."""
        if generation is not None and generation != self._generation:
            return  # from a reader abandoned by restart(): stale
        self._put(item)

    def _new_queue(self) -> DropOldest[Any]:
        # live: the oldest frame goes, never an end marker / error; replay: unbounded here,
        # the reader waits for space (self._space) instead
        return DropOldest(None if self._backpressure else self.config.queue_frames,
                          keep=lambda item: not isinstance(item, Frame))

    def _put(self, item: Any) -> None:
        """Runs on the event loop: into the hand-over queue, waking ``recv``."""
        assert self._queue is not None and self._ready is not None
        self._dropped += len(self._queue.put(item))
        self._ready.set()

    def _run(self, generation: int = 0) -> None:
        # this generation's own events: restart() replaces the attributes for the next one
        stop, space, opened = self._stop_event, self._space, self._opened
        try:
            self.open_device()
        except BaseException as exc:  # handed to start()
            self._open_error = exc
            opened.set()
            self._safe_close(generation)
            return
        opened.set()
        sequence = 0
        try:
            while not stop.is_set():
                if self._backpressure:
                    while not space.acquire(timeout=0.1):
                        if stop.is_set():
                            return
                    if stop.is_set():
                        return
                try:
                    image, driver_ns, trigger_id = self.read_frame()
                except SourceEnded:
                    self._post(_END, generation)
                    return
                if stop.is_set():
                    return
                frame = Frame(image=image, timestamp_ns=self._rebase(driver_ns),
                              sequence=sequence, trigger_id=trigger_id, source=self.name)
                sequence += 1
                self._captured += 1
                self._post(frame, generation)
        except Exception as exc:
            if not stop.is_set():
                log.exception("source %s: reader failed", self.name)
                self._post(exc, generation)
        finally:
            self._safe_close(generation)

    def _safe_close(self, generation: int | None = None) -> None:
        if generation is not None and generation != self._generation:
            log.warning("source %s: an abandoned reader returned; not closing the reopened "
                        "device", self.name)
            return
        try:
            self.close_device()
        except Exception:
            log.exception("source %s: closing the device failed", self.name)
