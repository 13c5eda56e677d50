"""The recording beside a live stream (``relief client --record F``): a side branch.

The client writes every packet it streams into a recording as well; a failing write (disk
full, an I/O error, a file size limit) must cost the recording, never the stream. So the
branch catches the writer's :class:`common.errors.RecordingError` once, logs one error
line naming the file, closes the recording (every record written before stays readable)
and ignores the packets after it; ``counters()`` says so to the server's stats
(``record_failed``, ``record_frames``) and ``summary()`` to the client's exit summary
(``record_error``). ``on_failed`` lets the client stop when the recording was all it was
doing (``relief record``: no stream to keep).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from common.errors import RecordingError
from common.protocol.recording import RecordingWriter

log = logging.getLogger("capture_client.main")


class RecordingBranch:
    """A recording that fails alone: ``write`` never raises after the file is open."""

    def __init__(self, path: Path, *, scene: str, pair: str,
                 on_failed: Callable[[RecordingError], None] | None = None) -> None:
        self.path = path
        self.on_failed = on_failed
        self.error: RecordingError | None = None
        self.frames = 0
        self._writer: RecordingWriter | None = RecordingWriter(
            path, scene=scene, pairs=[pair], overwrite=True)

    @property
    def failed(self) -> bool:
        return self.error is not None

    def write(self, parts: Sequence[bytes]) -> None:
        """Append one message; after a failure (logged once) nothing more is written."""
        writer = self._writer
        if writer is None:
            return
        try:
            writer.write(parts)
        except RecordingError as exc:
            self._writer = None
            writer.close()
            self.error = exc
            log.error("recording stopped, live streaming goes on: %s", exc)
            if self.on_failed is not None:
                self.on_failed(exc)
            return
        self.frames += 1

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()

    def counters(self) -> dict[str, int | float]:
        """For ClientStats (numbers only)."""
        return {"record_failed": int(self.failed), "record_frames": self.frames}

    def summary(self) -> dict[str, Any]:
        """For the client's exit summary: the file and, when it failed, why."""
        return {"record": str(self.path), "record_failed": self.failed,
                "record_frames": self.frames,
                "record_error": str(self.error) if self.error is not None else None}
