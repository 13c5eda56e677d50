"""USB steering wheel (Logitech G29 / G27 / Driving Force family, or any HID wheel described in
the scene config) read as raw HID interrupt reports through pyusb.

The operator's wheel orbits the virtual camera, the pedals zoom, the buttons reset and change
elevation. We read the wheel's own reports instead of going through the kernel joystick layer
so one code path works on any Linux render PC with only libusb and a udev rule
(deploy/udev/99-relief-wheel.rules): the kernel HID driver is detached from the interface for
the lifetime of :class:`HidWheel` and re-attached on close. Each report is decoded by a
:class:`WheelProfile` (bit fields for steering, pedals, hat and buttons) into a
:class:`WheelReading`, and :class:`HidWheel` turns readings into :class:`ControlState` s with
edge-triggered actions.

Report layouts (native mode, no report id byte; bit 0 = least significant bit; multi-byte
fields little-endian). Source: sonik-br/lgff_wheel_adapter ``pico_lgff_wheel_adapter/reports.h``
(structs ``g29_report_t``, ``g27_report_t``, ``dfp_report_t``, ``dfgt_report_t``,
``df_report_t``, taken from GIMX) and ``wheel_ids.h`` for the product ids; the DFP layout agrees
with the Linux kernel's ``dfp_rdesc_fixed`` (drivers/hid/hid-lg.c: 14-bit X, 14 buttons,
4-bit hat, then Y = gas at byte 5 and Rz = brake at byte 6). Logitech pedals read 255 when
released and 0 when pressed, so the pedal fields are inverted.

=========  =======  ===================================================================
profile    id       layout
=========  =======  ===================================================================
g29        c24f     12 bytes. b0: hat 0-3, cross, square, circle, triangle; b1: r1 (right
                    paddle), l1 (left paddle), r2, l2, share, options, r3, l3; b2: shifter
                    1-6, shifter_r, plus; b3: minus, dial_cw, dial_ccw, enter, ps; b4-5:
                    wheel uint16 (0 full left, 32768 centre, 65535 full right, 900 deg);
                    b6 gas, b7 brake, b8 clutch; b9-10 shifter x/y; b11 flags.
g27        c29b     11 bytes. b0: hat 0-3, cross, square, circle, triangle; b1: r1, l1, r2,
                    l2, select, start, r3, l3; b2: r4, r5, shifter 1-6; b3: l4, l5, then
                    bits 2-7 of b3 and all of b4 hold the 14-bit wheel (8192 centre,
                    900 deg); b5 gas, b6 brake, b7 clutch; b8-9 shifter x/y; b10 flags.
dfp        c298     8 bytes. b0-1 bits 0-13: wheel (14 bit, 900 deg); bits 14-27: cross,
                    square, circle, triangle, r1, l1, r2, l2, select, start, r3, l3,
                    gear_plus, gear_minus; b3 bits 4-7: hat; b4 combined pedals; b5 gas;
                    b6 brake; b7 flags.
dfgt       c29a     8 bytes. b0: hat, cross, square, circle, triangle; b1: r1, l1, r2, l2,
                    select, start, r3, l3; b2: gear_plus, gear_minus, enter, plus, dial_cw,
                    dial_ccw, minus, horn; b3: ps, flags; b4-5: wheel (14 significant bits,
                    900 deg); b6 gas; b7 brake.
df         c294     7 bytes. b0-1 bits 0-9: wheel (10 bit, 200 deg); bits 10-21: cross,
                    square, circle, triangle, r1, l1, r2, l2, select, start, r3, l3; b3
                    combined pedals; b4 bits 0-3 hat; b5 gas; b6 brake. Every Logitech
                    wheel enumerates as c294 with this report until it is switched to its
                    native mode (the kernel's hid-logitech driver does that on plug-in).
=========  =======  ===================================================================

Hat values: 0 up, 1 up-right, 2 right, ... 7 up-left, 8-15 released; they appear as the
virtual buttons ``hat_up``, ``hat_down``, ``hat_left``, ``hat_right``.
"""

from __future__ import annotations

import errno
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import usb.core
import usb.util

from common.errors import ConfigError, DeviceError
from render_server.input.base import (
    Action,
    ConfigTable,
    ControlState,
    InputSource,
    apply_deadzone,
)

log = logging.getLogger(__name__)

LOGITECH_VENDOR_ID = 0x046D
UDEV_RULE = "deploy/udev/99-relief-wheel.rules"
UDEV_GROUP = "plugdev"
HAT_BUTTONS = ("hat_up", "hat_right", "hat_down", "hat_left")


# --------------------------------------------------------------------------- report layout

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


def _bits(start: int, names: str) -> tuple[ButtonBit, ...]:
    """Buttons packed one per bit from absolute bit index ``start`` (byte*8 + bit)."""
    return tuple(ButtonBit(n, (start + i) // 8, (start + i) % 8)
                 for i, n in enumerate(names.split()) if n != "_")


def _pedal(byte: int) -> AxisLayout:
    return AxisLayout(BitField(byte, 0, 8), 0, 255, invert=True)


_FACE = "cross square circle triangle"
_PAD = "r1 l1 r2 l2 select start r3 l3"
_DEFAULT_ACTIONS: tuple[tuple[Action, tuple[str, ...]], ...] = (
    (Action.RESET, ("start",)),
    (Action.TOGGLE_HUD, ("select",)),
    (Action.SCREENSHOT, ("r3",)),
    (Action.ELEVATION_UP, ("hat_up", "r1")),
    (Action.ELEVATION_DOWN, ("hat_down", "l1")),
)

BUILTIN_PROFILES: dict[str, WheelProfile] = {
    "g29": WheelProfile(
        name="g29", title="Logitech G29", vendor_id=LOGITECH_VENDOR_ID, product_id=0xC24F,
        report_length=12,
        steering=AxisLayout(BitField(4, 0, 16), 0, 65535, centre_raw=32768),
        throttle=_pedal(6), brake=_pedal(7), clutch=_pedal(8), hat=BitField(0, 0, 4),
        buttons=_bits(4, _FACE) + _bits(8, "r1 l1 r2 l2 share options r3 l3")
        + _bits(16, "shifter_1 shifter_2 shifter_3 shifter_4 shifter_5 shifter_6 shifter_r "
                    "plus minus dial_cw dial_ccw enter ps"),
        actions=((Action.RESET, ("options",)), (Action.TOGGLE_HUD, ("share",)),
                 (Action.SCREENSHOT, ("ps",)), (Action.ELEVATION_UP, ("hat_up", "r1")),
                 (Action.ELEVATION_DOWN, ("hat_down", "l1")))),
    "g27": WheelProfile(
        name="g27", title="Logitech G27", vendor_id=LOGITECH_VENDOR_ID, product_id=0xC29B,
        report_length=11,
        steering=AxisLayout(BitField(3, 2, 14), 0, 16383, centre_raw=8192),
        throttle=_pedal(5), brake=_pedal(6), clutch=_pedal(7), hat=BitField(0, 0, 4),
        buttons=_bits(4, _FACE) + _bits(8, _PAD)
        + _bits(16, "r4 r5 shifter_1 shifter_2 shifter_3 shifter_4 shifter_5 shifter_6 l4 l5")
        + _bits(80, "shifter_r"),
        actions=_DEFAULT_ACTIONS),
    "dfp": WheelProfile(
        name="dfp", title="Logitech Driving Force Pro", vendor_id=LOGITECH_VENDOR_ID,
        product_id=0xC298, report_length=8,
        steering=AxisLayout(BitField(0, 0, 14), 0, 16383, centre_raw=8192),
        throttle=_pedal(5), brake=_pedal(6), hat=BitField(3, 4, 4),
        buttons=_bits(14, _FACE + " " + _PAD + " gear_plus gear_minus"),
        actions=_DEFAULT_ACTIONS),
    "dfgt": WheelProfile(
        name="dfgt", title="Logitech Driving Force GT", vendor_id=LOGITECH_VENDOR_ID,
        product_id=0xC29A, report_length=8,
        steering=AxisLayout(BitField(4, 0, 14), 0, 16383, centre_raw=8192),
        throttle=_pedal(6), brake=_pedal(7), hat=BitField(0, 0, 4),
        buttons=_bits(4, _FACE) + _bits(8, _PAD)
        + _bits(16, "gear_plus gear_minus enter plus dial_cw dial_ccw minus horn ps"),
        actions=_DEFAULT_ACTIONS),
    "df": WheelProfile(
        name="df", title="Logitech Driving Force (or any Logitech wheel in compatibility mode)",
        vendor_id=LOGITECH_VENDOR_ID, product_id=0xC294, report_length=7,
        steering=AxisLayout(BitField(0, 0, 10), 0, 1023, centre_raw=512),
        throttle=_pedal(5), brake=_pedal(6), hat=BitField(4, 0, 4),
        buttons=_bits(10, _FACE + " " + _PAD), lock_deg=200.0,
        actions=_DEFAULT_ACTIONS),
}
#: the order ``profile = "auto"`` tries; native modes before the compatibility id
AUTO_ORDER = ("g29", "g27", "dfgt", "dfp", "df")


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


# --------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class WheelConfig:
    """``[input.wheel]`` of the scene. ``profile``: one of BUILTIN_PROFILES, ``auto`` (first
    Logitech wheel found) or ``generic`` (layout from ``generic``); ``vendor_id`` /
    ``product_id`` override the profile's ids; ``actions`` overrides the button bindings."""

    profile: str = "auto"
    vendor_id: int | None = None
    product_id: int | None = None
    interface: int = 0
    detach_kernel_driver: bool = True
    steering_deadzone: float = 0.01
    pedal_deadzone: float = 0.03
    steering_gain: float = 1.0
    read_timeout_ms: int = 50
    generic: WheelProfile | None = None
    actions: tuple[tuple[Action, tuple[str, ...]], ...] | None = None

    def __post_init__(self) -> None:
        if self.profile not in (*BUILTIN_PROFILES, "auto", "generic"):
            known = ", ".join((*BUILTIN_PROFILES, "auto", "generic"))
            raise ConfigError(f"unknown wheel profile '{self.profile}' (known: {known})",
                              key="input.wheel.profile")
        if self.profile == "generic" and self.generic is None:
            raise ConfigError("profile 'generic' needs an [input.wheel.generic] table",
                              key="input.wheel.generic")
        for name, v, hi in (("steering_deadzone", self.steering_deadzone, 0.5),
                            ("pedal_deadzone", self.pedal_deadzone, 0.5)):
            if not 0.0 <= v < hi:
                raise ConfigError(f"must be within 0..{hi}, got {v}", key=f"input.wheel.{name}")
        if not self.steering_gain > 0:
            raise ConfigError(f"must be positive, got {self.steering_gain}",
                              key="input.wheel.steering_gain")

    def candidates(self) -> list[WheelProfile]:
        """Profiles to look for on the bus, in order, with id overrides applied."""
        if self.profile == "generic":
            assert self.generic is not None
            profiles = [self.generic]
        elif self.profile == "auto":
            profiles = [BUILTIN_PROFILES[n] for n in AUTO_ORDER]
        else:
            profiles = [BUILTIN_PROFILES[self.profile]]
        out = []
        for p in profiles:
            changes: dict[str, Any] = {}
            if self.vendor_id is not None:
                changes["vendor_id"] = self.vendor_id
            if self.product_id is not None:
                changes["product_id"] = self.product_id
            if self.actions is not None:
                changes["actions"] = self.actions
            out.append(_replace(p, **changes) if changes else p)
        return out

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, file: str | None = None,
                     where: str = "input.wheel") -> WheelConfig:
        t = ConfigTable(data, where, file)
        profile = t.get("profile", str, "auto")
        known = (*BUILTIN_PROFILES, "auto", "generic")
        if profile not in known:
            raise t.error("profile", f"unknown wheel profile '{profile}'",
                          hint=f"known: {', '.join(known)}")
        vendor_id = _usb_id(t, "vendor_id")
        product_id = _usb_id(t, "product_id")
        generic = None
        if t.has("generic") or profile == "generic":
            if profile != "generic":
                raise t.error("generic", "only used with profile = 'generic'")
            if vendor_id is None or product_id is None:
                raise t.error("product_id" if vendor_id is not None else "vendor_id",
                              "a generic wheel needs vendor_id and product_id",
                              hint="read them with `lsusb`, e.g. 046d:c24f")
            generic = _generic_profile(t.table("generic"), vendor_id, product_id)
        actions = None
        if t.has("actions"):
            base = generic or BUILTIN_PROFILES.get(profile)
            names = set(base.button_names) if base else \
                {n for p in BUILTIN_PROFILES.values() for n in p.button_names}
            actions = _actions(t.table("actions"), names)
        cfg = cls(
            profile=profile, vendor_id=vendor_id, product_id=product_id,
            interface=t.integer("interface", 0, 0, 255),
            detach_kernel_driver=t.get("detach_kernel_driver", bool, True),
            steering_deadzone=t.number("steering_deadzone", 0.01, 0.0, 0.49),
            pedal_deadzone=t.number("pedal_deadzone", 0.03, 0.0, 0.49),
            steering_gain=t.number("steering_gain", 1.0, 0.01, 100.0),
            read_timeout_ms=t.integer("read_timeout_ms", 50, 1, 10000),
            generic=generic, actions=actions)
        t.finish()
        return cfg


def _replace(p: WheelProfile, **changes: Any) -> WheelProfile:
    from dataclasses import replace
    return replace(p, **changes)


def _usb_id(t: ConfigTable, name: str) -> int | None:
    v = t.get(name, (int, str), None)
    if v is None:
        return None
    if isinstance(v, str):
        try:
            v = int(v, 16)
        except ValueError:
            raise t.error(name, f"must be a 16-bit USB id like 0x046d or \"046d\", got '{v}'") \
                from None
    if not 0 <= v <= 0xFFFF:
        raise t.error(name, f"must be a 16-bit USB id (0..0xffff), got {v:#x}")
    return int(v)


def _bitfield(t: ConfigTable, report_length: int, default_bits: int = 8) -> BitField:
    byte = t.integer("byte", -1, 0, 1023) if t.has("byte") else None
    if byte is None:
        raise t.error("byte", "is required (byte offset of the field in the report)")
    bit = t.integer("bit", 0, 0, 7)
    bits = t.integer("bits", default_bits, 1, 32)
    endian = t.get("endian", str, "little")
    if endian not in ("little", "big"):
        raise t.error("endian", f"must be 'little' or 'big', got '{endian}'")
    f = BitField(byte, bit, bits, endian)
    if f.end_byte > report_length:
        raise t.error("byte", f"field ends at byte {f.end_byte}, past report_length "
                              f"{report_length}")
    return f


def _axis(t: ConfigTable, report_length: int, *, steering: bool) -> AxisLayout:
    f = _bitfield(t, report_length, 16 if steering else 8)
    top = (1 << f.bits) - 1
    lo = t.integer("min", 0, 0, top)
    hi = t.integer("max", top, 0, top)
    if lo == hi:
        raise t.error("max", f"must differ from min ({lo})")
    centre = None
    if steering:
        centre = t.number("centre", (lo + hi) / 2)
        if not min(lo, hi) < centre < max(lo, hi):
            raise t.error("centre", f"must lie strictly between min {lo} and max {hi}, "
                                    f"got {centre}")
        if lo > hi:
            raise t.error("min", f"steering min must be below max (use invert = true to flip "
                                 f"the direction), got min {lo} > max {hi}")
    invert = t.get("invert", bool, not steering)
    t.finish()
    return AxisLayout(f, lo, hi, centre_raw=centre, invert=invert)


def _generic_profile(t: ConfigTable, vendor_id: int, product_id: int) -> WheelProfile:
    n = t.integer("report_length", 8, 1, 1024)
    report_id = t.integer("report_id", 0, 0, 255) if t.has("report_id") else None
    steering = _axis(t.table("steering"), n, steering=True)
    throttle = _axis(t.table("throttle"), n, steering=False)
    brake = _axis(t.table("brake"), n, steering=False)
    hat = None
    if t.has("hat"):
        ht = t.table("hat")
        hat = _bitfield(ht, n, 4)
        ht.finish()
    buttons = []
    bt = t.table("buttons")
    for name in list(bt.data):
        pos = bt.get(name, list)
        if (len(pos) != 2 or not all(isinstance(v, int) and not isinstance(v, bool)
                                     for v in pos)):
            raise bt.error(name, f"must be [byte, bit], got {pos!r}")
        if not 0 <= pos[0] < n or not 0 <= pos[1] <= 7:
            raise bt.error(name, f"byte must be 0..{n - 1} and bit 0..7, got {pos!r}")
        buttons.append(ButtonBit(name, pos[0], pos[1]))
    bt.finish()
    lock = t.number("lock_deg", 900.0, 1.0, 3600.0)
    t.finish()
    names = {b.name for b in buttons} | (set(HAT_BUTTONS) if hat else set())
    # keep only the default bindings this layout can honour
    actions = tuple((a, tuple(x for x in bound if x in names)) for a, bound in _DEFAULT_ACTIONS)
    return WheelProfile(name="generic", title=f"USB wheel {vendor_id:04x}:{product_id:04x}",
                        vendor_id=vendor_id, product_id=product_id, report_length=n,
                        steering=steering, throttle=throttle, brake=brake, hat=hat,
                        buttons=tuple(buttons), lock_deg=lock, report_id=report_id,
                        actions=actions)


def _actions(t: ConfigTable, names: set[str]) -> tuple[tuple[Action, tuple[str, ...]], ...]:
    out = []
    for key in list(t.data):
        action = Action.parse(key, file=t.file, key=t.key(key))
        bound = t.get(key, (list, str))
        bound = [bound] if isinstance(bound, str) else bound
        for b in bound:
            if b not in names:
                raise t.error(key, f"no button '{b}' on this wheel",
                              hint=f"buttons: {', '.join(sorted(names))}")
        out.append((action, tuple(bound)))
    t.finish()
    return tuple(out)


# --------------------------------------------------------------------------- the device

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
