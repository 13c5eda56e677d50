"""One error hierarchy for the whole system.

Every user-facing error says what was wrong, which file / field / device, and what to do.
Callers catch ``ReliefError`` at the process boundary (the CLI) and print the message
without a traceback; programming errors stay ordinary exceptions.
"""

from __future__ import annotations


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


class CalibrationError(ReliefError):
    """A calibration could not be computed, or is too poor to use."""


class DeviceError(ReliefError):
    """A camera, FireWire bus, wheel or other device is missing, busy or not permitted."""


class SourceEnded(ReliefError):
    """A frame source has no more frames (end of file / recording); not a failure."""


class WireError(ReliefError):
    """A message on the wire is malformed, truncated, oversized or of an unknown version."""


class CodecError(WireError):
    """An encoded colour or depth payload cannot be decoded."""


class RecordingError(ReliefError):
    """A recording file cannot be written or read."""


class NotBuiltError(ReliefError):
    """A subcommand or backend that is not implemented yet; it says so rather than pretend."""
