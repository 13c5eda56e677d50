"""In-process network simulator: the studio network between capture clients and the server.

``relief replay``, ``relief demo`` and the ``relief netsim`` proxy push every pair's
messages (whole ZeroMQ multipart messages, sized by their total length) through a
``NetworkLink`` described by a readable ``NetSpec`` string such as
``rate=100mbit,delay=5ms,jitter=2ms,loss=0.1%``. A message travels

    sender -> link serializer (token bucket or Mahimahi trace, tail-drop queue)
           -> shared ``Bottleneck`` (optional: the 100 Mbit/s studio switch several links feed)
           -> propagation delay + jitter (+ optional netem-style reordering) -> receiver

and is either delivered at its computed time or counted as a drop by cause (random /
Gilbert-Elliott loss, queue overflow, partition). Everything random is drawn from
``random.Random`` streams seeded from the link's seed, so a run is reproducible. The work
per message is O(1) and at most two event-loop timers, no per-byte work. Time comes from
a ``Scheduler``: the running asyncio loop by default, or a ``VirtualScheduler``
(discrete-event, virtual time) for exact, fast offline simulation and tests.

Semantics worth knowing:

- Jitter never reorders: a link is FIFO, a message is delivered no earlier than the one
  before it (like netem with a rate). Only ``reorder=P`` reorders: with probability P a
  message skips the propagation delay (netem's "sent immediately"), so it overtakes
  messages still in flight; it has an effect only when the delay exceeds the gap between
  messages.
- Jitter ``uniform`` adds U(-j, +j); ``normal`` adds N(0, j^2); the total one-way delay
  is clipped at zero.
- ``queue=`` limits the bytes waiting in a serializer (messages not yet fully sent);
  a message that would exceed it is tail-dropped, except that an empty queue always
  accepts one message (so a message larger than the limit still passes an idle link).
  Without ``queue=`` the queue is unbounded (a link still caps in-flight messages at
  ``max_in_flight``, counted as queue drops, so memory stays bounded).
- Loss is decided when a message enters the link; Gilbert-Elliott moves its two-state
  chain once per message (good -> bad with p, bad -> good with r), so the mean bad-state
  run is 1/r messages; it loses ``bad`` (default 100%) of messages in the bad state and
  ``good`` (default 0%) in the good state.
- Partition windows (``partition=2s-3s``, relative to the link's start) and
  ``NetworkLink.set_partitioned`` drop what is sent during the cut and what would
  arrive during it, so nothing stale piles up: traffic resumes as soon as it heals.
- Mahimahi traces: one millisecond timestamp per line = one 1500-byte delivery
  opportunity, looping with the period of the last timestamp; unused opportunities are
  lost, a message leaves at the opportunity that carries its last byte.
"""

from __future__ import annotations

from common.netsim.clock import AsyncioScheduler, Scheduler, TimerHandle, VirtualScheduler
from common.netsim.link import Bottleneck, LinkStats, NetworkLink, star_network
from common.netsim.spec import (
    DEFAULT_MAX_IN_FLIGHT,
    MTU_BYTES,
    DeliverCallback,
    GilbertElliott,
    NetSpec,
    Parts,
    load_mahimahi_trace,
)

__all__ = [
    "AsyncioScheduler",
    "Bottleneck",
    "DEFAULT_MAX_IN_FLIGHT",
    "DeliverCallback",
    "GilbertElliott",
    "LinkStats",
    "MTU_BYTES",
    "NetSpec",
    "NetworkLink",
    "Parts",
    "Scheduler",
    "TimerHandle",
    "VirtualScheduler",
    "load_mahimahi_trace",
    "star_network",
]
