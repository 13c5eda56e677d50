"""``iidc://GUID`` sources: IEEE-1394 IIDC (DCAM) machine-vision cameras through libdc1394.

The pip OpenCV wheels have no FireWire support, so this binds libdc1394 2.x with ctypes:
enumerate the bus, pick the camera by GUID (hex, as ``dc1394_camera_enumerate`` reports
it; no GUID = the first camera), set ISO speed, video mode and frame rate, optionally the
external (hardware) trigger, then dequeue / enqueue DMA ring buffers on the reader thread.
Query parameters: ``mode`` (e.g. 640x480_MONO8, 640x480_YUV422, 1024x768_RGB8), ``fps``
(an IIDC rate: 1.875 ... 240), ``trigger`` (hardware | free), ``trigger_source`` (0-3),
``buffers`` (DMA ring size), ``iso`` (100 | 200 | 400 | 800).
In hardware-trigger mode every frame is one trigger pulse, so the trigger id is the count
of pulses since start: frames the DMA ring lost are detected from the ring timestamps (a
gap of k periods advances the counter by k) so both cameras of a pair keep counting alike.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from capture_client.sources.base import SourceConfig, SourceUri, ThreadedFrameSource
from common.clock import wall_to_mono_ns
from common.errors import ConfigError, DeviceError

LIB_HELP = ("install libdc1394: `sudo apt install libdc1394-25` (Debian 12 name; "
            "`apt-cache search libdc1394` shows the current one)")
PERMISSION_HELP = ("the user needs read/write access to /dev/fw* (the 'video' group, or "
                   "deploy/udev/99-relief-cameras.rules in /etc/udev/rules.d/)")

# libdc1394 2.x enums (dc1394/types.h, video.h, control.h, capture.h)
DC1394_SUCCESS = 0
DC1394_OFF, DC1394_ON = 0, 1
DC1394_CAPTURE_POLICY_WAIT = 672
DC1394_CAPTURE_FLAGS_DEFAULT = 0x04
DC1394_OPERATION_MODE_LEGACY = 480
DC1394_TRIGGER_MODE_0 = 384
DC1394_TRIGGER_SOURCE_0 = 576
ISO_SPEEDS = {100: 0, 200: 1, 400: 2, 800: 3}
FRAMERATES = {1.875: 32, 3.75: 33, 7.5: 34, 15.0: 35, 30.0: 36, 60.0: 37, 120.0: 38,
              240.0: 39}


@dataclass(frozen=True)
class IidcMode:
    """A fixed IIDC video mode: libdc1394 enum, size and how to turn its bytes into BGR."""

    value: int
    width: int
    height: int
    coding: str  # MONO8 | YUV422 | RGB8


VIDEO_MODES: dict[str, IidcMode] = {
    "320x240_YUV422": IidcMode(65, 320, 240, "YUV422"),
    "640x480_YUV422": IidcMode(67, 640, 480, "YUV422"),
    "640x480_RGB8": IidcMode(68, 640, 480, "RGB8"),
    "640x480_MONO8": IidcMode(69, 640, 480, "MONO8"),
    "800x600_YUV422": IidcMode(71, 800, 600, "YUV422"),
    "800x600_RGB8": IidcMode(72, 800, 600, "RGB8"),
    "800x600_MONO8": IidcMode(73, 800, 600, "MONO8"),
    "1024x768_YUV422": IidcMode(74, 1024, 768, "YUV422"),
    "1024x768_RGB8": IidcMode(75, 1024, 768, "RGB8"),
    "1024x768_MONO8": IidcMode(76, 1024, 768, "MONO8"),
    "1280x960_YUV422": IidcMode(79, 1280, 960, "YUV422"),
    "1280x960_RGB8": IidcMode(80, 1280, 960, "RGB8"),
    "1280x960_MONO8": IidcMode(81, 1280, 960, "MONO8"),
}


class _CameraId(ctypes.Structure):
    _fields_ = [("unit", ctypes.c_uint16), ("guid", ctypes.c_uint64)]


class _CameraList(ctypes.Structure):
    _fields_ = [("num", ctypes.c_uint32), ("ids", ctypes.POINTER(_CameraId))]


class _VideoFrame(ctypes.Structure):
    """dc1394video_frame_t of libdc1394 2.x (dc1394/video.h), field for field."""

    _fields_ = [
        ("image", ctypes.POINTER(ctypes.c_ubyte)),
        ("size", ctypes.c_uint32 * 2),
        ("position", ctypes.c_uint32 * 2),
        ("color_coding", ctypes.c_int),
        ("color_filter", ctypes.c_int),
        ("yuv_byte_order", ctypes.c_uint32),
        ("data_depth", ctypes.c_uint32),
        ("stride", ctypes.c_uint32),
        ("video_mode", ctypes.c_int),
        ("total_bytes", ctypes.c_uint64),
        ("image_bytes", ctypes.c_uint32),
        ("padding_bytes", ctypes.c_uint32),
        ("packet_size", ctypes.c_uint32),
        ("packets_per_frame", ctypes.c_uint32),
        ("timestamp", ctypes.c_uint64),
        ("frames_behind", ctypes.c_uint32),
        ("camera", ctypes.c_void_p),
        ("id", ctypes.c_uint32),
        ("allocated_image_bytes", ctypes.c_uint64),
        ("little_endian", ctypes.c_int),
        ("data_in_padding", ctypes.c_int),
    ]


def load_libdc1394(find: Callable[[str], str | None] = ctypes.util.find_library
                   ) -> ctypes.CDLL:
    """The libdc1394 shared library with the signatures used here; DeviceError if absent."""
    name = find("dc1394")
    if name is None:
        raise DeviceError(f"libdc1394 is not installed (IIDC FireWire cameras need it); "
                          f"{LIB_HELP}")
    try:
        lib = ctypes.CDLL(name)
    except OSError as exc:
        raise DeviceError(f"cannot load libdc1394 ({name}: {exc}); {LIB_HELP}") from None
    vp = ctypes.c_void_p
    lib.dc1394_new.restype = vp
    lib.dc1394_free.argtypes = [vp]
    lib.dc1394_camera_enumerate.argtypes = [vp, ctypes.POINTER(ctypes.POINTER(_CameraList))]
    lib.dc1394_camera_free_list.argtypes = [ctypes.POINTER(_CameraList)]
    lib.dc1394_camera_new.restype = vp
    lib.dc1394_camera_new.argtypes = [vp, ctypes.c_uint64]
    lib.dc1394_camera_free.argtypes = [vp]
    lib.dc1394_error_get_string.restype = ctypes.c_char_p
    lib.dc1394_error_get_string.argtypes = [ctypes.c_int]
    for fn in ("dc1394_video_set_iso_speed", "dc1394_video_set_mode",
               "dc1394_video_set_framerate", "dc1394_video_set_operation_mode",
               "dc1394_video_set_transmission", "dc1394_external_trigger_set_mode",
               "dc1394_external_trigger_set_source", "dc1394_external_trigger_set_power"):
        getattr(lib, fn).argtypes = [vp, ctypes.c_int]
    lib.dc1394_capture_setup.argtypes = [vp, ctypes.c_uint32, ctypes.c_uint32]
    lib.dc1394_capture_stop.argtypes = [vp]
    lib.dc1394_capture_dequeue.argtypes = [vp, ctypes.c_int,
                                           ctypes.POINTER(ctypes.POINTER(_VideoFrame))]
    lib.dc1394_capture_enqueue.argtypes = [vp, ctypes.POINTER(_VideoFrame)]
    return lib


def enumerate_guids(lib: ctypes.CDLL, context: int) -> list[int]:
    """GUIDs of every IIDC camera on the bus."""
    lst = ctypes.POINTER(_CameraList)()
    err = lib.dc1394_camera_enumerate(context, ctypes.byref(lst))
    if err != DC1394_SUCCESS:
        raise DeviceError(f"cannot enumerate IIDC cameras: "
                          f"{lib.dc1394_error_get_string(err).decode()}; {PERMISSION_HELP}")
    if not lst:
        return []
    try:
        return [int(lst.contents.ids[i].guid) for i in range(lst.contents.num)]
    finally:
        lib.dc1394_camera_free_list(lst)


def parse_guid(text: str) -> int:
    try:
        return int(text.removeprefix("0x"), 16)
    except ValueError:
        raise ConfigError(f"IIDC GUID must be hexadecimal (e.g. iidc://00b09d0100a1b2c3), "
                          f"got '{text}'", key="source") from None


def trigger_counter_step(delta_us: int, period_us: float) -> int:
    """How many trigger pulses a ring-timestamp gap spans (>= 1; 2 = one frame lost)."""
    if period_us <= 0:
        return 1
    return max(1, int(round(delta_us / period_us)))


def to_bgr(data: NDArray[np.uint8], mode: IidcMode) -> NDArray[np.uint8]:
    """Raw IIDC frame bytes of ``mode`` -> BGR uint8 (H, W, 3)."""
    h, w = mode.height, mode.width
    if mode.coding == "MONO8":
        return cv2.cvtColor(data[: h * w].reshape(h, w), cv2.COLOR_GRAY2BGR)
    if mode.coding == "RGB8":
        return cv2.cvtColor(data[: h * w * 3].reshape(h, w, 3), cv2.COLOR_RGB2BGR)
    return cv2.cvtColor(data[: h * w * 2].reshape(h, w, 2), cv2.COLOR_YUV2BGR_UYVY)


class IidcSource(ThreadedFrameSource):
    """One IIDC camera through libdc1394; hardware trigger optional."""

    def __init__(self, config: SourceConfig, *, guid: int | None = None,
                 mode: str = "640x480_MONO8", hardware_trigger: bool = False,
                 trigger_source: int = 0, buffers: int = 4, iso: int = 400) -> None:
        super().__init__(config)
        if mode not in VIDEO_MODES:
            raise ConfigError(f"unknown IIDC video mode '{mode}'", key="source",
                              hint="one of " + ", ".join(VIDEO_MODES))
        fps = config.fps or 30.0
        if fps not in FRAMERATES:
            raise ConfigError(f"IIDC cameras run at fixed rates; {fps} fps is not one",
                              key="source", hint="one of " + ", ".join(map(str, FRAMERATES)))
        if iso not in ISO_SPEEDS:
            raise ConfigError(f"iso must be one of {sorted(ISO_SPEEDS)}, got {iso}",
                              key="source")
        if not 0 <= trigger_source <= 3:
            raise ConfigError(f"trigger_source must be 0-3, got {trigger_source}",
                              key="source")
        self.guid = guid
        self.mode = VIDEO_MODES[mode]
        self.fps = fps
        self.hardware_trigger = hardware_trigger
        self.trigger_source = trigger_source
        self.buffers = buffers
        self.iso = iso
        self._lib: ctypes.CDLL | None = None
        self._context: int | None = None
        self._camera: int | None = None
        self._capturing = False
        self._last_stamp_us: int | None = None
        self._trigger_count = -1

    @classmethod
    def from_uri(cls, uri: SourceUri, config: SourceConfig) -> IidcSource:
        uri.check_params({"mode", "fps", "trigger", "trigger_source", "buffers", "iso"})
        trigger = uri.params.get("trigger", "free")
        if trigger not in ("hardware", "free"):
            raise ConfigError(f"source URI '{uri.text}': trigger must be 'hardware' or "
                              f"'free', got '{trigger}'", key="source")
        config = replace(config, fps=uri.get_float("fps", config.fps))
        return cls(config, guid=parse_guid(uri.netloc) if uri.netloc else None,
                   mode=uri.params.get("mode", "640x480_MONO8"),
                   hardware_trigger=trigger == "hardware",
                   trigger_source=uri.get_int("trigger_source", 0) or 0,
                   buffers=uri.get_int("buffers", 4) or 4, iso=uri.get_int("iso", 400) or 400)

    # -- driver hooks ----------------------------------------------------------------------
    def open_device(self) -> None:
        lib = self._lib = load_libdc1394()
        context = lib.dc1394_new()
        if not context:
            raise DeviceError(f"libdc1394 cannot open the FireWire stack; {PERMISSION_HELP}")
        self._context = context
        guids = enumerate_guids(lib, context)
        guid = self.guid if self.guid is not None else (guids[0] if guids else None)
        if guid is None or guid not in guids:
            found = ", ".join(f"{g:016x}" for g in guids) or "none"
            wanted = f"{self.guid:016x}" if self.guid is not None else "any"
            raise DeviceError(f"no IIDC camera with GUID {wanted} on the FireWire bus "
                              f"(found: {found}); check cabling and power; {PERMISSION_HELP}")
        camera = lib.dc1394_camera_new(context, guid)
        if not camera:
            raise DeviceError(f"cannot open IIDC camera {guid:016x}; {PERMISSION_HELP}")
        self._camera = camera
        self._check(lib.dc1394_video_set_operation_mode(camera, DC1394_OPERATION_MODE_LEGACY),
                    "set the operation mode")
        self._check(lib.dc1394_video_set_iso_speed(camera, ISO_SPEEDS[self.iso]),
                    f"set ISO speed {self.iso}")
        self._check(lib.dc1394_video_set_mode(camera, self.mode.value),
                    f"set video mode {self.mode.width}x{self.mode.height} {self.mode.coding}")
        self._check(lib.dc1394_video_set_framerate(camera, FRAMERATES[self.fps]),
                    f"set {self.fps} fps")
        if self.hardware_trigger:
            self._check(lib.dc1394_external_trigger_set_mode(camera, DC1394_TRIGGER_MODE_0),
                        "set external trigger mode 0")
            self._check(lib.dc1394_external_trigger_set_source(
                camera, DC1394_TRIGGER_SOURCE_0 + self.trigger_source),
                f"set trigger source {self.trigger_source}")
        self._check(lib.dc1394_external_trigger_set_power(
            camera, DC1394_ON if self.hardware_trigger else DC1394_OFF), "switch the trigger")
        self._check(lib.dc1394_capture_setup(camera, self.buffers, DC1394_CAPTURE_FLAGS_DEFAULT),
                    "set up DMA capture (is the ISO bandwidth used by another camera?)")
        self._capturing = True
        self._check(lib.dc1394_video_set_transmission(camera, DC1394_ON), "start transmission")

    def _check(self, err: int, what: str) -> None:
        if err != DC1394_SUCCESS:
            assert self._lib is not None
            text = self._lib.dc1394_error_get_string(err).decode()
            raise DeviceError(f"IIDC camera {self.guid or 0:016x}: cannot {what}: {text}")

    def read_frame(self) -> tuple[NDArray[np.uint8], int | None, int | None]:
        assert self._lib is not None and self._camera is not None
        frame = ctypes.POINTER(_VideoFrame)()
        self._check(self._lib.dc1394_capture_dequeue(self._camera, DC1394_CAPTURE_POLICY_WAIT,
                                                     ctypes.byref(frame)), "dequeue a frame")
        try:
            f = frame.contents
            data = np.ctypeslib.as_array(f.image, shape=(int(f.image_bytes),)).copy()
            stamp_us = int(f.timestamp)
        finally:
            self._lib.dc1394_capture_enqueue(self._camera, frame)
        if self._last_stamp_us is None:
            self._trigger_count = 0
        else:
            self._trigger_count += trigger_counter_step(stamp_us - self._last_stamp_us,
                                                        1e6 / self.fps)
        self._last_stamp_us = stamp_us
        # ring timestamps are CLOCK_REALTIME microseconds (common.clock: offset of the moment)
        stamp_ns = wall_to_mono_ns(stamp_us * 1000) if stamp_us else None
        trigger = self._trigger_count if self.hardware_trigger else None
        return to_bgr(data, self.mode), stamp_ns, trigger

    def close_device(self) -> None:
        lib = self._lib
        if lib is None:
            return
        if self._camera is not None:
            lib.dc1394_video_set_transmission(self._camera, DC1394_OFF)
            if self._capturing:
                lib.dc1394_capture_stop(self._camera)
            lib.dc1394_camera_free(self._camera)
            self._camera = None
        if self._context is not None:
            lib.dc1394_free(self._context)
            self._context = None
