"""``dv1394://`` sources: DV camcorders on IEEE-1394 (the thesis' Sony DCR-PC4), via pipes.

The pip OpenCV wheels have no FireWire support, so the DV stream comes from ``dvgrab``
(``dv1394://`` or ``dv1394://GUID``) or, without dvgrab, from FFmpeg's iec61883 input, and
is decoded by an ``ffmpeg -f dv -i pipe:0 -f rawvideo -pix_fmt bgr24 pipe:1`` subprocess
whose output is read in exact frame-size chunks (720x576 PAL, 720x480 NTSC). A DV file
(``dv1394:///path/take.dv``) is fed through the very same decoder, so the decode path is
testable without a camcorder. Subprocesses get argument lists, never shell strings.
Query parameters: ``standard`` (pal | ntsc; files are detected from the DIF header),
``tool`` (auto | dvgrab | ffmpeg), ``deinterlace`` (0/1), ``pace`` (files: real time or
as fast as consumed), ``fps``, ``trigger=index`` (files: each frame's index in the file is
its trigger id, for the two frame-locked files of one take: they pair by that index alone).
"""

from __future__ import annotations

import glob
import logging
import os
import shutil
import subprocess
import tempfile
from dataclasses import replace
from typing import IO

import numpy as np
from numpy.typing import NDArray

from capture_client.sources.base import Pacer, SourceConfig, SourceUri, ThreadedFrameSource
from common.errors import ConfigError, DeviceError, SourceEnded

log = logging.getLogger(__name__)

#: standard -> (width, height, fps)
DV_STANDARDS: dict[str, tuple[int, int, float]] = {
    "pal": (720, 576, 25.0),
    "ntsc": (720, 480, 30000 / 1001),
}
FIREWIRE_HELP = ("the user needs read/write access to /dev/fw* (add it to the 'video' group, "
                 "or install deploy/udev/99-relief-cameras.rules into /etc/udev/rules.d/), "
                 "and the camcorder must be on and in camera/VCR mode")


def detect_standard(header: bytes) -> str | None:
    """'pal' / 'ntsc' from the first DIF block of a DV stream, None if it is not one.

    The header DIF block has section type 0 (top 3 bits of byte 0); bit 7 of byte 3 is the
    DSF flag: 1 = 625/50 (PAL), 0 = 525/60 (NTSC).
    """
    if len(header) < 80 or (header[0] >> 5) != 0:
        return None
    return "pal" if header[3] & 0x80 else "ntsc"


#: bytes of one DV frame on tape / in a raw .dv file (12 / 10 DIF sequences of 150 blocks)
DV_FRAME_BYTES: dict[str, int] = {"pal": 144_000, "ntsc": 120_000}


def dv_frame_bytes(header: bytes) -> int | None:
    """Bytes per frame of the raw DV stream whose first bytes are ``header`` (None: not DV)."""
    standard = detect_standard(header)
    return None if standard is None else DV_FRAME_BYTES[standard]


def decoder_command(ffmpeg: str, *, deinterlace: bool = False) -> list[str]:
    """The DV -> raw BGR decoder, reading DV on stdin and writing frames on stdout."""
    cmd = [ffmpeg, "-hide_banner", "-loglevel", "error", "-nostdin", "-f", "dv",
           "-i", "pipe:0"]
    if deinterlace:
        cmd += ["-vf", "yadif"]
    return cmd + ["-f", "rawvideo", "-pix_fmt", "bgr24", "pipe:1"]


def grabber_command(tool: str, path: str, guid: str | None) -> list[str]:
    """The FireWire grabber writing the raw DV stream to stdout."""
    if tool == "dvgrab":
        cmd = [path, "--format", "raw", "--noavc"]
        if guid:
            cmd += ["--guid", guid]
        return cmd + ["-"]
    return [path, "-hide_banner", "-loglevel", "error", "-nostdin", "-f", "iec61883",
            "-i", guid or "auto", "-c", "copy", "-f", "dv", "pipe:1"]


class DvFirewireSource(ThreadedFrameSource):
    """A DV camcorder on FireWire, or a DV file replayed through the same decoder."""

    def __init__(self, config: SourceConfig, *, guid: str | None = None,
                 file: str | None = None, standard: str | None = None, tool: str = "auto",
                 deinterlace: bool = False, trigger_from_index: bool = False) -> None:
        # live DV has no usable capture timestamps (arrival time it is); files have media time
        self.trust_monotonic_timestamps = file is None
        super().__init__(config, backpressure=file is not None and not config.pace)
        if standard is not None and standard not in DV_STANDARDS:
            raise ConfigError(f"DV standard must be one of {sorted(DV_STANDARDS)}, "
                              f"got '{standard}'", key="source")
        if tool not in ("auto", "dvgrab", "ffmpeg"):
            raise ConfigError(f"DV tool must be auto, dvgrab or ffmpeg, got '{tool}'",
                              key="source")
        self.guid = guid
        self.file = file
        self.standard = standard
        self.tool = tool
        self.deinterlace = deinterlace
        if trigger_from_index and file is None:
            raise ConfigError("trigger=index numbers the frames of a DV file; a live camcorder "
                              "has no frame index", key="source")
        self.trigger_from_index = trigger_from_index
        self._grabber: subprocess.Popen[bytes] | None = None
        self._decoder: subprocess.Popen[bytes] | None = None
        self._input: IO[bytes] | None = None
        self._stderr: list[IO[bytes]] = []
        self._frame_bytes = 0
        self._shape = (0, 0, 3)
        self._pacer: Pacer | None = None
        self._index = 0

    @classmethod
    def from_uri(cls, uri: SourceUri, config: SourceConfig) -> DvFirewireSource:
        uri.check_params({"standard", "tool", "deinterlace", "pace", "fps", "trigger"})
        trigger = uri.params.get("trigger", "none")
        if trigger not in ("index", "none"):
            raise ConfigError(f"source URI '{uri.text}': trigger must be 'index' or 'none', "
                              f"got '{trigger}'", key="source")
        config = replace(config, fps=uri.get_float("fps", config.fps),
                         pace=uri.get_bool("pace", config.pace))
        file = uri.path if uri.path not in ("", "/") and not uri.netloc else None
        guid = uri.netloc or None
        if uri.netloc and uri.path not in ("", "/"):
            raise ConfigError(f"source URI '{uri.text}': give a GUID (dv1394://GUID) or a "
                              f"file (dv1394:///path/take.dv), not both", key="source")
        return cls(config, guid=guid, file=file, standard=uri.params.get("standard"),
                   tool=uri.params.get("tool", "auto"),
                   deinterlace=uri.get_bool("deinterlace", False),
                   trigger_from_index=trigger == "index")

    @property
    def frame_locked(self) -> bool:
        return self.trigger_from_index

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of decoded frames (known once started)."""
        return self._shape[1], self._shape[0]

    # -- driver hooks ----------------------------------------------------------------------
    def open_device(self) -> None:
        ffmpeg = shutil.which("ffmpeg")
        if ffmpeg is None:
            raise DeviceError("ffmpeg is not installed; it decodes DV: "
                              "`sudo apt install ffmpeg` (Debian package 'ffmpeg')")
        standard = self.standard
        if self.file is not None:
            if not os.path.isfile(self.file):
                raise ConfigError("DV file does not exist", file=self.file)
            with open(self.file, "rb") as fh:
                detected = detect_standard(fh.read(80))
            if detected is None:
                raise ConfigError("not a raw DV stream (no DIF header at the start)",
                                  file=self.file, hint="make one with "
                                  "`ffmpeg -i IN -target pal-dv OUT.dv`")
            standard = standard or detected
            self._input = open(self.file, "rb")  # noqa: SIM115 - closed in close_device
        else:
            self._input = self._start_grabber(ffmpeg)
        standard = standard or "pal"
        width, height, fps = DV_STANDARDS[standard]
        self._shape = (height, width, 3)
        self._frame_bytes = width * height * 3
        err = tempfile.TemporaryFile()  # noqa: SIM115 - a file, not a pipe: cannot fill up
        self._stderr.append(err)
        self._decoder = subprocess.Popen(decoder_command(ffmpeg, deinterlace=self.deinterlace),
                                         stdin=self._input, stdout=subprocess.PIPE, stderr=err,
                                         bufsize=0)
        if self._grabber is not None and self._grabber.stdout is not None:
            self._grabber.stdout.close()  # the decoder holds it now; lets dvgrab see SIGPIPE
        self._pacer = Pacer((self.config.fps or fps)
                            if self.file is not None and self.config.pace else None,
                            self.config.epoch_ns)
        self._fps = self.config.fps or fps

    def _start_grabber(self, ffmpeg: str) -> IO[bytes]:
        if not glob.glob("/dev/fw*"):
            raise DeviceError("no FireWire device found (/dev/fw* is missing): connect the "
                              "camcorder, check the 1394 card and `lsmod | grep firewire_ohci`; "
                              + FIREWIRE_HELP)
        dvgrab = shutil.which("dvgrab")
        if self.tool == "dvgrab" and dvgrab is None:
            raise DeviceError("dvgrab is not installed: `sudo apt install dvgrab` "
                              "(Debian package 'dvgrab'), or use tool=ffmpeg")
        if self.tool == "dvgrab" or (self.tool == "auto" and dvgrab is not None):
            cmd = grabber_command("dvgrab", str(dvgrab), self.guid)
        else:
            probe = subprocess.run([ffmpeg, "-hide_banner", "-devices"], capture_output=True,
                                   text=True, timeout=10, check=False)
            if "iec61883" not in probe.stdout:
                raise DeviceError("neither dvgrab nor an ffmpeg with iec61883 input is "
                                  "installed: `sudo apt install dvgrab` (Debian package "
                                  "'dvgrab') or the Debian 'ffmpeg' package")
            cmd = grabber_command("ffmpeg", ffmpeg, self.guid)
        err = tempfile.TemporaryFile()  # noqa: SIM115
        self._stderr.append(err)
        self._grabber = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                         stderr=err, bufsize=0)
        assert self._grabber.stdout is not None
        return self._grabber.stdout

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        assert self._decoder is not None and self._decoder.stdout is not None
        data = self._read_exact(self._decoder.stdout, self._frame_bytes)
        if data is None:
            self._end_of_stream()
        image = np.frombuffer(data, dtype=np.uint8).reshape(self._shape).copy()
        index = self._index
        self._index += 1
        if self.file is None:
            return image, None, None
        assert self._pacer is not None
        self._pacer.wait(index, self._stop_event)
        return (image, int(round(index * 1e9 / self._fps)),
                index if self.trigger_from_index else None)

    @staticmethod
    def _read_exact(stream: IO[bytes], size: int) -> bytes | None:
        buf = bytearray(size)
        view = memoryview(buf)
        got = 0
        while got < size:
            n = stream.readinto(view[got:])  # type: ignore[attr-defined]
            if not n:
                return None  # EOF: a torn last frame is dropped, never returned
            got += n
        return bytes(buf)

    def _end_of_stream(self) -> None:
        assert self._decoder is not None
        code = self._decoder.wait(timeout=10)
        if self.file is not None and code == 0:
            raise SourceEnded(f"{self.file}: end of DV file after {self._index} frames")
        tail = self._stderr_tail()
        what = f"DV file {self.file}" if self.file else "the FireWire DV stream"
        raise DeviceError(f"{what} ended (decoder exit {code}): {tail or 'no message'}; "
                          + ("" if self.file else FIREWIRE_HELP))

    def _stderr_tail(self) -> str:
        lines: list[str] = []
        for err in self._stderr:
            err.seek(0)
            lines += err.read().decode(errors="replace").strip().splitlines()
        return " | ".join(lines[-3:])

    def close_device(self) -> None:
        for proc in (self._grabber, self._decoder):
            if proc is None:
                continue
            if proc.stdout is not None:
                proc.stdout.close()  # first: a process blocked writing to us gets EPIPE
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=3)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=3)
        if self._input is not None and self.file is not None:
            self._input.close()
        for err in self._stderr:
            err.close()
        self._grabber = self._decoder = self._input = None
        self._stderr = []
