"""The render PC's feed: recordings of the real client chain played into a server at studio load.

``relief bench e2e --render-pc`` measures the render server alone, as the studio's render PC
runs it, so whatever feeds it must cost as little CPU as possible on the same cores. The
studio network is therefore modelled *ahead of time*: every frame's capture instant (all
pairs on one hardware trigger, ``period`` apart), its send instant (capture plus the capture
-> send interval its recording holds) and its arrival at the render PC (the scene's ``--net``
spec run through ``common.netsim`` on a ``VirtualScheduler``: the shared studio switch, each
pair's link, their delays and drops) are computed when the plan is made. The feed then only
sleeps until each arrival and sends the recorded message on that pair's own ZeroMQ socket,
with its header re-stamped (capture and send times moved to now, keeping both intervals);
the payloads go out as recorded, never re-encoded. No proxy, no event loop, no per-byte work.

By default (``timing="steady"``) every frame leaves its client the recordings' median capture
-> send interval after its capture, so the five frames of a tick reach the switch together
and the render PC is measured alone: how far one client's frames lag behind the others is the
client PC's figure (its capture -> send p95), summed into the studio's budget apart.
``timing="recorded"`` keeps each frame's own recorded interval instead (the clients' jitter,
as recorded on this host, included). The studio delivers a frame set per trigger tick; a
recording made on a shared host may lack frames its client lost (the client PC's figure
counts those). The plan keeps the trigger
indices every recording holds and numbers them anew, so the render PC gets 5 complete pairs
per tick at the recorded rate; the sets left out are reported (``sets_left_out``), and the
plan loops over the recordings until the run's duration with indices counting upward.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from common.bench.timing import process_cpu_s
from common.cliargs import summary
from common.errors import ConfigError
from common.netsim import VirtualScheduler, star_network
from common.protocol import wire
from common.protocol.tracks import load_track


@dataclass(frozen=True)
class Recorded:
    """One pair's recording: frames by trigger index (their parts and capture -> send
    interval), its hello (if any) and its frame period."""

    pair: str
    frames: dict[int, tuple[list[bytes], int]]
    hello: list[bytes] | None
    period_ns: int
    counters: dict[str, Any] | None


def load_recording(path: Path) -> Recorded:
    """One pair's recording as the feed sends it (``common.protocol.tracks.load_track``:
    every message checked by ``wire.parse`` once): its frames, last hello and counters."""
    track = load_track(path)
    hellos = track.control(wire.ClientHello)
    return Recorded(track.name, {e.trigger: (e.parts, e.interval_ns) for e in track.entries
                                 if e.trigger is not None},
                    hellos[-1] if hellos else None, track.period_ns, track.client_counters)


@dataclass(order=True)
class Delivery:
    """One message's arrival at the render PC: ``due_ns`` after the feed's start."""

    due_ns: int
    seq: int
    pair: str = field(compare=False)
    parts: list[bytes] = field(compare=False)
    #: arrival - capture and arrival - send (ns); None for a control message
    since_capture_ns: int | None = field(compare=False, default=None)
    since_send_ns: int | None = field(compare=False, default=None)
    trigger_index: int | None = field(compare=False, default=None)


@dataclass
class FeedPlan:
    """Every message of the run in arrival order, and what the model says about them."""

    deliveries: list[Delivery]
    pairs: list[str]
    sets: int
    sets_left_out: int
    first_index: int
    last_index: int
    #: per delivered frame: send -> arrival (ns), the modelled network
    network_ns: list[int]
    link_stats: dict[str, dict[str, int]]
    period_ns: int
    timing: str = "steady"
    #: the median recorded capture -> send interval (ms): each frame's with "steady" timing
    client_interval_ms: float = 0.0


def plan_feed(recordings: Sequence[Recorded], *, duration_s: float, net: str = "",
              seed: int = 0, lead_in_s: float = 0.3, timing: str = "steady") -> FeedPlan:
    """The run's deliveries: the trigger indices every recording holds, numbered anew from
    0 and looped up to ``duration_s``; frame k of every pair captured at ``lead_in_s`` + k
    periods, sent the recordings' median capture -> send interval later (``timing``
    "steady") or its own recorded one ("recorded"), delivered as ``net`` (a
    ``common.netsim`` spec; empty: at once) says, or dropped by it."""
    if timing not in ("steady", "recorded"):
        raise ConfigError(f"feed timing must be 'steady' or 'recorded', got '{timing}'",
                          key="--client-timing")
    names = [r.pair for r in recordings]
    if len(set(names)) != len(names):
        raise ConfigError(f"two recordings are of the same pair: {names}",
                          hint="give one recording per pair")
    periods = {r.period_ns for r in recordings}
    if max(periods) - min(periods) > min(periods) // 100:
        raise ConfigError("the recordings have different frame rates",
                          hint="record every pair of one scene at its rate")
    period = recordings[0].period_ns
    shared = sorted(set.intersection(*(set(r.frames) for r in recordings)))
    span = max(max(r.frames) for r in recordings) - min(min(r.frames) for r in recordings) + 1
    if not shared:
        raise ConfigError("the recordings share no trigger index",
                          hint="record the pairs of one scene with relief record")
    n_sets = max(1, int(duration_s * 1e9 // period))
    steady = int(np.median([iv for r in recordings for _, iv in r.frames.values()]))
    sched = VirtualScheduler()
    arrivals: list[Delivery] = []
    seq = 0
    sent: dict[int, tuple[str, int, int, list[bytes], int]] = {}

    def on_deliver(name: str) -> Any:
        def deliver(parts: list[bytes]) -> None:
            key = int.from_bytes(parts[0][:8], "little")
            pair, index, capture_ns, real, send_ns = sent.pop(key)
            now = int(round(sched.now() * 1e9))
            arrivals.append(Delivery(now, key, pair, real, now - capture_ns, now - send_ns,
                                     index))
        return deliver

    links = star_network(net, names, seed=seed, scheduler=sched,
                         on_deliver=on_deliver)[1] if net else {}
    for k in range(n_sets):
        source = shared[k % len(shared)]
        capture_ns = int(lead_in_s * 1e9) + k * period
        for r in recordings:
            parts, interval = r.frames[source]
            if timing == "steady":
                interval = steady
            send_ns = capture_ns + interval
            seq += 1
            if not links:
                arrivals.append(Delivery(send_ns, seq, r.pair, parts, interval, 0, k))
                continue
            sent[seq] = (r.pair, k, capture_ns, parts, send_ns)
            size = sum(len(p) for p in parts)
            # the link sizes a message by its bytes: a stand-in of that size carries the key
            stand_in = [seq.to_bytes(8, "little"), bytes(max(0, size - 8))]
            sched.call_at(send_ns / 1e9, links[r.pair].send_nowait, stand_in)
    sched.run()
    network = [d.since_send_ns for d in arrivals if d.since_send_ns is not None]
    # each pair says hello before its first frame, as a client does when it connects
    hellos = [Delivery(0, -i - 1, r.pair, r.hello) for i, r in enumerate(recordings)
              if r.hello is not None]
    stats = {name: link.stats.as_dict() for name, link in links.items()}
    for link in links.values():
        link.close()
    return FeedPlan(deliveries=hellos + sorted(arrivals), pairs=names, sets=n_sets,
                    sets_left_out=span - len(shared), first_index=0, last_index=n_sets - 1,
                    network_ns=network, link_stats=stats, period_ns=period,
                    timing=timing, client_interval_ms=steady / 1e6)


def restamp(parts: list[bytes], delivery: Delivery, index: int, now_ns: int) -> list[bytes]:
    """The recorded message with its trigger index and capture / send instants moved so it
    arrives ``now_ns`` (wall clock) as the plan says: only the small header is packed again."""
    if delivery.since_capture_ns is None:
        return parts
    header = msgpack.unpackb(parts[0], raw=False)
    header["trigger_index"] = index
    header["capture_ns"] = now_ns - delivery.since_capture_ns
    header["send_ns"] = now_ns - (delivery.since_send_ns or 0)
    return [msgpack.packb(header, use_bin_type=True), *parts[1:]]


def feed(plan: FeedPlan, server: str, *, context: zmq.Context | None = None,
         settle_s: float = 0.3) -> dict[str, Any]:
    """Send every delivery at its instant, one PUSH socket per pair; returns what happened
    (sent, refused by a full socket, late sends, the feed's own CPU time)."""
    ctx = context or zmq.Context.instance()
    socks: dict[str, zmq.Socket] = {}
    for name in plan.pairs:
        s = ctx.socket(zmq.PUSH)
        s.setsockopt(zmq.SNDHWM, 8)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.IMMEDIATE, 1)
        s.connect(server)
        socks[name] = s
    time.sleep(settle_s)   # the connections up before the first due message
    if plan.deliveries:   # the first message is checked as the receiver will check it
        d0 = next((d for d in plan.deliveries if d.since_capture_ns is not None), None)
        if d0 is not None:
            wire.parse(restamp(d0.parts, d0, 0, time.time_ns()))
    sent = dict.fromkeys(plan.pairs, 0)
    busy = dict.fromkeys(plan.pairs, 0)
    late_ns: list[int] = []
    cpu0 = process_cpu_s()
    start = time.monotonic_ns()
    for d in plan.deliveries:
        wait = (start + d.due_ns - time.monotonic_ns()) / 1e9
        if wait > 0:
            time.sleep(wait)
        else:
            late_ns.append(-int(wait * 1e9))
        index = d.trigger_index if d.trigger_index is not None else 0
        try:
            socks[d.pair].send_multipart(restamp(d.parts, d, index, time.time_ns()),
                                         flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            busy[d.pair] += 1
            continue
        sent[d.pair] += 1
    seconds = (time.monotonic_ns() - start) / 1e9
    cpu1 = process_cpu_s()
    for s in socks.values():
        s.close(linger=0)
    cpu = cpu1 - cpu0
    late = np.asarray(late_ns, float) / 1e6
    return {"sent": sent, "dropped_busy": busy, "seconds": seconds, "cpu_s": cpu,
            "cpu_pct_of_core": 100.0 * cpu / max(seconds, 1e-9),
            "late_sends": len(late_ns),
            "late_ms_p95": float(np.percentile(late, 95)) if late.size else 0.0}


def plan_summary(plan: FeedPlan) -> dict[str, Any]:
    """The plan's figures for the bench record: sets, the network's delay and drops."""
    net = np.asarray(plan.network_ns, float) / 1e6
    dropped = sum(int(s.get("dropped", 0)) for s in plan.link_stats.values())
    return {"sets": plan.sets, "sets_left_out": plan.sets_left_out,
            "first_index": plan.first_index, "last_index": plan.last_index,
            "network_ms_p50": float(np.percentile(net, 50)) if net.size else 0.0,
            "network_ms_p95": float(np.percentile(net, 95)) if net.size else 0.0,
            "network_ms_max": float(net.max()) if net.size else 0.0,
            "network_dropped": dropped, "link": plan.link_stats, "timing": plan.timing,
            "client_interval_ms": plan.client_interval_ms}


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m common.app.render_pc_feed",
                                     description=summary(__doc__))
    parser.add_argument("recordings", nargs="+", help="recording files, one per pair")
    parser.add_argument("--server", required=True, help="the render server's address")
    parser.add_argument("--net", default="", help="the studio network (common.netsim spec)")
    parser.add_argument("--duration", type=float, required=True, help="seconds of frame sets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--client-timing", choices=("steady", "recorded"), default="steady",
                        help="frames leave their clients the median recorded interval after "
                             "capture (steady) or each its own (recorded)")
    parser.add_argument("--stats", required=True, help="write the feed's figures here (JSON)")
    args = parser.parse_args(list(argv))
    t0 = time.perf_counter()
    plan = plan_feed([load_recording(Path(p)) for p in args.recordings],
                     duration_s=args.duration, net=args.net, seed=args.seed,
                     timing=args.client_timing)
    out = {**plan_summary(plan), "plan_s": time.perf_counter() - t0}
    out.update(feed(plan, args.server))
    Path(args.stats).write_text(json.dumps(out))
    print(json.dumps({k: out[k] for k in ("sets", "sent", "cpu_pct_of_core", "network_ms_p95")}))
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main(sys.argv[1:]))
