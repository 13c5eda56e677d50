"""Solid (3D) procedural textures for the synthetic figure.

Color is a function of the 3D surface point in a body part's own coordinates, never of
the pixel, so every camera sees the same color at the same point (view-consistent stereo
ground truth) and the pattern moves with the limb. Value noise on an integer lattice
hashed into a seeded table gives several octaves of blotchy, isotropic detail - good
texture for a filter-bank matcher in every direction (the ``natural`` camouflage); flat
color, a checker and grey clothes give the hard cases. ``garment_albedo`` adds what real
people wear to a studio - plain cloth, stripes, pinstripes, checks, denim, skin and hair -
laid out in arc-length/along-the-bone coordinates so stripes run round a limb or down a
leg, and band-limited by the pixel footprint (detail finer than about two pixels fades to
its mean, as a real lens and sensor area would) so point-sampled renders do not alias and
the left and right views still agree at true correspondences. All functions are
vectorised over points (N, 3).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

TextureStyle = Literal["natural", "flat", "repetitive", "grey"]
#: garment styles of ``garment_albedo`` (the looks of common.synthetic.looks use them)
GarmentStyle = Literal["plain", "stripes", "pinstripe", "check", "denim", "skin", "hair"]
GARMENT_STYLES: tuple[str, ...] = ("plain", "stripes", "pinstripe", "check", "denim", "skin",
                                   "hair")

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


def albedo(noise: SolidNoise, local_m: F64, color_a: F64, color_b: F64,
           style: TextureStyle, cell_m: float, octaves: int = 2,
           contrast: float = 2.6) -> F32:
    """Reflectance (N, 3) BGR in [0, 1] at body-coordinate points ``local_m`` (N, 3), metres.

    natural: two cloth colors mixed by coarse noise, times ``octaves`` octaves of fine
    noise (lattices ``cell_m``, ``cell_m / 2`` ...) scaled by ``contrast``;
    flat: ``color_a`` only (textureless);
    repetitive: a periodic checker of period ``2 * cell_m`` in the body's horizontal plane
    (constant along the limb, so image rows repeat); grey: the luminance of ``color_a``
    (R = G = B exactly, hue undefined) with mild fine noise.
    """
    n = len(local_m)
    a = np.asarray(color_a, dtype=np.float32)
    b = np.asarray(color_b, dtype=np.float32)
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


def _fade(cell_m: float | F32, footprint_m: F32) -> F32:
    """Weight of detail of size ``cell_m``: 1 at >= 4 pixel footprints, 0 at <= 2."""
    return np.clip(np.float32(cell_m) / (2.0 * footprint_m) - 1.0, 0.0, 1.0).astype(np.float32)


def _band_fbm(noise: SolidNoise, p: F64, footprint_m: F32, cell_m: float,
              octaves: int) -> F32:
    """fBm of ``octaves`` octaves (cells ``cell_m``, /2, ...) minus 0.5, each faded by the
    footprint: zero-mean detail in about [-0.5, 0.5] with no aliasing."""
    total = np.zeros(len(p), dtype=np.float32)
    norm = 0.0
    amp = 1.0
    for k in range(octaves):
        cell = cell_m / 2.0 ** k
        w = _fade(cell, footprint_m)
        if np.any(w > 0):
            total += np.float32(amp) * w * (noise.value(p / cell + noise._octave_offsets[k])
                                            - 0.5)
        norm += amp
        amp *= 0.6
    return total / np.float32(norm)


def _lines(s_m: F64, period_m: float, width_m: float, footprint_m: F32) -> F32:
    """Periodic soft lines across coordinate ``s_m``: (N,) coverage in [0, 1].

    A line of width ``width_m`` every ``period_m``, blurred by the footprint with its area
    kept (a thin line seen from afar is wider and fainter), faded to its mean coverage when
    the period drops below about 2.5 footprints.
    """
    d = (np.abs(((s_m / period_m + 0.5) % 1.0) - 0.5) * period_m).astype(np.float32)
    sigma = np.sqrt(np.float32((width_m / 2.5) ** 2) + (0.8 * footprint_m) ** 2)
    profile = np.exp(-0.5 * (d / sigma) ** 2) * np.float32(width_m / 2.5) / sigma
    mean = np.float32(width_m / period_m)
    w = np.clip((period_m / footprint_m - 2.5) / 1.5, 0.0, 1.0).astype(np.float32)
    return np.clip(mean + w * (profile - mean), 0.0, 1.0)


def _bands(s_m: F64, period_m: float, duty: float, footprint_m: F32) -> F32:
    """Periodic bands (square wave of duty ``duty``, soft edges 1.5 footprints wide)."""
    phase = (s_m / period_m) % 1.0
    edge = np.maximum(1.5 * footprint_m / np.float32(period_m), np.float32(0.02))
    up = np.clip((phase - 0.0) / edge + 0.5, 0.0, 1.0)
    down = np.clip((duty - phase) / edge + 0.5, 0.0, 1.0)
    wrap = np.clip((phase - 1.0) / edge + 0.5, 0.0, 1.0)   # the next band's soft start
    m = (np.minimum(up, down) + wrap).astype(np.float32)
    w = np.clip((period_m / footprint_m - 2.5) / 1.5, 0.0, 1.0).astype(np.float32)
    return np.float32(duty) + w * (m - np.float32(duty))


def garment_albedo(noise: SolidNoise, style: str, local_m: F64, arc_m: F64, radius_m: float,
                   offset_m: F64, color_a: F64, color_b: F64, footprint_m: F32,
                   footprint_y_m: F32 | None = None,
                   footprint_arc_m: F32 | None = None) -> F32:
    """Reflectance (N, 3) BGR in [0, 1] of a garment ``style`` (one of ``GARMENT_STYLES``).

    ``local_m`` (N, 3): body coordinates in metres (y along the bone or up the torso);
    ``arc_m`` (N,): arc length round the part's y axis (m, 0 at the front, +-pi r at the
    back), so vertical stripes keep their spacing round the body; ``radius_m``: the part's
    mean radius round that axis; ``offset_m`` (3,): a per-part shift of the noise (parts do not
    share a pattern); ``footprint_m`` (N,): the surface size of one pixel (m), and
    ``footprint_y_m`` / ``footprint_arc_m`` the same along y / along the arc, where a
    slanted surface packs more pattern into a pixel (default: ``footprint_m``).
    plain: ``color_a`` with faint weave and dye variation; stripes: bands of ``color_b``
    (2.4 cm period) round the bone axis; pinstripe: thin ``color_b`` lines 2 cm apart down
    the bone; check: crossed bands of ``color_b`` with dark lines (5 cm); denim:
    ``color_a`` with streaky slubs along the bone, lighter wear patches and the side
    seams; skin: ``color_a`` with soft mottling; hair: ``color_a`` in strands and clumps
    running along the bone (down the head).
    """
    a = np.asarray(color_a, dtype=np.float32)
    b = np.asarray(color_b, dtype=np.float32)
    p = local_m + offset_m

    def round_period(period_m: float) -> float:
        # a whole number of periods round the part: no seam where the arc wraps (at the back)
        circumference = 2.0 * np.pi * max(radius_m, 1e-4)
        return circumference / max(1.0, round(circumference / period_m))

    y = local_m[:, 1]
    fp = np.maximum(np.asarray(footprint_m, dtype=np.float32), np.float32(1e-5))
    fy = fp if footprint_y_m is None else np.maximum(np.asarray(footprint_y_m, np.float32), fp)
    fa = fp if footprint_arc_m is None else np.maximum(np.asarray(footprint_arc_m, np.float32),
                                                       fp)
    # weave, pilling, dye: the faint isotropic detail every fabric has (cells 6 mm - 2 cm)
    weave = _band_fbm(noise, p, fp, 0.02, 2)
    blotch = noise.fbm(p / 0.12 + 11.0, 2) - np.float32(0.5)
    if style == "plain":
        f = 1.0 + 0.22 * weave + 0.10 * blotch
        return np.clip(a * f[:, None], 0.0, 1.0)
    if style == "skin":
        f = 1.0 + 0.06 * blotch + 0.06 * weave
        red = (0.04 * (noise.fbm(p / 0.05 + 5.0, 2) - 0.5)).astype(np.float32)
        out = a * f[:, None]
        out[:, 2] += red
        return np.clip(out, 0.0, 1.0)
    if style == "stripes":
        m = _bands(y + 0.004 * blotch, 0.024, 0.5, fy)[:, None]
        base = a + m * (b - a)
        return np.clip(base * (1.0 + 0.15 * weave + 0.06 * blotch)[:, None], 0.0, 1.0)
    if style == "pinstripe":
        m = _lines(arc_m, round_period(0.02), 0.0025, fa)[:, None]
        base = a + m * (b - a)
        return np.clip(base * (1.0 + 0.25 * weave + 0.08 * blotch)[:, None], 0.0, 1.0)
    if style == "check":
        period = round_period(0.05)
        h = _bands(y, 0.05, 0.4, fy)
        v = _bands(arc_m, period, 0.4, fa)
        dark = np.maximum(_lines(y + 0.025, 0.05, 0.004, fy),
                          _lines(arc_m + 0.5 * period, period, 0.004, fa))
        mix = (0.5 * (h + v))[:, None]
        base = (a + mix * (b - a)) * (1.0 - 0.55 * dark)[:, None]
        return np.clip(base * (1.0 + 0.15 * weave)[:, None], 0.0, 1.0)
    if style == "denim":
        # slubs: yarn thickness varies along the warp, so streaks run down the leg
        q = local_m * np.array([1.0, 1.0 / 12.0, 1.0]) + offset_m
        slub = _band_fbm(noise, q, fp, 0.03, 3)
        wear = np.clip(noise.fbm(p / 0.15 + 3.0, 2) - 0.45, 0.0, None)
        side = 0.5 * np.pi * radius_m                          # the inner and outer seams
        seam = np.maximum(_lines(arc_m - side, 10.0, 0.006, fa),
                          _lines(arc_m + side, 10.0, 0.006, fa))
        f = 1.0 + 0.45 * slub + 0.9 * wear + 0.12 * weave
        out = a * f[:, None] + np.float32(0.25) * wear[:, None] * (1.0 - a)
        return np.clip(out * (1.0 - 0.35 * seam)[:, None], 0.0, 1.0)
    if style == "hair":
        q = local_m * np.array([1.0, 1.0 / 8.0, 1.0]) + offset_m
        strands = _band_fbm(noise, q, fp, 0.016, 3)
        clumps = noise.fbm(p / 0.03 + 7.0, 2) - np.float32(0.5)
        f = 1.0 + 1.1 * strands + 0.35 * clumps
        return np.clip(a * f[:, None] + 0.04 * strands[:, None], 0.0, 1.0)
    raise ValueError(f"unknown garment style '{style}' (one of {', '.join(GARMENT_STYLES)})")
