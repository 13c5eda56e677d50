"""Where frames are lost: one vocabulary for the demo, the e2e bench and the replay.

A frame can be lost at the camera (a pair that never formed because a camera's or the
capture queue dropped a frame, or a camera could not read it: a take's missing or corrupt
file), at the pairing (both cameras delivered, but the frames found no partner: a time
check, a counter realignment), at the sync gate (a pair that formed while sync was not yet
established, held back), in the client (the pipeline was busy, the frame went stale,
processing failed), at the send (the socket's queue was full), in the network, or at the
server (late, superseded, skipped, other: see ``render_server.stats``). Every run reports a
``losses`` mapping with one count per place (``PLACES``, in pipeline order) and ``drops``
as their sum, so a figure never hides a loss that happened elsewhere.

How many frames were lost before the server is known exactly: the trigger indices of the
run that no frame arrived for (the server's ``upstream_gaps``). Where they were lost comes
from the clients' counters (and the network simulator's), which are cumulative and reach
the server once a second, so they may include a client's start-up losses just before the
run: :func:`attribute` shares the exact count out in the counters' proportions.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: the places, in pipeline order
PLACES = ("camera", "pairing", "gate", "client_busy", "client_stale", "client_error", "send",
          "network", "server_late", "server_superseded", "server_skipped", "server_other")

_CLIENT_COUNTERS = {"gate": ("gate_held_back",), "client_busy": ("dropped_busy",),
                    "client_stale": ("dropped_stale",), "client_error": ("errors",),
                    "send": ("send_dropped",)}


def _unformed(counters: Mapping[str, Any]) -> tuple[int, int]:
    """(camera, pairing): the pairs that never formed, by cause.

    A pair that never formed left, on each side, a frame the camera lost (its queue dropped
    it or it could not be read) or a frame without a partner: the larger side's count is the
    pairs lost. Each frame a camera lost is one of them (the same instant lost by both
    cameras is one pair), the rest found no partner at the pairing."""
    lost = {s: int(counters.get(f"camera_dropped_{s}", 0)) +
            int(counters.get(f"camera_failed_{s}", 0)) for s in ("left", "right")}
    unformed = max(int(counters.get(f"unpaired_{s}", 0)) + lost[s] for s in ("left", "right"))
    camera = min(unformed, lost["left"] + lost["right"])
    return int(counters.get("dropped_pairs", 0)) + camera, unformed - camera


def client_losses(end: Mapping[str, Any], start: Mapping[str, Any] | None = None
                  ) -> dict[str, int]:
    """A client's losses by place between two snapshots of its counters (``start`` None:
    over its whole life)."""
    start = start or {}
    (cam_end, pair_end), (cam_start, pair_start) = _unformed(end), _unformed(start)
    out = {"camera": max(0, cam_end - cam_start), "pairing": max(0, pair_end - pair_start)}
    for place, keys in _CLIENT_COUNTERS.items():
        out[place] = sum(max(0, int(end.get(k, 0)) - int(start.get(k, 0))) for k in keys)
    return out


def server_losses(server_stats: Mapping[str, Any]) -> dict[str, int]:
    """The server's losses by place from its ``stats.json``."""
    lost = server_stats.get("losses", {})
    return {f"server_{k}": int(lost.get(k, 0))
            for k in ("late", "superseded", "skipped", "other")}


def link_dropped(link_stats: Mapping[str, Any]) -> int:
    """Messages a simulated link dropped (loss, queue overflow, partition)."""
    if "dropped" in link_stats:
        return int(link_stats["dropped"])
    return sum(int(link_stats.get(k, 0)) for k in ("dropped_loss", "dropped_queue",
                                                    "dropped_partition"))


def total(*parts: Mapping[str, int]) -> dict[str, int]:
    """Losses by place summed over ``parts``, every place present (0 where none)."""
    out = dict.fromkeys(PLACES, 0)
    for part in parts:
        for place, n in part.items():
            if place not in out:
                raise ValueError(f"unknown loss place '{place}' (known: {', '.join(PLACES)})")
            out[place] += int(n)
    return out


def drops(losses: Mapping[str, int]) -> int:
    """The run's drops: every loss, wherever it happened."""
    return sum(int(v) for v in losses.values())


def attribute(lost: int, *named: Mapping[str, int]) -> dict[str, int]:
    """``lost`` frames shared out over the places ``named`` counts (in their proportions,
    largest remainders first), so the total is exact whatever the counters' resolution;
    with no counts at all they go to ``camera`` (capture instants that never became a
    frame: a tick the trigger clock skipped, a camera that delivered nothing)."""
    if lost <= 0:
        return {}
    counts = total(*named)
    whole = sum(counts.values())
    if whole == 0:
        return {"camera": lost}
    shares = {k: lost * v / whole for k, v in counts.items()}
    out = {k: int(v) for k, v in shares.items()}
    short = lost - sum(out.values())
    for k in sorted(shares, key=lambda k: shares[k] - out[k], reverse=True)[:short]:
        out[k] += 1
    return {k: v for k, v in out.items() if v}
