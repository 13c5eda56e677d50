"""ZeroMQ sender: streams a pair's encoded frames to the render server.

The client PUSH-connects to the server's bind address (the server binds, clients stay
stateless; ZeroMQ reconnects by itself after a server restart). A slow or absent server
must cost dropped *old* frames, never memory growth or seconds of lag, so the send
high-water mark is tiny, ``ZMQ_IMMEDIATE`` keeps frames from queueing for a peer that is not
connected, and a send that would block drops the frame (counted) instead of waiting.
Building a sender checks its security against the server's address (``common.protocol.security``:
no keys off loopback refuses, explicit plain text off loopback warns) and that its CURVE
key files are there, so a client with a wrong scene stops before it opens a camera.

A socket monitor (:class:`HandshakeWatch`) tells the client what happened to its
connection, because a PUSH socket never says so itself: "connected ... (accepted)" once the
handshake (with CURVE: the server's allowlist) succeeds; a line every few seconds while
no server listens; and a refusal the server will not change its mind about (the key is not
in the allowlist, the server key is wrong, plain text against a CURVE server) becomes a
:class:`ClientRejected` naming the key files, which ends the client with exit status 2.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zmq
import zmq.asyncio
from zmq.utils.monitor import parse_monitor_message

from common.errors import ConfigError
from common.protocol import wire
from common.protocol.security import CLIENTS_DIR, SecurityConfig, configure_client_socket

log = logging.getLogger(__name__)


class ClientRejected(ConfigError):
    """The server refuses this client's connection and will go on refusing it (a key it
    does not allow, a server key that is not the server's, plain text against CURVE)."""


#: the monitor events :class:`HandshakeWatch` follows
WATCHED_EVENTS = (zmq.EVENT_CONNECTED | zmq.EVENT_CONNECT_RETRIED | zmq.EVENT_DISCONNECTED
                  | zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
                  | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_AUTH)


class HandshakeWatch:
    """What the socket monitor says about one client connection, as the crew needs it.

    Fed the monitor's events (:meth:`event`) and a clock (:meth:`tick`), it logs one line
    per change of state (``connected to EP as 'front' (accepted)``, ``lost the connection
    to EP``, ``connected to EP again``) and, while no server answers, one line
    ``first_log_s`` seconds after the start (or the loss), then every ``wait_log_s``. A
    definite refusal calls ``on_rejected`` once with a :class:`ClientRejected`
    (``rejection``): the server's ZAP handler refused the key
    (EVENT_HANDSHAKE_FAILED_AUTH), the security mechanisms differ (plain against CURVE),
    or ``failures_to_reject`` CURVE handshakes in a row failed without detail (what a
    server key that is not the server's gives: the server cannot open the client's hello).
    """

    def __init__(self, endpoint: str, security: SecurityConfig, key_name: str, *,
                 on_rejected: Callable[[ClientRejected], None] | None = None,
                 wait_log_s: float = 5.0, first_log_s: float = 2.0,
                 failures_to_reject: int = 3,
                 who: str | None = None, plain_hint: str | None = None) -> None:
        self.endpoint = endpoint
        self.security = security
        self.key_name = key_name
        self.on_rejected = on_rejected
        self.wait_log_s = wait_log_s
        self.first_log_s = first_log_s
        self.failures_to_reject = failures_to_reject
        self.who = who or f"'{key_name}'"
        self.plain_hint = plain_hint or ("set keys_dir in the scene's [server] to the folder "
                                         "holding server.key and this pair's client key "
                                         "('relief keys' made them)")
        self.accepted = False            # a handshake succeeded and no disconnect since
        self.connections = 0             # handshakes that succeeded
        self.rejection: ClientRejected | None = None
        self._failures = 0               # consecutive handshakes failed without detail
        self._waiting_since: float | None = time.monotonic()
        self._next_wait_log = self._waiting_since + first_log_s
        self._lost = False

    # ---- the key files each message names ---------------------------------------------

    def _client_key(self) -> str:
        if self.security.curve:
            return str(self.security.client_secret(self.key_name))
        return f"KEYS_DIR/{CLIENTS_DIR}/{self.key_name}.key_secret"

    def _server_key(self) -> str:
        if self.security.curve:
            return str(self.security.server_public())
        return "KEYS_DIR/server.key"

    def _reject(self, message: str, hint: str) -> None:
        if self.rejection is not None:
            return
        self.rejection = ClientRejected(message, file=self.security.scene_file,
                                        key="server.keys_dir", hint=hint)
        if self.on_rejected is not None:
            self.on_rejected(self.rejection)

    # ---- events ----------------------------------------------------------------------

    def event(self, event: int, value: int, now: float | None = None) -> None:
        """One monitor event (``zmq.EVENT_*`` and its value)."""
        now = time.monotonic() if now is None else now
        if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
            self._failures = 0
            self.connections += 1
            how = "accepted" if self.security.curve else "accepted, plain text"
            if self.connections == 1:
                log.info("connected to %s as %s (%s)", self.endpoint, self.who, how)
            else:
                waited = now - self._waiting_since if self._waiting_since is not None else 0.0
                log.info("connected to %s again as %s (%s) after %.1f s", self.endpoint,
                         self.who, how, waited)
            self.accepted = True
            self._waiting_since = None
            self._lost = False
        elif event == zmq.EVENT_DISCONNECTED:
            if self.accepted:
                self.accepted = False
                self._lost = True
                self._waiting_since = now
                self._next_wait_log = now + self.first_log_s
                log.warning("lost the connection to %s (server stopped or unreachable); "
                            "waiting for it to come back, frames are dropped meanwhile",
                            self.endpoint)
        elif event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            self._reject(f"the server at {self.endpoint} refused the key of {self.who} "
                         f"({self._client_key()}): it is not in the server's allowlist "
                         f"(its keys_dir/{CLIENTS_DIR}/*.key)",
                         f"copy {CLIENTS_DIR}/{self.key_name}.key of this key pair into the "
                         f"render host's keys_dir/{CLIENTS_DIR}/ and restart the server, or "
                         f"give this host the key pair the server allows")
        elif event == zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL and \
                value == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH:
            if self.security.curve:
                self._reject(f"the server at {self.endpoint} speaks plain text, this client "
                             f"uses CURVE ({self._client_key()}, {self._server_key()})",
                             "give client and server the same [server] security and keys_dir")
            else:
                self._reject(f"the server at {self.endpoint} requires CURVE keys, this client "
                             f"connects in plain text (it needs {self._server_key()} and "
                             f"{self._client_key()})", self.plain_hint)
        elif event in (zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL):
            self._failures += 1
            if self.security.curve and self._failures >= self.failures_to_reject:
                self._reject(f"the server at {self.endpoint} fails every CURVE handshake of "
                             f"{self.who} ({self._failures} in a row): {self._server_key()} is "
                             f"not that server's public key",
                             "copy server.key from the render host's keys_dir to this host")
        self.tick(now)

    def tick(self, now: float | None = None) -> None:
        """While no server answers: one line every ``wait_log_s`` seconds."""
        now = time.monotonic() if now is None else now
        if self.accepted or self.rejection is not None or self._waiting_since is None:
            return
        if now >= self._next_wait_log:
            self._next_wait_log = now + self.wait_log_s
            log.warning("server %s not reachable for %.0f s%s; still waiting for it (frames "
                        "are dropped meanwhile; not a camera fault)", self.endpoint,
                        now - self._waiting_since,
                        " since the connection was lost" if self._lost else "")

    def drain(self, monitor: zmq.Socket[Any]) -> None:
        """Feed every event waiting on a (sync) monitor socket without blocking."""
        while True:
            try:
                frames = monitor.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            except zmq.ZMQError:
                return
            ev = parse_monitor_message(frames)
            self.event(int(ev["event"]), int(ev["value"]))
        self.tick()


@dataclass(frozen=True)
class SenderConfig:
    """Where to send and how much may queue: ``sndhwm`` whole messages at most."""

    server: str = "tcp://127.0.0.1:5555"
    sndhwm: int = 2
    sndbuf_bytes: int = 1024 * 1024
    reconnect_ms: int = 100
    reconnect_max_ms: int = 2000
    security: SecurityConfig = SecurityConfig()
    #: CURVE key of this client (the pair's name): keys_dir/clients/NAME.key_secret
    key_name: str = ""


@dataclass
class SenderStats:
    sent: int = 0
    dropped_busy: int = 0
    bytes_sent: int = 0


class ZmqFrameSender:
    """Async PUSH sender; ``send(packet)`` never blocks the pipeline."""

    def __init__(self, config: SenderConfig, *,
                 context: zmq.asyncio.Context | None = None,
                 on_rejected: Callable[[ClientRejected], None] | None = None) -> None:
        config.security.check_endpoint(config.server, role="client")
        config.security.check_keys(role="client", key_name=config.key_name)
        self.config = config
        self.stats = SenderStats()
        self._ctx = context or zmq.asyncio.Context.instance()
        self._sock: zmq.asyncio.Socket | None = None
        self.watch = HandshakeWatch(config.server, config.security, config.key_name,
                                    on_rejected=on_rejected)
        self._monitor: zmq.asyncio.Socket | None = None
        self._monitor_task: asyncio.Task[None] | None = None

    @property
    def rejection(self) -> ClientRejected | None:
        """Why the server refuses this client, once it did (see :class:`HandshakeWatch`)."""
        return self.watch.rejection

    def _socket_options(self, sock: zmq.asyncio.Socket) -> None:
        """CURVE client keys when the scene asks for them (``common.protocol.security``)."""
        configure_client_socket(sock, self.config.security, self.config.key_name)

    def start(self) -> None:
        if self._sock is not None:
            return
        sock = self._ctx.socket(zmq.PUSH)
        sock.setsockopt(zmq.SNDHWM, self.config.sndhwm)
        sock.setsockopt(zmq.SNDBUF, self.config.sndbuf_bytes)
        sock.setsockopt(zmq.IMMEDIATE, 1)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RECONNECT_IVL, self.config.reconnect_ms)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, self.config.reconnect_max_ms)
        self._socket_options(sock)
        self._start_monitor(sock)
        sock.connect(self.config.server)
        self._sock = sock

    def _start_monitor(self, sock: zmq.asyncio.Socket) -> None:
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:   # built outside a loop (a test): no monitor
            return
        mon = sock.get_monitor_socket(WATCHED_EVENTS)
        self._monitor = mon  # type: ignore[assignment]
        self._monitor_task = loop.create_task(self._watch(mon),  # type: ignore[arg-type]
                                              name="handshake-watch")

    async def _watch(self, mon: zmq.asyncio.Socket) -> None:
        while True:
            try:
                if not await mon.poll(250):
                    self.watch.tick()
                    continue
                ev = parse_monitor_message(await mon.recv_multipart())
            except asyncio.CancelledError:
                raise
            except (zmq.ZMQError, ValueError):
                return
            self.watch.event(int(ev["event"]), int(ev["value"]))

    def stop(self) -> None:
        task, self._monitor_task = self._monitor_task, None
        if task is not None:
            task.cancel()
        if self._sock is not None:
            with contextlib.suppress(zmq.ZMQError):
                self._sock.disable_monitor()
        if self._monitor is not None:
            self._monitor.close(linger=0)
            self._monitor = None
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    async def send_parts(self, parts: list[bytes]) -> bool:
        """Queue one message without blocking; False (and counted) when the queue is full."""
        if self._sock is None:
            self.start()
        assert self._sock is not None
        try:
            await self._sock.send_multipart(parts, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.stats.dropped_busy += 1
            return False
        self.stats.sent += 1
        self.stats.bytes_sent += sum(len(p) for p in parts)
        return True

    async def send_when_connected(self, parts: list[bytes], timeout_s: float = 2.0) -> bool:
        """Send once the server is reachable (hello messages), waiting up to ``timeout_s``."""
        if self._sock is None:
            self.start()
        assert self._sock is not None
        deadline = time.monotonic() + timeout_s
        while self.rejection is None:   # a refused client need not wait the whole timeout
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if await self._sock.poll(int(min(left, 0.1) * 1000) + 1, zmq.POLLOUT):
                return await self.send_parts(parts)
        return False

    async def send(self, packet: wire.FramePacket) -> bool:
        """Re-stamp ``send_ns`` now and send; the header is re-serialised, payloads are not."""
        stamped = dataclasses.replace(packet, send_ns=time.time_ns())
        return await self.send_parts(stamped.serialize())
