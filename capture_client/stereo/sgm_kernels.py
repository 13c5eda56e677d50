"""Compiled kernels of the semi-global matcher (sgm.py): cost, path sweeps, selection, fill.

numba-compiled, nogil (the driver runs them on its worker threads), cached on disk. Each
works on a band of rows [ya, yb) of ROI-sized arrays so that the driver can split a frame
between threads; the two path sweeps are the exception (each runs a whole direction set).

Arithmetic is int16 throughout, written with explicit casts and conditional expressions
so that LLVM keeps 16 lanes per AVX2 register (numba otherwise widens small integers to
int64 and the loops run scalar: measured 0.08 vs 0.5-2.7 ns per disparity step). Layout:
descriptors (H, C, W) uint8; cost and path-sum volumes (H, W, D) int16, D innermost,
D rounded up to whole registers. Costs are capped at COST_CAP and P2 at P2_CAP so that
four path sums always fit int16.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

I16 = NDArray[np.int16]
F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

#: largest matching cost (also the cost of a candidate whose partner is outside the image)
COST_CAP = 4000
#: largest P2; a path value stays below COST_CAP + P2_CAP, four of them below 32767
P2_CAP = 4000

#: numba options of every stereo kernel (refine.py and edge_layers.py compile with them too).
#: Fast math without its no-NaN / no-inf assumptions: with them LLVM folds np.isfinite and
#: np.isnan to constants, and the kernels' tests for a missing estimate never fire
FAST_MATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
JIT_OPTIONS = dict(nogil=True, cache=True, fastmath=FAST_MATH, error_model="numpy",
                   boundscheck=False)


@numba.njit(**JIT_OPTIONS)
def cost_rows(fl: U8, fr: U8, dmin: int, n_real: int, ya: int, yb: int,
              out: I16) -> None:  # pragma: no cover - compiled
    """Matching cost of the rows ``ya:yb`` of ``out``: L1 distance of the descriptors.

    fl: (H, C, W) uint8 left descriptors of the ROI columns; fr: (H, C, Wr) uint8 right
    descriptors, right column k = left column k + dmin of candidate 0 (the caller shifts
    dmin by the crop offsets); out: (H, W, D) int16, out[y, x, i] = sum_c
    |fl[y, c, x] - fr[y, c, x - dmin - i]|, capped at COST_CAP; COST_CAP where the partner is
    outside fr and for the padding candidates i >= n_real (D is rounded up to whole SIMD
    registers: a partial last register runs scalar).

    Each row is computed per candidate over x (contiguous in both images, 16 lanes), then
    transposed into the (x, d) layout the path sweeps read. Slices, not x - d indices: a
    possibly negative index makes numba wrap it, and the loop then runs scalar (10x).
    """
    h, w, nd = out.shape
    c = fl.shape[1]
    wr = fr.shape[2]
    tmp = np.empty((nd, w), np.int16)
    cap = np.int16(COST_CAP)
    for y in range(ya, yb):
        for i in range(nd):
            d = dmin + i
            lo = max(0, d)
            hi = min(w, wr + d)
            if i >= n_real or hi < lo:
                lo = w
                hi = w
            t = tmp[i]
            for x in range(w):
                t[x] = 0
            if hi > lo:
                tt = t[lo:hi]
                for ch in range(c):
                    av = fl[y, ch, lo:hi]
                    bv = fr[y, ch, lo - d:hi - d]
                    for k in range(hi - lo):
                        u = av[k]
                        v = bv[k]
                        dv = np.int16(u - v) if u > v else np.int16(v - u)
                        tt[k] = np.int16(tt[k] + dv)
                for k in range(hi - lo):
                    tt[k] = tt[k] if tt[k] < cap else cap
            for x in range(lo):
                t[x] = cap
            for x in range(hi, w):
                t[x] = cap
        for x in range(w):
            for i in range(nd):
                out[y, x, i] = tmp[i, x]


@numba.njit(**JIT_OPTIONS)
def _p2_at(p1: int, p2: int, edge: float, g: float, gp: float) -> np.int16:  # pragma: no cover
    if edge <= 0:
        return np.int16(p2)
    q = p2 * edge / (edge + abs(g - gp))
    return np.int16(max(p1, int(q)))


@numba.njit(inline="always", **JIT_OPTIONS)
def _relax(c: np.int16, lm: np.int16, l0: np.int16, lp: np.int16, p1: np.int16, jump: np.int16,
           prev_min: np.int16) -> np.int16:  # pragma: no cover - compiled
    """One disparity of one path step: C + min(L(d), L(d +- 1) + P1, min L + P2) - min L,
    with ``jump`` = min L + P2; int16 conditional expressions keep the loop in 16 lanes."""
    a = lm if lm < lp else lp
    a = np.int16(a + p1)
    a = a if a < l0 else l0
    a = a if a < jump else jump
    return np.int16(c + a - prev_min)


@numba.njit(**JIT_OPTIONS)
def sweep(cost: I16, grey: F32, mask: U8, p1: int, p2: int, p2_edge_grey: float,
          reverse: bool, out: I16) -> None:  # pragma: no cover - compiled
    """Four of the eight SGM paths in one sweep, summed into ``out`` (H, W, D) int16.

    Forward (reverse=False): rows top to bottom, each row left to right: the paths from
    the left, top, top-left and top-right. Reverse: the opposite four. ``grey`` (H, W) is
    the reference image of the ROI: P2 is scaled by p2_edge_grey / (p2_edge_grey + |dI|)
    along each path, never below P1 (0 disables). ``mask`` (H, W) uint8: 0 cuts every path.

    Each path's recursion, L(p, d) = C(p, d) + min(L(p-r, d), L(p-r, d+-1) + P1,
    min L(p-r) + P2) - min L(p-r), runs for the four paths in one fused loop over d. Row
    buffers hold the previous row of the three paths that come from it, padded with a large
    value at both ends of the disparity axis; buffer column 0 is the all-zero "no
    predecessor" (image edge, or cut by the mask), so such a path restarts at C(p, d).
    """
    h, w, nd = cost.shape
    big = np.int16(30000)
    p1s = np.int16(p1)
    p2 = min(p2, P2_CAP)
    p2s = np.int16(p2)
    # [path, buffer column (x + 1), d + 1]: vertical, diagonal behind, diagonal ahead.
    # Indexed directly (no per-pixel array views: each view costs a reference count).
    prev = np.zeros((3, w + 1, nd + 2), np.int16)
    cur = np.zeros((3, w + 1, nd + 2), np.int16)
    prev_min = np.zeros((3, w + 1), np.int16)
    cur_min = np.zeros((3, w + 1), np.int16)
    # horizontal path: two alternating rows and the all-zero row 2 (no predecessor)
    hb = np.zeros((3, nd + 2), np.int16)
    prev[:, :, 0] = big
    prev[:, :, nd + 1] = big
    cur[:, :, 0] = big
    cur[:, :, nd + 1] = big
    hb[:, 0] = big
    hb[:, nd + 1] = big
    s = -1 if reverse else 1
    for yi in range(h):
        y = h - 1 - yi if reverse else yi
        yp = y - s
        row_ok = yi > 0
        hp = 2
        hn = 0
        h_min = np.int16(0)
        for xi in range(w):
            x = w - 1 - xi if reverse else xi
            bx = x + 1
            if mask[y, x] == 0:
                for i in range(nd + 2):
                    cur[0, bx, i] = prev[0, 0, i]
                    cur[1, bx, i] = prev[0, 0, i]
                    cur[2, bx, i] = prev[0, 0, i]
                for i in range(nd):
                    out[y, x, i] = 0
                cur_min[0, bx] = 0
                cur_min[1, bx] = 0
                cur_min[2, bx] = 0
                hp = 2
                h_min = np.int16(0)
                continue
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
            for i in range(nd):
                ci = cost[y, x, i]
                r0 = _relax(ci, hb[hp, i], hb[hp, i + 1], hb[hp, i + 2], p1s, k0, m0)
                r1 = _relax(ci, prev[0, j1, i], prev[0, j1, i + 1], prev[0, j1, i + 2], p1s, k1,
                            m1)
                r2 = _relax(ci, prev[1, j2, i], prev[1, j2, i + 1], prev[1, j2, i + 2], p1s, k2,
                            m2)
                r3 = _relax(ci, prev[2, j3, i], prev[2, j3, i + 1], prev[2, j3, i + 2], p1s, k3,
                            m3)
                hb[hn, i + 1] = r0
                cur[0, bx, i + 1] = r1
                cur[1, bx, i + 1] = r2
                cur[2, bx, i + 1] = r3
                n0 = r0 if r0 < n0 else n0
                n1 = r1 if r1 < n1 else n1
                n2 = r2 if r2 < n2 else n2
                n3 = r3 if r3 < n3 else n3
                out[y, x, i] = np.int16(r0 + r1 + r2 + r3)
            h_min = n0
            hp = hn
            hn = 1 - hn
            cur_min[0, bx] = n1
            cur_min[1, bx] = n2
            cur_min[2, bx] = n3
        prev, cur = cur, prev
        prev_min, cur_min = cur_min, prev_min


@numba.njit(**JIT_OPTIONS)
def select_rows(s_a: I16, s_b: I16, mask: U8, dmin: int, n_real: int, ya: int, yb: int,
                disp: F32, rdisp: NDArray[np.int32], margin: F32,
                peak: F32, equiangular: bool) -> None:  # pragma: no cover - compiled
    """Winner of the summed path costs (s_a + s_b) for rows ``ya:yb`` of the ROI.

    disp (H, W) float32: winner + subpixel offset (equiangular or parabola fit of the three
    summed costs around the winner) in disparity units, NaN outside
    the mask; rdisp (H, W + D - 1) int32: the right view's winning candidate index at right
    column xr, stored at (xr - x0) + dmin + D - 1 (the diagonal minimum of the same
    volume), -1 where none; margin: (second - best) / second,
    the second best taken more than one candidate from the winner (1 where there is none);
    peak: 1 - best / mean over the real candidates, how far the winner stands out of the
    whole cost curve (near 0 when no candidate fits: a range that misses the truth).
    """
    h, w, nd = s_a.shape
    tot = np.empty(nd, np.int32)
    totr = np.empty(nd, np.int32)
    wr = rdisp.shape[1]
    rbest = np.empty(wr, np.int32)
    rbi = np.empty(wr, np.int32)
    big = np.int32(1 << 30)
    for y in range(ya, yb):
        for j in range(wr):
            rbest[j] = big
            rbi[j] = -1
        for x in range(w):
            if mask[y, x] == 0:
                disp[y, x] = np.nan
                margin[y, x] = 0.0
                peak[y, x] = 0.0
                continue
            a = s_a[y, x]
            b = s_b[y, x]
            bv = big
            tsum = np.int64(0)
            for i in range(nd):
                t = np.int32(a[i]) + np.int32(b[i])
                tot[i] = t
                bv = t if t < bv else bv
            for i in range(n_real):
                tsum += tot[i]
            mean = np.float32(tsum) / np.float32(max(1, n_real))
            peak[y, x] = np.float32(1.0) - np.float32(bv) / mean if mean > 0 else np.float32(0)
            bi = 0
            for i in range(nd):
                if tot[i] == bv:
                    bi = i
                    break
            sec = big
            for i in range(nd):
                t = tot[i] if (i < bi - 1 or i > bi + 1) else big
                sec = t if t < sec else sec
            off = np.float32(0.0)
            if 0 < bi < n_real - 1:
                cm = np.float32(tot[bi - 1])
                cp = np.float32(tot[bi + 1])
                c0 = np.float32(bv)
                if equiangular:
                    den = np.float32(2.0) * (max(cm, cp) - c0)
                else:
                    den = np.float32(2.0) * (cm + cp - np.float32(2.0) * c0)
                if den > 0:
                    off = (cm - cp) / den
                    off = min(max(off, np.float32(-0.5)), np.float32(0.5))
            disp[y, x] = np.float32(bi + dmin) + off
            margin[y, x] = (np.float32(sec - bv) / np.float32(sec)) if (sec < big and sec > 0) \
                else np.float32(1.0)
            # right pixel xr = x - d at candidate i is stored at x + nd - 1 - i: candidate
            # nd - 1 - k lands at x + k, a forward run over the reversed costs
            for k in range(nd):
                totr[k] = tot[nd - 1 - k]
            rb = rbest[x:x + nd]
            ri = rbi[x:x + nd]
            for k in range(nd):
                t = totr[k]
                better = t < rb[k]
                rb[k] = t if better else rb[k]
                ri[k] = np.int32(nd - 1 - k) if better else ri[k]
        for j in range(wr):
            rdisp[y, j] = rbi[j]


@numba.njit(**JIT_OPTIONS)
def refine_subpixel(cost: I16, disp: F32, mask: U8, dmin: int, n_real: int, radius: int,
                    ya: int, yb: int) -> None:  # pragma: no cover - compiled
    """Subpixel offset of the rows ``ya:yb`` re-fitted on the raw matching cost summed over
    a (2r+1)^2 window of mask pixels at the winner and its two neighbours (equiangular fit,
    right for L1 costs). The path penalties pull the aggregated cost towards integer
    disparities (pixel locking); the window sum does not."""
    h, w, nd = cost.shape
    for y in range(ya, yb):
        for x in range(w):
            d = disp[y, x]
            if mask[y, x] == 0 or not np.isfinite(d):
                continue
            i = int(np.floor(d - dmin + 0.5))
            if i <= 0 or i >= n_real - 1:
                continue
            cm = 0.0
            c0 = 0.0
            cp = 0.0
            for yy in range(max(0, y - radius), min(h, y + radius + 1)):
                for xx in range(max(0, x - radius), min(w, x + radius + 1)):
                    if mask[yy, xx] == 0:
                        continue
                    c = cost[yy, xx]
                    cm += c[i - 1]
                    c0 += c[i]
                    cp += c[i + 1]
            if c0 > cm or c0 > cp:
                continue          # the window disagrees with the winner: keep its offset
            den = 2.0 * (max(cm, cp) - c0)
            if den > 0:
                off = min(max((cm - cp) / den, -0.5), 0.5)
                disp[y, x] = np.float32(i + dmin + off)


#: lr_consistency verdicts
LR_MISMATCH, LR_OK, LR_OCCLUDED = 0, 1, 2


@numba.njit(**JIT_OPTIONS)
def lr_consistency(disp: F32, rdisp: NDArray[np.int32], dmin: int, tol: float, ya: int,
                   yb: int, ok: U8) -> None:  # pragma: no cover - compiled
    """Left-right check of the rows ``ya:yb``: ok[y, x] = LR_OK where the right view's winner
    at x - d points back within ``tol``; LR_OCCLUDED where it points to a larger disparity
    (the right camera sees a nearer surface there: this pixel is hidden from it); else
    LR_MISMATCH (Hirschmüller's distinction, so the two get different fills)."""
    h, w = disp.shape
    nd = rdisp.shape[1] - w + 1
    for y in range(ya, yb):
        for x in range(w):
            d = disp[y, x]
            if not np.isfinite(d):
                ok[y, x] = LR_MISMATCH
                continue
            i = int(np.floor(d - dmin + 0.5))
            i = min(max(i, 0), nd - 1)
            r = rdisp[y, x + nd - 1 - i]
            if r >= 0 and abs(r - i) <= tol:
                ok[y, x] = LR_OK
            elif r > i:
                ok[y, x] = LR_OCCLUDED
            else:
                ok[y, x] = LR_MISMATCH


@numba.njit(**JIT_OPTIONS)
def fill_rows(disp: F32, ok: U8, mask: U8, ya: int, yb: int,
              out: F32) -> None:  # pragma: no cover - compiled
    """Occlusion fill along rows: a pixel marked LR_OCCLUDED takes the smaller (farther:
    x_right = x_left - d) of the nearest LR_OK disparities left and right of it in the same
    mask run, because a pixel one view cannot see is hidden by the nearer surface and
    belongs to the one behind it. LR_OK pixels are copied; every other pixel is NaN (the
    mismatches are filled afterwards from all their neighbours), as is a run with no good
    pixel."""
    h, w = disp.shape
    left = np.empty(w, np.float32)
    for y in range(ya, yb):
        last = np.float32(np.nan)
        for x in range(w):
            if mask[y, x] == 0:
                last = np.float32(np.nan)
                left[x] = np.nan
                continue
            if ok[y, x] == LR_OK:
                last = disp[y, x]
            left[x] = last
        nxt = np.float32(np.nan)
        for xi in range(w):
            x = w - 1 - xi
            if mask[y, x] == 0:
                nxt = np.float32(np.nan)
                out[y, x] = np.nan
                continue
            if ok[y, x] == LR_OK:
                nxt = disp[y, x]
                out[y, x] = disp[y, x]
                continue
            if ok[y, x] != LR_OCCLUDED:
                out[y, x] = np.nan
                continue
            a = left[x]
            if np.isnan(a):
                out[y, x] = nxt
            elif np.isnan(nxt):
                out[y, x] = a
            else:
                out[y, x] = min(a, nxt)


@numba.njit(**JIT_OPTIONS)
def upsample_rows(d2: F32, c2: F32, s2: U8, keep: U8, dmin: float, dmax: float, ya: int,
                  yb: int, disp: F32, conf: F32, sure: U8) -> None:  # pragma: no cover
    """Half-resolution results onto the full grid for the rows ``ya:yb`` of ``disp``.

    d2: (h, w) reduced disparity already in full-resolution units; c2 / s2 its confidence
    and sure flags; keep (H, W): full-resolution pixels that may carry an estimate. A pixel
    takes the bilinear blend of its four nearest reduced estimates where all four exist and
    agree within 2 px (a smooth surface), else the nearest one (an edge or a hole: never
    mix two surfaces), clamped into [dmin, dmax] when it lies at most 1 px beyond (the
    reduced range's rounding); confidence and sure come from the nearest reduced pixel.
    """
    h2, w2 = d2.shape
    h, w = disp.shape
    for y in range(ya, yb):
        fy = (y + 0.5) * 0.5 - 0.5
        y0 = int(np.floor(fy))
        wy = fy - y0
        ya0 = min(max(y0, 0), h2 - 1)
        ya1 = min(max(y0 + 1, 0), h2 - 1)
        yn = min(y // 2, h2 - 1)
        for x in range(w):
            xn = min(x // 2, w2 - 1)
            if keep[y, x] == 0:
                disp[y, x] = np.nan
                conf[y, x] = 0.0
                sure[y, x] = 0
                continue
            fx = (x + 0.5) * 0.5 - 0.5
            x0 = int(np.floor(fx))
            wx = fx - x0
            xa0 = min(max(x0, 0), w2 - 1)
            xa1 = min(max(x0 + 1, 0), w2 - 1)
            a = d2[ya0, xa0]
            b = d2[ya0, xa1]
            c = d2[ya1, xa0]
            e = d2[ya1, xa1]
            v = d2[yn, xn]
            lo = min(min(a, b), min(c, e))
            hi = max(max(a, b), max(c, e))
            if np.isfinite(lo) and np.isfinite(hi) and hi - lo <= 2.0:
                v = (a * (1 - wx) + b * wx) * (1 - wy) + (c * (1 - wx) + e * wx) * wy
            # the halved range rounds outwards (floor / ceil of dmin / 2, dmax / 2): an
            # estimate up to 1 px beyond the range is its end, not a miss
            if not np.isfinite(v) or v < dmin - 1.0 or v > dmax + 1.0:
                disp[y, x] = np.nan
                conf[y, x] = 0.0
                sure[y, x] = 0
            else:
                disp[y, x] = min(max(v, dmin), dmax)
                conf[y, x] = c2[yn, xn]
                sure[y, x] = s2[yn, xn]
