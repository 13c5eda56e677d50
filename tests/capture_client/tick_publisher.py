"""A trigger-tick publisher for the tests: a ZeroMQ PUB socket that sends real tick messages.

The server publishes its ticks through ``render_server/trigger.py`` (paced by its trigger
clock); the tests need ticks they can send at will, with chosen indices and server times,
to drive ``capture_client.sync.TriggerTickListener`` over real ZeroMQ on loopback. The
messages are the client's own ``serialize_tick``, so the one wire format is what arrives.
"""

from __future__ import annotations

import time

import zmq

from capture_client.sync import serialize_tick


class TriggerTickPublisher:
    """Binds a PUB socket at ``endpoint`` (``tcp://127.0.0.1:*`` picks a port; the bound one is
    in ``endpoint``) and publishes ticks."""

    def __init__(self, endpoint: str, *, context: zmq.Context | None = None) -> None:
        self._context = context or zmq.Context.instance()
        self._socket = self._context.socket(zmq.PUB)
        self._socket.setsockopt(zmq.SNDHWM, 16)
        self._socket.setsockopt(zmq.LINGER, 0)
        self._socket.bind(endpoint)
        self.endpoint = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def publish(self, index: int, server_ns: int | None = None) -> None:
        """One tick; ``server_ns`` defaults to now on the monotonic clock."""
        self._socket.send_multipart(serialize_tick(
            index, time.monotonic_ns() if server_ns is None else server_ns))

    def close(self) -> None:
        self._socket.close(0)
