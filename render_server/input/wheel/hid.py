"""HID report decoding for steering wheels: where each control sits in a report, and decode.

A wheel's raw interrupt report is bytes; a :class:`WheelProfile` says where the steering,
the pedals, the hat and the buttons sit in it (:class:`BitField`, :class:`AxisLayout`,
:class:`ButtonBit`), and :func:`decode_report` turns one report into a normalised
:class:`WheelReading`. The layouts of the known models are in
``render_server.input.wheel.profiles``; a scene can describe any other HID wheel
(``render_server.input.wheel.config``). Bit 0 is the least significant bit; multi-byte
fields are little-endian unless a layout says otherwise.

Hat values: 0 up, 1 up-right, 2 right, ... 7 up-left, 8-15 released; they appear as the
virtual buttons ``hat_up``, ``hat_down``, ``hat_left``, ``hat_right``.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.errors import DeviceError
from render_server.input.base import Action

HAT_BUTTONS = ("hat_up", "hat_right", "hat_down", "hat_left")


@dataclass(frozen=True)
class BitField:
    """An unsigned integer of ``bits`` bits inside a report, starting at bit ``bit`` (0 = least
    significant) of the integer formed by the bytes from ``byte`` on, read with ``endian``."""

    byte: int
    bit: int = 0
    bits: int = 8
    endian: str = "little"

    @property
    def end_byte(self) -> int:
        """One past the last byte the field touches."""
        return self.byte + (self.bit + self.bits + 7) // 8

    def extract(self, report: bytes) -> int:
        chunk = report[self.byte:self.end_byte]
        value = int.from_bytes(chunk, "little" if self.endian == "little" else "big")
        return (value >> self.bit) & ((1 << self.bits) - 1)


@dataclass(frozen=True)
class AxisLayout:
    """Where an axis lives and its raw range. Steering maps min/centre/max to -1/0/+1 (each
    side scaled on its own); a pedal maps min..max to 0..1, ``invert`` flips it (Logitech
    pedals read max when released)."""

    field: BitField
    min_raw: int
    max_raw: int
    centre_raw: float | None = None
    invert: bool = False

    @property
    def centre(self) -> float:
        return (self.min_raw + self.max_raw) / 2 if self.centre_raw is None else self.centre_raw

    def steering(self, raw: int) -> float:
        c = self.centre
        x = (raw - c) / (self.max_raw - c) if raw >= c else (raw - c) / (c - self.min_raw)
        x = max(-1.0, min(1.0, x))
        return -x if self.invert else x

    def pedal(self, raw: int) -> float:
        p = (raw - self.min_raw) / (self.max_raw - self.min_raw)
        p = max(0.0, min(1.0, p))
        return 1.0 - p if self.invert else p


@dataclass(frozen=True)
class ButtonBit:
    name: str
    byte: int
    bit: int


@dataclass(frozen=True)
class WheelProfile:
    """How to decode one wheel model's input report."""

    name: str
    title: str
    vendor_id: int
    product_id: int
    report_length: int
    steering: AxisLayout
    throttle: AxisLayout
    brake: AxisLayout
    clutch: AxisLayout | None = None
    hat: BitField | None = None
    buttons: tuple[ButtonBit, ...] = ()
    lock_deg: float = 900.0
    report_id: int | None = None
    actions: tuple[tuple[Action, tuple[str, ...]], ...] = ()

    @property
    def usb_id(self) -> str:
        return f"{self.vendor_id:04x}:{self.product_id:04x}"

    @property
    def button_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.buttons) + (HAT_BUTTONS if self.hat else ())


@dataclass(frozen=True)
class WheelReading:
    """One decoded report: normalised axes, raw axis values, and the buttons held."""

    steering: float
    throttle: float
    brake: float
    clutch: float | None
    buttons: frozenset[str]
    steering_raw: int
    throttle_raw: int
    brake_raw: int
    hat: int | None


def decode_report(profile: WheelProfile, report: bytes) -> WheelReading:
    """Decode one raw input report (bytes as read from the interrupt IN endpoint)."""
    if len(report) < profile.report_length:
        raise DeviceError(f"{profile.title} ({profile.usb_id}) sent a {len(report)}-byte "
                          f"report, expected at least {profile.report_length}; check the "
                          f"wheel profile in the scene config")
    if profile.report_id is not None and report[0] != profile.report_id:
        raise DeviceError(f"{profile.title} ({profile.usb_id}) sent report id {report[0]}, "
                          f"expected {profile.report_id}")
    pressed = {b.name for b in profile.buttons if report[b.byte] >> b.bit & 1}
    hat = None
    if profile.hat is not None:
        hat = profile.hat.extract(report)
        if hat <= 7:
            # 8 directions clockwise from up; diagonals press both neighbours
            if hat in (7, 0, 1):
                pressed.add("hat_up")
            if hat in (1, 2, 3):
                pressed.add("hat_right")
            if hat in (3, 4, 5):
                pressed.add("hat_down")
            if hat in (5, 6, 7):
                pressed.add("hat_left")
    s_raw = profile.steering.field.extract(report)
    t_raw = profile.throttle.field.extract(report)
    b_raw = profile.brake.field.extract(report)
    return WheelReading(
        steering=profile.steering.steering(s_raw), throttle=profile.throttle.pedal(t_raw),
        brake=profile.brake.pedal(b_raw),
        clutch=None if profile.clutch is None else
        profile.clutch.pedal(profile.clutch.field.extract(report)),
        buttons=frozenset(pressed), steering_raw=s_raw, throttle_raw=t_raw, brake_raw=b_raw,
        hat=hat)
