"""Trigger sync: pair the left and right frames of one trigger instant, and say when it holds.

The second pipeline stage, one job per module:

- :mod:`~capture_client.sync.pairing`: :class:`TriggerPairer` pairs frames in ``hardware``
  (trigger counter), ``software`` (server ticks) or ``free`` (nearest timestamps) mode into
  :class:`StereoPair` objects, with :class:`SyncStats` counters;
- :mod:`~capture_client.sync.gate`: :class:`SyncGate` reports "synced" (an
  ``asyncio.Event``) only after N consecutive good pairs, and drops back on any sign of
  trouble;
- :mod:`~capture_client.sync.ticks`: :class:`TriggerTickListener` receives the server's
  ZeroMQ trigger ticks and maps them onto this machine's clock for software mode;
- :mod:`~capture_client.sync.capture`: :class:`StereoCapture` runs two sources, the pairer
  and the gate behind one ``recv()``, with a camera watchdog.

Callers import from here (``from capture_client.sync import StereoCapture``).
"""

from __future__ import annotations

from capture_client.sync.capture import (
    CameraHealth,
    StereoCapture,
    StereoCaptureStats,
    WatchdogConfig,
)
from capture_client.sync.gate import GateStats, SyncGate
from capture_client.sync.pairing import (
    Side,
    StereoPair,
    SyncConfig,
    SyncMode,
    SyncStats,
    TickLookup,
    TriggerPairer,
)
from capture_client.sync.ticks import (
    Tick,
    TickTimeline,
    TriggerTickListener,
    parse_tick,
    serialize_tick,
)

__all__ = [
    "CameraHealth", "GateStats", "Side", "StereoCapture", "StereoCaptureStats", "StereoPair",
    "SyncConfig", "SyncGate", "SyncMode", "SyncStats", "Tick", "TickLookup", "TickTimeline",
    "TriggerPairer", "TriggerTickListener", "WatchdogConfig", "parse_tick", "serialize_tick",
]
