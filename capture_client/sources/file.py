"""``file://`` sources: a stereo recording the user already has, replayed as a live camera.

``file://take/left.mp4`` (any video OpenCV's FFmpeg backend reads) or an image sequence
``file://take/left_%04d.png`` (printf pattern; the first index is found automatically or
given with ``start=``). Query parameters: ``fps`` (default: the video's own rate, else the
scene's, else 25), ``loop`` (restart at the end instead of ending), ``pace`` (1: deliver
in real time at ``fps``, dropping the oldest frame if the consumer is slow, like a camera;
0: as fast as the consumer takes frames, losing none), ``trigger=index`` (stamp each frame
with its index in the file as the trigger id, for recordings whose two files are frame-locked:
they pair by that index alone). Timestamps are media time (index / fps), rebased once onto
CLOCK_MONOTONIC at the pair's common epoch when the client gives one.

A take must arrive whole or say what it lost: an image of a sequence that is missing or cannot
be decoded (between the first and the last file of the sequence), and the frames a video
announces but does not deliver, are logged by name, counted as failed
(:meth:`ThreadedFrameSource.skip_unreadable`) and skipped; the frame index, and so the
trigger id, of every later frame stays that of its file.
"""

from __future__ import annotations

import os
import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.sources.base import Pacer, SourceConfig, SourceUri, ThreadedFrameSource
from common.errors import ConfigError, SourceEnded

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp"}
_PATTERN = re.compile(r"%0?\d*d")
DEFAULT_FPS = 25.0


class FileSource(ThreadedFrameSource):
    """Frames from a video file or a printf-numbered image sequence."""

    trust_monotonic_timestamps = False  # media time starts at 0, not at boot

    def __init__(self, path: str | os.PathLike[str], config: SourceConfig, *,
                 loop: bool = False, start_index: int | None = None,
                 trigger_from_index: bool = False) -> None:
        super().__init__(config, backpressure=not config.pace)
        self.path = str(path)
        self.loop = loop
        self.trigger_from_index = trigger_from_index
        self._is_sequence = bool(_PATTERN.search(self.path)) or \
            Path(self.path).suffix.lower() in IMAGE_SUFFIXES
        self._start_index = start_index
        self._capture: cv2.VideoCapture | None = None
        self._fps = config.fps
        self._pacer: Pacer | None = None
        self._index = 0  # frames emitted, across loops
        self._file_index = 0  # position inside the file
        self._loops = 0  # times the file was rewound
        self._length: int | None = None  # frames the file holds (announced, for a video)

    @classmethod
    def from_uri(cls, uri: SourceUri, config: SourceConfig) -> FileSource:
        uri.check_params({"fps", "loop", "pace", "start", "trigger"})
        trigger = uri.params.get("trigger", "none")
        if trigger not in ("index", "none"):
            raise ConfigError(f"source URI '{uri.text}': trigger must be 'index' or 'none', "
                              f"got '{trigger}'", key="source")
        config = replace(config, fps=uri.get_float("fps", config.fps),
                         pace=uri.get_bool("pace", config.pace))
        if not uri.location:
            raise ConfigError(f"source URI '{uri.text}' names no file", key="source",
                              hint="file://take/left.mp4 or file://take/left_%04d.png")
        return cls(uri.location, config, loop=uri.get_bool("loop", False),
                   start_index=uri.get_int("start"), trigger_from_index=trigger == "index")

    @property
    def frame_locked(self) -> bool:
        return self.trigger_from_index

    @property
    def length(self) -> int | None:
        return None if self.loop else self._length

    @property
    def fps(self) -> float | None:
        """The replay rate (known once the file is open)."""
        return self._fps

    # -- driver hooks ----------------------------------------------------------------------
    def open_device(self) -> None:
        if self._is_sequence:
            if self._start_index is None:
                self._start_index = self._find_first_index()
            elif not os.path.exists(self._sequence_path(self._start_index)):
                raise ConfigError(f"image sequence starts with "
                                  f"{self._sequence_path(self._start_index)}, which does not "
                                  f"exist", file=self.path, hint="check start= in the URI")
            self._length = self._last_index() - self._start_index + 1
        else:
            if not os.path.isfile(self.path):
                raise ConfigError("video file does not exist", file=self.path)
            self._capture = cv2.VideoCapture(self.path, cv2.CAP_FFMPEG)
            if not self._capture.isOpened():
                raise ConfigError("OpenCV's FFmpeg backend cannot open this video", file=self.path,
                                  hint="check it plays with ffprobe; convert with ffmpeg")
            if self._fps is None:
                file_fps = float(self._capture.get(cv2.CAP_PROP_FPS) or 0.0)
                self._fps = file_fps if 0 < file_fps < 1000 else None
            self._length = self._video_length()
        if self._fps is None:
            self._fps = DEFAULT_FPS
        self._pacer = Pacer(self._fps if self.config.pace else None, self.config.epoch_ns)

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        assert self._pacer is not None and self._fps is not None
        image = self._next_image()
        if image is None and self.loop and self._file_index > 0:
            self._rewind()
            image = self._next_image()
        if image is None:
            raise SourceEnded(f"{self.path}: end of file after {self._index} frames")
        # the frame's place in the take (file position across loops): a skipped file
        # leaves a gap here, so the later frames keep their partners
        index = (self._index if self._length is None
                 else self._loops * self._length + self._file_index - 1)
        self._pacer.wait(index, self._stop_event)
        self._index += 1
        media_ns = int(round(index * 1e9 / self._fps))
        return image, media_ns, (index if self.trigger_from_index else None)

    def close_device(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    # -- helpers ---------------------------------------------------------------------------
    def _sequence_path(self, index: int) -> str:
        if not _PATTERN.search(self.path):
            return self.path  # a single still image
        return _PATTERN.sub(lambda m: m.group(0) % index, self.path, count=1)

    def _video_length(self) -> int | None:
        """Frames the video holds: a raw DV stream by its size (fixed-size frames; OpenCV's
        count for it is an estimate from a nominal duration), else the container's count."""
        assert self._capture is not None
        if Path(self.path).suffix.lower() == ".dv":
            from capture_client.sources.dv1394 import dv_frame_bytes
            with open(self.path, "rb") as fh:
                frame_bytes = dv_frame_bytes(fh.read(80))
            return os.path.getsize(self.path) // frame_bytes if frame_bytes else None
        count = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        return count if count > 0 else None

    def _last_index(self) -> int:
        """The highest index of the sequence's files in its folder (the start index for a
        single still image)."""
        assert self._start_index is not None
        if not _PATTERN.search(self.path):
            return self._start_index
        folder, name = os.path.split(self.path)
        head, tail = _PATTERN.split(name, maxsplit=1)
        numbered = re.compile(re.escape(head) + r"(\d+)" + re.escape(tail) + "$")
        found = [int(m.group(1)) for f in os.listdir(folder or ".")
                 if (m := numbered.match(f)) is not None]
        return max([self._start_index, *found])

    def _find_first_index(self) -> int:
        for index in (0, 1):
            if os.path.exists(self._sequence_path(index)):
                return index
        raise ConfigError(f"no image of the sequence exists (looked for "
                          f"{self._sequence_path(0)} and {self._sequence_path(1)})",
                          file=self.path, hint="pass start=N in the URI if numbering starts later")

    def _next_image(self) -> NDArray[np.uint8] | None:
        """The next frame of the file, skipping (and counting) the ones that cannot be read;
        None at the end."""
        if self._capture is not None:
            ok, image = self._capture.read()
            if not ok:
                if self._length is not None and self._file_index < self._length:
                    self.skip_unreadable(f"{self.path} ends after {self._file_index} of the "
                                         f"{self._length} frames it announces",
                                         self._length - self._file_index)
                    self._file_index = self._length
                return None
            self._file_index += 1
            return np.ascontiguousarray(image)
        assert self._start_index is not None and self._length is not None
        while self._file_index < self._length:
            path = self._sequence_path(self._start_index + self._file_index)
            self._file_index += 1
            if not os.path.exists(path):
                self.skip_unreadable(f"{path} is missing")
                continue
            image = cv2.imread(path, cv2.IMREAD_COLOR)
            if image is None:
                self.skip_unreadable(f"{path} cannot be decoded (corrupt or not an image)")
                continue
            return np.ascontiguousarray(image)
        return None

    def _rewind(self) -> None:
        self._loops += 1
        self._file_index = 0
        if self._capture is not None:
            self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
