"""The ``[input.wheel]`` table of the scene: which wheel to open and how to read it.

:class:`WheelConfig` names a built-in profile (``render_server.input.wheel.profiles``),
``auto`` or ``generic`` (a layout described in the scene, read here into a
``render_server.input.wheel.hid.WheelProfile``), optional USB id and button-binding
overrides, deadzones, gain and the USB read settings. :meth:`WheelConfig.from_mapping`
reads the TOML table (types, unknown keys with did-you-mean, the generic layout); the
values themselves are checked in one place, ``WheelConfig.__post_init__``, against
:data:`RANGES` and the profile names, so a config built in code and one read from a scene
obey the same bounds and every error names the file and key. (``from_mapping`` also applies
the profile rule as soon as it has read the profile: the rest of the table is read per
profile.)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import InitVar, dataclass, replace
from typing import Any

from common.errors import ConfigError
from render_server.input.base import Action, ConfigTable
from render_server.input.wheel.hid import (
    HAT_BUTTONS,
    AxisLayout,
    BitField,
    ButtonBit,
    WheelProfile,
)
from render_server.input.wheel.profiles import AUTO_ORDER, BUILTIN_PROFILES, DEFAULT_ACTIONS

#: the inclusive bounds of [input.wheel]'s numbers, the one place they are defined and checked
RANGES: tuple[tuple[str, float, float], ...] = (
    ("interface", 0, 255),
    ("steering_deadzone", 0.0, 0.49),
    ("pedal_deadzone", 0.0, 0.49),
    ("steering_gain", 0.01, 100.0),
    ("read_timeout_ms", 1, 10000),
)
_PROFILE_NAMES = (*BUILTIN_PROFILES, "auto", "generic")
#: the plain keys of [input.wheel] and their TOML types, in reading order
_SCALARS: tuple[tuple[str, type], ...] = (
    ("interface", int), ("detach_kernel_driver", bool), ("steering_deadzone", float),
    ("pedal_deadzone", float), ("steering_gain", float), ("read_timeout_ms", int))


def _check_profile(profile: str, where: str, file: str | None) -> None:
    if profile not in _PROFILE_NAMES:
        raise ConfigError(f"unknown wheel profile '{profile}'", file=file,
                          key=f"{where}.profile", hint=f"known: {', '.join(_PROFILE_NAMES)}")


@dataclass(frozen=True)
class WheelConfig:
    """``[input.wheel]`` of the scene. ``profile``: one of BUILTIN_PROFILES, ``auto`` (first
    Logitech wheel found) or ``generic`` (layout from ``generic``); ``vendor_id`` /
    ``product_id`` override the profile's ids; ``actions`` overrides the button bindings.

    ``file`` and ``where`` (not fields) only say where the values came from, for the errors
    of the checks in ``__post_init__``."""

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
    file: InitVar[str | None] = None
    where: InitVar[str] = "input.wheel"

    def __post_init__(self, file: str | None, where: str) -> None:
        _check_profile(self.profile, where, file)
        if self.profile == "generic" and self.generic is None:
            raise ConfigError(f"profile 'generic' needs an [{where}.generic] table",
                              file=file, key=f"{where}.generic")
        for name, lo, hi in RANGES:
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ConfigError(f"must be within {lo}..{hi}, got {v}", file=file,
                                  key=f"{where}.{name}")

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
            out.append(replace(p, **changes) if changes else p)
        return out

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, file: str | None = None,
                     where: str = "input.wheel") -> WheelConfig:
        t = ConfigTable(data, where, file)
        profile = t.get("profile", str, "auto")
        _check_profile(profile, where, file)  # early: how the rest reads depends on it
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
        given: dict[str, Any] = {}  # what the table sets; the rest keeps the field defaults
        for name, kind in _SCALARS:
            value = t.get(name, kind)
            if value is not None:
                given[name] = value
        cfg = cls(profile=profile, vendor_id=vendor_id, product_id=product_id, generic=generic,
                  actions=actions, file=file, where=where, **given)
        t.finish()
        return cfg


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
    actions = tuple((a, tuple(x for x in bound if x in names)) for a, bound in DEFAULT_ACTIONS)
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


