"""Ingest: receive every pair's stream on the server's bind address and decode off the loop.

A ZeroMQ PULL socket (bound; clients PUSH-connect, so they stay stateless and reconnect by
themselves) is read by one asyncio task. Headers are parsed on the loop (cheap, bounded by
``common.protocol.wire`` limits); color / mask / depth decoding runs in a thread pool (OpenCV and
zstd release the GIL). A frame that is not newer than the last one accepted from its pair
is dropped as late and counted — it is never shown after a newer one. Each pair has one
decode in flight and up to ``pending_per_pair`` frames queued behind it, in order: the
frames that pile up during a stall of the host (a few frame periods) are all decoded and
shown, while a server that stays slower than its streams drops the oldest queued frame
(counted as superseded) instead of building seconds of lag. Malformed or
unknown-version messages are rejected, counted by reason and logged (rate-limited), and
never stop the server. Decoded frames go to ``on_frame`` (the dual buffer's writer); each
frame taken for decoding is announced to ``on_pending`` first (and withdrawn if it is then
dropped), so the dual buffer does not give up on a pair whose frame is already here.

Frames are decoded at the resolution the view needs (``common.protocol.codecs.decode_frame``
with a reduction: ``IngestConfig.reduction``, or per pair from :class:`ViewInterest`, which
the render loop tells where the view is: the pairs the view sees squarely at the base
reduction, those it sees obliquely or not at all at half that). The thread CPU time spent
decoding and handing frames on is counted (``ServerStats.cpu``).

With CURVE, each message carries the ZAP User-Id of the key its connection authenticated
with (the allowlist file's name = the pair's name): a frame, hello or stats message whose
pair is not that key's pair is rejected (``pair_key_mismatch``), so one client's key cannot
speak for another pair. Frame sizes are bounded by :class:`common.protocol.codecs.CodecLimits` built
from the scene's frame size (``IngestConfig.for_scene``): a header declaring a bigger frame
is refused before anything is decoded or allocated.

The receiver checks its security when it is built (``common.protocol.security``: no keys off
loopback refuses, explicit plain text warns, CURVE key files must be there), and a bind
that fails (port in use, address not on this host) is a :class:`common.errors.BindError`
naming the scene key or option the address came from (``IngestConfig.bind_key``). Control
messages (hellos, client stats) arrive on this same socket.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq
import zmq.asyncio
from numpy.typing import NDArray

from common.camera import PinholeCamera
from common.drop_oldest import DropOldest
from common.errors import BindError, ConfigError, WireError
from common.protocol import wire
from common.protocol.codecs import (
    DEFAULT_LIMITS,
    REDUCTIONS,
    CodecLimits,
    DecodedFrame,
    EncodedFrame,
    decode_frame,
)
from common.protocol.security import CurveServerGuard, SecurityConfig
from common.tasks import cancel_and_wait
from render_server.stats import ServerStats

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IngestConfig:
    """Bind address, queue bounds and decode threads of the ingest."""

    bind: str = "tcp://127.0.0.1:5555"
    rcvhwm: int = 32
    decode_threads: int = 2
    #: frames of one pair queued behind its decode in flight (4 = 160 ms at 25 fps)
    pending_per_pair: int = 4
    rcvbuf_bytes: int = 4 * 1024 * 1024
    security: SecurityConfig = SecurityConfig()
    limits: CodecLimits = DEFAULT_LIMITS
    #: where ``bind`` came from, for error messages: a scene key (with ``scene_file``) or
    #: an option
    bind_key: str = "server.address"
    scene_file: str | None = None
    #: decode frames at 1/reduction of their size (1, 2, 4 or 8; see ``decode_reduction``)
    reduction: int = 1

    def __post_init__(self) -> None:
        if self.reduction not in REDUCTIONS:
            raise ConfigError(f"the decode reduction must be one of "
                              f"{', '.join(map(str, REDUCTIONS))}, got {self.reduction}",
                              key="--decode-reduction")

    @classmethod
    def for_scene(cls, scene: Any, bind: str, **kw: Any) -> IngestConfig:
        """The scene's security and frame-size limits (see :func:`limits_for_scene`);
        ``bind`` other than the scene's ``server.address`` came from ``--bind``."""
        from_scene = bind == scene.server.address
        file = str(scene.source_path) if from_scene and scene.source_path else None
        return cls(bind=bind, security=SecurityConfig.from_scene(scene),
                   limits=limits_for_scene(scene),
                   bind_key="server.address" if from_scene else "--bind", scene_file=file,
                   **kw)


def limits_for_scene(scene: Any, slack: float = 1.25) -> CodecLimits:
    """Decoder limits from the scene's ``[frames]`` size, with ``slack`` (+16 px) to spare:
    full-size garbage is refused before its payload is decoded."""
    w, h = int(scene.frames.width), int(scene.frames.height)
    return CodecLimits(max_width_px=min(DEFAULT_LIMITS.max_width_px, int(w * slack) + 16),
                       max_height_px=min(DEFAULT_LIMITS.max_height_px, int(h * slack) + 16))


def decode_reduction(render_scale: float, view_size: tuple[int, int],
                     frame_size: tuple[int, int]) -> int:
    """The largest reduction (1, 2, 4, 8) that still decodes two frame pixels per pixel the
    view is drawn with (``render_scale`` x ``view_size``) across: the input cameras see the
    object about as large as the view does, and the renderer's bilinear texel lookups keep
    the detail of the upscaled view only with that margin (at 0.5 of a 720x576 view, half
    resolution texels cost ~1 dB over the object)."""
    drawn = render_scale * max(view_size[0] / frame_size[0], view_size[1] / frame_size[1])
    best = 1
    for r in REDUCTIONS:
        if 1.0 / r >= 2.0 * drawn - 1e-9:
            best = r
    return best


def decoded_camera(camera: PinholeCamera, image: DecodedFrame) -> PinholeCamera:
    """The camera of a decoded frame's grid: ``camera`` (the pair's rectified left camera at
    the frame size) itself, or at ``image.reduction`` the same rays through the grid's block
    centres, anchored at ``image.origin_px`` (see :class:`DecodedFrame`)."""
    r = image.reduction
    if r == 1:
        return camera
    ox, oy = image.origin_px
    S = np.array([[1.0 / r, 0.0, -(ox + (r - 1) / 2) / r],
                  [0.0, 1.0 / r, -(oy + (r - 1) / 2) / r],
                  [0.0, 0.0, 1.0]])
    h, w = image.mask.shape
    return PinholeCamera(K=S @ camera.K, R=camera.R, t=camera.t, width=int(w), height=int(h),
                         dist=camera.dist)


class ViewInterest:
    """How finely each pair's frames are decoded, from where the virtual camera is.

    ``centres_m``: each pair's camera centre (m); ``box_centre_m``: the object's. A pair whose
    camera direction (from the box centre) lies within acos(``sharp_cos``) of the viewer's
    is decoded at ``reduction``; the others, seen obliquely or not at all (those only carve
    the volume and lend color where no facing camera sees a point), at ``oblique`` x that
    (at most 8). Before the first view every pair gets ``reduction``. ``look_from`` is
    called by the render loop, ``reduction_for`` by the decode threads.
    """

    def __init__(self, centres_m: dict[str, NDArray[np.floating]],
                 box_centre_m: NDArray[np.floating], *, reduction: int = 1,
                 sharp_cos: float = 0.5, oblique: int = 2) -> None:
        self.box_centre_m = np.asarray(box_centre_m, np.float64)
        self._dirs = {p: _unit(np.asarray(c, np.float64) - self.box_centre_m)
                      for p, c in centres_m.items()}
        if reduction not in REDUCTIONS or oblique < 1:
            raise ConfigError(f"decode reductions {reduction} (x{oblique} oblique) not "
                              f"supported", key="--decode-reduction",
                              hint=f"use one of {', '.join(map(str, REDUCTIONS))}")
        self.reduction = reduction
        self.oblique_reduction = min(REDUCTIONS[-1], reduction * oblique)
        self.sharp_cos = sharp_cos
        self._eye: NDArray[np.float64] | None = None   # replaced whole: no lock needed

    def look_from(self, eye_m: NDArray[np.floating]) -> None:
        self._eye = _unit(np.asarray(eye_m, np.float64) - self.box_centre_m)

    def reduction_for(self, pair: str) -> int:
        eye, d = self._eye, self._dirs.get(pair)
        if eye is None or d is None or float(d @ eye) >= self.sharp_cos:
            return self.reduction
        return self.oblique_reduction


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / max(float(np.linalg.norm(v)), 1e-12)


@dataclass(frozen=True)
class IngestedFrame:
    """A decoded pair-frame ready for the dual buffer."""

    pair: str
    trigger_index: int
    capture_ns: int
    receive_ns: int
    calibration_id: str
    image: DecodedFrame


class ZmqFrameReceiver:
    """Receives, validates, orders and decodes pair-frames; start/stop like any service."""

    def __init__(self, config: IngestConfig, stats: ServerStats,
                 on_frame: Callable[[IngestedFrame], None], *,
                 on_pending: Callable[[str, int, bool], None] | None = None,
                 context: zmq.asyncio.Context | None = None,
                 expected_calibration: dict[str, str] | None = None,
                 interest: ViewInterest | None = None) -> None:
        config.security.check_endpoint(config.bind, role="server")
        config.security.check_keys(role="server")
        self.config = config
        self.stats = stats
        self.on_frame = on_frame
        #: (pair, trigger index, True) when a frame is taken for decoding, (..., False) when
        #: that frame will not be delivered after all (the dual buffer's ``expect``/``forget``)
        self.on_pending = on_pending
        self.expected_calibration = expected_calibration or {}
        self.interest = interest
        self._ctx = context or zmq.asyncio.Context.instance()
        self._sock: zmq.asyncio.Socket | None = None
        self._task: asyncio.Task[None] | None = None
        self._pool = ThreadPoolExecutor(max_workers=config.decode_threads,
                                        thread_name_prefix="decode")
        self._last_trigger: dict[str, int] = {}
        self._last_log_s = 0.0
        self._inflight: set[asyncio.Future[None]] = set()
        self._decoding: set[str] = set()
        self._waiting: dict[str, DropOldest[tuple[wire.FramePacket, int]]] = {}
        self.clients: dict[str, wire.ClientHello] = {}
        self.client_stats: dict[str, dict[str, int | float]] = {}
        self.bound_endpoint: str | None = None
        self._guard: CurveServerGuard | None = None

    def _socket_options(self, sock: zmq.asyncio.Socket) -> None:
        """CURVE server + allowlist when the scene asks for it; handshake failures counted."""
        self._guard = CurveServerGuard(self.config.security, self._ctx,
                                       on_reject=self._reject_peer)
        self._guard.configure(sock)

    def _reject_peer(self, reason: str, peer: str) -> None:
        self.stats.reject(reason, peer)
        self._log_reject(reason, f"peer {peer}")

    async def start(self) -> None:
        if self._task is not None:
            return
        sock = self._ctx.socket(zmq.PULL)
        sock.setsockopt(zmq.RCVHWM, self.config.rcvhwm)
        sock.setsockopt(zmq.RCVBUF, self.config.rcvbuf_bytes)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, wire.MAX_MESSAGE_BYTES)
        self._socket_options(sock)
        try:
            sock.bind(self.config.bind)
        except zmq.ZMQError as exc:
            if self._guard is not None:
                await self._guard.stop()
                self._guard = None
            sock.close(linger=0)
            raise BindError(self.config.bind, key=self.config.bind_key, code=exc.errno,
                            reason=exc.strerror, file=self.config.scene_file) from None
        self.bound_endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._sock = sock
        self._task = asyncio.create_task(self._run(), name="ingest")

    async def stop(self) -> None:
        task, self._task = self._task, None
        await cancel_and_wait(task)
        if self._inflight:
            await asyncio.gather(*self._inflight, return_exceptions=True)
        if self._guard is not None:
            await self._guard.stop()
            self._guard = None
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None
        self._pool.shutdown(wait=True, cancel_futures=True)

    def _reject(self, reason: str, detail: str) -> None:
        self.stats.reject(reason)
        self._log_reject(reason, detail)

    def _log_reject(self, reason: str, detail: str) -> None:
        now = time.monotonic()
        if now - self._last_log_s > 1.0:   # a flood of garbage must not flood the log
            self._last_log_s = now
            log.warning("rejected message (%s): %s", reason, detail)

    async def _run(self) -> None:
        assert self._sock is not None
        loop = asyncio.get_running_loop()
        while True:
            try:
                batch = [self._unpack(await self._sock.recv_multipart(copy=False))]
                # whatever else is already waiting (after a stall: several frames per pair)
                while len(batch) < 64:
                    try:
                        batch.append(self._unpack(
                            self._sock.recv_multipart(flags=zmq.NOBLOCK, copy=False).result()))
                    except zmq.Again:
                        break
            except asyncio.CancelledError:
                raise
            except zmq.ZMQError as exc:
                self._reject("socket", str(exc))
                await asyncio.sleep(0.01)
                continue
            for parts, user in batch:
                msg = self._parse(parts, user)
                if isinstance(msg, wire.FramePacket):
                    self._accept_frame(msg, loop)
                elif msg is not None:
                    self._control(msg)

    def _unpack(self, frames: list[zmq.Frame]) -> tuple[list[memoryview], str | None]:
        """The parts (zero-copy views) and, with CURVE, the sender key's ZAP User-Id."""
        user: str | None = None
        if self.config.security.curve and frames:
            try:
                user = frames[0].get("User-Id")
            except (zmq.ZMQError, UnicodeDecodeError):
                user = ""
        return [f.buffer for f in frames], user

    def _parse(self, parts: list[memoryview] | list[bytes],
               user: str | None = None) -> wire.Message | None:
        try:
            msg = wire.parse(parts)
        except WireError as exc:
            text = str(exc)
            reason = "version" if "protocol version" in text else "malformed"
            self._reject(reason, text)
            return None
        pair = getattr(msg, "pair", None)
        if user is not None and pair is not None and pair != user:
            # an allowlisted key, but another pair's: it must not speak for this pair
            self.stats.reject("pair_key_mismatch", user or "?")
            self._log_reject("pair_key_mismatch", f"a {type(msg).__name__} for pair "
                             f"'{pair}' came with key '{user}'")
            return None
        lim = self.config.limits
        if isinstance(msg, wire.FramePacket) and (msg.width > lim.max_width_px
                                                  or msg.height > lim.max_height_px):
            # refused before it can supersede a good frame or reach a decoder
            self._reject("size", f"pair '{msg.pair}' sent a {msg.width}x{msg.height} frame, "
                         f"the scene allows up to {lim.max_width_px}x{lim.max_height_px}")
            return None
        return msg

    def _control(self, msg: wire.Message) -> None:
        if isinstance(msg, wire.ClientHello):
            self.clients[msg.pair] = msg
            log.info("client %s for pair '%s' (%dx%d @ %.1f fps, calibration %s)",
                     msg.client_id, msg.pair, msg.width, msg.height, msg.fps,
                     msg.calibration_id)
        elif isinstance(msg, wire.ClientStats):
            self.client_stats[msg.pair] = dict(msg.counters)
        else:
            self._reject("unexpected", f"{type(msg).__name__} is not sent to the server")

    def _accept_frame(self, pkt: wire.FramePacket, loop: asyncio.AbstractEventLoop) -> None:
        expected = self.expected_calibration.get(pkt.pair)
        if expected is not None and pkt.calibration_id != expected:
            self._reject("calibration", f"pair '{pkt.pair}' sent calibration "
                         f"'{pkt.calibration_id}', the scene has '{expected}'")
            return
        self.stats.received(pkt.pair, pkt.payload_bytes(), pkt.send_ns, pkt.trigger_index)
        last = self._last_trigger.get(pkt.pair)
        if last is not None and pkt.trigger_index <= last:
            self.stats.dropped(pkt.pair, "late")
            return
        self._last_trigger[pkt.pair] = pkt.trigger_index
        receive_ns = time.time_ns()
        self._pending(pkt, True)
        # one decode in flight per pair, a bounded queue behind it (see the module docstring)
        if pkt.pair in self._decoding:
            waiting = self._waiting.get(pkt.pair)
            if waiting is None:
                waiting = self._waiting[pkt.pair] = DropOldest(self.config.pending_per_pair)
            for old, _ in waiting.put((pkt, receive_ns)):
                self._pending(old, False)
                self.stats.dropped(pkt.pair, "superseded")
            return
        self._launch(pkt, receive_ns, loop)

    def _pending(self, pkt: wire.FramePacket, coming: bool) -> None:
        if self.on_pending is not None:
            self.on_pending(pkt.pair, pkt.trigger_index, coming)

    def _launch(self, pkt: wire.FramePacket, receive_ns: int,
                loop: asyncio.AbstractEventLoop) -> None:
        self._decoding.add(pkt.pair)
        fut = loop.run_in_executor(self._pool, self._decode_and_deliver, pkt, receive_ns)
        self._inflight.add(fut)

        def done(f: asyncio.Future[None], pair: str = pkt.pair) -> None:
            self._inflight.discard(f)
            self._decoding.discard(pair)
            waiting = self._waiting.get(pair)
            nxt = waiting.pop() if waiting is not None else None
            if nxt is not None and self._task is not None:
                self._launch(nxt[0], nxt[1], loop)
        fut.add_done_callback(done)

    def decode(self, pkt: wire.FramePacket) -> DecodedFrame:
        """A frame's images at the reduction the view needs of its pair
        (:class:`ViewInterest`; without one, ``IngestConfig.reduction``)."""
        reduction = self.config.reduction if self.interest is None \
            else self.interest.reduction_for(pkt.pair)
        return decode_frame(EncodedFrame(pkt.crop, pkt.color, pkt.mask, pkt.depth),
                            pkt.width, pkt.height, limits=self.config.limits,
                            reduction=reduction)

    def _decode_and_deliver(self, pkt: wire.FramePacket, receive_ns: int) -> None:
        t0 = time.thread_time()
        try:
            image = self.decode(pkt)
        except WireError as exc:   # CodecError is a WireError
            self._reject("codec", f"pair '{pkt.pair}' frame {pkt.trigger_index}: {exc}")
            self._pending(pkt, False)
            return
        finally:
            t1 = time.thread_time()
            self.stats.cpu("decode", t1 - t0)
        self.stats.decoded(pkt.pair)
        try:
            self.on_frame(IngestedFrame(pair=pkt.pair, trigger_index=pkt.trigger_index,
                                        capture_ns=pkt.capture_ns, receive_ns=receive_ns,
                                        calibration_id=pkt.calibration_id, image=image))
        except Exception:  # the buffer's problem must not kill the decode pool
            log.exception("delivering frame %d of pair '%s' failed", pkt.trigger_index,
                          pkt.pair)
        finally:
            self.stats.cpu("deliver", time.thread_time() - t1)
