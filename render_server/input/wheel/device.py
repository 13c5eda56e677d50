"""The wheel on USB: :class:`HidWheel` opens it through pyusb and reads its HID reports.

The operator's wheel orbits the virtual camera, the pedals zoom, the buttons reset and change
elevation. We read the wheel's own reports instead of going through the kernel joystick layer
so one code path works on any Linux render PC with only libusb and a udev rule
(deploy/udev/99-relief-wheel.rules): the kernel HID driver is detached from the interface for
the lifetime of :class:`HidWheel` and re-attached on close. Each report is decoded by a
``WheelProfile`` (``render_server.input.wheel.hid``: bit fields for steering, pedals, hat and
buttons) into a ``WheelReading``, and :class:`HidWheel` turns readings into
:class:`ControlState` s with edge-triggered actions. USB failures become DeviceErrors that
say what to do (udev rule and group, the program holding the wheel, the cable).
"""

from __future__ import annotations

import errno
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import usb.core
import usb.util

from common.errors import DeviceError
from render_server.input.base import Action, ControlState, InputSource, apply_deadzone
from render_server.input.wheel.config import WheelConfig
from render_server.input.wheel.hid import WheelProfile, WheelReading, decode_report
from render_server.input.wheel.profiles import LOGITECH_VENDOR_ID

# the package's logger: log lines keep the name they had before wheel.py became a package
log = logging.getLogger(__package__)

UDEV_RULE = "deploy/udev/99-relief-wheel.rules"
UDEV_GROUP = "plugdev"


def _usb_error(exc: usb.core.USBError, doing: str, label: str) -> DeviceError:
    code = getattr(exc, "errno", None)
    if code in (errno.EACCES, errno.EPERM):
        return DeviceError(
            f"permission denied {doing} {label}: install {UDEV_RULE} into /etc/udev/rules.d/, "
            f"run `sudo udevadm control --reload && sudo udevadm trigger`, add yourself to "
            f"group '{UDEV_GROUP}' (`sudo usermod -aG {UDEV_GROUP} $USER`, then log in again) "
            f"and replug the wheel")
    if code == errno.EBUSY:
        return DeviceError(f"{label} is busy while {doing}: another program (a game, "
                           f"oversteer, jstest) holds it; close it and retry")
    if code in (errno.ENODEV, errno.ENOENT):
        return DeviceError(f"{label} disappeared while {doing}: check the USB cable and "
                           f"power, then restart the server")
    return DeviceError(f"USB error while {doing} {label}: {exc}")


@dataclass
class _Shared:
    """What the reader thread hands to poll(), guarded by ``lock``."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    reading: WheelReading | None = None
    active: frozenset[Action] = frozenset()
    events: set[Action] = field(default_factory=set)
    reports: int = 0
    rejected: int = 0
    error: DeviceError | None = None


class HidWheel(InputSource):
    """A USB wheel read through pyusb. ``backend`` is passed to ``usb.core.find`` (tests give
    a fake one). With ``threaded`` (default) a reader thread blocks on the interrupt endpoint
    and ``poll`` only takes a snapshot; without it, ``poll`` drains pending reports itself.

    Raises DeviceError when no matching wheel is on the bus (naming the ids it looked for),
    when permissions are missing (naming the udev rule and group), or when it is busy.
    """

    name = "wheel"

    def __init__(self, config: WheelConfig | None = None, *, backend: Any = None,
                 threaded: bool = True) -> None:
        self.config = config or WheelConfig()
        self._shared = _Shared()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._detached = False
        self._claimed = False
        self._closed = False
        self.device, self.profile = self._find(backend)
        self.label = (f"{self.profile.title} ({self.profile.usb_id}, bus {self.device.bus} "
                      f"address {self.device.address})")
        self._bindings = tuple((a, frozenset(names)) for a, names in self.profile.actions)
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        if threaded:
            self._thread = threading.Thread(target=self._reader, name="relief-wheel",
                                            daemon=True)
            self._thread.start()

    # -- setup

    def _find(self, backend: Any) -> tuple[Any, WheelProfile]:
        candidates = self.config.candidates()
        for p in candidates:
            try:
                dev = usb.core.find(idVendor=p.vendor_id, idProduct=p.product_id,
                                    backend=backend)
            except usb.core.NoBackendError:
                raise DeviceError("pyusb found no libusb backend: install libusb-1.0 "
                                  "(`sudo apt install libusb-1.0-0`)") from None
            if dev is not None:
                return dev, p
        looked = ", ".join(f"{p.title} {p.usb_id}" for p in candidates)
        hint = ""
        if self.config.profile not in ("auto", "df", "generic") and usb.core.find(
                idVendor=LOGITECH_VENDOR_ID, idProduct=0xC294, backend=backend) is not None:
            hint = ("; a Logitech wheel in compatibility mode (046d:c294) is present: load "
                    "the hid-logitech kernel module to switch it to native mode, or set "
                    "input.wheel.profile = 'df'")
        raise DeviceError(f"no steering wheel found on USB (looked for {looked}): plug it "
                          f"in, check `lsusb -d {candidates[0].vendor_id:04x}:`, or set "
                          f"input.wheel.profile / vendor_id / product_id in the scene{hint}")

    def _open(self) -> None:
        dev, iface = self.device, self.config.interface
        try:
            if self.config.detach_kernel_driver and dev.is_kernel_driver_active(iface):
                dev.detach_kernel_driver(iface)
                self._detached = True
        except NotImplementedError:
            pass  # backends without kernel drivers (macOS, Windows) need no detach
        except usb.core.USBError as exc:
            raise _usb_error(exc, "detaching the kernel HID driver from", self.label) from None
        try:
            usb.util.claim_interface(dev, iface)
            self._claimed = True
            cfg = dev.get_active_configuration()
            intf = cfg[(iface, 0)]
        except usb.core.USBError as exc:
            raise _usb_error(exc, "claiming interface of", self.label) from None
        except (KeyError, IndexError):
            raise DeviceError(f"{self.label} has no interface {iface}; set "
                              f"input.wheel.interface") from None
        ep = usb.util.find_descriptor(
            intf, custom_match=lambda e:
            usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_IN
            and usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_INTR)
        if ep is None:
            raise DeviceError(f"{self.label} interface {iface} has no interrupt IN endpoint; "
                              f"is this the HID interface?")
        self._endpoint = ep.bEndpointAddress
        self._packet = max(int(ep.wMaxPacketSize), self.profile.report_length)

    # -- reading

    def feed(self, report: bytes) -> WheelReading | None:
        """Decode one raw report and fold it into the state; malformed reports are counted
        in ``rejected`` and skipped."""
        try:
            reading = decode_report(self.profile, bytes(report))
        except DeviceError:
            with self._shared.lock:
                self._shared.rejected += 1
            return None
        active = frozenset(a for a, names in self._bindings if names & reading.buttons)
        with self._shared.lock:
            sh = self._shared
            sh.events |= active - sh.active
            sh.active = active
            sh.reading = reading
            sh.reports += 1
        return reading

    def read_pending(self, max_reports: int = 64, timeout_ms: int = 1) -> int:
        """Read reports until none arrives within ``timeout_ms``; returns how many were read."""
        n = 0
        while n < max_reports:
            data = self._read(timeout_ms)
            if data is None:
                break
            self.feed(data)
            n += 1
        return n

    def _read(self, timeout_ms: int) -> bytes | None:
        try:
            return bytes(self.device.read(self._endpoint, self._packet, timeout_ms))
        except usb.core.USBTimeoutError:
            return None
        except usb.core.USBError as exc:
            if getattr(exc, "errno", None) == errno.ETIMEDOUT:
                return None
            raise _usb_error(exc, "reading", self.label) from None

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._read(self.config.read_timeout_ms)
            except DeviceError as exc:
                with self._shared.lock:
                    self._shared.error = exc
                return
            except Exception as exc:  # a bug must surface in poll(), not vanish with the thread
                log.exception("wheel reader for %s failed", self.label)
                with self._shared.lock:
                    self._shared.error = DeviceError(f"reading {self.label} failed: {exc!r}")
                return
            if data is not None:
                self.feed(data)

    @property
    def reports(self) -> int:
        return self._shared.reports

    @property
    def rejected(self) -> int:
        return self._shared.rejected

    def reading(self) -> WheelReading | None:
        """The latest decoded report (None before the first)."""
        with self._shared.lock:
            return self._shared.reading

    def poll(self) -> ControlState:
        if self._closed:
            raise DeviceError(f"{self.label} is closed")
        if self._thread is None:
            self.read_pending()
        with self._shared.lock:
            sh = self._shared
            if sh.error is not None:
                raise sh.error
            reading, events = sh.reading, frozenset(sh.events)
            sh.events.clear()
        now = time.monotonic_ns()
        if reading is None:
            return ControlState(events=events, timestamp_ns=now)
        cfg = self.config
        steer = apply_deadzone(reading.steering, cfg.steering_deadzone) * cfg.steering_gain
        return ControlState(
            steering=steer,
            throttle=max(0.0, apply_deadzone(reading.throttle, cfg.pedal_deadzone)),
            brake=max(0.0, apply_deadzone(reading.brake, cfg.pedal_deadzone)),
            events=events, timestamp_ns=now)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        dev = getattr(self, "device", None)
        if dev is None:
            return
        iface = self.config.interface
        try:
            if self._claimed:
                usb.util.release_interface(dev, iface)
            if self._detached:
                # give the wheel back to the kernel so it works for other programs again
                dev.attach_kernel_driver(iface)
        except (usb.core.USBError, NotImplementedError):
            pass  # unplugged or not supported: nothing left to give back
        finally:
            usb.util.dispose_resources(dev)
