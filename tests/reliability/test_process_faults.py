"""Faults with real processes: a flooded port, a killed client, a restarted server.

Every test runs ``relief server --headless`` and synthetic ``relief client`` processes on
loopback at a small size (96 x 80, 10 fps) and reads the server's ``stats.json`` and
``timeline.json`` afterwards. Recovery times are printed (``-s``) for the reliability note.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from faultlib import Rig, flood, read_stats, receive_times, wait_for_log

pytestmark = pytest.mark.slow


def _stop(rig: Rig, names: list[str]) -> dict[str, int]:
    return rig.group.stop(names, grace_s=15)


def test_flood_and_killed_client_server_keeps_rendering(tmp_path: Path) -> None:
    rig = Rig.make(tmp_path / "a", pairs=2)
    out = rig.root / "server"
    try:
        rig.server("server", out)
        rig.client("front", "front")
        rig.client("right", "right")
        wait_for_log(rig.group, "front", "streaming to", 90)
        wait_for_log(rig.group, "right", "streaming to", 90)
        time.sleep(3)
        sent = flood(rig.port, messages=400, raw_connections=20)
        time.sleep(2)
        t_kill = time.monotonic()
        rig.kill("front")                       # mid-stream, no goodbye
        time.sleep(3)
        t_restart = time.monotonic()
        rig.client("front2", "front")
        wait_for_log(rig.group, "front2", "streaming to", 90)
        time.sleep(3)
        codes = _stop(rig, ["front2", "right", "server"])
    finally:
        rig.group.stop()
    assert codes["server"] == 0, rig.group.tail("server", 40)
    stats, timeline = read_stats(out)
    # the garbage was refused and counted, by reason (raw TCP junk can count more than once:
    # libzmq may read it as ZMTP 1.0 frames, each then refused by common.protocol.wire)
    reasons = stats["reject_reasons"]
    assert reasons.get("malformed", 0) + reasons.get("version", 0) >= 0.95 * sent["messages"], \
        reasons
    assert stats["rejects"] >= sent["messages"]
    # the server went on rendering and displaying the healthy pair throughout
    assert stats["pairs"]["right"]["displayed"] > 20
    assert stats["render_fps"] > 5
    # the dead pair was shown stale (its last frame kept), then resumed with the new client
    assert stats["pairs"]["front"]["stale_swaps"] > 0
    times = np.asarray(receive_times(timeline, "front"))
    gaps = np.diff(times)
    gap = float(gaps.max())
    kill_to_restart = t_restart - t_kill
    assert gap >= kill_to_restart - 0.5
    after = times[np.argmax(gaps) + 1:]
    assert len(after) >= 5, "front did not resume after its client came back"
    recovery = gap - kill_to_restart
    print(f"\nflood: {sent}, rejects {reasons}; front gap {gap:.2f} s, client restart -> first "
          f"frame {recovery:.2f} s (incl. process start), stale swaps "
          f"{stats['pairs']['front']['stale_swaps']}, right displayed "
          f"{stats['pairs']['right']['displayed']}")


def test_server_restart_client_reconnects_by_itself(tmp_path: Path) -> None:
    # hardware trigger: the synthetic cameras number their own frames, so the stream does
    # not depend on the restarted server's tick counter (see the note on software ticks)
    rig = Rig.make(tmp_path / "b", pairs=1, trigger_mode="hardware")
    out1, out2 = rig.root / "server1", rig.root / "server2"
    try:
        rig.server("server1", out1)
        rig.client("front", "front")
        wait_for_log(rig.group, "front", "streaming to", 90)
        time.sleep(3)
        assert _stop(rig, ["server1"])["server1"] == 0
        time.sleep(2)                            # the client keeps running, unconnected
        assert rig.group.procs["front"].poll() is None
        t0 = time.monotonic()
        rig.server("server2", out2)
        listen_s = time.monotonic() - t0
        time.sleep(4)
        codes = _stop(rig, ["server2", "front"])
    finally:
        rig.group.stop()
    assert codes["server2"] == 0
    s1, _ = read_stats(out1)
    s2, tl2 = read_stats(out2)
    assert s1["pairs"]["front"]["received"] > 5
    assert s2["pairs"]["front"]["received"] > 10, "client did not reconnect to the new server"
    assert s2["pairs"]["front"]["displayed"] > 5
    first = receive_times(tl2, "front")[0]
    # the first frame reaches the new server within ~1 s of it listening (reconnect_ivl_max
    # is 2 s); the stats epoch starts before the GL context, so this bounds it from above
    assert first - listen_s < 2.5, (first, listen_s)
    print(f"\nserver restart: first frame {first:.2f} s after the new server's stats epoch "
          f"(listening after {listen_s:.2f} s); received {s2['pairs']['front']['received']}")
