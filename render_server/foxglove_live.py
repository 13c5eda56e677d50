"""``relief server --foxglove [HOST:PORT]``: a live Foxglove view of what the server shows.

Beside the relief view, a Foxglove WebSocket server (``foxglove-sdk``, on a context of its
own) publishes every pair's color, depth and calibration, the rig's transforms and the fused
point cloud of the newest frame set, on the topics of ``common.export.foxglove_messages``
(the ones the mcap export writes, from the same ``common.points`` conversion), so a crew
member opens ``ws://HOST:PORT`` in Foxglove and checks the cameras from a laptop.

The render loop only hands over the frame set it just took (:meth:`FoxgloveLivePublisher.offer`:
a one-slot mailbox, O(1), never blocks); the publisher's own thread encodes and logs it, at
most ``max_rate_hz`` times a second and only the channels a client subscribed to. A set
offered while the previous one is still waiting replaces it (counted as dropped): the view
skips sets rather than lag or slow the loop. The SDK's per-client backlog drops the oldest
message of a slow client the same way. What a laptop takes: depth as a lossless 16-bit PNG
(millimetres, as the mcap's raw depth), the cloud thinned to ``max_points_per_pair`` per
pair, color JPEG; ``--foxglove HOST:PORT,rate=HZ,points=N`` changes the rate and budget.

Clients: the SDK's server accepts only the WebSocket subprotocol ``foxglove.sdk.v1`` (what
current Foxglove apps offer) and answers HTTP 400 to ``foxglove.websocket.v1``, the same
protocol under its older name that ``@foxglove/ws-protocol``'s ``FoxgloveClient``, older
Foxglove apps and Lichtblick before its sdk.v1 support offer. :class:`SubprotocolFront`
therefore owns the public port: it reads each connection's upgrade request, lets
``foxglove.sdk.v1`` through, renames ``foxglove.websocket.v1`` to it for the SDK (and back
in the answer), then relays the bytes both ways untouched; a request with neither gets a
400 that names both.

The WebSocket has no CURVE: it binds loopback (plain, nothing leaves the host) or, off
loopback, only when the scene writes ``security = "plain"`` (then it warns); otherwise the
server refuses to start with one line saying so (``check_bind``).
"""

from __future__ import annotations

import asyncio
import contextlib
import difflib
import logging
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.drop_oldest import DropOldest
from common.errors import BindError, ConfigError
from common.export.foxglove_messages import FoxgloveTopics, PairView
from common.points import pair_points
from common.protocol.security import SecurityConfig, is_loopback

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "127.0.0.1:8765"


SUBPROTOCOL_SDK = "foxglove.sdk.v1"
SUBPROTOCOL_WS = "foxglove.websocket.v1"
_OPTIONS = {"rate": "max_rate_hz", "points": "max_points_per_pair"}


@dataclass(frozen=True)
class FoxgloveLiveConfig:
    """Where the live view listens and how much it may cost."""

    host: str = "127.0.0.1"
    port: int = 8765
    #: frame sets published per second at most (the rest are skipped)
    max_rate_hz: float = 10.0
    #: points of each pair in /points at most (a coarser pixel grid above it)
    max_points_per_pair: int = 4000
    #: messages buffered per client before the oldest is dropped (SDK default 1024)
    backlog: int = 64
    jpeg_quality: int = 80

    @classmethod
    def parse(cls, text: str | None, **kw: Any) -> FoxgloveLiveConfig:
        """``HOST:PORT``, ``:PORT`` or ``HOST`` (``--foxglove`` value; default
        127.0.0.1:8765), then optional ``,rate=HZ`` and ``,points=N`` (per pair)."""
        value, *options = (text or DEFAULT_ENDPOINT).strip().split(",")
        value = value.strip() or DEFAULT_ENDPOINT
        if value.startswith("ws://"):
            value = value[5:]
        host, sep, port_s = value.rpartition(":")
        if not sep:
            host, port_s = value, "8765"
        host = host.strip("[]") or "127.0.0.1"
        try:
            port = int(port_s)
        except ValueError:
            raise ConfigError(f"must be HOST:PORT[,rate=HZ][,points=N], got '{text}'",
                              key="--foxglove") from None
        if not 0 < port < 65536:
            raise ConfigError(f"port {port} is outside 1..65535", key="--foxglove")
        for opt in options:
            name, eq, raw = opt.strip().partition("=")
            if name not in _OPTIONS or not eq:
                close = difflib.get_close_matches(name, list(_OPTIONS), 1)
                raise ConfigError(f"unknown option '{opt.strip()}'", key="--foxglove",
                                  hint=f"did you mean '{close[0]}=...'?" if close else
                                  "options are rate=HZ and points=N")
            try:
                number = float(raw) if name == "rate" else int(raw)
            except ValueError:
                raise ConfigError(f"{name} must be a number, got '{raw}'",
                                  key="--foxglove") from None
            if number <= 0:
                raise ConfigError(f"{name} must be above 0, got {raw}", key="--foxglove")
            kw[_OPTIONS[name]] = number
        return cls(host=host, port=port, **kw)

    @property
    def endpoint(self) -> str:
        return f"ws://{self.host}:{self.port}"


def check_bind(config: FoxgloveLiveConfig, security: SecurityConfig) -> None:
    """Refuse a bind off loopback unless the scene wrote ``security = "plain"``."""
    if is_loopback(f"tcp://{config.host}:{config.port}"):
        return
    if security.mode != "plain":
        raise ConfigError(f"will not bind {config.endpoint} off loopback: the Foxglove "
                          f"WebSocket has no CURVE encryption", file=security.scene_file,
                          key="--foxglove",
                          hint="bind 127.0.0.1 and reach it through an SSH tunnel "
                               "(ssh -L 8765:127.0.0.1:8765 HOST), or write security = "
                               "\"plain\" in [server] for a closed studio network")
    log.warning("security = \"plain\": the Foxglove view on %s is unencrypted and open to any "
                "host that reaches it", config.endpoint)


_HEAD_LIMIT = 16384
_PROTOCOL_HEADER = re.compile(rb"^sec-websocket-protocol:[ \t]*(.*?)[ \t]*$", re.I | re.M)


def _bad_request(reason: str) -> bytes:
    body = (f"relief live view: {reason}. This is a Foxglove WebSocket server: connect "
            f"Foxglove to ws://HOST:PORT, or a client offering the WebSocket subprotocol "
            f"{SUBPROTOCOL_SDK} or {SUBPROTOCOL_WS}.\n").encode()
    return (b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\n"
            b"Connection: close\r\nContent-Length: " + str(len(body)).encode()
            + b"\r\n\r\n" + body)


def offered_subprotocols(head: bytes) -> list[str]:
    """The subprotocols an HTTP upgrade request offers (every Sec-WebSocket-Protocol)."""
    return [p.strip() for value in _PROTOCOL_HEADER.findall(head)
            for p in value.decode("latin-1").split(",") if p.strip()]


def _set_protocol(head: bytes, name: str) -> bytes:
    """An HTTP head (ending in an empty line) with its Sec-WebSocket-Protocol header(s)
    replaced by one naming ``name``."""
    lines = [ln for ln in head.split(b"\r\n")
             if ln and not ln.lower().startswith(b"sec-websocket-protocol:")]
    return b"\r\n".join([*lines, f"Sec-WebSocket-Protocol: {name}".encode()]) + b"\r\n\r\n"


class SubprotocolFront:
    """The live view's public port in front of the SDK's server (on a loopback port of its
    own): both subprotocols in, ``foxglove.sdk.v1`` to the SDK, bytes relayed untouched.

    Runs its own asyncio loop in a thread; ``start`` binds (``BindError`` when it cannot),
    ``stop`` closes the port and every relayed connection (idempotent)."""

    def __init__(self, host: str, port: int, upstream_port: int, *,
                 handshake_s: float = 10.0) -> None:
        self.host = host
        self.requested_port = port
        self.upstream_port = upstream_port
        self.handshake_s = handshake_s
        self.port = port
        self.connections = {SUBPROTOCOL_SDK: 0, SUBPROTOCOL_WS: 0}
        self.refused = 0
        self._loop = asyncio.new_event_loop()
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        try:
            self._server = self._loop.run_until_complete(asyncio.start_server(
                self._serve, self.host, self.requested_port, reuse_address=True))
        except OSError as exc:
            self._loop.close()
            raise BindError(f"ws://{self.host}:{self.requested_port}", key="--foxglove",
                            code=exc.errno or 0, reason=exc.strerror or str(exc)) from None
        self.port = int(self._server.sockets[0].getsockname()[1])
        self._thread = threading.Thread(target=self._loop.run_forever,
                                        name="foxglove-front", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is None:
            return

        async def close() -> None:
            assert self._server is not None
            self._server.close()
            for task in list(self._tasks):
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            self._loop.stop()

        asyncio.run_coroutine_threadsafe(close(), self._loop)
        self._thread.join(5)
        self._thread = None
        self._loop.close()

    async def _serve(self, reader: asyncio.StreamReader,
                     writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        upstream: asyncio.StreamWriter | None = None
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.handshake_s)
            offered = offered_subprotocols(head)
            if SUBPROTOCOL_SDK in offered:
                chosen = SUBPROTOCOL_SDK
            elif SUBPROTOCOL_WS in offered:
                chosen = SUBPROTOCOL_WS
                head = _set_protocol(head, SUBPROTOCOL_SDK)
            else:
                self.refused += 1
                writer.write(_bad_request(
                    f"the request offers subprotocols {', '.join(offered)}" if offered else
                    "the request offers no WebSocket subprotocol"))
                await writer.drain()
                return
            up_reader, upstream = await asyncio.open_connection("127.0.0.1",
                                                                self.upstream_port)
            upstream.write(head)
            await upstream.drain()
            answer = await asyncio.wait_for(up_reader.readuntil(b"\r\n\r\n"),
                                            self.handshake_s)
            if chosen != SUBPROTOCOL_SDK and offered_subprotocols(answer):
                answer = _set_protocol(answer, chosen)
            writer.write(answer)
            await writer.drain()
            if not answer.startswith(b"HTTP/1.1 101"):
                return
            self.connections[chosen] += 1
            await _relay(reader, writer, up_reader, upstream)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError,
                ConnectionError, asyncio.CancelledError):
            pass
        except Exception:  # noqa: BLE001 - one client's failure must not stop the front
            log.exception("Foxglove live view: relaying a connection failed")
        finally:
            for w in (writer, upstream):
                if w is not None:
                    w.close()
            self._tasks.discard(task)


async def _relay(a_reader: asyncio.StreamReader, a_writer: asyncio.StreamWriter,
                 b_reader: asyncio.StreamReader, b_writer: asyncio.StreamWriter) -> None:
    """Copy bytes both ways (each waits for its writer to drain: a slow client holds the
    SDK's sends back, and the SDK's backlog drops the oldest) until either side ends."""

    async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        while data := await src.read(1 << 16):
            dst.write(data)
            await dst.drain()

    tasks = [asyncio.ensure_future(pump(a_reader, b_writer)),
             asyncio.ensure_future(pump(b_reader, a_writer))]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        with contextlib.suppress(Exception, asyncio.CancelledError):
            await asyncio.gather(*tasks, return_exceptions=True)


class FoxgloveLivePublisher:
    """The live view's server and publishing thread; start/stop pair, ``offer`` per set."""

    def __init__(self, pairs: list[str], box: Any, config: FoxgloveLiveConfig) -> None:
        self.pairs = pairs
        self.box = box
        self.config = config
        self._mailbox: DropOldest[Any] = DropOldest(1)   # a newer set replaces a waiting one
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._front: SubprotocolFront | None = None
        self._ctx: Any = None
        self.topics: FoxgloveTopics | None = None
        self.offered = 0
        self.dropped = 0          # replaced in the mailbox before the thread took them
        self.published = 0
        self.unwatched = 0        # taken while no client listened: nothing encoded
        self.errors = 0
        self.publish_ms_total = 0.0

    @property
    def port(self) -> int:
        """The public port (the front's)."""
        return self._front.port if self._front is not None else self.config.port

    def start(self) -> None:
        import foxglove

        self._ctx = foxglove.Context()
        self.topics = FoxgloveTopics(self._ctx, self.pairs, jpeg_quality=self.config.jpeg_quality,
                                     compressed_depth=True,
                                     max_points_per_pair=self.config.max_points_per_pair)
        try:   # the SDK on a loopback port of its own, behind the front
            self._server = foxglove.start_server(
                name="relief", host="127.0.0.1", port=0, context=self._ctx,
                message_backlog_size=self.config.backlog)
        except Exception as exc:  # noqa: BLE001 - the SDK raises a plain RuntimeError
            raise BindError("ws://127.0.0.1:0", key="--foxglove", code=0,
                            reason=str(exc)) from None
        self._front = SubprotocolFront(self.config.host, self.config.port,
                                       int(self._server.port))
        try:
            self._front.start()
        except BindError:
            self._front = None
            self._server.stop()
            self._server = None
            raise
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        log.info("Foxglove live view on ws://%s:%d", self.config.host, self.port)

    def offer(self, frame_set: Any) -> None:
        """Hand over a frame set (anything with ``frames``: pair -> an object with
        ``payload`` (a relief FaceTexture) and ``capture_ns``); never blocks."""
        self.dropped += len(self._mailbox.put(frame_set))
        self.offered += 1

    def _take(self) -> Any:
        """The waiting set, or None after a while without one or once stopping."""
        return self._mailbox.wait(0.5)

    def _run(self) -> None:
        period = 1.0 / self.config.max_rate_hz if self.config.max_rate_hz > 0 else 0.0
        next_at = 0.0
        while not self._stopping:
            wait = next_at - time.monotonic()
            if wait > 0:           # rate limit: sets offered meanwhile replace each other
                time.sleep(min(wait, 0.1))
                continue
            fs = self._take()
            if fs is None:
                continue
            assert self.topics is not None
            if not self.topics.wanted():
                self.unwatched += 1
                continue
            next_at = time.monotonic() + period
            t0 = time.perf_counter()
            try:
                self.topics.publish(self.views(fs.frames))
                self.published += 1
            except Exception:  # noqa: BLE001 - the live view must never stop the server
                self.errors += 1
                log.exception("Foxglove live view: publishing a frame set failed")
            self.publish_ms_total += (time.perf_counter() - t0) * 1e3

    def views(self, frames: Mapping[str, Any]) -> list[PairView]:
        """PairViews (points from ``common.points``) of a frame set's relief faces."""
        out = []
        for pair, pf in frames.items():
            face = pf.payload
            mask = np.asarray(face.alpha) != 0
            pts = pair_points(face.camera, face.color, mask, face.height01, self.box, pair)
            out.append(PairView(pair, face.camera, face.color, pts, int(pf.capture_ns)))
        return out

    def stop(self) -> None:
        """Idempotent: stop the thread, then the server."""
        self._stopping = True
        self._mailbox.close()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None
        if self._front is not None:
            self._front.stop()
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self.topics is not None:
            self.topics.close()

    def stats(self) -> dict[str, float | int]:
        return {"offered_sets": self.offered, "published_sets": self.published,
                "dropped_sets": self.dropped, "unwatched_sets": self.unwatched,
                "errors": self.errors,
                "messages": self.topics.messages if self.topics is not None else 0,
                "clients": dict(self._front.connections) if self._front is not None else {},
                "clients_refused": self._front.refused if self._front is not None else 0,
                "publish_ms_mean": self.publish_ms_total / self.published
                if self.published else 0.0}


def open_live(scene: Any, text: str | None, **kw: Any) -> FoxgloveLivePublisher:
    """The publisher for ``--foxglove TEXT`` after the security check (not started)."""
    config = FoxgloveLiveConfig.parse(text, **kw)
    check_bind(config, SecurityConfig.from_scene(scene))
    return FoxgloveLivePublisher([p.face for p in scene.pairs], scene.box, config)
