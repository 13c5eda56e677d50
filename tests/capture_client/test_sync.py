"""Trigger sync: streams with injected jitter, drops and a 1-frame offset never mis-pair."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from tick_publisher import TriggerTickPublisher

from capture_client.sources import SourceConfig, open_source
from capture_client.sources.base import Frame, FrameSource
from capture_client.sync import (
    StereoCapture,
    SyncConfig,
    SyncGate,
    TickTimeline,
    TriggerPairer,
    TriggerTickListener,
    parse_tick,
    serialize_tick,
)
from common.errors import ConfigError, DeviceError, SourceEnded, WireError
from common.protocol import wire

PERIOD_NS = 40_000_000  # 25 fps
SLOP_NS = 12_000_000
JITTER_NS = 4_000_000
_IMAGE = np.zeros((1, 1, 3), np.uint8)


class Streams:
    """Two camera streams of the same trigger instants with injected faults, in arrival order.

    Instants 0..n-1 at i * PERIOD (+ a clock offset). The right camera starts one instant
    late (a 1-frame offset) and, in hardware mode, its counter is one behind (it missed the
    first pulse). Each side drops ~12% of frames at random (never in the first 4 instants).
    """

    def __init__(self, n: int, seed: int, *, counters: bool, clock_ns: int = 5_000_000_000):
        rng = np.random.default_rng(seed)
        self.truth: dict[int, int] = {}
        self.arrivals: list[tuple[int, str, Frame]] = []
        self.instants: dict[str, set[int]] = {"left": set(), "right": set()}
        self.clock_ns = clock_ns
        for side, first, counter_shift in (("left", 0, 0), ("right", 1, -1)):
            seq = 0
            for i in range(first, n):
                if i >= 4 and rng.random() < 0.12:
                    continue  # dropped by the camera / bus
                ts = clock_ns + i * PERIOD_NS + int(rng.integers(-JITTER_NS, JITTER_NS + 1))
                trig = (i + counter_shift) if counters else None
                frame = Frame(image=_IMAGE, timestamp_ns=ts, sequence=seq, trigger_id=trig,
                              source=side)
                seq += 1
                self.truth[id(frame)] = i
                self.instants[side].add(i)
                latency = int(rng.integers(1_000_000, 15_000_000))
                self.arrivals.append((ts + latency, side, frame))
        self.arrivals.sort(key=lambda a: a[0])
        self.common = self.instants["left"] & self.instants["right"]

    def run(self, pairer: TriggerPairer, before_each=None) -> list:
        pairs = []
        for arrival_ns, side, frame in self.arrivals:
            if before_each is not None:
                before_each(arrival_ns)
            pairs += pairer.push(side, frame)
        return pairs + pairer.flush()

    def check(self, pairs: list, pairer: TriggerPairer) -> None:
        for p in pairs:
            assert self.truth[id(p.left)] == self.truth[id(p.right)], "mixed trigger instants"
            assert p.left.source == "left" and p.right.source == "right"
            assert abs(p.skew_ns) <= 2 * JITTER_NS
        used = [id(p.left) for p in pairs] + [id(p.right) for p in pairs]
        assert len(used) == len(set(used)), "a frame was used twice"
        s = pairer.stats
        assert s.pairs == len(pairs) == len(self.common)
        assert sorted(self.truth[id(p.left)] for p in pairs) == sorted(self.common)
        # unpaired = exactly the frames whose other half was dropped / never taken
        assert s.unpaired_left == len(self.instants["left"] - self.common)
        assert s.unpaired_right == len(self.instants["right"] - self.common)
        assert s.left_frames == len(self.instants["left"])
        assert s.right_frames == len(self.instants["right"])
        assert s.pending_left == s.pending_right == 0
        assert s.skew_ns_max_abs is not None and s.skew_ns_max_abs <= 2 * JITTER_NS


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_hardware_mode_realigns_offset_counters_and_never_mispairs(seed: int) -> None:
    streams = Streams(300, seed, counters=True)
    pairer = TriggerPairer("hardware", SLOP_NS)
    pairs = streams.run(pairer)
    streams.check(pairs, pairer)
    s = pairer.stats
    assert s.realignments == 1 and s.counter_offset == -1
    assert s.rejected_time == 1  # the one counter clash that revealed the offset
    assert s.untagged == 0 and s.counter_resets == 0
    # the published index is the left camera's trigger count = the true instant
    assert all(p.trigger_index == streams.truth[id(p.left)] for p in pairs)


@pytest.mark.parametrize("seed", [5, 6, 7, 8])
def test_free_mode_pairs_nearest_timestamps_once(seed: int) -> None:
    streams = Streams(300, seed, counters=False)
    pairer = TriggerPairer("free", SLOP_NS)
    pairs = streams.run(pairer)
    streams.check(pairs, pairer)
    assert pairer.stats.untagged == 0 and pairer.stats.rejected_time == 0


@pytest.mark.parametrize("seed", [9, 10, 11])
def test_software_mode_stamps_frames_with_server_ticks(seed: int) -> None:
    streams = Streams(300, seed, counters=False)
    rng = np.random.default_rng(seed)
    timeline = TickTimeline()
    # the server's tick i is at its time i*P + 1000 (a global frame index offset); messages
    # arrive 2 ms late and ~10% of them are lost, so interpolation/extrapolation is exercised
    ticks = [(1000 + i, streams.clock_ns + i * PERIOD_NS) for i in range(300)
             if i < 3 or rng.random() > 0.10]
    for tick in ticks[:2]:  # the server was already ticking when the cameras started
        timeline.add(*tick)
    pending = list(ticks[2:])

    def deliver_ticks(now_ns: int) -> None:
        while pending and pending[0][1] + 2_000_000 <= now_ns:
            timeline.add(*pending.pop(0))

    pairer = TriggerPairer("software", SLOP_NS, ticks=timeline)
    pairs = streams.run(pairer, before_each=deliver_ticks)
    streams.check(pairs, pairer)
    assert all(p.trigger_index == 1000 + streams.truth[id(p.left)] for p in pairs)
    assert pairer.stats.untagged == 0


def test_hardware_counter_reset_is_detected() -> None:
    pairer = TriggerPairer("hardware", SLOP_NS)

    def frame(side: str, trig: int, t: int) -> Frame:
        return Frame(_IMAGE, t * PERIOD_NS, t, trig, side)
    out = []
    for t in range(5):
        out += pairer.push("left", frame("left", t, t))
        out += pairer.push("right", frame("right", t, t))
    for t in range(5, 10):  # both cameras restart counting at 0
        out += pairer.push("left", frame("left", t - 5, t))
        out += pairer.push("right", frame("right", t - 5, t))
    assert len(out) == 10 and pairer.stats.counter_resets >= 1
    assert all(p.left.timestamp_ns == p.right.timestamp_ns for p in out)


def test_frames_without_trigger_or_tick_are_untagged() -> None:
    pairer = TriggerPairer("hardware", SLOP_NS)
    assert pairer.push("left", Frame(_IMAGE, 0, 0, None, "left")) == []
    timeline = TickTimeline()
    soft = TriggerPairer("software", SLOP_NS, ticks=timeline)
    assert soft.push("left", Frame(_IMAGE, 0, 0, None, "left")) == []  # no tick known yet
    assert pairer.stats.untagged == 1 and soft.stats.untagged == 1
    assert soft.stats.unpaired_left == 1


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match="unknown sync mode 'genlock'"):
        TriggerPairer("genlock", SLOP_NS)
    with pytest.raises(ConfigError, match="software sync needs"):
        TriggerPairer("software", SLOP_NS)
    with pytest.raises(ConfigError, match="slop"):
        SyncConfig(slop_ns=0)


def test_gate_syncs_after_n_good_pairs_and_drops_on_realignment() -> None:
    streams = Streams(60, 3, counters=True)
    pairer = TriggerPairer("hardware", SLOP_NS)
    gate = SyncGate(pairer, stable_pairs=5)
    admitted, held, trajectory = [], [], []
    for _arrival, side, frame in streams.arrivals:
        for pair in pairer.push(side, frame):
            (admitted if gate.admit(pair) else held).append(pair)
            trajectory.append(gate.is_synced)
    # the first pair comes from the realignment (trouble) and is held, then 5 good pairs
    assert held and len(held) == 5
    assert trajectory[:5] == [False] * 5 and all(trajectory[5:])
    g = gate.stats
    assert g.times_synced == 1 and g.times_lost == 0
    assert g.admitted == len(admitted) and g.held_back == len(held)
    assert g.admitted + g.held_back == pairer.stats.pairs


def test_gate_loses_sync_when_a_time_check_fails() -> None:
    pairer = TriggerPairer("hardware", SLOP_NS)
    gate = SyncGate(pairer, stable_pairs=3)
    states = []
    for t in range(8):
        # instant 5: the right frame is stamped half a period off (a glitch)
        right_t = t * PERIOD_NS + (PERIOD_NS // 2 if t == 5 else 0)
        for p in pairer.push("left", Frame(_IMAGE, t * PERIOD_NS, t, t, "left")) + \
                pairer.push("right", Frame(_IMAGE, right_t, t, t, "right")):
            states.append(gate.admit(p))
    assert pairer.stats.rejected_time == 1 and pairer.stats.pairs == 7
    assert states == [False, False, True, True, True, False, False]
    assert gate.stats.times_lost == 1


def test_tick_timeline_extrapolates_and_refuses_between_ticks() -> None:
    tl = TickTimeline()
    for i in range(5):
        tl.add(i, i * PERIOD_NS)
    assert tl.index_for(2 * PERIOD_NS + 3_000_000, SLOP_NS) == 2
    assert tl.index_for(7 * PERIOD_NS - 2_000_000, SLOP_NS) == 7  # ahead of its tick message
    assert tl.index_for(2 * PERIOD_NS + PERIOD_NS // 2, SLOP_NS) is None  # between ticks
    assert tl.period_ns() == PERIOD_NS


def test_tick_messages_round_trip_and_reject_malformed() -> None:
    # ticks are common.protocol.wire TriggerTick messages: one format, one set of checks
    assert parse_tick(serialize_tick(42, 123456789)) == (42, 123456789)
    with pytest.raises(WireError, match="msgpack"):
        parse_tick([b"tick"])
    with pytest.raises(WireError, match="tick message has 2 parts"):
        parse_tick([serialize_tick(1, 2)[0], b"extra"])
    import msgpack
    with pytest.raises(WireError, match="protocol version 99"):
        parse_tick([msgpack.packb({"v": [99, 0], "type": "tick", "frame_index": 1,
                                   "server_ns": 1})])
    hello = wire.ClientHello(pair="front", client_id="c", calibration_id="x", width=8,
                             height=8, fps=25.0)
    with pytest.raises(WireError, match="expected a trigger tick"):
        parse_tick(hello.serialize())


def test_tick_listener_over_real_zmq_pub_sub() -> None:
    pub = TriggerTickPublisher("tcp://127.0.0.1:*")
    listener = TriggerTickListener(pub.endpoint)
    try:
        listener.start()
        deadline = time.monotonic() + 5
        while listener.current() is None and time.monotonic() < deadline:  # slow joiner
            pub.publish(0)
            time.sleep(0.01)
        assert listener.current() is not None
        pub._socket.send_multipart([b"tick", b"garbage"])
        base = time.monotonic_ns() - 6 * PERIOD_NS  # ticks from the recent past
        for i in range(1, 6):
            pub.publish(100 + i, base + i * PERIOD_NS)
        deadline = time.monotonic() + 5
        while (listener.current() is None or listener.current().index != 105) \
                and time.monotonic() < deadline:
            time.sleep(0.005)
        tick = listener.current()
        assert tick is not None and tick.index == 105
        assert listener.rejected == 1
        offset = listener.offset_ns
        assert offset is not None and 0 <= offset < 50_000_000  # same clock, loopback latency
        frame_ts = base + 3 * PERIOD_NS + offset + 2_000_000
        assert listener.index_for(frame_ts, SLOP_NS) == 103
    finally:
        listener.stop()
        pub.close()


def _sequence(folder: Path, name: str, n: int) -> str:
    for i in range(n):
        cv2.imwrite(str(folder / f"{name}_{i:03d}.png"), np.full((8, 8, 3), 5 * i, np.uint8))
    return f"file://{folder}/{name}_%03d.png?pace=0&trigger=index"


def test_stereo_capture_from_two_file_sources(tmp_path: Path) -> None:
    epoch = time.monotonic_ns()  # one media-time origin for both files of the recording
    left = open_source(_sequence(tmp_path, "left", 12),
                       SourceConfig(name="front.left", epoch_ns=epoch))
    right = open_source(_sequence(tmp_path, "right", 12),
                        SourceConfig(name="front.right", epoch_ns=epoch))
    # unpaced files race ahead of each other: let the pairer hold all 12 frames of one side
    pairer = TriggerPairer("hardware", SLOP_NS, max_pending=16)
    capture = StereoCapture(left, right, pairer, gate=SyncGate(pairer, stable_pairs=3),
                            queue_pairs=64)

    async def run() -> list:
        pairs = []
        try:
            while True:
                pairs.append(await capture.recv())
        except SourceEnded:
            pass
        await capture.stop()
        return pairs
    pairs = asyncio.run(run())
    assert [p.trigger_index for p in pairs] == list(range(2, 12)), capture.stats  # 3rd syncs
    assert all(int(p.left.image[0, 0, 0]) == int(p.right.image[0, 0, 0]) == 5 * p.trigger_index
               for p in pairs)
    stats = capture.stats
    assert stats.gate is not None and stats.gate.held_back == 2 and stats.dropped_pairs == 0


def test_a_triggered_synthetic_camera_streams_from_the_first_tick_after_it_opens(
        four_pair_scene) -> None:  # type: ignore[no-untyped-def]
    """Ticks the listener kept from before the camera was switched on (the client warming
    up) are not frames it took: the first frame carries the next tick, not the ring's
    oldest (which burst into the hand-over queue and overflowed it)."""
    from capture_client.sources.synthetic import (
        SyntheticCycle,
        SyntheticCycleConfig,
        SyntheticSource,
    )
    listener = TriggerTickListener("tcp://127.0.0.1:1")       # fed directly, never started
    now = time.monotonic_ns()
    for i in range(100, 106):
        listener.handle(serialize_tick(i, now + (i - 106) * PERIOD_NS), now)
    cycle = SyntheticCycle(four_pair_scene, "front", SyntheticCycleConfig(frames=2, width=48,
                                                                          height=32))
    cam = SyntheticSource(SourceConfig(name="front.left", fps=25), cycle, "left",
                          trigger=listener)
    cam.open_device()
    listener.handle(serialize_tick(106, now + PERIOD_NS), now + PERIOD_NS)
    _, _, first = cam.read_frame()
    listener.handle(serialize_tick(107, now + 2 * PERIOD_NS), now + 2 * PERIOD_NS)
    _, _, second = cam.read_frame()
    assert (first, second) == (106, 107)


class _OpenFails(FrameSource):
    """A camera whose open fails after ``delay_s`` with a DeviceError naming it."""

    def __init__(self, name: str, delay_s: float) -> None:
        super().__init__(SourceConfig(name=name))
        self.delay_s = delay_s

    async def start(self) -> None:
        await asyncio.sleep(self.delay_s)
        raise DeviceError(f"camera {self.name} does not exist")


def test_a_pair_whose_cameras_both_fail_names_the_left_one_first(tmp_path: Path) -> None:
    # the right camera fails first in time; the error still names the left one, every run
    left, right = _OpenFails("L", 0.05), _OpenFails("R", 0.0)
    capture = StereoCapture(left, right, TriggerPairer("free", SLOP_NS))
    with pytest.raises(DeviceError, match="camera L"):
        asyncio.run(capture.recv())
    # one camera that opened is closed again when its partner cannot open
    good = open_source(_sequence(tmp_path, "left", 2), SourceConfig(name="front.left"))
    capture = StereoCapture(good, _OpenFails("R", 0.0), TriggerPairer("free", SLOP_NS))
    with pytest.raises(DeviceError, match="camera R"):
        asyncio.run(capture.recv())
    with pytest.raises(SourceEnded):
        asyncio.run(good.recv())
