"""``relief server --foxglove [HOST:PORT]``: a live Foxglove view of what the server shows.

Beside the relief view, a Foxglove WebSocket server (``foxglove-sdk``, on a context of its
own) publishes every pair's color, depth and calibration, the rig's transforms and the fused
point cloud of the newest frame set, on the topics of ``common.export.foxglove_messages``
(the ones the mcap export writes, from the same ``common.points`` conversion), so a crew
member opens ``ws://HOST:PORT`` in Foxglove and checks the cameras from a laptop.

The render loop only hands over the frame set it just took (:meth:`FoxgloveLivePublisher.offer`:
a one-slot mailbox, O(1), never blocks); the publisher's own thread encodes and logs it, at
most ``max_rate_hz`` times a second and only while a client is subscribed. A set offered
while the previous one is still waiting replaces it (counted as dropped): the view skips
sets rather than lag or slow the loop. The SDK's per-client backlog drops the oldest
message of a slow client the same way.

The WebSocket has no CURVE: it binds loopback (plain, nothing leaves the host) or, off
loopback, only when the scene writes ``security = "plain"`` (then it warns); otherwise the
server refuses to start with one line saying so (``check_bind``).
"""

from __future__ import annotations

import errno
import logging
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


@dataclass(frozen=True)
class FoxgloveLiveConfig:
    """Where the live view listens and how much it may cost."""

    host: str = "127.0.0.1"
    port: int = 8765
    #: frame sets published per second at most (the rest are skipped)
    max_rate_hz: float = 10.0
    #: messages buffered per client before the oldest is dropped (SDK default 1024)
    backlog: int = 64
    jpeg_quality: int = 80

    @classmethod
    def parse(cls, text: str | None, **kw: Any) -> FoxgloveLiveConfig:
        """``HOST:PORT``, ``:PORT`` or ``HOST`` (``--foxglove`` value); default 127.0.0.1:8765."""
        value = (text or DEFAULT_ENDPOINT).strip()
        if value.startswith("ws://"):
            value = value[5:]
        host, sep, port_s = value.rpartition(":")
        if not sep:
            host, port_s = value, "8765"
        host = host.strip("[]") or "127.0.0.1"
        try:
            port = int(port_s)
        except ValueError:
            raise ConfigError(f"must be HOST:PORT, got '{text}'", key="--foxglove") from None
        if not 0 < port < 65536:
            raise ConfigError(f"port {port} is outside 1..65535", key="--foxglove")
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
        return int(self._server.port) if self._server is not None else self.config.port

    def start(self) -> None:
        import foxglove

        self._ctx = foxglove.Context()
        self.topics = FoxgloveTopics(self._ctx, self.pairs, jpeg_quality=self.config.jpeg_quality)
        try:
            self._server = foxglove.start_server(
                name="relief", host=self.config.host, port=self.config.port,
                context=self._ctx, message_backlog_size=self.config.backlog)
        except Exception as exc:  # noqa: BLE001 - the SDK raises a plain RuntimeError
            text = str(exc)
            code = errno.EADDRINUSE if "in use" in text.lower() else (
                errno.EADDRNOTAVAIL if "assign" in text.lower() else 0)
            raise BindError(self.config.endpoint, key="--foxglove", code=code,
                            reason=text) from None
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
                "publish_ms_mean": self.publish_ms_total / self.published
                if self.published else 0.0}


def open_live(scene: Any, text: str | None, **kw: Any) -> FoxgloveLivePublisher:
    """The publisher for ``--foxglove TEXT`` after the security check (not started)."""
    config = FoxgloveLiveConfig.parse(text, **kw)
    check_bind(config, SecurityConfig.from_scene(scene))
    return FoxgloveLivePublisher([p.face for p in scene.pairs], scene.box, config)
