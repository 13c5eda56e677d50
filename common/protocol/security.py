"""Transport security of the client -> server stream: ZeroMQ CURVE with a key allowlist.

Both ends call this module and nothing else decides. The scene's ``[server]`` table says
``security = "curve"`` (the default) with ``keys_dir``, the folder ``relief keys`` writes::

    KEYS_DIR/server.key            server public key   (copy to every client host)
    KEYS_DIR/server.key_secret     server secret key   (render host only)
    KEYS_DIR/clients/NAME.key      client public keys  (the server's allowlist)
    KEYS_DIR/clients/NAME.key_secret  client secret    (host of client NAME only)

or ``security = "plain"`` (no encryption, any peer: a closed test network or the simulator),
which must be written out and is warned about at start when the stream leaves loopback. A
scene that names neither ``security`` nor ``keys_dir`` streams unencrypted on loopback only
(127.0.0.0/8, ::1, localhost, ipc://, inproc://: nothing leaves the host, so the demo and
the synthetic scenes run out of the box); off loopback such a scene refuses to start with
one line naming ``server.keys_dir`` and ``relief keys`` (:meth:`SecurityConfig.check_endpoint`,
called by the sender and the ingest when they are built, before any socket exists).

A client uses the key named after its pair (``clients/front.key_secret``) and the server's
public key; the server is a CURVE server whose ZAP handler (``CurveServerGuard``, an
asyncio authenticator on the ingest's loop) accepts exactly the public keys in
``clients/``. Every refused handshake (unknown key, wrong mechanism, garbage that is not
ZMTP) is reported to ``on_reject(reason, peer)`` so the server's stats count it; a refused
peer's frames never reach the application.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq
import zmq.asyncio
import zmq.auth
from zmq.auth.asyncio import AsyncioAuthenticator
from zmq.utils.monitor import parse_monitor_message

from common.errors import ConfigError

log = logging.getLogger(__name__)

SECURITY_MODES: tuple[str, ...] = ("plain", "curve")
SERVER_KEY_NAME = "server"
CLIENTS_DIR = "clients"
ZAP_DOMAIN = b"relief"
#: key names become file names: keep them to a safe alphabet (no path separators, no dots)
KEY_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")

RejectCallback = Callable[[str, str], None]


def check_key_name(name: str) -> str:
    """A client / server key name, or ConfigError (it becomes a file name under keys_dir)."""
    if not KEY_NAME_RE.match(name):
        raise ConfigError(f"key name '{name}' must be 1-64 letters, digits, '_' or '-' "
                          f"(it names a file)", key="--clients")
    return name


_KEYS_HINT = ("run 'relief keys --out DIR --clients front,...' and set keys_dir = \"DIR\" "
              "in [server]")
#: hosts of a tcp:// endpoint that never leave this machine
_LOOPBACK_NAMES = frozenset({"localhost", "ip6-localhost", "lo"})


def is_loopback(endpoint: str) -> bool:
    """True when a ZeroMQ endpoint stays on this host (loopback tcp, ipc, inproc).

    ``tcp://*:P`` and ``tcp://0.0.0.0:P`` bind every interface, so they are not loopback;
    a connect endpoint with a source (``tcp://SRC;HOST:P``) is judged by its destination."""
    scheme, _, rest = endpoint.partition("://")
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp" or not rest:
        return False
    host = rest.rsplit(";", 1)[-1].rsplit(":", 1)[0].strip("[]").lower()
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class SecurityConfig:
    """How a socket of the frame stream is secured: ``mode`` plain or curve, and the keys.

    ``mode=None`` means the scene chose nothing (no ``security``, no ``keys_dir``): the
    stream may run unencrypted on loopback, and :meth:`check_endpoint` refuses anything
    else. ``scene_file`` only names the scene in error messages."""

    mode: str | None = None
    keys_dir: Path | None = None
    scene_file: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in SECURITY_MODES:
            raise ConfigError(f"must be one of {', '.join(SECURITY_MODES)}, got '{self.mode}'",
                              file=self.scene_file, key="server.security")
        if self.mode == "curve" and self.keys_dir is None:
            raise ConfigError("security = \"curve\" needs keys_dir (the folder 'relief keys' "
                              "wrote)", file=self.scene_file, key="server.keys_dir",
                              hint=_KEYS_HINT)

    @classmethod
    def from_scene(cls, scene: Any) -> SecurityConfig:
        """From a ``SceneConfig``'s ``[server]`` table: ``security`` and ``keys_dir``, and
        whether ``security`` was written (``security_explicit``; unwritten is curve when
        ``keys_dir`` is set and loopback-only plain when it is not)."""
        server = scene.server
        keys_dir = getattr(server, "keys_dir", None)
        explicit = getattr(server, "security_explicit", True)
        file = str(scene.source_path) if getattr(scene, "source_path", None) else None
        mode: str | None = server.security
        if not explicit and mode == "curve" and keys_dir is None:
            mode = None
        return cls(mode=mode, keys_dir=keys_dir, scene_file=file)

    def check_endpoint(self, endpoint: str, *, role: str) -> None:
        """Before a socket of ``role`` (``server`` binds, ``client`` connects) uses
        ``endpoint``: refuse an unchosen security off loopback (ConfigError naming
        ``server.keys_dir``), warn about explicit plain text off loopback."""
        if is_loopback(endpoint) or self.curve:
            return
        verb = "bind" if role == "server" else "connect to"
        if self.mode is None:
            raise ConfigError(f"no CURVE keys, so the {role} will not {verb} {endpoint} "
                              f"(off loopback) in plain text", file=self.scene_file,
                              key="server.keys_dir",
                              hint=_KEYS_HINT + ", or write security = \"plain\" for a closed "
                                   "test network")
        log.warning("security = \"plain\": the %s %s %s without encryption or an allowlist; "
                    "any host that reaches it can read%s the stream (run 'relief keys' and set "
                    "security = \"curve\" in [server])", role,
                    "binds" if role == "server" else "connects to", endpoint,
                    " and inject into" if role == "server" else "")

    def check_keys(self, *, role: str, key_name: str = "") -> None:
        """With CURVE, that the key files ``role`` needs are there and valid (ConfigError
        naming the file otherwise): called when a socket is built, so a missing key stops
        the process before it opens a window or a camera."""
        if not self.curve:
            return
        if role == "server":
            _load(self.server_secret(), secret=True)
            CurveServerGuard.allowlist(self)
        else:
            _load(self.client_secret(key_name), secret=True)
            _load(self.server_public(), secret=False)

    @property
    def curve(self) -> bool:
        return self.mode == "curve"

    # ---- where the keys are ---------------------------------------------------------

    def _dir(self) -> Path:
        assert self.keys_dir is not None
        return Path(self.keys_dir)

    def server_public(self) -> Path:
        return self._dir() / f"{SERVER_KEY_NAME}.key"

    def server_secret(self) -> Path:
        return self._dir() / f"{SERVER_KEY_NAME}.key_secret"

    def allowlist_dir(self) -> Path:
        return self._dir() / CLIENTS_DIR

    def client_secret(self, name: str) -> Path:
        return self.allowlist_dir() / f"{check_key_name(name)}.key_secret"


def _load(path: Path, *, secret: bool) -> tuple[bytes, bytes | None]:
    try:
        present = path.is_file()
    except PermissionError:   # a folder on the way the service user may not enter
        raise ConfigError("cannot read key file: permission denied (on its folder)",
                          file=str(path), hint="make the keys folder searchable by the "
                          "service user, e.g. 'chmod 0750 DIR && chgrp relief DIR' "
                          "(deploy/README.md section 7)") from None
    if not present:
        raise ConfigError("CURVE key file not found (the scene's server.keys_dir)",
                          file=str(path),
                          hint="run 'relief keys --out KEYS_DIR --clients ...' and copy the "
                               "files this host needs")
    try:
        public, secret_key = zmq.auth.load_certificate(path)
    except PermissionError:
        raise ConfigError("cannot read key file: permission denied", file=str(path),
                          hint="make it readable by the service user, e.g. 'chown root:relief "
                               "FILE && chmod 0640 FILE' (deploy/README.md section 7)") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"not a ZeroMQ certificate ({exc})", file=str(path)) from None
    if public is None or len(public) != 40 or (secret and (secret_key is None
                                                          or len(secret_key) != 40)):
        raise ConfigError("certificate holds no valid "
                          + ("secret" if secret else "public") + " key", file=str(path),
                          hint="regenerate it with 'relief keys'")
    return public, secret_key


def configure_client_socket(sock: zmq.Socket[Any], security: SecurityConfig,
                            key_name: str) -> None:
    """Make ``sock`` (before connect) a CURVE client with key ``key_name``; no-op if plain."""
    if not security.curve:
        return
    public, secret = _load(security.client_secret(key_name), secret=True)
    server_public, _ = _load(security.server_public(), secret=False)
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_serverkey = server_public


class _CountingAuthenticator(AsyncioAuthenticator):
    """pyzmq's asyncio ZAP handler, telling ``on_reject`` of every refusal and its peer.

    ZAP requests are handled one at a time on the loop, so remembering the request's peer
    address between ``handle_zap_message`` and its reply is safe."""

    def __init__(self, context: zmq.Context[Any], on_reject: RejectCallback,
                 names: dict[bytes, str]) -> None:
        super().__init__(context)
        self._on_reject = on_reject
        self._names = names
        self._peer = "?"

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        self._peer = msg[3].decode("utf-8", "replace") if len(msg) > 3 else "?"
        await super().handle_zap_message(msg)

    def curve_user_id(self, client_public_key: bytes) -> str:
        return self._names.get(zmq.utils.z85.encode(client_public_key), "unknown")

    def _send_zap_reply(self, request_id: bytes, status_code: bytes, status_text: bytes,
                        user_id: str = "anonymous") -> None:
        super()._send_zap_reply(request_id, status_code, status_text, user_id)
        if status_code != b"200":
            reason = status_text.decode("utf-8", "replace").lower().replace(" ", "_")
            try:
                self._on_reject(f"auth_{reason}", self._peer)
            except Exception:  # counting must never break authentication
                log.exception("reject callback failed")


#: handshake failures the socket monitor reports (mechanism mismatch, bad ZMTP, bad auth)
_HANDSHAKE_FAILURES: dict[int, str] = {
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "handshake",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "handshake_protocol",
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "handshake_auth",
}


class CurveServerGuard:
    """Server side: CURVE server options and the allowlist authenticator, plus a socket
    monitor that counts failed handshakes (in plain mode too: garbage on the port).

    ``configure(sock)`` before ``bind`` (on the running loop); ``await stop()`` after the
    socket is closed. ``stats`` holds the counts by reason."""

    def __init__(self, security: SecurityConfig, context: zmq.asyncio.Context,
                 on_reject: RejectCallback | None = None) -> None:
        self.security = security
        self._ctx = context
        self._on_reject = on_reject or (lambda reason, peer: None)
        self._auth: _CountingAuthenticator | None = None
        self._monitor_task: asyncio.Task[None] | None = None
        self._monitor_sock: zmq.asyncio.Socket | None = None
        self._watched: zmq.Socket[Any] | None = None
        self.allowed: dict[bytes, str] = {}

    @staticmethod
    def allowlist(security: SecurityConfig) -> dict[bytes, str]:
        """Public key (z85) -> client name of every ``clients/*.key``; ConfigError if none."""
        folder = security.allowlist_dir()
        if not folder.is_dir():
            raise ConfigError("CURVE allowlist folder not found", file=str(folder),
                              hint="run 'relief keys --out KEYS_DIR --clients ...'")
        names: dict[bytes, str] = {}
        for path in sorted(folder.glob("*.key")):
            public, _ = _load(path, secret=False)
            names[public] = path.stem
        if not names:
            raise ConfigError("CURVE allowlist is empty: no client would be accepted",
                              file=str(folder), hint="add client public keys (NAME.key)")
        return names

    def configure(self, sock: zmq.Socket[Any]) -> None:
        self._start_monitor(sock)
        if not self.security.curve:
            return
        public, secret = _load(self.security.server_secret(), secret=True)
        self.allowed = self.allowlist(self.security)
        # the ZAP handler must live in the socket's context; a sync shadow of it, because
        # pyzmq's asyncio authenticator reads its REP socket without awaiting
        sync_ctx = zmq.Context.shadow(self._ctx.underlying)
        auth = _CountingAuthenticator(sync_ctx, self._on_reject, self.allowed)
        auth.start()
        auth.certs[ZAP_DOMAIN.decode()] = {key: True for key in self.allowed}
        self._auth = auth
        sock.curve_secretkey = secret
        sock.curve_publickey = public
        sock.curve_server = True
        sock.zap_domain = ZAP_DOMAIN
        log.info("CURVE: %d allowed client keys (%s)", len(self.allowed),
                 ", ".join(sorted(self.allowed.values())))

    def _start_monitor(self, sock: zmq.Socket[Any]) -> None:
        events = 0
        for ev in _HANDSHAKE_FAILURES:
            events |= ev
        mon = sock.get_monitor_socket(events)
        self._watched = sock
        self._monitor_sock = mon  # type: ignore[assignment]
        self._monitor_task = asyncio.get_running_loop().create_task(
            self._watch(mon), name="handshake-monitor")  # type: ignore[arg-type]

    async def _watch(self, mon: zmq.asyncio.Socket) -> None:
        while True:
            try:
                frames = await mon.recv_multipart()
                event = parse_monitor_message(frames)
            except asyncio.CancelledError:
                raise
            except (zmq.ZMQError, ValueError):
                return
            reason = _HANDSHAKE_FAILURES.get(int(event["event"]))
            if reason is None:
                continue
            # CURVE refusals by the allowlist are counted by the authenticator with their
            # peer address; the monitor adds the ones ZAP never saw
            if reason == "handshake_auth" and self._auth is not None:
                continue
            try:
                self._on_reject(reason, "?")
            except Exception:
                log.exception("reject callback failed")

    async def stop(self) -> None:
        task, self._monitor_task = self._monitor_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._watched is not None:
            with contextlib.suppress(zmq.ZMQError):
                self._watched.disable_monitor()
            self._watched = None
        if self._monitor_sock is not None:
            self._monitor_sock.close(linger=0)
            self._monitor_sock = None
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
