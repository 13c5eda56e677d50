"""Raw takes: both cameras' frames as they came, kept losslessly to be processed again later.

A studio streams live at real-time quality and re-processes the same take afterwards at the
best quality for the final cut (the thesis worked from recorded DV tapes the same way). The
client writes a raw take beside its stream (``relief record --raw DIR``): every synchronised
pair as it left the trigger sync, before the workers could drop anything, as two lossless
PNG sequences, ``left_%06d.png`` and ``right_%06d.png``, numbered 0, 1, 2 ... in trigger
order, so the two files are frame-locked by construction. ``take.json`` is written first
(the scene file, the pair, its calibration id, frame size and rate) and ``frames.jsonl``
gets one line per pair written (its number, trigger index and both capture instants), so a
take cut short by a crash still holds every pair written before it. PNG encoding runs on a
writer thread; a writer that cannot keep up loses pairs, counted (``raw_dropped``), never
the live stream.

A take replays as an ordinary frame-locked file pair (:meth:`Take.sources`:
``file://DIR/left_%06d.png?trigger=index&pace=0``), which the client reads losslessly;
``relief process`` (``capture_client.offline``) turns it into a wire recording at any preset.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2

from capture_client.sync.pairing import StereoPair
from common.errors import ConfigError
from common.geometry import StereoRig
from common.scene import SceneConfig

log = logging.getLogger(__name__)

TAKE_FORMAT = "relief-take/1"
MANIFEST = "take.json"
FRAME_LOG = "frames.jsonl"
#: file pattern of each camera's frames inside a take (printf, as file:// sources read it)
PATTERN = "{side}_%06d.png"
#: fast lossless PNG: a 720x576 frame in a few ms on the writer thread
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]


class RawTakeWriter:
    """Writes one pair's raw take into ``folder`` (see the module docstring).

    ``write(pair)`` never blocks the caller: pairs wait in a queue of ``queue_pairs`` for
    the writer thread, and one that finds it full is dropped and counted. ``close()`` writes
    what is queued and returns the counters.
    """

    def __init__(self, folder: Path, *, scene: SceneConfig, rig: StereoRig,
                 queue_pairs: int = 64) -> None:
        self.folder = folder
        if (folder / MANIFEST).exists() or (folder.exists() and any(folder.glob("*.png"))):
            raise ConfigError("already holds a take; give a new folder", file=str(folder),
                              key="--raw")
        folder.mkdir(parents=True, exist_ok=True)
        manifest = {"format": TAKE_FORMAT,
                    "scene": str(scene.source_path.resolve()) if scene.source_path else None,
                    "scene_name": scene.name, "pair": rig.face,
                    "calibration_id": rig.calibration_id, "width": rig.left.width,
                    "height": rig.left.height, "fps": scene.frames.fps,
                    "left": PATTERN.format(side="left"), "right": PATTERN.format(side="right")}
        (folder / MANIFEST).write_text(json.dumps(manifest, indent=2))
        self._log = open(folder / FRAME_LOG, "a", buffering=1)  # noqa: SIM115 - closed in close()
        self._queue: queue.Queue[StereoPair | None] = queue.Queue(maxsize=queue_pairs)
        self.written = 0
        self.dropped = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"raw-take-{rig.face}",
                                        daemon=True)
        self._thread.start()

    def write(self, pair: StereoPair) -> None:
        """Queue one synchronised pair for the take (called on the event loop)."""
        if self.error is not None:
            self.dropped += 1
            return
        try:
            self._queue.put_nowait(pair)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while (pair := self._queue.get()) is not None:
            if self.error is not None:
                continue
            n = self.written
            try:
                for side, frame in (("left", pair.left), ("right", pair.right)):
                    path = self.folder / (PATTERN.format(side=side) % n)
                    if not cv2.imwrite(str(path), frame.image, PNG_PARAMS):
                        raise OSError(f"cannot write {path}")
                self._log.write(json.dumps({"n": n, "trigger_index": pair.trigger_index,
                                            "left_ns": pair.left.timestamp_ns,
                                            "right_ns": pair.right.timestamp_ns}) + "\n")
                self.written += 1
            except OSError as exc:   # disk full, I/O error: the take stops, the stream not
                self.error = exc
                self.dropped += 1
                log.error("raw take %s stopped after %d pairs, the stream goes on: %s",
                          self.folder, n, exc)

    def counters(self) -> dict[str, int]:
        return {"raw_frames": self.written, "raw_dropped": self.dropped + self._queue.qsize(),
                "raw_failed": int(self.error is not None)}

    def close(self) -> dict[str, int]:
        """Write what is queued, stop the thread; the take's counters."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._log.close()
        return self.counters()


@dataclass(frozen=True)
class Take:
    """A raw take on disk: its folder and what ``take.json`` / ``frames.jsonl`` say."""

    folder: Path
    scene: Path | None
    pair: str
    calibration_id: str
    width: int
    height: int
    fps: float
    frames: int

    @classmethod
    def load(cls, folder: Path) -> Take:
        manifest = folder / MANIFEST
        if not manifest.is_file():
            raise ConfigError(f"is not a raw take (no {MANIFEST})", file=str(folder),
                              hint="relief record --raw DIR writes one")
        try:
            data: dict[str, Any] = json.loads(manifest.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot be read ({exc})", file=str(manifest)) from None
        if data.get("format") != TAKE_FORMAT:
            raise ConfigError(f"format '{data.get('format')}' is not {TAKE_FORMAT}",
                              file=str(manifest))
        log_path = folder / FRAME_LOG
        lines = log_path.read_text().splitlines() if log_path.is_file() else []
        return cls(folder=folder, scene=Path(data["scene"]) if data.get("scene") else None,
                   pair=str(data["pair"]), calibration_id=str(data["calibration_id"]),
                   width=int(data["width"]), height=int(data["height"]),
                   fps=float(data["fps"]), frames=sum(1 for line in lines if line.strip()))

    def sources(self) -> tuple[str, str]:
        """The take's two cameras as frame-locked file sources that wait for the chain."""
        return tuple(f"file://{self.folder.resolve()}/{PATTERN.format(side=side)}"   # type: ignore[return-value]
                     f"?trigger=index&pace=0&fps={self.fps:g}" for side in ("left", "right"))

    def scene_for(self, scene: SceneConfig) -> SceneConfig:
        """``scene`` with this take's pair reading the take; refused when the scene's
        calibration of the pair is not the one the take was recorded with."""
        rig = StereoRig.from_pair(scene.pair(self.pair), scene, size=(self.width, self.height))
        if rig.calibration_id != self.calibration_id:
            raise ConfigError(f"pair '{self.pair}' is calibrated differently from when the take "
                              f"{self.folder} was recorded (calibration {rig.calibration_id} vs "
                              f"{self.calibration_id})",
                              file=str(scene.source_path) if scene.source_path else None,
                              key=f"pairs.{self.pair}",
                              hint="give the scene the take was recorded with (--scene)")
        left, right = self.sources()
        pairs = tuple(dataclasses.replace(p, left=left, right=right) if p.face == self.pair
                      else p for p in scene.pairs)
        frames = dataclasses.replace(scene.frames, width=self.width, height=self.height)
        return dataclasses.replace(scene, pairs=pairs, frames=frames)
