"""``relief bench export``: export speed and size of every format on a synthetic take.

Records the 5-pair 720x576 synthetic take (``five_pairs`` scene, ``relief record --depth gt``
through the CLI, cached by scene, frames, size and commit), then exports it once per format after an
untimed warm-up export of two frame sets (imports, first ffmpeg start). Each record: format,
pairs, width, height, frame_sets, ``sets_per_s`` (wall clock), ``cpu_s_per_set`` (this
process and its ffmpeg children), ``bytes_per_set`` and ``points_per_set`` (the fused cloud).
On a shared 2-core host the wall clock mostly measures the neighbours: read the CPU figure
beside it.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.bench import bench_parser, format_table, write_report
from common.bench.takes import record_pairs
from common.bench.timing import process_cpu_s
from common.cliargs import parse_size
from common.errors import ReliefError
from common.export import FORMATS, export_take
from common.export.take import Take
from common.protocol.tracks import load_track
from common.scene import load_scene

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "five_pairs.toml"
COLUMNS = ("format", "pairs", "width", "height", "frame_sets", "sets_per_s", "cpu_s_per_set",
           "bytes_per_set", "points_per_set")


def record_take(scene_path: Path, frames: int, size: tuple[int, int], cache: Path
                ) -> list[Path]:
    """One ground-truth recording per pair of the scene (``common.bench.takes``: reused
    while the scene, frames, size and commit are the same)."""
    scene = load_scene(scene_path)
    return record_pairs(scene_path, [pair.face for pair in scene.pairs],
                        cache / f"{scene.name}-{size[0]}x{size[1]}-{frames}", frames=frames,
                        depth="gt", size=size)


def bench_format(take: Take, fmt: str, out: Path) -> dict[str, Any]:
    export_take(take, fmt, out / f"warm-{fmt}", stop=2, progress=False)
    cpu0 = process_cpu_s(children=True)
    res = export_take(take, fmt, out / fmt, progress=False)
    cpu = process_cpu_s(children=True) - cpu0
    points = 0
    if fmt == "ply":
        import json
        index = json.loads((out / fmt / "frames_ply.json").read_text())["frame_sets"]
        points = sum(s["points"] for s in index)
    first = take.rig(take.pairs[0], *_size(take))
    return {"format": fmt, "pairs": len(take.pairs), "width": first.left.width,
            "height": first.left.height, "frame_sets": res.frame_sets,
            "seconds": res.seconds, "sets_per_s": res.sets_per_s,
            "cpu_s_per_set": cpu / max(1, res.frame_sets),
            "bytes_per_set": res.bytes / max(1, res.frame_sets),
            "points_per_set": points / max(1, res.frame_sets) if points else None,
            "depth": "gt"}


def _size(take: Take) -> tuple[int, int]:
    first = next(iter(load_track(take.tracks[0].path).packets().values()))
    return first.width, first.height


def main(argv: Sequence[str]) -> int:
    parser = bench_parser("export", __doc__, quick="3 frame sets instead of 10",
                          frames="frame sets in the take (default 10, quick 3)")
    parser.add_argument("--scene", default=str(SCENE), help="scene TOML (default five_pairs)")
    parser.add_argument("--size", default="720x576", help="frame size WxH")
    parser.add_argument("--formats", default=",".join(FORMATS),
                        help=f"comma-separated subset of {','.join(FORMATS)}")
    parser.add_argument("--cache-dir", default=None,
                        help="where the recorded take is kept (default: a temp folder)")
    args = parser.parse_args(list(argv))
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise ReliefError(f"--formats: unknown {unknown}, use {', '.join(FORMATS)}")
    size = parse_size(args.size)
    cache = Path(args.cache_dir) if args.cache_dir else \
        Path(tempfile.gettempdir()) / "relief-export-bench"
    t0 = time.perf_counter()
    frames = args.frames or (3 if args.quick else 10)
    recs = record_take(Path(args.scene), frames, size, cache)
    take = Take(recs, load_scene(args.scene))
    print(f"take: {len(recs)} pairs x {len(take.triggers)} frame sets at {size[0]}x{size[1]} "
          f"(recorded / cached in {time.perf_counter() - t0:.1f} s)")
    results = []
    with tempfile.TemporaryDirectory(prefix="relief-export-bench-") as tmp:
        for fmt in formats:
            results.append(bench_format(take, fmt, Path(tmp)))
            print(format_table(results[-1:], COLUMNS).splitlines()[-1])
    write_report(args.json, results, bench="export", scene=take.scene.name)
    print(format_table(results, COLUMNS))
    return 0
