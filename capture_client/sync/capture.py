"""Stereo capture: two camera sources, one pairer and one gate behind one ``recv()``.

The stage the client pipeline reads from. :class:`StereoCapture` runs both sources of a
pair, pushes their frames through a ``capture_client.sync.pairing.TriggerPairer`` and an
optional ``capture_client.sync.gate.SyncGate``, and hands the pairs over through a small
drop-oldest queue. Its watchdog (:class:`WatchdogConfig`) reports and restarts a camera that
stalls or fails, keeping per-side :class:`CameraHealth` counters; everything is exposed as
frozen :class:`StereoCaptureStats` snapshots.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from capture_client.sources.base import Frame, FrameSource, SourceStats
from capture_client.sync.gate import GateStats, SyncGate
from capture_client.sync.pairing import Side, StereoPair, SyncStats, TriggerPairer
from common.errors import ConfigError, SourceEnded

# the package's logger: log lines keep the name they had before sync.py became a package
log = logging.getLogger(__package__)


@dataclass(frozen=True)
class WatchdogConfig:
    """When a camera counts as stalled and how its restarts back off.

    stall_s: no frame for this long = a stall (default: max(1 s, 10 frame periods), see
    :meth:`for_fps`). Restarts wait backoff_s, then double it up to max_backoff_s; the
    backoff starts over once the camera delivers again.
    """

    stall_s: float = 1.0
    backoff_s: float = 0.5
    max_backoff_s: float = 10.0

    def __post_init__(self) -> None:
        if self.stall_s <= 0 or self.backoff_s <= 0 or self.max_backoff_s < self.backoff_s:
            raise ConfigError("watchdog needs stall_s > 0 and 0 < backoff_s <= max_backoff_s",
                              key="watchdog")

    @classmethod
    def for_fps(cls, fps: float | None, periods: int = 10) -> WatchdogConfig:
        return cls(stall_s=max(1.0, periods / fps) if fps else 1.0)


@dataclass(frozen=True)
class CameraHealth:
    """Watchdog counters of one side: stalls, device errors, restarts (done / failed), the
    last recovery time (fault detected -> first frame again) and whether it is down now."""

    stalls: int = 0
    errors: int = 0
    restarts: int = 0
    restart_failures: int = 0
    last_recovery_s: float | None = None
    max_recovery_s: float | None = None
    down: bool = False


@dataclass(frozen=True)
class StereoCaptureStats:
    sync: SyncStats
    gate: GateStats | None
    dropped_pairs: int
    health: dict[str, CameraHealth] | None = None
    sources: dict[str, SourceStats] | None = None   # each camera's own hand-over queue

    def camera_counters(self) -> dict[str, int | float]:
        """The watchdog's totals over both cameras, for the client's ClientStats."""
        hs = list((self.health or {}).values())
        last = [h.last_recovery_s for h in hs if h.last_recovery_s is not None]
        worst = [h.max_recovery_s for h in hs if h.max_recovery_s is not None]
        src = self.sources or {}
        return {"camera_captured": sum(c.captured for c in src.values()),
                # frames a camera's hand-over queue dropped (its reader outran the loop)
                "camera_dropped_left": src["left"].dropped if "left" in src else 0,
                "camera_dropped_right": src["right"].dropped if "right" in src else 0,
                # frames a camera could not read at all (a take's missing or corrupt file)
                "camera_failed_left": src["left"].failed if "left" in src else 0,
                "camera_failed_right": src["right"].failed if "right" in src else 0,
                "camera_stalls": sum(h.stalls for h in hs),
                "camera_errors": sum(h.errors for h in hs),
                "camera_restarts": sum(h.restarts for h in hs),
                "camera_restart_failures": sum(h.restart_failures for h in hs),
                "cameras_down": sum(h.down for h in hs),
                "camera_recovery_ms_last": round(max(last) * 1e3, 1) if last else -1.0,
                "camera_recovery_ms_max": round(max(worst) * 1e3, 1) if worst else -1.0}


#: lossless capture: frames one side may hold unpaired before its reader waits for the other
LOSSLESS_AHEAD = 4


class StereoCapture:
    """``await recv() -> StereoPair`` from two sources: reads both, pairs, gates, queues.

    The hand-over queue holds ``queue_pairs`` pairs and drops the oldest (latest wins); pairs
    the gate holds back while not synced never reach the queue (``stats.gate.held_back``
    counts them). When either source ends the pairer is flushed and ``recv`` raises
    SourceEnded once the queue is empty.

    Two sources that can wait (``FrameSource.can_wait``: files and takes read with
    ``pace=0``) make the capture lossless: a full queue makes the readers wait instead of
    dropping, neither side reads more than ``LOSSLESS_AHEAD`` frames ahead of the other's
    pairing, and both files are read to their end so that every frame is either paired or
    counted.

    With a ``watchdog``, a camera that delivers nothing for ``stall_s`` or raises (a
    DeviceError, a driver failure) is reported and restarted (``FrameSource.restart``) with
    exponential backoff while the other camera keeps being read; its counters are in
    ``stats.health``. ``trigger_alive`` (software trigger) says whether ticks arrive: no
    frames without ticks is the server's absence, not a camera stall.
    """

    def __init__(self, left: FrameSource, right: FrameSource, pairer: TriggerPairer, *,
                 gate: SyncGate | None = None, queue_pairs: int = 2,
                 watchdog: WatchdogConfig | None = None,
                 trigger_alive: Callable[[], bool] | None = None) -> None:
        self.left, self.right = left, right
        self.pairer = pairer
        self.gate = gate
        self.watchdog = watchdog
        self._trigger_alive = trigger_alive
        self._queue_pairs = queue_pairs
        self.lossless = left.can_wait and right.can_wait
        self._moved = asyncio.Event()   # lossless: a pair was taken or a side moved on
        self._order = asyncio.Lock()    # pairs reach the queue in the order they formed
        self._queue: asyncio.Queue[StereoPair | BaseException | None] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._dropped = 0
        self._ended = False
        self._last_ns: dict[str, int] = {}
        self._done_at: dict[str, int] = {}
        self._health: dict[str, CameraHealth] = {"left": CameraHealth(),
                                                 "right": CameraHealth()}

    async def start(self) -> None:
        if self._tasks:
            return
        self._queue = asyncio.Queue()
        await self._start_cameras()
        self._tasks = [asyncio.create_task(self._pump("left", self.left)),
                       asyncio.create_task(self._pump("right", self.right))]

    async def _start_cameras(self) -> None:
        """Open both cameras at once. If either fails, the one that opened is closed again
        and the left camera's error is raised before the right's, so the same scene always
        names the same device first; a second failure is logged, not lost."""
        sides = (("left", self.left), ("right", self.right))
        results = await asyncio.gather(*(source.start() for _, source in sides),
                                       return_exceptions=True)
        failures = [(side, r) for (side, _), r in zip(sides, results, strict=True)
                    if isinstance(r, BaseException)]
        if not failures:
            return
        for (_, source), result in zip(sides, results, strict=True):
            if not isinstance(result, BaseException):
                with contextlib.suppress(Exception):
                    await source.stop()
        for side, exc in failures[1:]:
            log.error("the %s camera did not start either: %s", side, exc)
        raise failures[0][1]

    async def stop(self) -> None:
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await asyncio.gather(self.left.stop(), self.right.stop())
        if self._queue is not None:
            self._queue.put_nowait(None)

    async def recv(self) -> StereoPair:
        if not self._tasks and not self._ended:
            await self.start()
        assert self._queue is not None
        if self._ended and self._queue.empty():
            raise SourceEnded("stereo capture ended")
        item = await self._queue.get()
        self._moved.set()
        if item is None:
            self._ended = True
            self._queue.put_nowait(None)
            raise SourceEnded("stereo capture ended")
        if isinstance(item, BaseException):
            self._ended = True
            self._queue.put_nowait(None)
            raise item
        return item

    @property
    def stats(self) -> StereoCaptureStats:
        return StereoCaptureStats(sync=self.pairer.stats,
                                  gate=None if self.gate is None else self.gate.stats,
                                  dropped_pairs=self._dropped, health=dict(self._health),
                                  sources={"left": self.left.stats, "right": self.right.stats})

    def _note(self, side: Side, **changes: object) -> None:
        self._health[side] = dataclasses.replace(self._health[side], **changes)  # type: ignore[arg-type]

    async def _next(self, side: Side, source: FrameSource) -> Frame:
        """The source's next frame; TimeoutError when the watchdog sees a stall."""
        if self.watchdog is None:
            return await source.recv()
        recv = asyncio.ensure_future(source.recv())
        try:
            while True:
                done, _ = await asyncio.wait({recv}, timeout=self.watchdog.stall_s)
                if recv in done:
                    return recv.result()
                # without trigger ticks (server away) the camera cannot fire: keep waiting
                if self._trigger_alive is None or self._trigger_alive():
                    raise TimeoutError(f"no frame for {self.watchdog.stall_s:.1f} s")
        finally:
            if not recv.done():
                recv.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await recv

    async def _recover(self, side: Side, source: FrameSource, why: str) -> bool:
        """Restart a faulty source with backoff until it delivers; False if it cannot."""
        assert self.watchdog is not None
        wd = self.watchdog
        t0 = time.monotonic()
        self._note(side, down=True)
        backoff = wd.backoff_s
        while True:
            log.warning("camera %s (%s): %s; restarting in %.1f s", source.name, side, why,
                        backoff)
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, wd.max_backoff_s)
            try:
                await source.restart()
            except SourceEnded:
                log.warning("camera %s cannot be reopened: treated as ended", source.name)
                return False
            except Exception as exc:
                self._note(side, restart_failures=self._health[side].restart_failures + 1)
                why = f"reopening failed ({exc})"
                continue
            self._note(side, restarts=self._health[side].restarts + 1)
            try:
                frame = await self._next(side, source)
            except SourceEnded:
                return False
            except TimeoutError:
                self._note(side, stalls=self._health[side].stalls + 1)
                why = f"still no frame {wd.stall_s:.1f} s after the restart"
                continue
            except Exception as exc:
                self._note(side, errors=self._health[side].errors + 1)
                why = f"failed again after the restart ({exc})"
                continue
            took = time.monotonic() - t0
            h = self._health[side]
            self._note(side, down=False, last_recovery_s=took,
                       max_recovery_s=max(took, h.max_recovery_s or 0.0))
            log.warning("camera %s (%s) delivers again, %.2f s after the fault", source.name,
                        side, took)
            await self._take(side, frame)
            return True

    async def _take(self, side: Side, frame: Frame) -> bool:
        """Pair one frame; True when the other side ended and nothing later can pair (a
        lossless capture reads on to the end: every frame is paired or counted)."""
        self._last_ns[side] = frame.timestamp_ns
        async with self._order:
            await self._offer(self.pairer.push(side, frame))
        other: Side = "right" if side == "left" else "left"
        done = self._done_at.get(other)
        return not self.lossless and done is not None and \
            frame.timestamp_ns > done + self.pairer.slop_ns

    async def _wait_for_partner(self, side: Side) -> None:
        """Lossless: hold this side's reader while it is ``LOSSLESS_AHEAD`` frames ahead of
        the other side (until the other side catches up or ends)."""
        other: Side = "right" if side == "left" else "left"
        while self.pairer.pending(side) >= LOSSLESS_AHEAD and other not in self._done_at:
            self._moved.clear()
            await self._moved.wait()

    async def _pump(self, side: Side, source: FrameSource) -> None:
        assert self._queue is not None
        other: Side = "right" if side == "left" else "left"
        try:
            while True:
                if self.lossless:
                    await self._wait_for_partner(side)
                try:
                    frame = await self._next(side, source)
                except (SourceEnded, asyncio.CancelledError):
                    raise
                except TimeoutError as exc:
                    self._note(side, stalls=self._health[side].stalls + 1)
                    if not await self._recover(side, source, f"stalled ({exc})"):
                        break
                    continue
                except Exception as exc:
                    if self.watchdog is None:
                        raise
                    log.error("camera %s (%s) failed: %s", source.name, side, exc)
                    self._note(side, errors=self._health[side].errors + 1)
                    if not await self._recover(side, source, f"failed ({exc})"):
                        break
                    continue
                ended = await self._take(side, frame)
                self._moved.set()
                if ended:
                    break  # the other side ended: nothing later can find a partner
        except SourceEnded:
            pass
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.exception("stereo capture: %s source failed", side)
            self._queue.put_nowait(exc)
            return
        self._done_at.setdefault(side, self._last_ns.get(side, -1))
        self._moved.set()
        if other in self._done_at or (not self.lossless and self._last_ns.get(other, -1) >
                                      self._done_at[side] + self.pairer.slop_ns):
            async with self._order:
                await self._offer(self.pairer.flush())
            self._queue.put_nowait(None)

    async def _offer(self, pairs: list[StereoPair]) -> None:
        assert self._queue is not None
        for pair in pairs:
            if self.gate is not None and not self.gate.admit(pair):
                continue
            while self.lossless and self._queue.qsize() >= self._queue_pairs:
                self._moved.clear()
                await self._moved.wait()   # the consumer takes its time: nothing is dropped
            while self._queue.qsize() >= self._queue_pairs:
                old = self._queue.get_nowait()
                if isinstance(old, StereoPair):
                    self._dropped += 1
                else:
                    self._queue.put_nowait(old)
                    break
            self._queue.put_nowait(pair)
