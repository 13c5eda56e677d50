"""``relief export --format mkv``: per pair, a Matroska file with a color and a depth track.

Track 0 is the pair's rectified left color (H.264, libx264 CRF 18, no B-frames, so both tracks
start at 0; tagged with the colour matrix it was converted with: BT.601 for standard
definition, the 625-line primaries of DV-PAL at 576 lines and the 525-line ones at 480,
BT.709 from 720 lines up, limited range), track 1 its camera depth
as FFV1 ``gray16le`` (lossless: millimetres of camera z, 0 = no depth, the depth convention of
Kinect-style tools, ``common.points.depth_image_mm``), both at the scene's frame rate with one
video frame per exported frame set, so frame k of every pair's file is frame set k. A set the
pair missed repeats its last color with an empty depth (``frames.json`` says which). Two
attachments (``application/json``): ``calibration.json`` (physical and rectified cameras) and
``frames.json`` (trigger index and capture instant of every video frame).

Each track is encoded by its own ``ffmpeg`` process fed raw frames on stdin (no process
waits on another, so nothing can deadlock); ``close`` ends them and muxes the two tracks with
the attachments into ``PAIR.mkv`` (stream copy), so an export cut short still leaves a valid
file of the frames written before.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import IO, Any

import numpy as np

from common.errors import ConfigError, RecordingError, ReliefError
from common.export.base import Exporter
from common.export.mcap_file import calibration_json
from common.export.take import FrameSet, PairFrame
from common.points import depth_image_mm


def ffmpeg_path() -> str:
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise ConfigError("ffmpeg is not installed, and the mkv export encodes with it",
                          key="--format", hint="install it (apt-get install ffmpeg)")
    return exe


def color_tags(width: int, height: int) -> dict[str, str]:
    """ffmpeg's names of the matrix, primaries, transfer and range a frame size gets."""
    if height >= 720:
        matrix = primaries = transfer = "bt709"
    else:   # standard definition: BT.601 (PAL / SECAM 625 lines unless NTSC's 480)
        matrix = primaries = "smpte170m" if height in (480, 486) else "bt470bg"
        transfer = "smpte170m"
    return {"colorspace": matrix, "color_primaries": primaries, "color_trc": transfer,
            "color_range": "tv"}


class _Encoder:
    """One ffmpeg process turning raw frames on stdin into a one-track Matroska file."""

    def __init__(self, args: list[str], out: Path, log: Path) -> None:
        self.out = out
        self.log_path = log
        self._log: IO[bytes] = open(log, "wb")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen([ffmpeg_path(), "-hide_banner", "-loglevel", "error",
                                      "-y", *args, str(out)], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, stderr=self._log)
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(np.ascontiguousarray(frame).data)
        except BrokenPipeError:
            self.close()
            raise ReliefError(f"ffmpeg stopped while encoding {self.out.name}: "
                              f"{self._tail()}") from None
        self.frames += 1

    def _tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace").strip()[-300:] or "no message"
        except OSError:
            return "no message"

    def close(self) -> None:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        rc = self.proc.wait()
        self._log.close()
        if rc != 0:
            raise ReliefError(f"ffmpeg failed encoding {self.out.name} (exit {rc}): "
                              f"{self._tail()}")


class _PairTrack:
    """The two encoders and the frame list of one pair."""

    def __init__(self, exporter: MkvExporter, first: PairFrame) -> None:
        self.pair = first.pair
        self.width, self.height = first.camera.width, first.camera.height
        self.rig = first.rig
        tmp = exporter.tmp
        fps = str(exporter.take.scene.frames.fps)
        size = f"{self.width}x{self.height}"
        even = self.width % 2 == 0 and self.height % 2 == 0
        raw = ["-f", "rawvideo", "-s", size, "-framerate", fps]
        tags = color_tags(self.width, self.height)
        swscale_matrix = "bt709" if tags["colorspace"] == "bt709" else "bt601"
        self.color = _Encoder([*raw, "-pix_fmt", "bgr24", "-i", "pipe:0",
                                "-vf", f"scale=out_color_matrix={swscale_matrix}:out_range=tv",
                                "-c:v", "libx264", "-preset", "veryfast", "-crf", "18",
                                "-bf", "0", "-pix_fmt", "yuv420p" if even else "yuv444p",
                                *[a for k, v in tags.items() for a in (f"-{k}", v)],
                                "-threads", "1"],
                               tmp / f"{self.pair}_color.mkv", tmp / f"{self.pair}_color.log")
        self.depth = _Encoder([*raw, "-pix_fmt", "gray16le", "-i", "pipe:0",
                               "-c:v", "ffv1", "-level", "3", "-g", "1", "-threads", "1"],
                              tmp / f"{self.pair}_depth.mkv", tmp / f"{self.pair}_depth.log")
        self.last_bgr = np.zeros((self.height, self.width, 3), np.uint8)
        self.empty_depth = np.zeros((self.height, self.width), np.uint16)
        self.frames: list[dict[str, Any]] = []

    def add(self, fs: FrameSet, frame: PairFrame) -> None:
        if (frame.camera.width, frame.camera.height) != (self.width, self.height):
            raise RecordingError(f"pair '{self.pair}' changes frame size at trigger "
                                 f"{frame.trigger_index} ({frame.camera.width}x"
                                 f"{frame.camera.height}, was {self.width}x{self.height})")
        self.last_bgr = frame.image.bgr
        self.color.write(frame.image.bgr)
        self.depth.write(depth_image_mm(frame.points, self.width, self.height))
        self.frames.append({"position": fs.index, "trigger_index": frame.trigger_index,
                            "capture_ns": frame.capture_ns, "present": True})

    def missing(self, position: int, trigger_index: int) -> None:
        self.color.write(self.last_bgr)
        self.depth.write(self.empty_depth)
        self.frames.append({"position": position, "trigger_index": trigger_index,
                            "capture_ns": None, "present": False})


class MkvExporter(Exporter):
    name = "mkv"

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        ffmpeg_path()
        self._tmpdir = tempfile.TemporaryDirectory(prefix="relief-mkv-", dir=self.out)
        self.tmp = Path(self._tmpdir.name)
        self.tracks: dict[str, _PairTrack] = {}
        self.sets = 0
        self._written: list[tuple[int, int]] = []   # (position, trigger) of every set

    def write(self, fs: FrameSet) -> None:
        for pair in self.take.pairs:
            frame = fs.frames.get(pair)
            track = self.tracks.get(pair)
            if frame is not None and track is None:
                track = self.tracks[pair] = _PairTrack(self, frame)
                for position, trigger in self._written:   # sets before its first frame
                    track.missing(position, trigger)
            if track is None:
                continue
            if frame is None:
                track.missing(fs.index, fs.trigger_index)
            else:
                track.add(fs, frame)
        self._written.append((fs.index, fs.trigger_index))
        self.sets += 1

    def finish(self) -> None:
        errors: list[ReliefError] = []
        try:
            for track in self.tracks.values():
                try:
                    track.color.close()
                    track.depth.close()
                    self._mux(track)
                except ReliefError as exc:
                    errors.append(exc)
        finally:
            self._tmpdir.cleanup()
        if errors:
            raise errors[0]

    def _mux(self, track: _PairTrack) -> None:
        calib = self.tmp / "calibration.json"
        calib.write_bytes(calibration_json(track.rig))
        frames = self.tmp / "frames.json"
        frames.write_text(json.dumps({"pair": track.pair, "fps": self.take.scene.frames.fps,
                                      "depth_scale_m": 0.001, "frames": track.frames}))
        out = self.out / f"{track.pair}.mkv"
        part = out.with_name(out.name + ".part")
        cmd = [ffmpeg_path(), "-hide_banner", "-loglevel", "error", "-y",
               "-i", str(track.color.out), "-i", str(track.depth.out),
               "-map", "0:v:0", "-map", "1:v:0", "-c", "copy",
               "-metadata:s:v:0", "title=color", "-metadata:s:v:1", "title=depth_mm",
               "-attach", str(calib), "-metadata:s:t:0", "mimetype=application/json",
               "-attach", str(frames), "-metadata:s:t:1", "mimetype=application/json",
               "-f", "matroska", str(part)]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise ReliefError(f"ffmpeg could not mux {out.name}: "
                              f"{done.stderr.strip()[-300:]}")
        os.replace(part, out)
        self.files.append(out)
