"""``v4l2:///dev/videoN`` sources: USB / capture-card cameras through OpenCV's V4L2 backend.

Query parameters: ``width``, ``height``, ``fps`` (requested mode; the scene's values are
the default), ``fourcc`` (e.g. MJPG, YUYV), ``exposure`` (V4L2 ``exposure_time_absolute``
units of 100 us; without it the current exposure is kept), ``buffers`` (driver buffer count).
Auto exposure is always switched off so both cameras of a pair keep the same exposure and
the matte's background color does not drift. Timestamps are the V4L2 buffer timestamps
(CLOCK_MONOTONIC, read through CAP_PROP_POS_MSEC) where the driver gives them, else the
time the frame reached us.
"""

from __future__ import annotations

import logging
import os
from dataclasses import replace

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.sources.base import SourceConfig, SourceUri, ThreadedFrameSource
from common.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)

#: V4L2_EXPOSURE_MANUAL as OpenCV's V4L2 backend passes CAP_PROP_AUTO_EXPOSURE through
V4L2_EXPOSURE_MANUAL = 1
UDEV_RULE = "deploy/udev/99-relief-cameras.rules"


def _device_help(device: str) -> str:
    return (f"list cameras with `v4l2-ctl --list-devices`; the user needs read/write access to "
            f"{device} (add it to the 'video' group: `sudo usermod -aG video $USER`, or install "
            f"{UDEV_RULE} into /etc/udev/rules.d/)")


def check_device(device: str) -> None:
    """Raise DeviceError if ``device`` is missing or not accessible (before OpenCV tries)."""
    if not os.path.exists(device):
        raise DeviceError(f"V4L2 device {device} does not exist; {_device_help(device)}")
    if not os.access(device, os.R_OK | os.W_OK):
        raise DeviceError(f"no permission to open V4L2 device {device}; {_device_help(device)}")


def buffer_timestamp_ns(pos_msec: float) -> int | None:
    """CAP_PROP_POS_MSEC of OpenCV's V4L2 backend (buffer timestamp in ms) -> ns, or None.

    The backend reports 0 (or -1) when the driver gives no timestamp.
    """
    if not np.isfinite(pos_msec) or pos_msec <= 0:
        return None
    return int(round(pos_msec * 1e6))


class V4l2Source(ThreadedFrameSource):
    """One V4L2 camera; the mode is set and checked when the source starts."""

    def __init__(self, device: str, config: SourceConfig, *, fourcc: str | None = None,
                 exposure: float | None = None, buffers: int | None = None) -> None:
        super().__init__(config)
        if fourcc is not None and len(fourcc) != 4:
            raise ConfigError(f"fourcc must be 4 characters (e.g. MJPG), got '{fourcc}'",
                              key="source")
        self.device = device
        self.fourcc = fourcc
        self.exposure = exposure
        self.buffers = buffers
        self._capture: cv2.VideoCapture | None = None

    @classmethod
    def from_uri(cls, uri: SourceUri, config: SourceConfig) -> V4l2Source:
        uri.check_params({"width", "height", "fps", "fourcc", "exposure", "buffers"})
        device = uri.location or "/dev/video0"
        config = replace(config, width=uri.get_int("width", config.width),
                         height=uri.get_int("height", config.height),
                         fps=uri.get_float("fps", config.fps))
        return cls(device, config, fourcc=uri.params.get("fourcc"),
                   exposure=uri.get_float("exposure"), buffers=uri.get_int("buffers"))

    def open_device(self) -> None:
        check_device(self.device)
        cap = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"OpenCV's V4L2 backend cannot open {self.device} (not a video "
                              f"capture device, or busy in another program); "
                              f"{_device_help(self.device)}")
        self._capture = cap
        cfg = self.config
        if self.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self.fourcc))
        if cfg.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
        if cfg.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        if cfg.fps:
            cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        if self.buffers:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, self.buffers)
        self._lock_exposure(cap)
        got_w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        got_h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (cfg.width and got_w != cfg.width) or (cfg.height and got_h != cfg.height):
            raise DeviceError(f"{self.device} does not support {cfg.width}x{cfg.height} "
                              f"(it gave {got_w}x{got_h}); list its modes with "
                              f"`v4l2-ctl -d {self.device} --list-formats-ext`")
        got_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if cfg.fps and got_fps and abs(got_fps - cfg.fps) > 0.01 * cfg.fps:
            log.warning("%s: asked for %.3g fps, the driver runs at %.3g fps",
                        self.device, cfg.fps, got_fps)

    def _lock_exposure(self, cap: cv2.VideoCapture) -> None:
        current = cap.get(cv2.CAP_PROP_EXPOSURE)
        if not cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL):
            log.warning("%s: cannot switch auto exposure off (the driver refused); "
                        "exposure may drift", self.device)
        value = self.exposure if self.exposure is not None else current
        if value and value > 0 and not cap.set(cv2.CAP_PROP_EXPOSURE, value):
            log.warning("%s: cannot set exposure %s", self.device, value)

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        assert self._capture is not None
        ok, image = self._capture.read()
        if not ok or image is None:
            raise DeviceError(f"{self.device} stopped delivering frames (unplugged, or the "
                              f"USB bus is out of bandwidth: try fourcc=MJPG or a lower mode)")
        stamp = buffer_timestamp_ns(float(self._capture.get(cv2.CAP_PROP_POS_MSEC)))
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return np.ascontiguousarray(image), stamp, None

    def close_device(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
