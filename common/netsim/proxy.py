"""``relief netsim``: a network-simulator proxy between live capture clients and the server.

Clients connect their PUSH sockets to ``--listen`` (as if it were the server); the proxy
PULLs each multipart message, passes it through one simulated ``NetworkLink`` built from
``--net SPEC`` and PUSHes it on to ``--forward`` (the server's bind address) at its
delivery time. Message contents are never inspected. Both sockets have bounded
high-water marks; the forward socket never blocks the event loop: when the server is
absent or slow (``zmq.IMMEDIATE`` + send high-water mark reached) the message is dropped
and counted, so no backlog of stale frames builds up. Counters are printed on exit
(SIGINT / SIGTERM / ``--duration``) and optionally written as JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zmq
import zmq.asyncio

from common.errors import ConfigError
from common.netsim import NetSpec, NetworkLink, Parts

log = logging.getLogger(__name__)

DEFAULT_HWM = 32
"""Messages each proxy socket may buffer (about 3 MB of 100 kB pair-frames)."""


@dataclass(frozen=True)
class NetsimProxyConfig:
    """Where to listen and forward, what network to simulate."""

    listen: str
    forward: str
    spec: NetSpec = field(default_factory=NetSpec)
    seed: int = 0
    hwm: int = DEFAULT_HWM


@dataclass
class ProxyStats:
    received: int = 0
    received_bytes: int = 0
    forwarded: int = 0
    forwarded_bytes: int = 0
    dropped_forward: int = 0
    link: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "received_bytes": self.received_bytes,
                "forwarded": self.forwarded, "forwarded_bytes": self.forwarded_bytes,
                "dropped_forward": self.dropped_forward, "link": dict(self.link)}

    def summary(self) -> str:
        link = self.link
        return (f"received {self.received} ({self.received_bytes} B), forwarded "
                f"{self.forwarded} ({self.forwarded_bytes} B); dropped: loss "
                f"{link.get('dropped_loss', 0)}, queue {link.get('dropped_queue', 0)}, "
                f"partition {link.get('dropped_partition', 0)}, forward-hwm "
                f"{self.dropped_forward}, in flight at exit {link.get('dropped_closed', 0)}")


class NetsimProxy:
    """PULL (bind) -> NetworkLink -> PUSH (connect); ``start()`` / ``stop()``, both idempotent."""

    def __init__(self, config: NetsimProxyConfig, *, context: zmq.Context | None = None) -> None:
        self.config = config
        self.stats = ProxyStats()
        self._ctx = context if context is not None else zmq.Context()
        self._own_ctx = context is None
        self._actx = zmq.asyncio.Context.shadow(self._ctx.underlying)
        self._pull: zmq.asyncio.Socket | None = None
        self._push: zmq.Socket | None = None
        self._link: NetworkLink | None = None
        self._task: asyncio.Task[None] | None = None
        self.listen_endpoint = ""

    async def start(self) -> None:
        if self._task is not None:
            return
        cfg = self.config
        pull = self._actx.socket(zmq.PULL)
        pull.setsockopt(zmq.RCVHWM, cfg.hwm)
        pull.setsockopt(zmq.LINGER, 0)
        push = self._ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.SNDHWM, cfg.hwm)
        push.setsockopt(zmq.LINGER, 0)
        # queue only towards a connected server: frames for an absent one are dropped now
        push.setsockopt(zmq.IMMEDIATE, 1)
        try:
            pull.bind(cfg.listen)
            push.connect(cfg.forward)
        except zmq.ZMQError as exc:
            pull.close()
            push.close()
            raise ConfigError(f"cannot bind --listen {cfg.listen} / connect --forward "
                              f"{cfg.forward}: {exc}", key="listen",
                              hint="use tcp://HOST:PORT with a free port") from exc
        self._pull, self._push = pull, push
        self.listen_endpoint = pull.getsockopt_string(zmq.LAST_ENDPOINT)
        self._link = NetworkLink(cfg.spec, cfg.seed, on_deliver=self._forward, name="netsim")
        self._task = asyncio.create_task(self._pump(), name="netsim-proxy")
        log.info("netsim: %s -> [%s] -> %s", self.listen_endpoint, cfg.spec, cfg.forward)

    async def _pump(self) -> None:
        assert self._pull is not None and self._link is not None
        while True:
            try:
                parts: Parts = await self._pull.recv_multipart()
            except asyncio.CancelledError:
                raise
            except zmq.ZMQError:
                log.exception("netsim: receive failed")
                await asyncio.sleep(0.01)
                continue
            self.stats.received += 1
            self.stats.received_bytes += sum(len(p) for p in parts)
            self._link.send_nowait(parts)

    def _forward(self, parts: Parts) -> None:
        assert self._push is not None
        try:
            self._push.send_multipart(parts, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.stats.dropped_forward += 1
            return
        self.stats.forwarded += 1
        self.stats.forwarded_bytes += sum(len(p) for p in parts)

    async def stop(self) -> ProxyStats:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._link is not None:
            self._link.close()
            self.stats.link = self._link.stats.as_dict()
        for sock in (self._pull, self._push):
            if sock is not None:
                sock.close(linger=0)
        self._pull = self._push = None
        if self._own_ctx:
            self._ctx.term()
            self._own_ctx = False
        return self.stats


async def run_proxy(config: NetsimProxyConfig, stop: asyncio.Event,
                    duration_s: float | None = None) -> ProxyStats:
    """Run until ``stop`` is set (or ``duration_s`` passes); return the counters."""
    proxy = NetsimProxy(config)
    await proxy.start()
    try:
        if duration_s is None:
            await stop.wait()
        else:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), duration_s)
    finally:
        stats = await proxy.stop()
    return stats


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="relief netsim",
        description="PULL at --listen, simulate --net, PUSH to --forward (clients -> server).")
    p.add_argument("--listen", required=True, metavar="ENDPOINT",
                   help="bind address the clients connect to, e.g. tcp://0.0.0.0:5556")
    p.add_argument("--forward", required=True, metavar="ENDPOINT",
                   help="the server's bind address, e.g. tcp://127.0.0.1:5555")
    p.add_argument("--net", default="", metavar="SPEC",
                   help="e.g. 'rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%%' (default: none)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated link")
    p.add_argument("--hwm", type=int, default=DEFAULT_HWM,
                   help=f"high-water mark of each socket, messages (default {DEFAULT_HWM})")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT / SIGTERM)")
    p.add_argument("--stats", type=Path, default=None, metavar="JSON",
                   help="also write the exit counters to this JSON file")
    return p


def main(argv: Sequence[str]) -> int:
    args = _parser().parse_args(list(argv))
    if args.hwm < 1:
        raise ConfigError(f"--hwm must be at least 1, got {args.hwm}", key="hwm",
                          hint=f"give --hwm 1 or more (default {DEFAULT_HWM})")
    config = NetsimProxyConfig(listen=args.listen, forward=args.forward,
                               spec=NetSpec.parse(args.net), seed=args.seed, hwm=args.hwm)

    async def _run() -> ProxyStats:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        return await run_proxy(config, stop, args.duration)

    stats = asyncio.run(_run())
    print(f"relief netsim: {stats.summary()}", flush=True)
    if args.stats is not None:
        args.stats.parent.mkdir(parents=True, exist_ok=True)
        args.stats.write_text(json.dumps(stats.as_dict(), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
