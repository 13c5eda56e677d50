"""``relief bench <stereo|client|codec|render|e2e|transport>``: benchmarks and their JSON record.

Every benchmark writes one JSON object ``{commit, machine, versions, results: [flat records]}``
(DESIGN.md "Bench JSON"), prints a readable table and optionally a plot. The helpers here
give each benchmark the same header, timing discipline (warm-up, median of runs) and table.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from common.cli import summary
from common.errors import ReliefError

#: kind -> module with ``main(argv) -> int``
BENCHES: dict[str, str] = {
    "stereo": "capture_client.stereo.bench",
    "client": "capture_client.bench",
    "codec": "common.codec_bench",
    "render": "render_server.bench",
    "e2e": "common.e2e_bench",
    "transport": "common.transport_bench",
    "export": "common.export.bench",
}

_VERSIONED = ("numpy", "opencv-contrib-python-headless", "pyzmq", "msgpack", "moderngl",
              "glfw", "zstandard", "relief")


def git_commit() -> str:
    """The commit of the source tree this runs from ('unknown' outside a checkout)."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5, check=False)
        commit = out.stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, timeout=5,
                               check=False).stdout.strip()
        if commit:
            return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"hostname": platform.node(), "system": platform.system(),
            "machine": platform.machine(), "cpu": cpu, "cores": os.cpu_count(),
            "python": platform.python_version()}


def versions() -> dict[str, str]:
    out: dict[str, str] = {}
    for name in _VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def write_report(path: str | os.PathLike[str] | None, results: list[dict[str, Any]],
                 **extra: Any) -> dict[str, Any]:
    """Write the bench JSON (if ``path``) and return the whole report object."""
    report = {"commit": git_commit(), "machine": machine_info(), "versions": versions(),
              "created_unix": time.time(), **extra, "results": results}
    if path is not None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(report, indent=2, default=_jsonable))
    return report


def _jsonable(value: Any) -> Any:
    try:
        import numpy as np
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def time_call(fn: Callable[[], Any], *, repeats: int = 5, warmup: int = 1) -> tuple[float, float]:
    """Median and spread (max - min) in ms of ``fn()`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    samples.sort()
    return samples[len(samples) // 2], samples[-1] - samples[0]


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    """A fixed-width text table of ``columns`` from ``rows`` (floats to 3 significant places)."""
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return "" if v is None else str(v)
    table = [[c for c in columns]] + [[cell(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(columns))]
    lines = ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _count(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def bench_parser(kind: str, doc: str | None, *, quick: str, json_required: bool = False,
                 plot: str | None = None, repeat: str | None = None,
                 frames: str | None = None) -> argparse.ArgumentParser:
    """The argument parser every ``relief bench KIND`` starts from: the flags they share,
    with one spelling and one help text, to which each bench adds its own.

    ``--json PATH`` (required where ``json_required``), ``--quick`` (``quick`` says what it
    shortens), and where the bench has them ``--plot PATH`` (``plot``: what the figure
    shows), ``--repeat N`` (``repeat``: what is repeated; ``--repeats`` is a hidden alias)
    and ``--frames N`` (``frames``: frames of what). Paths come back as ``Path``, counts as
    ints of at least 1 and None where not given (each bench has its own defaults)."""
    parser = argparse.ArgumentParser(prog=f"relief bench {kind}", description=summary(doc))
    parser.add_argument("--json", type=Path, required=json_required, metavar="PATH",
                        help="write the bench JSON here" + (" (required)" if json_required
                                                            else ""))
    if plot is not None:
        parser.add_argument("--plot", type=Path, metavar="PNG",
                            help=f"write the figure here: {plot}")
    parser.add_argument("--quick", action="store_true", help=f"a short run: {quick}")
    if repeat is not None:
        parser.add_argument("--repeat", type=_count, metavar="N", help=repeat)
        parser.add_argument("--repeats", type=_count, dest="repeat", help=argparse.SUPPRESS)
    if frames is not None:
        parser.add_argument("--frames", type=_count, metavar="N", help=frames)
    return parser


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief bench", description=summary(__doc__))
    parser.add_argument("kind", choices=sorted(BENCHES), help="which benchmark")
    argv = list(argv)
    # the kind is the first word; everything after it (``--help`` included) is that
    # bench's own, so `relief bench stereo --help` lists the stereo bench's options
    if argv and argv[0] in BENCHES:
        kind, rest = argv[0], argv[1:]
    else:
        kind, rest = parser.parse_args(argv[:1] or argv).kind, argv[1:]
    try:
        module = importlib.import_module(BENCHES[kind])
    except ModuleNotFoundError as exc:
        raise ReliefError(f"'relief bench {kind}' is not built yet") from exc
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
