"""``relief bench transport``: PUSH/PULL against PUB/SUB for the client -> server stream.

The question the capture client's socket choice must answer: when the server stalls (a GC
pause, a slow frame, a restart), what reaches it afterwards? A sender streams 25 fps of
frame-sized messages over loopback TCP to a receiver that stops reading for ``--stall``
seconds every few seconds. For each socket pattern (with the high-water marks the client
uses) it reports how many frames were dropped, and how old the frames are that arrive
right after each stall — a backlog of stale frames shows up as age in the seconds — plus
the sender's RSS growth. The client uses the pattern this shows to lose old frames, not
time.
"""

from __future__ import annotations

import resource
import statistics
import threading
import time
from collections.abc import Sequence
from typing import Any

import zmq

from common.app.launch import free_port
from common.bench import bench_parser, format_table, write_report


def _run(pattern: str, *, hwm: int, fps: float, size: int, seconds: float, stall_s: float,
         every_s: float, immediate: bool) -> dict[str, Any]:
    ctx = zmq.Context()
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    if pattern == "push":
        rx, tx = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
    else:
        rx, tx = ctx.socket(zmq.SUB), ctx.socket(zmq.PUB)
        rx.setsockopt(zmq.SUBSCRIBE, b"")
    for s in (rx, tx):
        s.setsockopt(zmq.LINGER, 0)
    rx.setsockopt(zmq.RCVHWM, hwm)
    rx.setsockopt(zmq.RCVBUF, 256 * 1024)
    tx.setsockopt(zmq.SNDHWM, hwm)
    tx.setsockopt(zmq.SNDBUF, 256 * 1024)
    if immediate and pattern == "push":
        tx.setsockopt(zmq.IMMEDIATE, 1)
    rx.bind(addr)
    tx.connect(addr)
    time.sleep(0.3)
    payload = bytes(size)
    sent = dropped = 0
    ages_after_stall: list[float] = []
    catch_up_s: list[float] = []
    stale_after_stall: list[int] = []
    received = 0
    stop = threading.Event()
    stalled = threading.Event()
    t0 = time.monotonic()

    def receive() -> None:
        nonlocal received
        poller = zmq.Poller()
        poller.register(rx, zmq.POLLIN)
        just_resumed = False
        resumed_at = 0.0
        stale = 0
        catching_up = False
        while not stop.is_set():
            t = time.monotonic() - t0
            if t % every_s < stall_s and t > every_s / 2:
                stalled.set()
                time.sleep(0.005)
                just_resumed = True
                continue
            if just_resumed:
                resumed_at, stale, catching_up, just_resumed = time.monotonic(), 0, True, False
                first = True
            stalled.clear()
            if not poller.poll(20):
                continue
            stamp, _ = rx.recv_multipart()
            received += 1
            now = time.monotonic()
            age = now - float(stamp.decode())
            if catching_up:
                if first:
                    ages_after_stall.append(age)
                    first = False
                if age > 2 * period:
                    stale += 1
                else:   # a fresh frame: the stall's backlog is gone
                    catch_up_s.append(now - resumed_at)
                    stale_after_stall.append(stale)
                    catching_up = False

    period = 1.0 / fps
    thread = threading.Thread(target=receive, daemon=True)
    thread.start()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    i = 0
    while time.monotonic() - t0 < seconds:
        due = t0 + i * period
        time.sleep(max(0.0, due - time.monotonic()))
        try:
            tx.send_multipart([f"{time.monotonic():.6f}".encode(), payload], flags=zmq.NOBLOCK)
            sent += 1
        except zmq.Again:
            dropped += 1
        i += 1
    time.sleep(0.5)
    stop.set()
    thread.join(2)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rx.close()
    tx.close()
    ctx.term()
    attempted = sent + dropped
    return {"pattern": pattern, "hwm": hwm, "immediate": immediate, "fps": fps,
            "message_bytes": size, "stall_s": stall_s, "attempted": attempted,
            "sender_dropped": dropped, "received": received,
            "lost_total": attempted - received,
            "age_after_stall_ms_median": (statistics.median(ages_after_stall) * 1e3
                                          if ages_after_stall else None),
            "stale_frames_after_stall": (statistics.median(stale_after_stall)
                                         if stale_after_stall else None),
            "catch_up_ms": statistics.median(catch_up_s) * 1e3 if catch_up_s else None,
            "rss_growth_kb": rss1 - rss0}


def main(argv: Sequence[str]) -> int:
    parser = bench_parser("transport", __doc__, json_required=True,
                          quick="7 s per pattern instead of 16 s")
    parser.add_argument("--size", type=int, default=60_000, help="message bytes")
    args = parser.parse_args(list(argv))
    seconds = 7.0 if args.quick else 16.0
    results = []
    for pattern, hwm, immediate in (("push", 2, True), ("push", 1000, False),
                                    ("pub", 2, False), ("pub", 1000, False)):
        results.append(_run(pattern, hwm=hwm, fps=25.0, size=args.size, seconds=seconds,
                            stall_s=1.0, every_s=3.0, immediate=immediate))
    write_report(args.json, results, bench="transport")
    print(format_table(results, ("pattern", "hwm", "immediate", "attempted", "sender_dropped",
                                 "received", "lost_total", "age_after_stall_ms_median",
                                 "stale_frames_after_stall", "catch_up_ms", "rss_growth_kb")))
    return 0
