"""One error hierarchy for the whole system.

Every user-facing error says what was wrong, which file / field / device, and what to do.
Callers catch ``ReliefError`` at the process boundary (the CLI) and print the message
without a traceback; programming errors stay ordinary exceptions.
"""

from __future__ import annotations

import errno


class ReliefError(Exception):
    """Base of every error the system raises on purpose."""


class ConfigError(ReliefError, ValueError):
    """A scene / calibration / option value is missing, unknown or of the wrong type."""

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None,
                 hint: str | None = None) -> None:
        self.file = file
        self.key = key
        self.hint = hint
        parts = []
        if file:
            parts.append(str(file))
        if key:
            parts.append(f"key '{key}'")
        prefix = ": ".join(parts)
        text = f"{prefix}: {message}" if prefix else message
        if hint:
            text += f" (hint: {hint})"
        super().__init__(text)


class BindError(ConfigError):
    """A server socket cannot bind its endpoint: the port is taken, the address is not one
    of this host's, or the endpoint is not usable. ``key`` is the scene key or option the
    endpoint came from (``server.address``, ``server.trigger_address``, ``--bind`` ...)."""

    def __init__(self, endpoint: str, *, key: str, code: int, reason: str,
                 file: str | None = None) -> None:
        self.endpoint = endpoint
        self.code = code
        rest = endpoint.partition("://")[2]
        host, _, port = rest.rpartition(":")
        where = f"in {key}" if not key.startswith("-") else f"with {key}"
        if code == errno.EADDRINUSE:
            message = (f"cannot bind {endpoint}: port {port} is already in use (another "
                       f"relief server, or another program)")
            hint = (f"stop it ('ss -ltnp sport = :{port}' shows who holds it) or choose a "
                    f"free port {where}")
        elif code in (errno.EADDRNOTAVAIL, errno.ENODEV):
            message = f"cannot bind {endpoint}: {host or rest} is not an address of this host"
            hint = (f"give one of this host's addresses ('ip -brief address' lists them), or "
                    f"0.0.0.0 for all of them, {where}")
        elif code == errno.EACCES:
            message = f"cannot bind {endpoint}: permission denied"
            hint = f"ports below 1024 need privileges: choose a port above 1024 {where}"
        else:
            message = f"cannot bind {endpoint}: {reason}"
            hint = f"give tcp://HOST:PORT with an address of this host and a free port {where}"
        super().__init__(message, file=file, key=key, hint=hint)


class NetSpecError(ConfigError):
    """A network-simulator spec (``--net``, a Mahimahi trace, a link or bottleneck spec) has an
    unknown field, a malformed value or a contradiction; ``key`` is the field."""


class StereoInputError(ReliefError, ValueError):
    """An image, disparity range, mask or option given to the stereo core is unusable (wrong
    shape or dtype, min > max, a mask of another size, an unknown preset or option).
    ``field`` names the argument or option; ``hint`` says what to give instead."""

    def __init__(self, message: str, *, field: str | None = None,
                 hint: str | None = None) -> None:
        self.field = field
        self.hint = hint
        super().__init__(f"{message} (hint: {hint})" if hint else message)


class UsageError(ReliefError, RuntimeError):
    """An object is called in a state that does not allow the call (a network link used after
    it was closed, a callback link read with ``recv()``); the message says which and how."""


class CalibrationError(ReliefError):
    """A calibration could not be computed, or is too poor to use."""


class DeviceError(ReliefError):
    """A camera, FireWire bus, wheel or other device is missing, busy or not permitted."""


class SourceEnded(ReliefError):
    """A frame source has no more frames (end of file / recording); not a failure."""


class WireError(ReliefError):
    """A message on the wire is malformed, truncated, oversized or of an unknown version."""


class CodecError(WireError):
    """An encoded color or depth payload cannot be decoded."""


class RecordingError(ReliefError):
    """A recording file cannot be written or read."""


class DiskFullError(RecordingError):
    """The disk of an output (``--out``, ``--record``, ``--stats``) has no room for the next
    write; what was written before is kept."""

    def __init__(self, path: str, *, option: str | None, free_bytes: int | None = None) -> None:
        self.path = path
        self.option = option
        self.free_bytes = free_bytes
        left = f" ({free_bytes // 1024} KiB free)" if free_bytes is not None else ""
        where = f"give {option} a folder" if option else "write to a folder"
        super().__init__(f"{path}: the disk is full{left} (hint: free disk space or {where} "
                         f"on another disk; what was written so far is kept)")
