"""``relief export``: a take's recordings in the formats other tools open.

``relief export REC... --format ply|glb|mcap|mkv --out DIR [--frames A:B]`` reads one
recording per pair (:mod:`common.export.take`: frame sets by trigger index, the scene's
geometry) and hands every frame set to one exporter: ``ply`` (a fused colored point cloud
per set), ``glb`` (each face's relief as a textured mesh per set), ``mcap`` (the take with
the Foxglove schemas) or ``mkv`` (per pair, color + lossless 16-bit depth). All of them
take their points from ``common.points``. :func:`export_take` is the one loop; a bad record
ends it with the reader's typed error after the exporter has closed its files.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from common.errors import ConfigError
from common.export.base import Exporter
from common.export.take import Take

#: --format -> (module, class)
FORMATS: dict[str, tuple[str, str]] = {
    "ply": ("common.export.ply", "PlyExporter"),
    "glb": ("common.export.glb", "GlbExporter"),
    "mcap": ("common.export.mcap_file", "McapExporter"),
    "mkv": ("common.export.mkv", "MkvExporter"),
}


@dataclass(frozen=True)
class ExportResult:
    """What one export wrote."""

    format: str
    frame_sets: int
    seconds: float
    bytes: int
    files: tuple[Path, ...]

    @property
    def sets_per_s(self) -> float:
        return self.frame_sets / self.seconds if self.seconds > 0 else 0.0


def make_exporter(fmt: str, take: Take, out: Path, **options: Any) -> Exporter:
    if fmt not in FORMATS:
        raise ConfigError(f"unknown format '{fmt}'", key="--format",
                          hint=f"use one of {', '.join(FORMATS)}")
    module, cls = FORMATS[fmt]
    exporter: Exporter = getattr(importlib.import_module(module), cls)(take, out, **options)
    return exporter


def export_take(take: Take, fmt: str, out: Path, *, start: int = 0, stop: int | None = None,
                progress: bool = True, **options: Any) -> ExportResult:
    """Export frame sets start..stop-1 of ``take`` to ``out`` as ``fmt``. Raises the take's
    problem (a RecordingError naming the bad record) after everything before it is written."""
    total = len(take.select(start, stop))
    t0 = time.perf_counter()
    exporter = make_exporter(fmt, take, out, **options)
    n = 0
    try:
        bar = tqdm(take.frame_sets(start, stop), total=total, unit="set",
                   desc=f"export {fmt}", disable=not progress or total < 2)
        for fs in bar:
            exporter.write(fs)
            n += 1
    finally:
        exporter.close()
    seconds = time.perf_counter() - t0
    if take.problem is not None and (stop is None or stop > len(take.triggers)):
        raise take.problem
    return ExportResult(fmt, n, seconds, exporter.bytes_written(), tuple(exporter.files))
