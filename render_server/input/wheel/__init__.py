"""USB steering wheel (Logitech G29 / G27 / Driving Force family, or any HID wheel described in
the scene config) read as raw HID interrupt reports through pyusb.

One job per module:

- :mod:`~render_server.input.wheel.hid`: where each control sits in a report
  (:class:`BitField`, :class:`AxisLayout`, :class:`ButtonBit`, :class:`WheelProfile`) and
  :func:`decode_report` into a :class:`WheelReading`;
- :mod:`~render_server.input.wheel.profiles`: :data:`BUILTIN_PROFILES`, the report layouts
  of the known Logitech wheels (with their sources), and :data:`AUTO_ORDER`;
- :mod:`~render_server.input.wheel.config`: :class:`WheelConfig`, the scene's
  ``[input.wheel]`` table, its values checked in one place;
- :mod:`~render_server.input.wheel.device`: :class:`HidWheel`, the pyusb device (kernel
  driver detach / re-attach, reader thread, USB errors that say what to do).

Callers import from here (``from render_server.input.wheel import HidWheel, WheelConfig``).
"""

from __future__ import annotations

from render_server.input.wheel.config import RANGES, WheelConfig
from render_server.input.wheel.device import UDEV_GROUP, UDEV_RULE, HidWheel
from render_server.input.wheel.hid import (
    HAT_BUTTONS,
    AxisLayout,
    BitField,
    ButtonBit,
    WheelProfile,
    WheelReading,
    decode_report,
)
from render_server.input.wheel.profiles import (
    AUTO_ORDER,
    BUILTIN_PROFILES,
    DEFAULT_ACTIONS,
    LOGITECH_VENDOR_ID,
)

__all__ = [
    "AUTO_ORDER", "BUILTIN_PROFILES", "DEFAULT_ACTIONS", "HAT_BUTTONS", "LOGITECH_VENDOR_ID",
    "RANGES", "UDEV_GROUP", "UDEV_RULE", "AxisLayout", "BitField", "ButtonBit", "HidWheel",
    "WheelConfig", "WheelProfile", "WheelReading", "decode_report",
]
