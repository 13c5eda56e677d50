"""What every exporter shares: the write/close seam, atomic files and the frame-set index.

An :class:`Exporter` gets the take's frame sets one at a time (``write``) and finishes its
files in ``close`` (idempotent, called on success and on error alike), so an export cut short
by a bad record leaves only complete files. Per-frame-set formats (PLY, GLB) write each file
under a temporary name and rename it into place, and list what they wrote in
``frames_<format>.json`` (position, trigger index, capture instant, pairs, file).
"""

from __future__ import annotations

import json
import os
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

from common.export.take import FrameSet, Take


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` at ``path``, never half-written: a temporary file renamed into place."""
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


class Exporter(ABC):
    """One output format of ``relief export``."""

    #: the --format name
    name: str = ""

    def __init__(self, take: Take, out: Path) -> None:
        self.take = take
        self.out = out
        self.files: list[Path] = []
        self.index: list[dict[str, Any]] = []
        self._closed = False
        out.mkdir(parents=True, exist_ok=True)

    @abstractmethod
    def write(self, fs: FrameSet) -> None:
        """Export one frame set."""

    @abstractmethod
    def finish(self) -> None:
        """Complete the outputs (after the last set, or after an error)."""

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.finish()

    def bytes_written(self) -> int:
        return sum(p.stat().st_size for p in self.files if p.exists())

    def _record(self, fs: FrameSet, file: Path, **extra: Any) -> None:
        self.files.append(file)
        self.index.append({"position": fs.index, "trigger_index": fs.trigger_index,
                           "capture_ns": fs.capture_ns, "pairs": list(fs.frames),
                           "file": file.name, **extra})

    def _write_index(self) -> None:
        path = self.out / f"frames_{self.name}.json"
        write_atomic(path, json.dumps({"scene": self.take.scene.name, "format": self.name,
                                       "frame_sets": self.index}, indent=1).encode())
