"""``relief replay``: play recordings into a server as if their clients were live.

Each recording (one per pair) gets its own ZeroMQ PUSH socket, like a real client. The
pairs replay as a hardware-triggered studio captures: frame ``k`` of every pair is captured
at the same instant (``k`` frame periods after a shared origin) and sent as long after it
as its recording says — a recording made through the real client pipeline keeps each
frame's real capture -> send interval (rectify, matte, stereo, encode on the recording
machine), so the server's latency is from the capture instant. A ground-truth recording
(``relief record --depth gt``) has send = capture: its latency is send -> display, and the
replay says so (``latency_from`` per pair: ``capture`` or ``send``). ``--speed`` scales time
and ``--loop`` repeats, with trigger indices continuing upward so the server never takes a
replayed frame for a late one. Every frame is re-stamped when it is sent — capture time =
now - its recorded interval, send time = now. Frames the recording lacks (the client lost
them while recording) are counted as ``recorded_gaps``, with the client's own counters of
why when the recording carries them (``relief record`` appends them). With ``--net`` the
messages go through the in-process network simulator: a shared bottleneck (the studio
switch) and one link per pair. Non-frame records (hello, stats) are passed through
unchanged, right after the frame before them.

``--scene S`` secures every pair's socket as that pair's live client would be
(``common.protocol.security``: the scene's keys_dir, the pair's own client key), so a
rehearsal runs against the studio server as it is configured; each socket's handshake is
watched (``capture_client.sender.HandshakeWatch``) and a server that refuses a pair ends
the replay with one line naming the key files and exit status 2, instead of sending
nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import heapq
import json
import logging
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq

from capture_client.sender import WATCHED_EVENTS, ClientRejected, HandshakeWatch
from common.cliargs import summary
from common.errors import ConfigError
from common.netsim import NetworkLink, star_network
from common.protocol import wire
from common.protocol.security import SecurityConfig, configure_client_socket
from common.protocol.tracks import Track, load_track

log = logging.getLogger(__name__)


@dataclass
class ReplayStats:
    sent: dict[str, int] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=dict)
    dropped_busy: dict[str, int] = field(default_factory=dict)
    recorded_gaps: dict[str, int] = field(default_factory=dict)
    send_times_ns: dict[str, list[int]] = field(default_factory=dict)
    link: dict[str, dict[str, int]] = field(default_factory=dict)
    latency_from: dict[str, str] = field(default_factory=dict)
    client_counters: dict[str, dict[str, int | float] | None] = field(default_factory=dict)
    loops: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        total_bytes = sum(self.bytes.values())
        return {"sent": self.sent, "bytes": self.bytes, "dropped_busy": self.dropped_busy,
                "frames_sent": sum(self.sent.values()), "bytes_total": total_bytes,
                "recorded_gaps": self.recorded_gaps, "latency_from": self.latency_from,
                "client_counters": self.client_counters,
                "mbit_per_s": total_bytes * 8 / 1e6 / self.seconds if self.seconds else 0.0,
                "loops": self.loops, "seconds": self.seconds, "link": self.link}


class Replayer:
    """Schedules every track's records on one clock and sends them (through the netsim)."""

    def __init__(self, tracks: list[Track], server: str, *, net: str = "", speed: float = 1.0,
                 loop: bool = False, duration_s: float | None = None, seed: int = 0,
                 context: zmq.Context | None = None,
                 security: SecurityConfig | None = None) -> None:
        names = [t.name for t in tracks]
        if len(set(names)) != len(names):
            raise ConfigError(f"two recordings are of the same pair: {names}",
                              hint="give one recording per pair")
        if speed <= 0:
            raise ConfigError(f"must be positive, got {speed}", key="--speed")
        periods = {t.period_ns for t in tracks}
        if max(periods) - min(periods) > min(periods) // 100:
            raise ConfigError(f"the recordings have different frame rates "
                              f"({', '.join(f'{1e9 / p:.2f}' for p in sorted(periods))} fps)",
                              hint="replay recordings of one scene together")
        self.tracks = tracks
        self.server = server
        self.net = net
        self.speed = speed
        self.loop = loop
        self.duration_s = duration_s
        self.seed = seed
        # without a scene: plain sockets, as before keys existed (a CURVE server's refusal
        # is still caught by the handshake watch and named)
        self.security = security or SecurityConfig(mode="plain")
        if security is not None:
            security.check_endpoint(server, role="client")
        for t in tracks:   # every pair's key file, before any socket exists
            self.security.check_keys(role="client", key_name=t.name)
        self.stats = ReplayStats()
        # plain sockets: a NOBLOCK send never waits, so it is safe on the event loop, and
        # its zmq.Again is raised here (an asyncio socket would hide it in a future)
        self._ctx = context or zmq.Context.instance()
        self._socks: dict[str, zmq.Socket] = {}
        self._links: dict[str, NetworkLink] = {}
        self._monitors: dict[str, tuple[zmq.Socket, HandshakeWatch]] = {}
        self._stop = asyncio.Event()
        #: why the server refused a pair's socket (the replay stopped), if it did
        self.rejection: ClientRejected | None = None

    def stop(self) -> None:
        self._stop.set()

    def _open(self) -> None:
        for t in self.tracks:
            s = self._ctx.socket(zmq.PUSH)
            s.setsockopt(zmq.SNDHWM, 4)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.IMMEDIATE, 1)
            configure_client_socket(s, self.security, t.name)
            watch = HandshakeWatch(self.server, self.security, t.name,
                                   who=f"pair '{t.name}' (replay)",
                                   on_rejected=self._rejected,
                                   plain_hint="pass the studio's scene: --scene S.toml (its "
                                              "keys_dir holds the keys)")
            self._monitors[t.name] = (s.get_monitor_socket(WATCHED_EVENTS), watch)
            s.connect(self.server)
            self._socks[t.name] = s
            self.stats.sent[t.name] = 0
            self.stats.bytes[t.name] = 0
            self.stats.dropped_busy[t.name] = 0
            self.stats.send_times_ns[t.name] = []
        if self.net:
            _, self._links = star_network(self.net, [t.name for t in self.tracks],
                                          seed=self.seed, on_deliver=self._deliverer)

    def never_connected(self) -> list[str]:
        """Pairs whose socket never completed a handshake with the server."""
        return [name for name, (_, watch) in self._monitors.items() if watch.connections == 0]

    def _rejected(self, exc: ClientRejected) -> None:
        if self.rejection is None:
            self.rejection = exc
        self._stop.set()

    def _watch(self) -> None:
        """Take in every socket's monitor events (never blocks)."""
        for mon, watch in self._monitors.values():
            watch.drain(mon)

    async def _watcher(self) -> None:
        while not self._stop.is_set():
            self._watch()
            await asyncio.sleep(0.05)

    def _deliverer(self, name: str) -> Any:
        def deliver(parts: list[bytes]) -> None:
            self._push(name, parts)
        return deliver

    def _push(self, name: str, parts: list[bytes]) -> None:
        try:
            self._socks[name].send_multipart(parts, flags=zmq.NOBLOCK)
        except zmq.Again:
            self.stats.dropped_busy[name] += 1
            return
        self.stats.sent[name] += 1
        self.stats.bytes[name] += sum(len(p) for p in parts)
        self.stats.send_times_ns[name].append(time.monotonic_ns())

    def _restamp(self, parts: list[bytes], loop_index: int, span: int) -> list[bytes]:
        msg = wire.parse(parts)
        if not isinstance(msg, wire.FramePacket):
            return parts
        now = time.time_ns()
        fresh = dataclasses.replace(
            msg, trigger_index=msg.trigger_index + loop_index * span,
            capture_ns=now - max(0, msg.send_ns - msg.capture_ns), send_ns=now)
        return fresh.serialize()

    def schedule(self) -> tuple[list[list[tuple[int, int]]], int, int]:
        """Per track, (due offset ns, entry index) of one pass in order; the pass length in
        trigger indices (shared, so the pairs stay in step across loops) and in ns."""
        first = min(min(t.triggers) for t in self.tracks)
        last = max(max(t.triggers) for t in self.tracks)
        period = self.tracks[0].period_ns
        plans = []
        for t in self.tracks:
            plan: list[tuple[int, int]] = []
            due = 0
            for i, e in enumerate(t.entries):
                if e.trigger is not None:   # captured on its tick, sent its interval later
                    due = (e.trigger - first) * period + e.interval_ns
                plan.append((due, i))
            plan.sort(key=lambda d: d[0])   # two workers may finish out of order
            plans.append(plan)
        span = last - first + 1
        return plans, span, span * period

    async def run(self) -> ReplayStats:
        self._open()
        for t in self.tracks:
            self.stats.latency_from[t.name] = t.latency_from
            self.stats.client_counters[t.name] = t.client_counters
            self.stats.recorded_gaps[t.name] = 0
        watcher = asyncio.create_task(self._watcher())
        # settle the TCP connections first: frames sent before that would only count as drops
        await asyncio.sleep(0.3)
        self._watch()
        plans, span, pass_ns = self.schedule()
        first = min(min(t.triggers) for t in self.tracks)
        start = time.monotonic_ns()
        heap: list[tuple[int, int, int, int]] = []   # (due ns, track, plan step, loop)
        for ti, plan in enumerate(plans):
            heap.append((plan[0][0], ti, 0, 0))
        heapq.heapify(heap)
        played: dict[int, set[int]] = {ti: set() for ti in range(len(plans))}
        try:
            while heap and not self._stop.is_set():
                offset_ns, ti, step, loop_i = heapq.heappop(heap)
                due = start + int(offset_ns / self.speed)
                if self.duration_s is not None and due - start > self.duration_s * 1e9:
                    break
                delay = (due - time.monotonic_ns()) / 1e9
                if delay > 0:
                    try:
                        await asyncio.wait_for(self._stop.wait(), delay)
                        break
                    except TimeoutError:
                        pass
                track = self.tracks[ti]
                entry = track.entries[plans[ti][step][1]]
                if entry.trigger is not None:
                    played[ti].add(entry.trigger - first + loop_i * span)
                parts = self._restamp(entry.parts, loop_i, span)
                if self._links:
                    self._links[track.name].send_nowait(parts)
                else:
                    self._push(track.name, parts)
                step += 1
                if step == len(plans[ti]):
                    if not self.loop:
                        continue
                    step, loop_i = 0, loop_i + 1
                    self.stats.loops = max(self.stats.loops, loop_i)
                heapq.heappush(heap, (plans[ti][step][0] + loop_i * pass_ns, ti, step, loop_i))
            if self._links:   # let what is in flight arrive
                await asyncio.sleep(0.2)
        finally:
            self.stats.seconds = (time.monotonic_ns() - start) / 1e9
            # slots every pair had reached that a pair has no frame for (at the cut the
            # pairs stand a send interval apart: later slots are not yet due, not missing)
            top = min((max(v) if v else -1) for v in played.values())
            for ti, t in enumerate(self.tracks):
                self.stats.recorded_gaps[t.name] = top + 1 - sum(1 for k in played[ti]
                                                                 if k <= top)
            watcher.cancel()
            self._watch()
            for name, link in self._links.items():
                self.stats.link[name] = link.stats.as_dict()
                link.close()
            for name, s in self._socks.items():
                s.disable_monitor()
                self._monitors[name][0].close(linger=0)
                s.close(linger=0)
        return self.stats


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="relief replay", description=summary(__doc__))
    parser.add_argument("recordings", nargs="+", help="recording files, one per pair")
    parser.add_argument("--server", default=None,
                        help="the server's address (default: the --scene's server.address)")
    parser.add_argument("--scene", default=None,
                        help="the studio's scene TOML: each recording's pair connects with "
                             "the scene's keys (security, keys_dir), as its live client would")
    parser.add_argument("--net", default="", help="simulated network spec, e.g. "
                        "'rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%%'")
    parser.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    parser.add_argument("--loop", action="store_true", help="repeat the recordings")
    parser.add_argument("--duration", type=float, default=None, help="stop after seconds")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated network")
    parser.add_argument("--stats", default=None, help="write replay counters (JSON) here")
    args = parser.parse_args(list(argv))
    scene = None
    if args.scene is not None:
        from common.scene import load_scene
        scene = load_scene(args.scene)
    if args.server is None and scene is None:
        raise ConfigError("give the server's address or the scene", key="--server",
                          hint="--server tcp://HOST:PORT, or --scene S.toml for its "
                               "server.address and keys")
    server = args.server or (scene.server.address if scene is not None else "")
    security = SecurityConfig.from_scene(scene) if scene is not None else None
    tracks = [load_track(Path(p)) for p in args.recordings]
    if scene is not None:
        for t in tracks:
            scene.pair(t.name)   # a recording of a pair the scene lacks: named, exit 2

    async def _run() -> tuple[Replayer, ReplayStats]:
        rep = Replayer(tracks, server, net=args.net, speed=args.speed, loop=args.loop,
                       duration_s=args.duration, seed=args.seed, security=security)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, rep.stop)
        return rep, await rep.run()

    rep, stats = asyncio.run(_run())
    if rep.rejection is not None:
        raise rep.rejection
    silent = rep.never_connected()
    if silent:
        # nothing went in: say so instead of exiting 0 with every frame dropped
        raise ConfigError(f"the server at {server} never answered pair(s) "
                          f"{', '.join(silent)}: "
                          f"{sum(stats.sent.get(n, 0) for n in silent)} frames sent, "
                          f"{sum(stats.dropped_busy.get(n, 0) for n in silent)} dropped",
                          key="--server", hint="start the server first, or check the address")
    out = stats.as_dict()
    if args.stats:
        Path(args.stats).parent.mkdir(parents=True, exist_ok=True)
        data = dict(out)
        data["send_times_ns"] = stats.send_times_ns
        Path(args.stats).write_text(json.dumps(data))
    print(json.dumps({k: out[k] for k in ("frames_sent", "mbit_per_s", "loops", "seconds")}))
    return 0
