"""How the stereo core splits a frame's work between the matcher's threads.

Stage 5 of the client pipeline, plumbing. The drivers (sgm.py, pyramid.py, edge_layers.py)
cut their work into contiguous bands (rows of a frame, or a list of edge pixels) and hand
them to a ``BandRunner``: the matcher's thread pool, or an inline loop. The compiled
kernels release the GIL, so two bands run on two cores at once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

#: map a function over bands (a thread pool or inline): run(fn, [(a, b), ...]) -> results
BandRunner = Callable[[Callable[[int, int], Any], Sequence[tuple[int, int]]], list[Any]]


def split_even(start: int, stop: int, parts: int, min_size: int) -> list[tuple[int, int]]:
    """[start, stop) cut into at most ``parts`` contiguous bands of nearly equal size, none
    smaller than ``min_size`` unless there is only one (below that a second thread costs
    more in overlap or dispatch than it gains)."""
    count = stop - start
    n = max(1, min(parts, count // min_size))
    edges = [start + (count * i) // n for i in range(n + 1)]
    return [(edges[i], edges[i + 1]) for i in range(n)]
