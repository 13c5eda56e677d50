"""Runs a real ``relief client`` process whose two cameras are :class:`ClockCamera` fakes
that fail on cue (the watchdog tests' real-process variant).

Usage: ``python faulty_client.py SIDE:FAULT:AFTER[,...] -- CLIENT ARGS...`` where FAULT is
``stall`` (the driver hangs) or ``raise`` (DeviceError) after AFTER frames.
"""

from __future__ import annotations

import sys
from typing import Any

from faultlib import ClockCamera

import capture_client.client as client_core
import capture_client.main as client_main


def main(argv: list[str]) -> int:
    split = argv.index("--")
    faults: dict[str, tuple[str, int]] = {}
    for spec in filter(None, argv[0].split(",")) if split > 0 else ():
        side, fault, after = spec.split(":")
        faults[side] = (fault, int(after))

    def open_pair(scene: Any, pair: Any, opts: Any, listener: Any) -> tuple[Any, Any, str]:
        size = (scene.frames.width, scene.frames.height)
        cams = [ClockCamera(f"{pair.face}.{side}", fps=float(scene.frames.fps), size=size,
                            fault=faults.get(side, (None, 0))[0],
                            after=faults.get(side, (None, 0))[1])
                for side in ("left", "right")]
        return cams[0], cams[1], "hardware"

    client_core._open_pair = open_pair   # type: ignore[assignment]
    return client_main.main(argv[split + 1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
