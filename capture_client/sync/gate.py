"""Sync gate: say when a pair's sync holds, and hold pairs back until it does.

Between the pairer and the pipeline. :class:`SyncGate` reports "synced" (an
``asyncio.Event``) only after N consecutive good pairs from a
``capture_client.sync.pairing.TriggerPairer``, and drops back on any sign of trouble; pairs
that arrive while it is not synced never go down the pipeline. Its counters are frozen
:class:`GateStats` snapshots.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from capture_client.sync.pairing import StereoPair, TriggerPairer
from common.errors import ConfigError

# the package's logger: log lines keep the name they had before sync.py became a package
log = logging.getLogger(__package__)


@dataclass(frozen=True)
class GateStats:
    synced: bool
    consecutive_good: int
    admitted: int
    held_back: int
    times_synced: int
    times_lost: int


class SyncGate:
    """Reports synced only after ``stable_pairs`` consecutive good pairs (picamera2-style).

    ``admit(pair)`` returns whether the pair may go down the pipeline. Sync is lost again on
    pairer trouble (time-check rejections, counter realignments / resets) or when more than
    ``stable_pairs`` frames went unpaired since the last pair. ``synced`` is an asyncio.Event.
    """

    def __init__(self, pairer: TriggerPairer, stable_pairs: int = 10) -> None:
        if stable_pairs < 1:
            raise ConfigError("stable_pairs must be >= 1", key="sync.stable_pairs")
        self.pairer = pairer
        self.stable_pairs = stable_pairs
        self.synced = asyncio.Event()
        self._trouble = pairer.trouble
        self._unpaired = 0
        self._good = 0
        self._admitted = 0
        self._held = 0
        self._times_synced = 0
        self._times_lost = 0

    @property
    def is_synced(self) -> bool:
        return self.synced.is_set()

    def admit(self, pair: StereoPair) -> bool:
        s = self.pairer.stats
        unpaired = s.unpaired_left + s.unpaired_right
        trouble = self.pairer.trouble
        bad = trouble != self._trouble or unpaired - self._unpaired > self.stable_pairs \
            or abs(pair.skew_ns) > self.pairer.slop_ns * 2
        self._trouble, self._unpaired = trouble, unpaired
        if bad:
            self._good = 0
            if self.synced.is_set():
                self.synced.clear()
                self._times_lost += 1
                log.warning("stereo sync lost (%s)", s)
        else:
            self._good += 1
            if self._good >= self.stable_pairs and not self.synced.is_set():
                self.synced.set()
                self._times_synced += 1
                log.info("stereo sync established after %d good pairs", self._good)
        if self.synced.is_set():
            self._admitted += 1
            return True
        self._held += 1
        return False

    @property
    def stats(self) -> GateStats:
        return GateStats(synced=self.is_synced, consecutive_good=self._good,
                         admitted=self._admitted, held_back=self._held,
                         times_synced=self._times_synced, times_lost=self._times_lost)
