"""ZeroMQ sender: streams a pair's encoded frames to the render server.

The client PUSH-connects to the server's bind address (the server binds, clients stay
stateless; ZeroMQ reconnects by itself after a server restart). A slow or absent server
must cost dropped *old* frames, never memory growth or seconds of lag, so the send
high-water mark is tiny, ``ZMQ_IMMEDIATE`` keeps frames from queueing for a peer that is not
connected, and a send that would block drops the frame (counted) instead of waiting.
Building a sender checks its security against the server's address (``common.protocol.security``:
no keys off loopback refuses, explicit plain text off loopback warns) and that its CURVE
key files are there, so a client with a wrong scene stops before it opens a camera.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import zmq
import zmq.asyncio

from common.protocol import wire
from common.protocol.security import SecurityConfig, configure_client_socket

log = logging.getLogger(__name__)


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
                 context: zmq.asyncio.Context | None = None) -> None:
        config.security.check_endpoint(config.server, role="client")
        config.security.check_keys(role="client", key_name=config.key_name)
        self.config = config
        self.stats = SenderStats()
        self._ctx = context or zmq.asyncio.Context.instance()
        self._sock: zmq.asyncio.Socket | None = None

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
        sock.connect(self.config.server)
        self._sock = sock

    def stop(self) -> None:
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
        if await self._sock.poll(int(timeout_s * 1000), zmq.POLLOUT):
            return await self.send_parts(parts)
        return False

    async def send(self, packet: wire.FramePacket) -> bool:
        """Re-stamp ``send_ns`` now and send; the header is re-serialised, payloads are not."""
        stamped = dataclasses.replace(packet, send_ns=time.time_ns())
        return await self.send_parts(stamped.serialize())
