"""The capture client of one camera pair, as an object both ``relief client`` and
``relief record`` run: :class:`ClientOptions` and :class:`CaptureClient`.

capture (two sources) -> trigger sync (pairer + gate) -> PairProcessor on worker threads
(rectify, matte, stereo, post-process, relief, encode) -> ZeroMQ PUSH to the server and/or
a recording file. ``capture_client.main`` is the composition root (argparse, signals);
``capture_client.recording`` runs the same client to fill a recording.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from capture_client.pipeline import PipelineConfig, ProcessedPair, make_runner
from capture_client.recording_branch import RecordingBranch
from capture_client.rectify import check_camera_frame
from capture_client.sender import SenderConfig, ZmqFrameSender
from capture_client.sources import FrameSource, SourceConfig, SourceUri, open_source
from capture_client.sources.synthetic import SyntheticCycle, SyntheticCycleConfig, SyntheticSource
from capture_client.sync import (
    StereoCapture,
    SyncGate,
    TriggerPairer,
    TriggerTickListener,
    WatchdogConfig,
)
from capture_client.take import RawTakeWriter
from common.clock import mono_to_wall_ns
from common.errors import ConfigError, SourceEnded
from common.geometry import StereoRig
from common.protocol import wire
from common.protocol.security import SecurityConfig
from common.scene import PairConfig, SceneConfig, check_live_trigger

log = logging.getLogger("capture_client.main")   # its log lines read as before the split


@dataclass(frozen=True)
class ClientOptions:
    """Command-line options of one client run."""

    server: str | None
    frames: int | None
    size: tuple[int, int] | None
    preset: str
    workers: int
    record: Path | None
    stats_out: Path | None
    cache_dir: Path | None
    synthetic_frames: int
    local_clock: bool = False   # ignore the server's trigger ticks (recording alone)
    stereo_threads: int = 1
    #: also write every synchronised pair, as it came, into this raw take folder
    raw: Path | None = None
    #: a progress bar over the pairs processed (offline commands)
    progress: bool = False
    #: an offline command: replayed files are read as fast as the chain takes them
    #: (``pace=0``) unless their URI says ``pace=1``
    offline: bool = False


def _open_pair(scene: SceneConfig, pair: PairConfig, opts: ClientOptions,
               listener: TriggerTickListener | None) -> tuple[FrameSource, FrameSource, str]:
    """The pair's two sources and the sync mode their frames need."""
    schemes = {SourceUri.parse(pair.left).scheme, SourceUri.parse(pair.right).scheme}
    if schemes == {"synthetic"}:
        # both synthetic cameras share one rendered cycle; they carry the trigger id
        w, h = opts.size or (None, None)
        cycle = SyntheticCycle(scene, pair.face, SyntheticCycleConfig(
            frames=opts.synthetic_frames, width=w, height=h, cache_dir=opts.cache_dir))
        sources = [SyntheticSource.from_uri(uri, scene, cycle=cycle, trigger=listener,
                                            max_frames=opts.frames)
                   for uri in (pair.left, pair.right)]
        return sources[0], sources[1], "hardware"
    if "synthetic" in schemes:
        raise ConfigError("a pair cannot mix synthetic and real cameras",
                          key=f"pairs.{pair.face}")
    # replayed files rebase their media time at one instant shared by both, so their
    # timestamps compare (a live camera's clock ignores it)
    epoch_ns = time.monotonic_ns()
    left = open_source(pair.left, SourceConfig(name=f"{pair.face}.left", fps=scene.frames.fps,
                                               epoch_ns=epoch_ns, pace=not opts.offline))
    right = open_source(pair.right, SourceConfig(name=f"{pair.face}.right",
                                                 fps=scene.frames.fps, epoch_ns=epoch_ns,
                                                 pace=not opts.offline))
    if left.frame_locked != right.frame_locked:
        raise ConfigError(f"only one camera of the pair is frame-locked ({pair.left} vs "
                          f"{pair.right}): two files of one take pair by index only when both "
                          "number their frames", key=f"pairs.{pair.face}",
                          hint="give both URIs trigger=index, or neither")
    if left.frame_locked:
        return left, right, "index"   # one take's two files: by index, never by time
    return left, right, scene.trigger.mode


class CaptureClient:
    """One pair's whole client; ``run()`` until stopped or the sources end."""

    def __init__(self, scene: SceneConfig, face: str, opts: ClientOptions) -> None:
        self.scene = scene
        self.pair = scene.pair(face)
        self.opts = opts
        self.rig = StereoRig.from_pair(self.pair, scene, size=opts.size)
        self.listener: TriggerTickListener | None = None
        if scene.trigger.mode == "software" and not opts.local_clock:
            self.listener = TriggerTickListener(scene.server.trigger_address)
        self.sender = ZmqFrameSender(SenderConfig(
            server=opts.server, security=SecurityConfig.from_scene(scene), key_name=face),
            on_rejected=lambda _exc: self.stop()) if opts.server else None
        if self.sender is not None and self.listener is None:
            check_live_trigger(scene, face)   # a studio of synthetic pairs needs the ticks
        cfg = PipelineConfig(preset=opts.preset, workers=opts.workers,
                             stereo_threads=opts.stereo_threads, matte=scene.background.matte)
        self.runner = make_runner(self.rig, cfg, self._send)
        self.client_id = f"{socket.gethostname()}-{face}-{uuid.uuid4().hex[:6]}"
        self._stop = asyncio.Event()
        self._recorder: RecordingBranch | None = None
        self._raw: RawTakeWriter | None = None   # relief record --raw
        self._progress: Any = None
        self.frames_sent = 0
        self.capture: StereoCapture | None = None

    async def _send(self, out: ProcessedPair) -> None:
        if self._progress is not None:
            self._progress.update(1)
        if self._recorder is not None:   # a side branch: a failing recording never raises
            self._recorder.write(out.packet.serialize())
        if self.sender is not None and await self.sender.send(out.packet):
            self.frames_sent += 1

    async def _send_parts(self, parts: list[bytes]) -> None:
        if self.sender is not None:
            await self.sender.send_parts(parts)

    def stop(self) -> None:
        self._stop.set()

    def counters(self) -> dict[str, int | float]:
        r = self.runner.stats
        c: dict[str, int | float] = {
            "pairs_in": r.pairs_in, "processed": r.processed, "dropped_busy": r.dropped_busy,
            "dropped_stale": r.dropped_stale, "errors": r.errors,
            "sent": self.sender.stats.sent if self.sender else 0,   # every message
            "frames_sent": self.frames_sent,
            "send_dropped": self.sender.stats.dropped_busy if self.sender else 0,
            "bytes_sent": self.sender.stats.bytes_sent if self.sender else 0}
        if self.sender is not None:   # what the handshake watch saw (accepted now, how often)
            c.update(server_accepted=int(self.sender.watch.accepted),
                     server_connections=self.sender.watch.connections)
        if self._recorder is not None:
            c.update(self._recorder.counters())
        if self._raw is not None:
            c.update(self._raw.counters())
        for k, v in r.stage_ms.items():
            c[f"ms_{k}"] = round(v, 3)
        c.update(r.latency_counters())
        # the rig's vertical misalignment the matchers compensate (0 while aligned)
        c["stereo_row_shift_px"] = round(max((p.matcher.row_shift_px
                                              for p in self.runner.processors), key=abs,
                                             default=0.0), 2)
        if self.capture is not None:
            s = self.capture.stats.sync
            gate = self.capture.stats.gate
            c.update(sync_pairs=s.pairs, unpaired_left=s.unpaired_left,
                     unpaired_right=s.unpaired_right,
                     dropped_pairs=self.capture.stats.dropped_pairs,
                     gate_held_back=gate.held_back if gate is not None else 0,
                     lossless=int(self.capture.lossless))
            c.update(self.capture.stats.camera_counters())
        return c

    def _ticks_alive(self, watchdog: WatchdogConfig) -> Callable[[], bool]:
        listener = self.listener
        assert listener is not None
        window_ns = int(watchdog.stall_s * 1e9)

        def alive() -> bool:
            tick = listener.current()
            return tick is not None and time.monotonic_ns() - tick.local_ns < window_ns
        return alive

    async def _report(self, hello: wire.ClientHello) -> None:
        ticks = 0
        while True:
            await asyncio.sleep(1.0)
            ticks += 1
            if ticks % 10 == 0 and self.sender is not None:   # a restarted server learns us
                await self.sender.send_parts(hello.serialize())
            msg = wire.ClientStats(pair=self.pair.face, sent_ns=time.time_ns(),
                                   counters=self.counters())
            await self._send_parts(msg.serialize())

    async def run(self) -> dict[str, Any]:
        if self.listener is not None:
            self.listener.start()
        left, right, mode = _open_pair(self.scene, self.pair, self.opts, self.listener)
        ticks = self.listener if mode == "software" else None
        lossless = left.can_wait and right.can_wait
        pairer = TriggerPairer(mode, int(self.scene.trigger.slop_ms * 1e6), ticks=ticks,
                               max_pending=64 if lossless else 8)
        # files pair on their own media times (frame-locked ones by index): there is no live
        # sync to settle, and a take loses none of its first frames to the gate
        gate = None if mode == "index" or lossless else SyncGate(pairer, stable_pairs=3)
        # a camera that stalls or fails is restarted with backoff; while the server's ticks
        # are missing (software trigger) no frames is expected, not a stall. A file that
        # waits for the chain is not stalled (and restarting it would read it again)
        watchdog = None if lossless else WatchdogConfig.for_fps(self.scene.frames.fps)
        self.capture = StereoCapture(left, right, pairer, gate=gate, watchdog=watchdog,
                                     trigger_alive=self._ticks_alive(watchdog)
                                     if self.listener is not None and watchdog is not None
                                     else None)
        if self.sender is not None:
            self.sender.start()
        if self.opts.record is not None:
            # with no stream beside it, a failed recording leaves nothing to do: stop
            self._recorder = RecordingBranch(
                self.opts.record, scene=self.scene.name, pair=self.pair.face,
                on_failed=(lambda _exc: self.stop()) if self.sender is None else None)
        if self.opts.raw is not None:
            self._raw = RawTakeWriter(self.opts.raw, scene=self.scene, rig=self.rig)
        hello = wire.ClientHello(pair=self.pair.face, client_id=self.client_id,
                                 calibration_id=self.rig.calibration_id,
                                 width=self.rig.left.width, height=self.rig.left.height,
                                 fps=float(self.scene.frames.fps), software="relief")
        if self.sender is not None:
            await self.sender.send_when_connected(hello.serialize())
        # first-call costs (compiled kernels, buffers) before the cameras run, not as drops
        if not self._stop.is_set():   # (already refused by the server: nothing to warm up)
            t_warm = time.perf_counter()
            await self.runner.warm_up()
            log.info("pipeline warmed up in %.0f ms", (time.perf_counter() - t_warm) * 1e3)
        reporter = asyncio.create_task(self._report(hello))
        log.info("client '%s' streaming to %s (range %d..%d px, preset %s)", self.pair.face,
                 self.opts.server or "nowhere (recording only)", self.runner.processors[0].dmin,
                 self.runner.processors[0].dmax, self.opts.preset)
        try:
            await self.capture.start()
            if self.opts.progress:
                from tqdm import tqdm
                known = [n for n in (left.length, right.length, self.opts.frames)
                         if n is not None]
                self._progress = tqdm(total=min(known) if known else None,
                                      desc=f"{self.pair.face} ({self.opts.preset})",
                                      unit="pair")
            stop_wait = asyncio.create_task(self._stop.wait())
            checked = False
            while not self._stop.is_set():
                recv = asyncio.create_task(self.capture.recv())
                done, _ = await asyncio.wait({recv, stop_wait},
                                             return_when=asyncio.FIRST_COMPLETED)
                if recv not in done:
                    recv.cancel()
                    break
                try:
                    pair = recv.result()
                except SourceEnded:
                    break
                if not checked:
                    # a camera the calibration does not fit ends the run with one line,
                    # not an error per frame from the workers
                    try:
                        check_camera_frame(self.rig, "left", pair.left.image)
                        check_camera_frame(self.rig, "right", pair.right.image)
                    except ConfigError:
                        stop_wait.cancel()
                        raise
                    checked = True
                if self._raw is not None:
                    self._raw.write(pair)
                capture_ns = mono_to_wall_ns(pair.left.timestamp_ns)
                if lossless:   # a source that can wait makes the chain wait: nothing dropped
                    await self.runner.submit_wait(pair.left.image, pair.right.image,
                                                  pair.trigger_index, capture_ns)
                else:
                    self.runner.submit(pair.left.image, pair.right.image, pair.trigger_index,
                                       capture_ns)
            stop_wait.cancel()
            await self.runner.drain()
        finally:
            reporter.cancel()
            await asyncio.gather(reporter, return_exceptions=True)
            await self.capture.stop()
            try:
                msg = wire.ClientStats(pair=self.pair.face, sent_ns=time.time_ns(),
                                       counters=self.counters())
                await self._send_parts(msg.serialize())
                await asyncio.sleep(0.05)
            finally:
                if self.sender is not None:
                    self.sender.stop()
                self.runner.close()
                if self.listener is not None:
                    self.listener.stop()
                if self._recorder is not None:
                    self._recorder.close()
                if self._raw is not None:
                    self._raw.close()
                if self._progress is not None:
                    self._progress.close()
        health = self.capture.stats.health or {}
        sources = self.capture.stats.sources or {}
        out = {"pair": self.pair.face, "client_id": self.client_id, **self.counters(),
               "sync": asdict(self.capture.stats.sync),
               "cameras": {side: asdict(h) for side, h in health.items()},
               # what a camera could not read, each by name (a take's missing file)
               "problems": [p for src in sources.values() for p in src.problems]}
        if self._recorder is not None:
            out.update(self._recorder.summary())
            if self._recorder.error is not None and self.sender is None:
                raise self._recorder.error   # recording only: the run failed
        return out
