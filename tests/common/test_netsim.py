"""Network simulator: spec parsing, seeded statistics against the spec, and the zmq proxy.

Statistical tolerances: the runs are seeded (so the asserts are deterministic), and each
tolerance is set at >= 4 standard errors of the estimator for the sample size used, so a
change of seed or of the draw order would still pass while a wrong model would not.
Timing runs use ``VirtualScheduler`` (exact virtual time) except the two real-time tests.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq
import zmq.asyncio
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import ConfigError, SourceEnded
from common.netsim import (
    Bottleneck,
    GilbertElliott,
    NetSpec,
    NetworkLink,
    VirtualScheduler,
    load_mahimahi_trace,
    star_network,
)
from common.netsim.proxy import NetsimProxy, NetsimProxyConfig

# ---------------------------------------------------------------------------------------
# spec parsing


def test_parse_the_readme_spec() -> None:
    spec = NetSpec.parse("rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%")
    assert spec.rate_bps == 100e6
    assert spec.delay_s == 0.005
    assert spec.jitter_s == 0.002 and spec.jitter_dist == "uniform"
    assert spec.loss == 0.001
    assert spec.gilbert is None and spec.reorder == 0.0 and spec.queue_bytes is None


@pytest.mark.parametrize("text, attr, value", [
    ("rate=1.5gbit", "rate_bps", 1.5e9),
    ("rate=64kbit/s", "rate_bps", 64e3),
    ("rate=800bit", "rate_bps", 800.0),
    ("delay=250us", "delay_s", 250e-6),
    ("delay=1.5s", "delay_s", 1.5),
    ("jitter=3ms:normal", "jitter_dist", "normal"),
    ("queue=64KiB", "queue_bytes", 65536),
    ("queue=1.5MB", "queue_bytes", 1_500_000),
    ("burst=3000B", "burst_bytes", 3000),
    ("reorder=2.5%", "reorder", 0.025),
    ("partition=1s-2s;3.5s-4s", "partitions_s", ((1.0, 2.0), (3.5, 4.0))),
    ("partition=5s-6s,partition=1s-2s", "partitions_s", ((1.0, 2.0), (5.0, 6.0))),
    ("", "rate_bps", None),
    ("none", "delay_s", 0.0),
])
def test_parse_fields_and_units(text: str, attr: str, value: object) -> None:
    assert getattr(NetSpec.parse(text), attr) == value


def test_parse_gilbert_elliott() -> None:
    spec = NetSpec.parse("loss=ge:p=1%,r=30%,rate=10mbit")
    assert spec.gilbert == GilbertElliott(p=0.01, r=0.3, loss_bad=1.0, loss_good=0.0)
    assert spec.rate_bps == 10e6
    spec = NetSpec.parse("loss=ge:p=2%,r=25%,bad=50%,good=0.1%")
    assert spec.gilbert == GilbertElliott(p=0.02, r=0.25, loss_bad=0.5, loss_good=0.001)
    assert math.isclose(spec.gilbert.mean_loss, 0.02 / 0.27 * 0.5 + 0.25 / 0.27 * 0.001)


@pytest.mark.parametrize("text", [
    "rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%",
    "loss=ge:p=1%,r=30%,bad=50%,rate=10kbit",
    "jitter=3ms:normal,reorder=2%,queue=64KiB,burst=3000B,partition=1s-2s;3.5s-4s",
    "rate=1.5gbit,delay=0.1ms,loss=0.007%",
])
def test_spec_string_round_trips(text: str) -> None:
    spec = NetSpec.parse(text)
    assert NetSpec.parse(str(spec)) == spec
    assert str(NetSpec.parse(str(spec))) == str(spec)


@pytest.mark.parametrize("text, field, words", [
    ("rate=100", "rate", "has no unit"),
    ("rate=100mb", "rate", "unknown unit 'mb'"),
    ("rate=0mbit", "rate", "positive"),
    ("dely=5ms", "dely", "unknown network spec field"),
    ("delay=5", "delay", "has no unit"),
    ("delay", "delay", "not 'field=value'"),
    ("jitter=2ms:cauchy", "jitter", "unknown distribution 'cauchy'"),
    ("loss=1", "loss", "percentage"),
    ("loss=101%", "loss", "outside 0%..100%"),
    ("loss=ge:p=1%", "loss", "lacks r"),
    ("loss=ge:q=1%", "loss", "unknown Gilbert-Elliott parameter 'q'"),
    ("p=1%", "p", "Gilbert-Elliott"),
    ("reorder=x%", "reorder", "percentage"),
    ("queue=64kbit", "queue", "unknown unit"),
    ("partition=3s-2s", "partition", "ends before it starts"),
    ("partition=3s", "partition", "START-END"),
    ("rate=5mbit,rate=6mbit", "rate", "given twice"),
])
def test_bad_spec_names_the_field_and_the_form(text: str, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        NetSpec.parse(text)
    assert info.value.key == field
    msg = str(info.value)
    assert words in msg
    assert "expected" in msg  # says what form is wanted


_SPEC_ALPHABET = "ratedlyjiuosqpbgmkKBMiG0123456789.%=,:;-_/ esn"


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=_SPEC_ALPHABET, max_size=40)
       | st.lists(st.sampled_from(["rate=", "delay=", "jitter=", "loss=ge:", "p=", "r=",
                                   "queue=", "partition=", "reorder=", "burst=", "1", "0.5",
                                   "ms", "mbit", "%", "kB", "s-", ",", ":normal", ";"]),
                  max_size=12).map("".join))
def test_any_spec_string_parses_or_raises_config_error(text: str) -> None:
    try:
        spec = NetSpec.parse(text)
    except ConfigError as exc:
        assert exc.key  # always names the offending field
    else:
        assert NetSpec.parse(str(spec)) == spec


def test_trace_file_parse_and_errors(tmp_path: Path) -> None:
    good = tmp_path / "t.trace"
    good.write_text("1\n1\n3\n10\n")
    assert load_mahimahi_trace(good) == (1, 1, 3, 10)
    spec = NetSpec.parse(f"trace={good},delay=1ms")
    assert spec.trace_ms == (1, 1, 3, 10) and spec.shapes_rate
    bad = tmp_path / "bad.trace"
    bad.write_text("5\n3\n")
    with pytest.raises(ConfigError, match="must not decrease"):
        NetSpec.parse(f"trace={bad}")
    with pytest.raises(ConfigError, match="cannot read"):
        NetSpec.parse(f"trace={tmp_path / 'missing'}")
    with pytest.raises(ConfigError, match="both 'rate' and 'trace'"):
        NetSpec.parse(f"rate=1mbit,trace={good}")


# ---------------------------------------------------------------------------------------
# seeded statistics in virtual time


def _stamp(v: VirtualScheduler, i: int, size: int = 16) -> list[bytes]:
    head = struct.pack("<dq", v.now(), i)
    return [head, b"\0" * max(0, size - len(head))]


def _run_periodic(spec: str, n: int, gap_s: float, size: int = 16, seed: int = 1
                  ) -> tuple[NetworkLink, list[tuple[int, float, float]]]:
    """Send n messages every gap_s; return (link, [(index, sent_s, delivered_s)])."""
    v = VirtualScheduler()
    out: list[tuple[int, float, float]] = []

    def got(parts: list[bytes]) -> None:
        sent, i = struct.unpack("<dq", parts[0])
        out.append((i, sent, v.now()))

    link = NetworkLink(spec, seed, scheduler=v, on_deliver=got)
    for i in range(n):
        v.call_at(i * gap_s, lambda i=i: link.send_nowait(_stamp(v, i, size)))
    v.run()
    return link, out


def test_rate_matches_spec_exactly_in_saturation() -> None:
    # 1000 x 10 kB offered at once into 10 Mbit/s: the last byte leaves after 8 s minus burst
    v = VirtualScheduler()
    times: list[float] = []
    link = NetworkLink("rate=10mbit", scheduler=v, on_deliver=lambda p: times.append(v.now()))
    for _ in range(1000):
        link.send_nowait([b"x" * 10_000])
    v.run()
    assert link.stats.delivered == 1000
    # throughput between first and last delivery (999 messages after the first)
    rate = 999 * 10_000 * 8 / (times[-1] - times[0])
    assert rate == pytest.approx(10e6, rel=1e-6)
    # serialisation of one message: 10 kB at 10 Mbit/s = 8 ms, less the 1500 B burst
    assert times[0] == pytest.approx((10_000 - 1500) * 8 / 10e6, rel=1e-9)


def test_delay_and_uniform_jitter_match_spec() -> None:
    link, out = _run_periodic("delay=5ms,jitter=2ms", 4000, 0.010)
    d = [(t - s) * 1e3 for _, s, t in out]
    assert len(d) == 4000
    # uniform on [3, 7] ms: mean 5 (se 0.018), sd 2/sqrt(3) = 1.155 (se ~0.009)
    assert statistics.fmean(d) == pytest.approx(5.0, abs=0.08)
    assert statistics.pstdev(d) == pytest.approx(2 / math.sqrt(3), rel=0.04)
    assert 3.0 <= min(d) < 3.05 and 6.95 < max(d) <= 7.0
    # FIFO: jitter alone never reorders
    assert [i for i, _, _ in out] == sorted(i for i, _, _ in out)
    assert link.stats.reordered == 0


def test_normal_jitter_sd_matches_spec() -> None:
    _, out = _run_periodic("delay=20ms,jitter=2ms:normal", 4000, 0.050)
    d = [(t - s) * 1e3 for _, s, t in out]
    assert statistics.fmean(d) == pytest.approx(20.0, abs=0.1)
    assert statistics.pstdev(d) == pytest.approx(2.0, rel=0.05)  # se of sd ~1.1%


def test_random_loss_matches_spec() -> None:
    link, out = _run_periodic("loss=1%", 40_000, 0.001)
    # se of the rate = sqrt(.01 * .99 / 40000) = 0.05 %-points
    assert link.stats.dropped_loss / 40_000 == pytest.approx(0.01, abs=0.002)
    assert link.stats.delivered + link.stats.dropped_loss == 40_000
    assert link.stats.dropped_queue == 0 and len(out) == link.stats.delivered


def test_gilbert_elliott_bursts_have_mean_length_one_over_r() -> None:
    v = VirtualScheduler()
    link = NetworkLink("loss=ge:p=1%,r=30%", 7, scheduler=v, on_deliver=lambda p: None)
    lost_flags = []
    n = 200_000
    for _ in range(n):
        before = link.stats.dropped_loss
        link.send_nowait([b"m"])
        lost_flags.append(link.stats.dropped_loss > before)
    v.run()
    bursts, run = [], 0
    for lost in lost_flags + [False]:
        if lost:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    # geometric run length, mean 1/r = 3.33, sd sqrt(1-r)/r = 2.79; ~1900 bursts -> se 0.064
    assert statistics.fmean(bursts) == pytest.approx(1 / 0.3, abs=0.3)
    # stationary loss p / (p + r) = 3.23 %, se ~0.1 %-points with this burstiness
    assert sum(lost_flags) / n == pytest.approx(0.01 / 0.31, abs=0.004)
    # random loss at the same mean has bursts near 1 / (1 - loss) = 1.03, far from 3.33
    assert max(bursts) > 10


def test_same_seed_same_run_other_seed_differs() -> None:
    spec = "delay=5ms,jitter=2ms,loss=5%"
    _, a = _run_periodic(spec, 500, 0.01, seed=3)
    _, b = _run_periodic(spec, 500, 0.01, seed=3)
    _, c = _run_periodic(spec, 500, 0.01, seed=4)
    assert a == b
    assert a != c


def test_reorder_overtakes_messages_in_flight() -> None:
    # delay 20 ms >> 1 ms gap: a reordered message (no propagation delay) overtakes ~20
    link, out = _run_periodic("delay=20ms,reorder=10%", 5000, 0.001)
    order = [i for i, _, _ in out]
    assert link.stats.reordered / 5000 == pytest.approx(0.10, abs=0.02)
    early = sum(1 for k in range(1, len(order)) if order[k] < order[k - 1])
    assert early > 0.5 * link.stats.reordered
    assert sorted(order) == list(range(5000))  # reordered, nothing lost


def test_queue_overflow_is_counted_apart_from_loss() -> None:
    v = VirtualScheduler()
    link = NetworkLink("rate=1mbit,queue=50kB", scheduler=v, on_deliver=lambda p: None)
    for _ in range(100):
        link.send_nowait([b"q" * 4_000, b"q" * 6_000])  # 10 kB, sized by the total length
    v.run()
    # 50 kB of queue holds 5 messages of 10 kB; the other 95 are tail-dropped
    assert link.stats.delivered == 5
    assert link.stats.dropped_queue == 95 and link.stats.dropped_loss == 0
    assert link.stats.delivered_bytes == 50_000


def test_bottleneck_is_shared_fairly_by_arrival() -> None:
    # two senders offering 80 Mbit/s each into one 100 Mbit/s switch port
    v = VirtualScheduler()
    bytes_at: dict[str, list[tuple[float, int]]] = {"a": [], "b": []}
    bottleneck, links = star_network(
        "rate=100mbit,delay=1ms", ["a", "b"], scheduler=v,
        on_deliver=lambda name: (lambda p: bytes_at[name].append((v.now(), len(p[0])))))
    assert bottleneck is not None and links["a"].spec.rate_bps is None
    size, gap = 10_000, 10_000 * 8 / 80e6
    for k in range(2000):
        v.call_at(k * gap, lambda: links["a"].send_nowait([b"a" * size]))
        v.call_at(k * gap + gap / 2, lambda: links["b"].send_nowait([b"b" * size]))
    v.run()
    every = sorted(bytes_at["a"] + bytes_at["b"])
    total_rate = sum(n for _, n in every[1:]) * 8 / (every[-1][0] - every[0][0])
    assert total_rate == pytest.approx(100e6, rel=0.005)
    got_a, got_b = len(bytes_at["a"]), len(bytes_at["b"])
    assert got_a == got_b == 2000  # unbounded queue: everything arrives, just later
    assert bottleneck.forwarded == 4000


def test_bottleneck_queue_drops_count_on_the_feeding_link() -> None:
    v = VirtualScheduler()
    neck = Bottleneck("rate=8mbit,queue=20kB", scheduler=v)
    a = NetworkLink("", 1, bottleneck=neck, scheduler=v, on_deliver=lambda p: None)
    b = NetworkLink("", 2, bottleneck=neck, scheduler=v, on_deliver=lambda p: None)
    for _ in range(10):
        a.send_nowait([b"x" * 10_000])
        b.send_nowait([b"y" * 10_000])
    v.run()
    assert neck.dropped_queue == a.stats.dropped_queue + b.stats.dropped_queue > 0
    assert a.stats.delivered + b.stats.delivered == neck.forwarded == 20 - neck.dropped_queue
    with pytest.raises(ConfigError, match="only rate"):
        Bottleneck("rate=1mbit,delay=5ms")


def test_mahimahi_trace_rate_and_opportunities(tmp_path: Path) -> None:
    trace = tmp_path / "12mbit.trace"
    trace.write_text("".join(f"{ms}\n" for ms in range(1, 11)))  # 1500 B per ms, period 10
    spec = NetSpec.parse(f"trace={trace}")
    v = VirtualScheduler()
    times: list[float] = []
    link = NetworkLink(spec, scheduler=v, on_deliver=lambda p: times.append(v.now()))
    link.send_nowait([b"z" * 3000])  # needs two opportunities: 1 ms and 2 ms
    v.run()
    assert times == [pytest.approx(0.002)]
    times.clear()
    v.call_at(1.0, lambda: [link.send_nowait([b"z" * 15_000]) for _ in range(100)])
    v.run()
    rate = 99 * 15_000 * 8 / (times[-1] - times[0])
    assert rate == pytest.approx(12e6, rel=1e-6)


def test_partition_window_drops_then_heals_without_backlog() -> None:
    link, out = _run_periodic("delay=5ms,partition=1s-2s", 300, 0.010)
    sent_in_window = [s for _, s, _ in out if 1.0 <= s < 2.0]
    arrived_in_window = [t for _, _, t in out if 1.0 <= t < 2.0]
    assert sent_in_window == [] and arrived_in_window == []
    assert link.stats.dropped_partition == 100
    first_after = min(t for _, _, t in out if t >= 2.0)
    assert first_after == pytest.approx(2.005, abs=1e-9)  # the first message sent after heal
    assert link.stats.delivered == 200


def test_manual_partition_and_heal() -> None:
    v = VirtualScheduler()
    got: list[float] = []
    link = NetworkLink("delay=10ms", scheduler=v, on_deliver=lambda p: got.append(v.now()))
    link.send_nowait([b"a"])
    v.run(0.005)
    link.set_partitioned(True)  # the message on the wire is lost with the cut
    link.send_nowait([b"b"])
    v.run(0.1)
    link.set_partitioned(False)
    link.send_nowait([b"c"])
    v.run()
    assert got == [pytest.approx(0.110)]
    assert link.stats.dropped_partition == 2


def test_partitioning_one_pair_leaves_the_others_alone() -> None:
    v = VirtualScheduler()
    got: dict[str, list[float]] = {"a": [], "b": []}
    _, links = star_network("rate=100mbit,delay=1ms", ["a", "b"], scheduler=v,
                            on_deliver=lambda n: (lambda p: got[n].append(v.now())))
    for k in range(100):
        for link in links.values():
            v.call_at(k * 0.02, link.send_nowait, [b"f" * 10_000])
    v.call_at(0.5, links["a"].set_partitioned, True)
    v.call_at(1.0, links["a"].set_partitioned, False)
    v.run()
    assert len(got["b"]) == 100 and links["b"].stats.dropped == 0
    assert not any(0.5 <= t < 1.0 for t in got["a"])
    # resumes with the first frame sent after healing, no stale backlog
    assert min(t for t in got["a"] if t >= 1.0) < 1.0 + 0.02 + 0.002
    # 25 sent during the cut + the one sent at 0.5 s (just before it), on the wire at the cut
    assert links["a"].stats.dropped_partition == 26


def test_five_pairs_at_25fps_cost_little() -> None:
    # one simulated minute of the studio load: 5 x 25 fps x 100 kB through a 100 Mbit/s switch
    v = VirtualScheduler()
    delivered = []
    _, links = star_network("rate=100mbit,delay=2ms,jitter=1ms", [f"p{i}" for i in range(5)],
                            scheduler=v, on_deliver=lambda n: delivered.append)
    payload = [b"h" * 200, b"c" * 70_000, b"d" * 29_800]
    for k in range(25 * 60):
        for link in links.values():
            v.call_at(k / 25, link.send_nowait, payload)
    t0 = time.process_time()
    v.run()
    cpu_s = time.process_time() - t0
    assert len(delivered) == 5 * 25 * 60
    assert cpu_s < 2.0  # typically ~0.05 s: far below one core for 60 s of traffic


# ---------------------------------------------------------------------------------------
# real time (asyncio loop)


def test_asyncio_link_delivers_at_the_delay_in_real_time() -> None:
    asyncio.run(asyncio.wait_for(_asyncio_link_delivers_at_the_delay_in_real_time(), 10))


async def _asyncio_link_delivers_at_the_delay_in_real_time() -> None:
    link = NetworkLink("delay=30ms,jitter=5ms", seed=2)
    delays: list[float] = []
    loop = asyncio.get_running_loop()

    async def sender() -> None:
        for _ in range(10):
            await link.send([struct.pack("<d", loop.time()), b"payload"])
            await asyncio.sleep(0.01)

    async def receiver() -> None:
        async for parts in link:
            delays.append(loop.time() - struct.unpack("<d", parts[0])[0])
            if len(delays) == 10:
                link.close()

    await asyncio.wait_for(asyncio.gather(sender(), receiver()), 5)
    assert len(delays) == 10
    assert min(delays) >= 0.025 - 1e-3  # never early (delay - jitter)
    assert statistics.median(delays) < 0.030 + 0.025  # generous: shared, loaded CPU
    with pytest.raises(SourceEnded):
        await link.recv()
    link.close()  # idempotent


def test_close_cancels_in_flight() -> None:
    asyncio.run(asyncio.wait_for(_close_cancels_in_flight(), 10))


async def _close_cancels_in_flight() -> None:
    link = NetworkLink("delay=10s")
    await link.send([b"never"])
    link.close()
    assert link.stats.dropped_closed == 1 and link.stats.in_flight == 0
    with pytest.raises(RuntimeError, match="closed"):
        await link.send([b"x"])


# ---------------------------------------------------------------------------------------
# the proxy, with real zmq sockets on loopback


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _with_context(coro_fn):  # type: ignore[no-untyped-def]
    """Run ``coro_fn(ctx)`` on a fresh event loop with its own zmq asyncio context."""
    async def body() -> None:
        ctx = zmq.asyncio.Context()
        try:
            await coro_fn(ctx)
        finally:
            ctx.term()
    asyncio.run(asyncio.wait_for(body(), 20))


def test_proxy_forwards_multipart_with_the_simulated_delay() -> None:
    _with_context(_proxy_forwards_multipart_with_the_simulated_delay)


async def _proxy_forwards_multipart_with_the_simulated_delay(actx: zmq.asyncio.Context) -> None:
    server = actx.socket(zmq.PULL)
    server.setsockopt(zmq.LINGER, 0)
    fwd_port = server.bind_to_random_port("tcp://127.0.0.1")
    proxy = NetsimProxy(NetsimProxyConfig(listen="tcp://127.0.0.1:*",
                                          forward=f"tcp://127.0.0.1:{fwd_port}",
                                          spec=NetSpec.parse("delay=40ms,loss=ge:p=0%,r=50%")))
    await proxy.start()
    client = actx.socket(zmq.PUSH)
    client.setsockopt(zmq.LINGER, 0)
    client.connect(proxy.listen_endpoint)
    loop = asyncio.get_running_loop()
    try:
        # wait until both hops are connected (the proxy drops frames for an absent server)
        warmups = 0
        while True:
            await client.send_multipart([b"warm-up"])
            warmups += 1
            if await server.poll(100):
                break
        while await server.poll(100):
            await server.recv_multipart()
        got: list[tuple[int, float, list[int]]] = []

        async def send() -> None:
            for i in range(20):
                await client.send_multipart([struct.pack("<dI", loop.time(), i), b"c" * 1000,
                                             b"d" * 500])
                await asyncio.sleep(0.005)

        async def receive() -> None:  # concurrently, so arrival times are read on arrival
            for _ in range(20):
                parts = await asyncio.wait_for(server.recv_multipart(), 3)
                sent, i = struct.unpack("<dI", parts[0])
                got.append((i, loop.time() - sent, [len(p) for p in parts[1:]]))

        await asyncio.gather(send(), receive())
    finally:
        stats = await proxy.stop()
        client.close()
        server.close()
    assert [i for i, _, _ in got] == list(range(20))
    assert all(sizes == [1000, 500] for _, _, sizes in got)
    delays = [d for _, d, _ in got]
    assert min(delays) >= 0.040 - 1e-3
    assert statistics.median(delays) < 0.040 + 0.030
    assert stats.received == 20 + warmups
    assert stats.forwarded + stats.dropped_forward == stats.received
    assert stats.received_bytes == 20 * (12 + 1500) + warmups * len(b"warm-up")
    assert stats.link["delivered"] == 20 + warmups


def test_proxy_drops_instead_of_queueing_for_an_absent_server() -> None:
    _with_context(_proxy_drops_instead_of_queueing_for_an_absent_server)


async def _proxy_drops_instead_of_queueing_for_an_absent_server(actx: zmq.asyncio.Context) -> None:
    proxy = NetsimProxy(NetsimProxyConfig(listen="tcp://127.0.0.1:*",
                                          forward=f"tcp://127.0.0.1:{_free_port()}",
                                          spec=NetSpec.parse("loss=50%"), seed=5))
    await proxy.start()
    client = actx.socket(zmq.PUSH)
    client.setsockopt(zmq.LINGER, 0)
    client.connect(proxy.listen_endpoint)
    try:
        for _ in range(40):
            await client.send_multipart([b"frame"])
        for _ in range(100):
            if proxy.stats.received == 40:
                break
            await asyncio.sleep(0.02)
    finally:
        stats = await proxy.stop()
        client.close()
    assert stats.received == 40
    assert stats.forwarded == 0
    assert stats.link["dropped_loss"] + stats.dropped_forward == 40
    assert 8 <= stats.link["dropped_loss"] <= 32  # binomial(40, .5), > 4 sd either side


def test_relief_netsim_cli_runs_and_prints_stats_on_sigterm(tmp_path: Path) -> None:
    listen, forward = _free_port(), _free_port()
    ctx = zmq.Context()
    server = ctx.socket(zmq.PULL)
    server.setsockopt(zmq.LINGER, 0)
    server.bind(f"tcp://127.0.0.1:{forward}")
    stats_path = tmp_path / "netsim.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "common.app.cli", "netsim", "--listen", f"tcp://127.0.0.1:{listen}",
         "--forward", f"tcp://127.0.0.1:{forward}", "--net", "rate=100mbit,delay=2ms",
         "--stats", str(stats_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    client = ctx.socket(zmq.PUSH)
    client.setsockopt(zmq.LINGER, 0)
    client.connect(f"tcp://127.0.0.1:{listen}")
    try:
        received = 0
        deadline = time.monotonic() + 20
        poller = zmq.Poller()
        poller.register(server, zmq.POLLIN)
        while received < 5 and time.monotonic() < deadline:
            client.send_multipart([b"hello", b"x" * 1000])
            if poller.poll(200):
                server.recv_multipart()
                received += 1
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()
        server.close()
        ctx.term()
    assert received == 5, err
    assert proc.returncode == 0, err
    assert "relief netsim: received" in out and "forwarded" in out
    import json
    stats = json.loads(stats_path.read_text())
    assert stats["forwarded"] >= 5 and stats["link"]["dropped_loss"] == 0


def test_relief_netsim_cli_rejects_bad_spec() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "common.app.cli", "netsim", "--listen", "tcp://127.0.0.1:1",
         "--forward", "tcp://127.0.0.1:2", "--net", "rate=fast"],
        capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert "rate" in proc.stderr and "expected" in proc.stderr
