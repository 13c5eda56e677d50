"""The built-in wheel profiles: the report layouts of the Logitech G29 / G27 / Driving Force
family, and the order ``profile = "auto"`` looks for them on the bus.

Each entry is a ``render_server.input.wheel.hid.WheelProfile`` with the model's USB ids,
its report layout and its default button bindings.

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

Hat values and the virtual ``hat_*`` buttons are described in
``render_server.input.wheel.hid``.
"""

from __future__ import annotations

from render_server.input.base import Action
from render_server.input.wheel.hid import AxisLayout, BitField, ButtonBit, WheelProfile

LOGITECH_VENDOR_ID = 0x046D


def _bits(start: int, names: str) -> tuple[ButtonBit, ...]:
    """Buttons packed one per bit from absolute bit index ``start`` (byte*8 + bit)."""
    return tuple(ButtonBit(n, (start + i) // 8, (start + i) % 8)
                 for i, n in enumerate(names.split()) if n != "_")


def _pedal(byte: int) -> AxisLayout:
    return AxisLayout(BitField(byte, 0, 8), 0, 255, invert=True)


_FACE = "cross square circle triangle"
_PAD = "r1 l1 r2 l2 select start r3 l3"
#: the bindings of the wheels with select / start buttons; a generic wheel keeps those its
#: buttons can honour
DEFAULT_ACTIONS: tuple[tuple[Action, tuple[str, ...]], ...] = (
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
        actions=DEFAULT_ACTIONS),
    "dfp": WheelProfile(
        name="dfp", title="Logitech Driving Force Pro", vendor_id=LOGITECH_VENDOR_ID,
        product_id=0xC298, report_length=8,
        steering=AxisLayout(BitField(0, 0, 14), 0, 16383, centre_raw=8192),
        throttle=_pedal(5), brake=_pedal(6), hat=BitField(3, 4, 4),
        buttons=_bits(14, _FACE + " " + _PAD + " gear_plus gear_minus"),
        actions=DEFAULT_ACTIONS),
    "dfgt": WheelProfile(
        name="dfgt", title="Logitech Driving Force GT", vendor_id=LOGITECH_VENDOR_ID,
        product_id=0xC29A, report_length=8,
        steering=AxisLayout(BitField(4, 0, 14), 0, 16383, centre_raw=8192),
        throttle=_pedal(6), brake=_pedal(7), hat=BitField(0, 0, 4),
        buttons=_bits(4, _FACE) + _bits(8, _PAD)
        + _bits(16, "gear_plus gear_minus enter plus dial_cw dial_ccw minus horn ps"),
        actions=DEFAULT_ACTIONS),
    "df": WheelProfile(
        name="df", title="Logitech Driving Force (or any Logitech wheel in compatibility mode)",
        vendor_id=LOGITECH_VENDOR_ID, product_id=0xC294, report_length=7,
        steering=AxisLayout(BitField(0, 0, 10), 0, 1023, centre_raw=512),
        throttle=_pedal(5), brake=_pedal(6), hat=BitField(4, 0, 4),
        buttons=_bits(10, _FACE + " " + _PAD), lock_deg=200.0,
        actions=DEFAULT_ACTIONS),
}
#: the order ``profile = "auto"`` tries; native modes before the compatibility id
AUTO_ORDER = ("g29", "g27", "dfgt", "dfp", "df")
