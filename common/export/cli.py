"""``relief export REC... --format ply|glb|mcap|mkv --out DIR [--frames A:B]``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from common.errors import RecordingError
from common.export import FORMATS, export_take
from common.export.take import Take, parse_frames, resolve_scene
from common.protocol.recording import RecordingReader


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="relief export",
        description="Export a take (one recording per pair) for other tools: ply point clouds, "
                    "glb meshes, an mcap for Foxglove, or per-pair mkv (color + 16-bit "
                    "depth).")
    parser.add_argument("recordings", nargs="+", metavar="REC", help="one .relrec per pair")
    parser.add_argument("--format", required=True, choices=sorted(FORMATS))
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--frames", default=None,
                        help="frame sets A:B by position in the take (B exclusive; default all)")
    parser.add_argument("--scene", default=None,
                        help="scene TOML the take was recorded with (default: the bundled "
                             "scene the recordings name)")
    parser.add_argument("--mesh-step", type=int, default=2,
                        help="glb: a vertex every N pixels (default 2)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(list(argv))
    paths = [Path(p) for p in args.recordings]
    start, stop = parse_frames(args.frames)
    take = Take(paths, resolve_scene(paths, args.scene))
    options = {"step": max(1, args.mesh_step)} if args.format == "glb" else {}
    # damaged records the reader skipped (it resyncs at the next valid one): the export
    # goes on, and its summary says it is partial
    damaged = {str(p): d for p in paths if (d := _damage(p)) is not None}
    try:
        result = export_take(take, args.format, Path(args.out), start=start, stop=stop,
                             progress=not args.no_progress, **options)
    except RecordingError as exc:
        if take.problem is None:
            raise
        # stopped early: what was written is complete, and the summary says it stopped
        print(json.dumps({"format": args.format, "frame_sets": len(take.select(start, stop)),
                          "partial": True, "stopped": str(exc), "damaged": damaged,
                          "out": str(args.out)}))
        raise
    print(json.dumps({"format": result.format, "frame_sets": result.frame_sets,
                      "bytes": result.bytes, "seconds": round(result.seconds, 3),
                      "files": len(result.files), "out": str(args.out),
                      "partial": bool(damaged), "damaged": damaged}))
    return 0


def _damage(path: Path) -> str | None:
    """What the reader skipped in ``path`` (damaged spans, a torn tail), or None."""
    with RecordingReader(path) as reader:
        for _ in reader:
            pass
        return reader.damage()
