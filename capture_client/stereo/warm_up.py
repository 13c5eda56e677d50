"""Compile the stereo core's numba kernels before the first frame.

The install script runs :func:`warm_up` once, so the first client, test or bench loads the
kernels from numba's on-disk cache instead of compiling them, and parallel client processes
do not all compile at the same time. It drives the whole matcher on a tiny pair (both the
full- and the half-resolution semi-global paths) and the kernels the matcher only reaches
on larger frames (edge layers, band SGM). It sits above the matcher, which it imports, so
no stage below imports the matcher back.
"""

from __future__ import annotations

import numpy as np

from capture_client.stereo.band_sgm import warm_up as band_warm_up
from capture_client.stereo.edge_layers import warm_up as edge_layers_warm_up
from capture_client.stereo.matcher import FilterBankMatcher


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) every stereo kernel on a tiny pair, so
    the first real frame does not pay for it."""
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (48, 96), dtype=np.uint8)
    b = np.roll(a, -3, axis=1)
    with FilterBankMatcher(sgm_max_cells=10_000) as m:
        m.match(a, b, 0, 16)                      # half resolution
        m.match(a, b, -2, 6, np.ones(a.shape, bool))   # full resolution, masked
    edge_layers_warm_up()
    band_warm_up()
