"""A fake pyusb backend (usb.backend.IBackend) that enumerates wheels with real descriptors.

The descriptors are raw USB descriptor bytes (device 18 bytes; configuration 9 + interface 9
+ HID 9 + two interrupt endpoints 7 each), parsed with the field layout of the USB 2.0 spec
chapter 9.6, so pyusb's own Device/Configuration/Interface/Endpoint objects are built from
them exactly as from libusb. Vendor/product ids are the real ones (046d:c24f G29,
046d:c29b G27); bcdDevice follows the model revisions the lgff_wheel_adapter uses to tell the
models apart (G29 0x135x, G27 0x123x); packet sizes and intervals are representative.
Reports are queued bytes handed out by ``intr_read``; an empty queue waits ``timeout`` ms and
raises USBTimeoutError as libusb does.
"""

from __future__ import annotations

import array
import errno
import queue
import struct
from dataclasses import dataclass, field
from types import SimpleNamespace

import pytest
import usb.backend
import usb.core


def _device_bytes(vid: int, pid: int, bcd_device: int) -> bytes:
    # bLength, bDescriptorType=DEVICE, bcdUSB 2.00, class/sub/proto 0 (per interface),
    # bMaxPacketSize0 8 (full-speed wheels), ids, bcdDevice, iManufacturer 1, iProduct 2,
    # iSerial 0, one configuration
    return struct.pack("<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0, 0, 0, 8, vid, pid, bcd_device,
                       1, 2, 0, 1)


def _config_bytes(report_desc_len: int, in_packet: int, interval: int) -> bytes:
    intf = struct.pack("<BBBBBBBBB", 9, 4, 0, 0, 2, 3, 0, 0, 0)  # HID, no boot protocol
    hid = struct.pack("<BBHBBBH", 9, 0x21, 0x0111, 0x21, 1, 0x22, report_desc_len)
    ep_in = struct.pack("<BBBBHB", 7, 5, 0x81, 0x03, in_packet, interval)   # interrupt IN
    ep_out = struct.pack("<BBBBHB", 7, 5, 0x01, 0x03, 16, interval)         # interrupt OUT
    body = intf + hid + ep_in + ep_out
    # bmAttributes 0x80 bus-powered-capable, bMaxPower 500 mA (250 x 2 mA)
    cfg = struct.pack("<BBHBBBBB", 9, 2, 9 + len(body), 1, 1, 0, 0x80, 250)
    return cfg + body


def _parse(fields: str, fmt: str, data: bytes) -> SimpleNamespace:
    values = struct.unpack(fmt, data[:struct.calcsize(fmt)])
    return SimpleNamespace(**dict(zip(fields.split(), values, strict=True)))


@dataclass
class FakeWheel:
    """One enumerated device: its descriptor bytes, kernel-driver state and report queue."""

    vid: int
    pid: int
    bcd_device: int
    in_packet: int = 16
    interval: int = 2
    bus: int = 1
    address: int = 7
    kernel_driver: bool = True
    deny_detach: bool = False
    busy: bool = False
    reports: queue.Queue = field(default_factory=queue.Queue)
    calls: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.device_bytes = _device_bytes(self.vid, self.pid, self.bcd_device)
        self.config_bytes = _config_bytes(137, self.in_packet, self.interval)

    def push(self, report: bytes) -> None:
        self.reports.put(bytes(report))


class FakeUsbBackend(usb.backend.IBackend):
    """Just enough of libusb for usb.core.find, claim_interface and interrupt reads."""

    def __init__(self, devices: list[FakeWheel]) -> None:
        self.devices = devices

    def enumerate_devices(self):  # noqa: ANN201 - pyusb's interface
        yield from self.devices

    def get_device_descriptor(self, dev: FakeWheel) -> SimpleNamespace:
        d = _parse("bLength bDescriptorType bcdUSB bDeviceClass bDeviceSubClass "
                   "bDeviceProtocol bMaxPacketSize0 idVendor idProduct bcdDevice "
                   "iManufacturer iProduct iSerialNumber bNumConfigurations",
                   "<BBHBBBBHHHBBBB", dev.device_bytes)
        d.bus, d.address, d.port_number, d.port_numbers, d.speed = \
            dev.bus, dev.address, 1, (1,), 2
        return d

    def get_configuration_descriptor(self, dev: FakeWheel, config: int) -> SimpleNamespace:
        c = _parse("bLength bDescriptorType wTotalLength bNumInterfaces bConfigurationValue "
                   "iConfiguration bmAttributes bMaxPower", "<BBHBBBBB", dev.config_bytes)
        c.extra_descriptors = b""
        return c

    def get_interface_descriptor(self, dev: FakeWheel, intf: int, alt: int,
                                 config: int) -> SimpleNamespace:
        if intf != 0 or alt != 0:
            raise IndexError("no such interface")
        i = _parse("bLength bDescriptorType bInterfaceNumber bAlternateSetting bNumEndpoints "
                   "bInterfaceClass bInterfaceSubClass bInterfaceProtocol iInterface",
                   "<BBBBBBBBB", dev.config_bytes[9:18])
        i.extra_descriptors = list(dev.config_bytes[18:27])  # the HID class descriptor
        return i

    def get_endpoint_descriptor(self, dev: FakeWheel, ep: int, intf: int, alt: int,
                                config: int) -> SimpleNamespace:
        off = 27 + 7 * ep
        e = _parse("bLength bDescriptorType bEndpointAddress bmAttributes wMaxPacketSize "
                   "bInterval", "<BBBBHB", dev.config_bytes[off:off + 7])
        e.bRefresh, e.bSynchAddress, e.extra_descriptors = 0, 0, b""
        return e

    def open_device(self, dev: FakeWheel) -> FakeWheel:
        dev.calls.append("open")
        return dev

    def close_device(self, handle: FakeWheel) -> None:
        handle.calls.append("close")

    def set_configuration(self, handle: FakeWheel, value: int) -> None:
        handle.calls.append(("set_configuration", value))

    def get_configuration(self, handle: FakeWheel) -> int:
        return 1

    def claim_interface(self, handle: FakeWheel, intf: int) -> None:
        if handle.kernel_driver or handle.busy:
            raise usb.core.USBError("Resource busy", error_code=-6, errno=errno.EBUSY)
        handle.calls.append(("claim", intf))

    def release_interface(self, handle: FakeWheel, intf: int) -> None:
        handle.calls.append(("release", intf))

    def intr_read(self, handle: FakeWheel, ep: int, intf: int, buff, timeout: int) -> int:
        assert ep == 0x81, f"read from endpoint {ep:#x}"
        try:
            data = handle.reports.get(timeout=max(timeout, 1) / 1000.0)
        except queue.Empty:
            raise usb.core.USBTimeoutError("Operation timed out", error_code=-7,
                                           errno=errno.ETIMEDOUT) from None
        n = min(len(data), len(buff))
        buff[:n] = array.array("B", data[:n])
        return n

    def is_kernel_driver_active(self, handle: FakeWheel, intf: int) -> bool:
        return handle.kernel_driver

    def detach_kernel_driver(self, handle: FakeWheel, intf: int) -> None:
        if handle.deny_detach:
            raise usb.core.USBError("Access denied (insufficient permissions)", error_code=-3,
                                    errno=errno.EACCES)
        handle.kernel_driver = False
        handle.calls.append(("detach", intf))

    def attach_kernel_driver(self, handle: FakeWheel, intf: int) -> None:
        handle.kernel_driver = True
        handle.calls.append(("attach", intf))


@pytest.fixture
def g29() -> FakeWheel:
    return FakeWheel(0x046D, 0xC24F, 0x1350, in_packet=64, interval=1)


@pytest.fixture
def g27() -> FakeWheel:
    return FakeWheel(0x046D, 0xC29B, 0x1230, in_packet=16, interval=2)


@pytest.fixture
def make_backend():  # noqa: ANN201
    """Factory: ``make_backend(*fake_wheels)`` -> a FakeUsbBackend enumerating them."""
    return lambda *devices: FakeUsbBackend(list(devices))


@pytest.fixture
def fake_wheel_cls() -> type[FakeWheel]:
    return FakeWheel
