"""The ``relief`` console script: one entry point, one subcommand per job.

Each subcommand lives in the package that owns it and is imported only when used, so
``common`` never imports ``capture_client`` or ``render_server`` at module level and a
broken optional part cannot stop the others from starting. A subcommand's ``main(argv)``
returns the process exit status. A ``ReliefError`` (a mistake the user can fix) ends the
process with its one-line message and exit status 2, no traceback; so does a write that
finds the disk full wherever it happens (the message names the output option whose disk
is full when one of the arguments points there).
"""

from __future__ import annotations

import errno
import importlib
import logging
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from common.errors import DiskFullError, ReliefError

#: subcommand -> (module, function, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "client": ("capture_client.main", "main", "run the capture client of one camera pair"),
    "server": ("render_server.main", "main", "run the central render server (window or headless)"),
    "trigger": ("render_server.trigger", "main",
                "publish the scene's trigger ticks alone (test a client PC without a renderer)"),
    "replay": ("capture_client.replay", "main",
               "replay recordings through the network simulator into a server"),
    "demo": ("common.app.demo", "main",
             "synthetic scene + clients + network simulator + server on this machine"),
    "record": ("capture_client.recording", "main",
               "record a pair's stream to a file (and, with --raw, its camera frames)"),
    "process": ("capture_client.offline", "main",
                "process a raw take or a pair's files into a recording, every frame, any preset"),
    "calibrate": ("capture_client.calibration.cli", "main",
                  "stereo calibration of a pair from ChArUco / chessboard captures; "
                  "'calibrate studio': every pair from its cameras, in one studio frame"),
    "depth": ("capture_client.stereo.cli", "main",
              "disparity map of an already rectified image pair"),
    "synth": ("common.synthetic.cli", "main", "write a synthetic ground-truth dataset"),
    "bench": ("common.app.bench_cli", "main",
              "benchmarks: stereo | client | codec | render | e2e | transport | export | "
              "calibration"),
    "netsim": ("common.netsim.proxy", "main", "network-simulator proxy between clients and server"),
    "keys": ("common.app.keys", "main", "generate CURVE key pairs for clients and the server"),
    "export": ("common.export.cli", "main",
               "export a take for other tools: ply | glb | mcap (Foxglove) | mkv"),
}


def _usage() -> str:
    width = max(len(name) for name in SUBCOMMANDS)
    lines = ["usage: relief <command> [options]", "", "commands:"]
    for name, (_mod, _fn, help_text) in SUBCOMMANDS.items():
        lines.append(f"  {name.ljust(width)}  {help_text}")
    lines += ["", "Run 'relief <command> --help' for the options of one command."]
    return "\n".join(lines)


def _resolve(name: str) -> Callable[[Sequence[str]], int]:
    module_name, func_name, _ = SUBCOMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == module_name or module_name.startswith(exc.name + ".")):
            raise ReliefError(f"'relief {name}' is not built yet ({module_name} is missing)") \
                from exc
        raise
    return getattr(module, func_name)


def _disk_full(exc: OSError, args: Sequence[str]) -> DiskFullError:
    """The error for a write that found no space: the option and path among ``args`` whose
    disk is (nearly) full, else the file the error names."""
    for option, value in zip(args, args[1:], strict=False):
        if not option.startswith("--") or value.startswith("-"):
            continue
        path = Path(value)
        folder = path if path.is_dir() else path.parent
        try:
            free = shutil.disk_usage(folder).free
        except OSError:
            continue
        if free < 1024 * 1024:
            return DiskFullError(value, option=option, free_bytes=free)
    return DiskFullError(exc.filename or "an output file", option=None)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"relief: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return int(_resolve(name)(rest) or 0)
    except ReliefError as exc:
        print(f"relief {name}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        print(f"relief {name}: error: {_disk_full(exc, rest)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
