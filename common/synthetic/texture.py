"""Solid (3D) procedural textures for the synthetic figure.

Colour is a function of the 3D surface point in a body part's own coordinates, never of
the pixel, so every camera sees the same colour at the same point (view-consistent stereo
ground truth) and the pattern moves with the limb. Value noise on an integer lattice
hashed into a seeded table gives several octaves of blotchy, isotropic detail - good
texture for a filter-bank matcher in every direction; stripes, flat colour and grey
clothes give the hard cases. All functions are vectorised over points (N, 3).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

TextureStyle = Literal["natural", "flat", "repetitive", "grey"]

_TABLE_BITS = 12


class SolidNoise:
    """Seeded 3D value noise: ``value(p)`` in [0, 1], smooth, lattice spacing 1."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng([seed, 0x7E47])
        self._table = rng.random(1 << _TABLE_BITS).astype(np.float32)
        self._octave_offsets = rng.uniform(0.0, 97.0, size=(8, 3))

    def _lattice(self, ix: NDArray[np.int64], iy: NDArray[np.int64],
                 iz: NDArray[np.int64]) -> F32:
        h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)
        h ^= h >> 13
        h *= 1274126177
        h ^= h >> 16
        return self._table[h & ((1 << _TABLE_BITS) - 1)]

    def value(self, p: F64) -> F32:
        """Value noise at points (N, 3) (lattice units); (N,) float32 in [0, 1]."""
        base = np.floor(p)
        f = (p - base).astype(np.float32)
        u = f * f * (3.0 - 2.0 * f)
        i = base.astype(np.int64)
        x0, y0, z0 = i[:, 0], i[:, 1], i[:, 2]
        x1, y1, z1 = x0 + 1, y0 + 1, z0 + 1
        ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
        lat = self._lattice
        c00 = lat(x0, y0, z0) + ux * (lat(x1, y0, z0) - lat(x0, y0, z0))
        c10 = lat(x0, y1, z0) + ux * (lat(x1, y1, z0) - lat(x0, y1, z0))
        c01 = lat(x0, y0, z1) + ux * (lat(x1, y0, z1) - lat(x0, y0, z1))
        c11 = lat(x0, y1, z1) + ux * (lat(x1, y1, z1) - lat(x0, y1, z1))
        c0 = c00 + uy * (c10 - c00)
        c1 = c01 + uy * (c11 - c01)
        return c0 + uz * (c1 - c0)

    def fbm(self, p: F64, octaves: int, gain: float = 0.5) -> F32:
        """Fractal sum of ``octaves`` octaves (lattice 1, 1/2, 1/4 ...), normalised to [0, 1]."""
        total = np.zeros(len(p), dtype=np.float32)
        amp, norm = 1.0, 0.0
        for k in range(octaves):
            total += np.float32(amp) * self.value(p * (2.0 ** k) + self._octave_offsets[k])
            norm += amp
            amp *= gain
        return total / np.float32(norm)


def _smoothstep(e0: float, e1: float, x: F32) -> F32:
    s = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def albedo(noise: SolidNoise, local_m: F64, colour_a: F64, colour_b: F64,
           style: TextureStyle, cell_m: float, octaves: int = 2,
           contrast: float = 2.6) -> F32:
    """Reflectance (N, 3) BGR in [0, 1] at body-coordinate points ``local_m`` (N, 3), metres.

    natural: two cloth colours mixed by coarse noise, times ``octaves`` octaves of fine
    noise (lattices ``cell_m``, ``cell_m / 2`` ...) scaled by ``contrast``;
    flat: ``colour_a`` only (textureless);
    repetitive: a periodic checker of period ``2 * cell_m`` in the body's horizontal plane
    (constant along the limb, so image rows repeat); grey: the luminance of ``colour_a``
    (R = G = B exactly, hue undefined) with mild fine noise.
    """
    n = len(local_m)
    a = np.asarray(colour_a, dtype=np.float32)
    b = np.asarray(colour_b, dtype=np.float32)
    if style == "flat":
        return np.broadcast_to(a, (n, 3)).copy()
    if style == "repetitive":
        w = 2.0 * np.pi / (2.0 * cell_m)
        s = np.sin(w * local_m[:, 0]) * np.sin(w * local_m[:, 2] + 0.7)
        m = (0.5 + 0.5 * np.tanh(2.5 * s)).astype(np.float32)[:, None]
        return a + m * (b - a)
    # fine detail: ~ +/-30 % of the albedo, most energy at 2-8 px for typical studio framing
    detail = noise.fbm(local_m / cell_m, octaves, gain=0.6)
    shade = np.clip(1.0 + contrast * (detail - 0.5), 0.35, 1.7)[:, None]
    if style == "grey":
        g = np.float32(0.114 * a[0] + 0.587 * a[1] + 0.299 * a[2])
        lum = np.clip(g * (0.85 + 0.5 * (detail - 0.5)), 0.0, 1.0)
        return np.repeat(lum[:, None], 3, axis=1)
    mix = _smoothstep(0.38, 0.62, noise.fbm(local_m / (4.0 * cell_m) + 31.0, 2))[:, None]
    return np.clip((a + mix * (b - a)) * shade, 0.0, 1.0)
