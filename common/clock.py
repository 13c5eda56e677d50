"""Monotonic <-> wall-clock timestamps, converted with the offset of the moment.

Frames are timestamped on CLOCK_MONOTONIC (capture, pacing, trigger ticks mapped onto this
host); the wire carries CLOCK_REALTIME nanoseconds (``capture_ns``, ``send_ns``) so that
hosts can compare them. The offset between the two clocks is read at every conversion,
never once at start-up: time sync (NTP, chrony, a hypervisor's clock agent) slews the wall
clock, and an offset frozen at start turns that slew into a latency that grows over a run.
(The 2-core VM the benchmarks ran on slewed its wall clock by 5 ms per second for a while:
a frozen offset showed the live latency climbing from 35 to 155 ms in 25 s.)
"""

from __future__ import annotations

import time


def wall_offset_ns() -> int:
    """CLOCK_REALTIME - CLOCK_MONOTONIC now (ns)."""
    return time.time_ns() - time.monotonic_ns()


def mono_to_wall_ns(mono_ns: int) -> int:
    """A CLOCK_MONOTONIC timestamp of this host as wall-clock ns."""
    return mono_ns + wall_offset_ns()


def wall_to_mono_ns(wall_ns: int) -> int:
    """A wall-clock timestamp (ns) on this host's CLOCK_MONOTONIC."""
    return wall_ns - wall_offset_ns()
