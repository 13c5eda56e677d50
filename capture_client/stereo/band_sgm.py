"""The full-resolution pass of a half-resolution semi-global match, over a narrow band.

Stage 5 of the client pipeline, whole frames with a wide range (sgm.py's half-resolution
path). Reduced once, a frame loses what is finer than two pixels: interlaced and finely
striped cloth, thin structures, the exact place of every depth edge. Matching the whole
range again at full resolution costs eight times the reduced volume (``preset="precise"``);
this pass searches only a band of ``2 * radius + 1`` disparities around each pixel's
upsampled estimate, semi-globally (the same 8 paths, penalties and intensity-scaled P2 as
sgm.py), so the volume is a fraction of the reduced one's on a wide range.

Each pixel's band starts at its own base disparity (the upsampled estimate, rounded, minus
the radius), so along a path a neighbour's candidate i sits at index i + (base - base of the
neighbour) of the neighbour's band: the path recursion reads its predecessor's values
shifted by that difference (a difference wider than the band leaves only the jump penalty
P2). The winner and its equiangular subpixel offset replace the estimate where the winner
lies inside the band; a winner on the band's first or last candidate (the truth may lie
beyond it) keeps the upsampled estimate. The descriptor is a five-channel bank at full
resolution (first and second derivatives, ``BAND_FILTERS``: cheaper than the whole-frame
match's nine channels), with the band's own P1 (``BAND_P1``). Only the
pixels the half-resolution match was sure of take part (sgm.py): a filled occlusion has no
partner to match, and keeps the surface it was filled from.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from capture_client.stereo.bands import BandRunner, split_even
from capture_client.stereo.filterbank import FilterBankConfig
from capture_client.stereo.sgm_kernels import COST_CAP, JIT_OPTIONS, P2_CAP, _p2_at, _relax

#: the band pass's descriptor: first and second derivatives at sigma 1.5 (5 channels)
BAND_FILTERS = FilterBankConfig(sigmas_px=(1.5,), orders=(1, 2),
                                orientations_deg=((0.0, 90.0), (0.0, 60.0, 120.0)))

#: the band pass's P1 per descriptor channel (its P2 is the match's)
BAND_P1 = 50.0

I16 = NDArray[np.int16]
I32 = NDArray[np.int32]
F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]


@numba.njit(**JIT_OPTIONS)
def band_cost(fl: U8, frr: U8, base: I32, mask: U8, ya: int, yb: int,
              out: I16) -> None:  # pragma: no cover - compiled
    """Matching cost of rows ``ya:yb`` over each pixel's band: out[y, x, i] = sum_c
    |fl[y, c, x] - fr[y, c, x - base[y, x] - i]|, capped at COST_CAP, COST_CAP where the
    partner is outside the image. fl: (H, C, W) uint8 left descriptors; frr: the right
    descriptors with the column axis reversed (column k is right column W - 1 - k, so the
    band's partners run forwards); base (H, W) int32; out (H, W, NB) int16."""
    h, w, nb = out.shape
    c = fl.shape[1]
    cap = np.int16(COST_CAP)
    acc = np.empty(nb, np.int16)
    for y in range(ya, yb):
        for x in range(w):
            if mask[y, x] == 0:
                continue
            k0 = w - 1 - x + base[y, x]          # reversed column of candidate 0
            lo = max(0, -k0)
            hi = min(nb, w - k0)
            for i in range(nb):
                acc[i] = 0
            if hi > lo:
                for ch in range(c):
                    a = fl[y, ch, x]
                    row = frr[y, ch, k0 + lo:k0 + hi]
                    t = acc[lo:hi]
                    for i in range(hi - lo):
                        v = row[i]
                        t[i] = np.int16(t[i] + (np.int16(a - v) if a > v else np.int16(v - a)))
            for i in range(nb):
                v = acc[i]
                out[y, x, i] = (v if v < cap else cap) if lo <= i < hi else cap


@numba.njit(**JIT_OPTIONS)
def band_sweep(cost: I16, base: I32, grey: F32, mask: U8, p1: int, p2: int,
               p2_edge_grey: float, reverse: bool, out: I16) -> None:  # pragma: no cover
    """Four of the eight paths over per-pixel bands, summed into ``out`` (H, W, NB) int16:
    sgm_kernels.sweep with each predecessor's values read at the offset of its base
    (candidate i of pixel p is candidate i + base[p] - base[q] of its predecessor q).
    Buffers pad the band by NB + 2 values of 30000 on each side, so any offset reads either
    the predecessor's band or the padding; buffer column 0 (no predecessor) is all zero."""
    h, w, nb = cost.shape
    big = np.int16(30000)
    pad = nb + 2
    width = nb + 2 * pad
    p1s = np.int16(p1)
    p2 = min(p2, P2_CAP)
    p2s = np.int16(p2)
    prev = np.full((3, w + 1, width), big, np.int16)
    cur = np.full((3, w + 1, width), big, np.int16)
    prev[:, 0, :] = 0
    cur[:, 0, :] = 0
    prev_min = np.zeros((3, w + 1), np.int16)
    cur_min = np.zeros((3, w + 1), np.int16)
    hb = np.full((3, width), big, np.int16)
    hb[2, :] = 0
    lim = nb + 1
    s = -1 if reverse else 1
    for yi in range(h):
        y = h - 1 - yi if reverse else yi
        yp = y - s
        row_ok = yi > 0
        hp = 2
        hn = 0
        h_min = np.int16(0)
        h_base = 0
        for xi in range(w):
            x = w - 1 - xi if reverse else xi
            bx = x + 1
            if mask[y, x] == 0:
                for i in range(width):
                    cur[0, bx, i] = 0
                    cur[1, bx, i] = 0
                    cur[2, bx, i] = 0
                for i in range(nb):
                    out[y, x, i] = 0
                cur_min[0, bx] = 0
                cur_min[1, bx] = 0
                cur_min[2, bx] = 0
                hp = 2
                h_min = np.int16(0)
                continue
            b = base[y, x]
            g = grey[y, x]
            xa = x - s
            xb = x + s
            h_ok = hp != 2
            va = row_ok and mask[yp, x] != 0
            da = row_ok and 0 <= xa < w and mask[yp, xa] != 0
            db = row_ok and 0 <= xb < w and mask[yp, xb] != 0
            j1 = bx if va else 0
            j2 = xa + 1 if da else 0
            j3 = xb + 1 if db else 0
            # offsets into each predecessor's band, clipped into the padding
            o0 = min(max(b - h_base, -lim), lim) if h_ok else 0
            o1 = min(max(b - base[yp, x], -lim), lim) if va else 0
            o2 = min(max(b - base[yp, xa], -lim), lim) if da else 0
            o3 = min(max(b - base[yp, xb], -lim), lim) if db else 0
            m0 = h_min
            m1 = prev_min[0, j1]
            m2 = prev_min[1, j2]
            m3 = prev_min[2, j3]
            if p2_edge_grey > 0:
                q0 = _p2_at(p1, p2, p2_edge_grey, g, grey[y, xa]) if h_ok else p2s
                q1 = _p2_at(p1, p2, p2_edge_grey, g, grey[yp, x]) if va else p2s
                q2 = _p2_at(p1, p2, p2_edge_grey, g, grey[yp, xa]) if da else p2s
                q3 = _p2_at(p1, p2, p2_edge_grey, g, grey[yp, xb]) if db else p2s
            else:
                q0 = q1 = q2 = q3 = p2s
            k0 = np.int16(m0 + q0)
            k1 = np.int16(m1 + q1)
            k2 = np.int16(m2 + q2)
            k3 = np.int16(m3 + q3)
            n0 = big
            n1 = big
            n2 = big
            n3 = big
            # each predecessor's values from candidate -1 on (slices: an index that may
            # look negative to the compiler makes it wrap and the loop run scalar)
            a0 = pad + o0 - 1
            a1 = pad + o1 - 1
            a2 = pad + o2 - 1
            a3 = pad + o3 - 1
            hrow = hb[hp, a0:a0 + nb + 2]
            r1row = prev[0, j1, a1:a1 + nb + 2]
            r2row = prev[1, j2, a2:a2 + nb + 2]
            r3row = prev[2, j3, a3:a3 + nb + 2]
            c_px = cost[y, x]
            h_out = hb[hn, pad:pad + nb]
            c1_out = cur[0, bx, pad:pad + nb]
            c2_out = cur[1, bx, pad:pad + nb]
            c3_out = cur[2, bx, pad:pad + nb]
            o_px = out[y, x]
            for i in range(nb):
                ci = c_px[i]
                r0 = _relax(ci, hrow[i], hrow[i + 1], hrow[i + 2], p1s, k0, m0)
                r1 = _relax(ci, r1row[i], r1row[i + 1], r1row[i + 2], p1s, k1, m1)
                r2 = _relax(ci, r2row[i], r2row[i + 1], r2row[i + 2], p1s, k2, m2)
                r3 = _relax(ci, r3row[i], r3row[i + 1], r3row[i + 2], p1s, k3, m3)
                h_out[i] = r0
                c1_out[i] = r1
                c2_out[i] = r2
                c3_out[i] = r3
                n0 = r0 if r0 < n0 else n0
                n1 = r1 if r1 < n1 else n1
                n2 = r2 if r2 < n2 else n2
                n3 = r3 if r3 < n3 else n3
                o_px[i] = np.int16(r0 + r1 + r2 + r3)
            h_min = n0
            h_base = b
            hp = hn
            hn = 1 - hn
            cur_min[0, bx] = n1
            cur_min[1, bx] = n2
            cur_min[2, bx] = n3
        prev, cur = cur, prev
        prev_min, cur_min = cur_min, prev_min


@numba.njit(**JIT_OPTIONS)
def band_select(s_a: I16, s_b: I16, base: I32, mask: U8, ya: int, yb: int,
                disp: F32) -> None:  # pragma: no cover - compiled
    """Rows ``ya:yb``: where the winner of the summed path costs lies inside the band (not
    its first or last candidate), disp = base + winner + equiangular offset; elsewhere disp
    is left as it is."""
    h, w, nb = s_a.shape
    tot = np.empty(nb, np.int32)
    for y in range(ya, yb):
        for x in range(w):
            if mask[y, x] == 0:
                continue
            a = s_a[y, x]
            b = s_b[y, x]
            bv = np.int32(1 << 30)
            bi = 0
            for i in range(nb):
                t = np.int32(a[i]) + np.int32(b[i])
                tot[i] = t
                if t < bv:
                    bv = t
                    bi = i
            if bi == 0 or bi == nb - 1:
                continue
            cm = np.float32(tot[bi - 1])
            cp = np.float32(tot[bi + 1])
            den = np.float32(2.0) * (max(cm, cp) - np.float32(bv))
            off = np.float32(0.0)
            if den > 0:
                off = min(max((cm - cp) / den, np.float32(-0.5)), np.float32(0.5))
            disp[y, x] = np.float32(base[y, x] + bi) + off


def band_match(fl: U8, fr: U8, grey: F32, disp: F32, mask: U8, radius: int, p1: int, p2: int,
               p2_edge_grey: float, dmin: int, dmax: int, run: BandRunner, threads: int,
               volumes: tuple[I16, I16, I16] | None = None) -> None:
    """Re-decide ``disp`` (H, W float32, in place) over bands of ``2 * radius + 1``
    disparities around it (rounded up to whole 8-lane registers: the extra candidates lie
    above), semi-globally at full resolution.

    fl, fr: (H, C, W) uint8 descriptors of the left and right images (the same columns);
    grey: (H, W) float32 left grey (for the intensity-scaled P2); mask (H, W) uint8: pixels
    that take part (0 cuts the paths; NaN disparities must be 0 here). p1 / p2 are the
    penalties in cost units (already times the channels). Every band lies inside [dmin,
    dmax]. ``volumes``: three (H, W, NB) int16 buffers to reuse (cost, two path sums), NB
    = 2 * radius + 1 rounded up to 8.
    """
    h, w = disp.shape
    nb = -(-(2 * radius + 1) // 8) * 8
    centre = np.rint(np.where(mask > 0, disp, np.float32(dmin + radius)))
    base = np.clip(centre.astype(np.int32) - radius, dmin, max(dmin, dmax - nb + 1))
    base = np.ascontiguousarray(base, dtype=np.int32)
    if volumes is None:
        volumes = tuple(np.empty((h, w, nb), np.int16) for _ in range(3))  # type: ignore[assignment]
    assert volumes is not None
    cost, vol_a, vol_b = volumes
    frr = np.ascontiguousarray(fr[:, :, ::-1])
    bands = split_even(0, h, threads, 16)
    run(lambda a, b: band_cost(fl, frr, base, mask, a, b, cost), bands)
    vols = (vol_a, vol_b)
    run(lambda k, _: band_sweep(cost, base, grey, mask, p1, p2, p2_edge_grey, k == 1,
                                vols[k]), [(0, 0), (1, 1)])
    run(lambda a, b: band_select(vol_a, vol_b, base, mask, a, b, disp), bands)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels on a tiny band, for stereo.warm_up."""
    rng = np.random.default_rng(0)
    fl = rng.integers(0, 255, (16, 2, 40), dtype=np.uint8)
    fr = np.roll(fl, -3, axis=2)
    disp = np.full((16, 40), 3.0, np.float32)
    band_match(fl, fr, np.zeros((16, 40), np.float32), disp, np.ones((16, 40), np.uint8), 2,
               10, 100, 10.0, 0, 12, lambda fn, bands: [fn(a, b) for a, b in bands], 1)
