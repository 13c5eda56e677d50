"""Offline processing: a take in, every frame out, or a loud exit naming what was lost where.

``relief process TAKE --out REC [--preset precise]`` runs a raw take (``relief record --raw``,
``capture_client.take``) through the real client chain, and ``relief process --scene S --pair
P --out REC`` does the same for the files a pair's sources name (image sequences, ``.mp4``,
DV files, read with ``pace=0``): sources that can wait, so the chain waits for them and
nothing is dropped as busy; frame-locked files pair by index. It runs as fast as the machine
allows on the client's workers, with a progress bar, at any preset, and writes a wire
recording that replays and exports like a live one.

:class:`OfflineSummary` is the one summary every offline command ends with (``relief
record`` too): camera pairs in, frames out, and each loss by place (``common.losses``:
camera, pairing, gate, busy, stale, error) with the files a camera could not read. It sets
the exit status: 0 when every pair came out, 1 when a source that can wait lost any or when
nothing was written (the line says why).
"""

from __future__ import annotations

import argparse
import asyncio
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.cliargs import summary
from common.errors import ConfigError
from common.losses import client_losses
from common.protocol import wire
from common.protocol.recording import RecordingWriter
from common.scene import SceneConfig, load_scene

#: the loss places an offline run can have (the network and the server are not in it)
OFFLINE_PLACES = ("camera", "pairing", "gate", "client_busy", "client_stale", "client_error")


@dataclass(frozen=True)
class OfflineSummary:
    """What an offline run did with the camera pairs that came in."""

    pair: str
    frames_in: int
    frames_out: int
    losses: dict[str, int]
    problems: tuple[str, ...]
    lossless: bool
    out: Path

    @classmethod
    def from_result(cls, result: Mapping[str, Any], out: Path) -> OfflineSummary:
        """From a client run's result (its counters, ``sync``, ``problems``)."""
        lost = client_losses(result)
        losses = {place: lost.get(place, 0) for place in OFFLINE_PLACES}
        # pairs that came in: those that formed, and those that never did (a camera lost a
        # frame, or a frame found no partner); the capture queue's drops formed first
        formed = int(result.get("sync_pairs", 0))
        unformed = losses["camera"] - int(result.get("dropped_pairs", 0)) + losses["pairing"]
        written = int(result.get("record_frames", result.get("processed", 0)))
        return cls(pair=str(result.get("pair", "?")), frames_in=formed + unformed,
                   frames_out=written, losses=losses,
                   problems=tuple(result.get("problems", ())),
                   lossless=bool(result.get("lossless", 0)), out=out)

    @property
    def lost(self) -> int:
        return sum(self.losses.values())

    @property
    def unaccounted(self) -> int:
        """Pairs that came in and are neither out nor counted anywhere (0 unless a bug)."""
        return self.frames_in - self.frames_out - self.lost

    @property
    def exit_status(self) -> int:
        if self.frames_out == 0:
            return 1
        if self.lossless and (self.lost or self.unaccounted):
            return 1
        return 0

    def line(self) -> str:
        """One line: what came in, what was written, what was lost where, and why."""
        where = ", ".join(f"{k} {v}" for k, v in self.losses.items() if v) or "none"
        if self.unaccounted:
            where += f", unaccounted {self.unaccounted}"
        text = (f"wrote {self.frames_out} of {self.frames_in} camera pairs of '{self.pair}' "
                f"to {self.out}; lost: {where}")
        if self.problems:
            shown = "; ".join(self.problems[:3])
            more = f" (+{len(self.problems) - 3} more)" if len(self.problems) > 3 else ""
            text += f" [{shown}{more}]"
        if self.frames_out == 0:
            text += " -- nothing was written: check the sources' paths and the scene's pair"
        elif self.exit_status:
            text += " -- the take is incomplete (its sources could wait: nothing may be lost)"
        return text

    def as_dict(self) -> dict[str, Any]:
        return {"pair": self.pair, "frames_in": self.frames_in, "frames_out": self.frames_out,
                "losses": self.losses, "unaccounted": self.unaccounted,
                "problems": list(self.problems), "lossless": self.lossless,
                "out": str(self.out), "exit_status": self.exit_status}


def run_client(scene: SceneConfig, face: str, out: Path, *, preset: str | None = None,
               workers: int = 2, stereo_threads: int = 1, frames: int | None = None,
               size: tuple[int, int] | None = None, server: str | None = None,
               cache_dir: Path | None = None, synthetic_frames: int | None = None,
               raw: Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the real client once into the recording ``out`` (and, with ``server``, to it);
    its final counters are appended to the recording as a ClientStats record and returned."""
    from capture_client.client import CaptureClient, ClientOptions
    from capture_client.sources.synthetic import default_cache_dir
    opts = ClientOptions(server=server, frames=frames, size=size,
                         preset=preset or scene.pair(face).stereo_preset,
                         workers=max(1, workers), stereo_threads=max(1, stereo_threads),
                         record=out, stats_out=None, cache_dir=cache_dir or default_cache_dir(),
                         synthetic_frames=synthetic_frames or min(frames or 50, 50),
                         local_clock=server is None, raw=raw, progress=progress,
                         offline=server is None)
    result = asyncio.run(CaptureClient(scene, face, opts).run())
    counters = {k: v for k, v in result.items()
                if isinstance(v, int | float) and not isinstance(v, bool)}
    if out.exists():
        with RecordingWriter.append(out) as w:
            w.write(wire.ClientStats(pair=face, sent_ns=time.time_ns(),
                                     counters=counters).serialize())
    return result


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief process", description=summary(__doc__))
    parser.add_argument("take", nargs="?", default=None,
                        help="raw take folder (relief record --raw); omit to read the pair's "
                             "own sources from --scene / --pair")
    parser.add_argument("--scene", default=None,
                        help="scene TOML (default: the one the take was recorded with)")
    parser.add_argument("--pair", default=None, help="camera pair (default: the take's)")
    parser.add_argument("--out", required=True, help="wire recording to write")
    parser.add_argument("--preset", default="precise",
                        help="stereo preset (default: precise, the offline quality)")
    parser.add_argument("--workers", type=int, default=2, help="pairs processed in parallel")
    parser.add_argument("--stereo-threads", type=int, default=1)
    parser.add_argument("--frames", type=int, default=None, help="stop after N pairs")
    parser.add_argument("--summary", default=None, help="also write the summary as JSON here")
    args = parser.parse_args(list(argv))
    if args.take is None:
        if args.scene is None or args.pair is None:
            raise ConfigError("give a raw take folder, or --scene and --pair whose sources "
                              "are files", key="take")
        scene = load_scene(args.scene)
        face = args.pair
        scene.pair(face)
    else:
        from capture_client.take import Take
        take = Take.load(Path(args.take))
        scene_path = args.scene or take.scene
        if scene_path is None:
            raise ConfigError("records no scene file", file=str(take.folder),
                              key="--scene", hint="give the scene with --scene")
        face = args.pair or take.pair
        scene = take.scene_for(load_scene(scene_path))
    out = Path(args.out)
    result = run_client(scene, face, out, preset=args.preset, workers=args.workers,
                        stereo_threads=args.stereo_threads, frames=args.frames)
    report = OfflineSummary.from_result(result, out)
    print(f"relief process: {report.line()}")
    if args.summary:
        import json
        Path(args.summary).write_text(json.dumps(report.as_dict(), indent=2))
    return report.exit_status
