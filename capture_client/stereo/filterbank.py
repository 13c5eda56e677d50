"""Steerable Gaussian-derivative filter bank: the per-pixel descriptor of the stereo matcher.

Jones & Malik (1992) match a pixel by the responses of a bank of oriented Gaussian-derivative
filters (thesis default: G1, G2, G3, 11x11, sigma 2, nine filters). An oriented n-th derivative
is an exact linear combination of the n+1 separable basis kernels g_a(x) g_b(y), a + b = n
(steerability), so the image is convolved only with separable 1-D passes and the oriented
responses are one small matrix product per pixel. The responses are then contrast-normalised
by their local energy (survives gain/offset differences between the cameras, never divides by
zero on textureless patches) and quantised to uint8 for fast SIMD cost computation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from numpy.typing import NDArray

from common.errors import StereoInputError

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: thesis default orientations per derivative order (degrees): 2 + 3 + 4 = nine filters
DEFAULT_ORIENTATIONS_DEG: dict[int, tuple[float, ...]] = {
    1: (0.0, 90.0),
    2: (0.0, 60.0, 120.0),
    3: (0.0, 45.0, 90.0, 135.0),
}


def gaussian_derivative_1d(order: int, sigma_px: float, radius_px: int, *,
                           exact_moments: bool = True) -> F64:
    """Sampled 1-D Gaussian derivative d^n/dx^n g(x) on x = -radius..radius, shape (2r+1,).

    With ``exact_moments`` the truncated kernel is corrected (minimal change in the span of
    x^j g(x)) so that its discrete moments are those of the continuous derivative:
    sum x^j k(x) = 0 for j < n and (-1)^n n! for j = n. That makes a derivative filter blind to
    polynomials of lower degree (brightness offsets, gradients) exactly, not to 1%.
    """
    if order < 0 or order > 4:
        raise StereoInputError(f"Gaussian derivative order must be 0..4, got {order}",
                               field="orders")
    if sigma_px <= 0 or radius_px < 1:
        raise StereoInputError(f"need sigma_px > 0 and radius_px >= 1, got {sigma_px}, "
                               f"{radius_px}", field="sigma_px" if sigma_px <= 0 else "radius_px")
    x = np.arange(-radius_px, radius_px + 1, dtype=np.float64)
    s2 = sigma_px * sigma_px
    g = np.exp(-0.5 * x * x / s2) / (math.sqrt(2 * math.pi) * sigma_px)
    # probabilists' Hermite polynomials: d^n/dx^n g = (-1)^n He_n(x / sigma) g / sigma^n
    u = x / sigma_px
    he = [np.ones_like(u), u, u * u - 1, u**3 - 3 * u, u**4 - 6 * u * u + 3][order]
    k = (-1) ** order * he * g / sigma_px**order
    if not exact_moments:
        return k
    # Correct with a combination of x^j g, j of the same parity as the order (keeps symmetry).
    js = [j for j in range(order + 1) if (j - order) % 2 == 0]
    target = np.array([0.0 if j < order else (-1) ** order * math.factorial(order) for j in js])
    moments = np.array([np.sum(x**j * k) for j in js])
    basis = np.stack([x**j * g for j in js])            # (m, taps)
    A = np.array([[np.sum(x**i * b) for b in basis] for i in js])  # moment i of basis b
    coef = np.linalg.solve(A, target - moments)
    return k + coef @ basis


def steering_coefficients(order: int, theta_deg: float) -> F64:
    """Weights w_k such that the derivative of order n along direction theta equals
    sum_k w_k * d^n / (dx^k dy^(n-k)) — the binomial expansion of (c dx + s dy)^n, k = 0..n."""
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    return np.array([math.comb(order, k) * c**k * s ** (order - k) for k in range(order + 1)])


def rotated_derivative_kernel(order: int, theta_deg: float, sigma_px: float,
                              radius_px: int) -> F64:
    """Analytic n-th directional derivative of the 2-D Gaussian along theta, sampled directly
    on the (2r+1)^2 grid (rows = y, cols = x): the reference the steered filters must equal."""
    x = np.arange(-radius_px, radius_px + 1, dtype=np.float64)
    X, Y = np.meshgrid(x, x)
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    u = X * c + Y * s
    v = -X * s + Y * c
    ku = _analytic_1d(order, sigma_px, u)
    kv = _analytic_1d(0, sigma_px, v)
    return ku * kv


def _analytic_1d(order: int, sigma_px: float, x: F64) -> F64:
    u = x / sigma_px
    g = np.exp(-0.5 * u * u) / (math.sqrt(2 * math.pi) * sigma_px)
    he = [np.ones_like(u), u, u * u - 1, u**3 - 3 * u][order]
    return (-1) ** order * he * g / sigma_px**order


@dataclass(frozen=True)
class FilterBankConfig:
    """The filter bank: derivative orders and orientations, scales, kernel size, normalisation.

    ``sigmas_px``: one or more scales (the thesis uses one, 2 px); ``radius_px`` per scale is
    ``ceil(radius_sigmas * sigma)`` (2.5 sigma -> 11x11 taps at sigma 2). ``norm_window_px``:
    side of the box over which the response energy is averaged for contrast normalisation;
    ``energy_floor``: response energy (grey levels^2) below which a patch counts as
    textureless — it keeps the division finite and leaves such patches near zero.
    ``gain``: uint8 quantisation scale of the normalised responses (128 +- gain).
    """

    sigmas_px: tuple[float, ...] = (2.0,)
    radius_sigmas: float = 2.5
    orders: tuple[int, ...] = (1, 2, 3)
    orientations_deg: tuple[tuple[float, ...], ...] = (
        DEFAULT_ORIENTATIONS_DEG[1], DEFAULT_ORIENTATIONS_DEG[2], DEFAULT_ORIENTATIONS_DEG[3])
    norm_window_px: int = 9
    energy_floor: float = 4.0
    gain: float = 56.0

    def __post_init__(self) -> None:
        if len(self.orders) != len(self.orientations_deg):
            raise StereoInputError(f"FilterBankConfig: one orientation tuple per derivative "
                                   f"order, got {len(self.orders)} orders and "
                                   f"{len(self.orientations_deg)} tuples",
                                   field="orientations_deg",
                                   hint="give orientations_deg as many tuples as orders")
        if not self.sigmas_px or min(self.sigmas_px) <= 0:
            raise StereoInputError(f"FilterBankConfig.sigmas_px must be positive, got "
                                   f"{self.sigmas_px}", field="sigmas_px")
        if self.norm_window_px < 1:
            raise StereoInputError(f"FilterBankConfig.norm_window_px must be >= 1, got "
                                   f"{self.norm_window_px}", field="norm_window_px")


class SteerableFilterBank:
    """Separable basis kernels + steering matrix for one :class:`FilterBankConfig`.

    ``responses(img)`` gives the oriented responses (C, H, W) float32 of a grey float32
    image; ``features(img)`` the contrast-normalised uint8 descriptor (C, H, W).
    """

    def __init__(self, config: FilterBankConfig | None = None) -> None:
        self.config = config or FilterBankConfig()
        cfg = self.config
        self.radius_px = max(self.radius_for(s) for s in cfg.sigmas_px)
        # basis: list of (scale index, kx order a, ky order b); steer rows mix those of a scale
        self.basis: list[tuple[int, int, int]] = []
        rows: list[tuple[int, dict[tuple[int, int], float]]] = []
        for si, _sigma in enumerate(cfg.sigmas_px):
            for order, thetas in zip(cfg.orders, cfg.orientations_deg, strict=True):
                for k in range(order + 1):
                    self.basis.append((si, k, order - k))
                for theta in thetas:
                    w = steering_coefficients(order, theta)
                    rows.append((si, {(k, order - k): float(w[k]) for k in range(order + 1)}))
        index = {b: i for i, b in enumerate(self.basis)}
        steer = np.zeros((len(rows), len(self.basis)), dtype=np.float64)
        for r, (si, weights) in enumerate(rows):
            for (a, b), w in weights.items():
                steer[r, index[(si, a, b)]] = w
        self.steer: F64 = steer

    def radius_for(self, sigma_px: float) -> int:
        return max(1, int(math.ceil(self.config.radius_sigmas * sigma_px - 1e-9)))

    @property
    def channels(self) -> int:
        return int(self.steer.shape[0])

    @property
    def margin_px(self) -> int:
        """Pixels of context one descriptor needs on each side (filter + normalisation)."""
        return self.radius_px + self.config.norm_window_px // 2

    @cached_property
    def kernels_1d(self) -> list[dict[int, F64]]:
        """Per scale, order -> moment-exact 1-D kernel (float64)."""
        out = []
        for sigma in self.config.sigmas_px:
            r = self.radius_for(sigma)
            orders = {a for (_, a, b) in self.basis} | {b for (_, a, b) in self.basis}
            out.append({o: gaussian_derivative_1d(o, sigma, r) for o in sorted(orders)})
        return out

    def basis_kernel_2d(self, index: int) -> F64:
        """The separable basis kernel ``index`` as a 2-D array (rows = y, cols = x)."""
        si, a, b = self.basis[index]
        k = self.kernels_1d[si]
        return np.outer(k[b], k[a])

    def steered_kernel_2d(self, channel: int) -> F64:
        """Oriented kernel of output ``channel``: the steering combination of basis kernels."""
        r = self.radius_px
        out = np.zeros((2 * r + 1, 2 * r + 1))
        for j, w in enumerate(self.steer[channel]):
            if w != 0.0:
                kb = self.basis_kernel_2d(j)
                p = r - kb.shape[0] // 2
                out[p:p + kb.shape[0], p:p + kb.shape[1]] += w * kb
        return out

    def responses(self, img: F32) -> F32:
        """Oriented filter responses of a grey float32 image (H, W) -> (C, H, W) float32.

        Convolution (not correlation): each response is the derivative of the smoothed image.
        Row passes are shared between basis kernels with the same x order.
        """
        h, w = img.shape
        basis = np.empty((len(self.basis), h, w), dtype=np.float32)
        one = np.ones(1, dtype=np.float32)
        for si in range(len(self.config.sigmas_px)):
            ks = {o: k[::-1].astype(np.float32) for o, k in self.kernels_1d[si].items()}
            row_pass: dict[int, F32] = {}
            for j, (sj, a, b) in enumerate(self.basis):
                if sj != si:
                    continue
                if a not in row_pass:
                    row_pass[a] = cv2.sepFilter2D(img, cv2.CV_32F, ks[a], one,
                                                  borderType=cv2.BORDER_REFLECT_101)
                cv2.sepFilter2D(row_pass[a], cv2.CV_32F, one, ks[b], dst=basis[j],
                                borderType=cv2.BORDER_REFLECT_101)
        # steer with scaled in-place adds: a BLAS matmul here spins up OpenBLAS threads that
        # fight the matcher's own workers (measured 2-4x slower on 2 cores)
        steered = np.empty((self.channels, h, w), dtype=np.float32)
        for r in range(self.channels):
            out = steered[r]
            terms = [(j, float(wt)) for j, wt in enumerate(self.steer[r]) if wt != 0.0]
            j0, w0 = terms[0]
            np.multiply(basis[j0], np.float32(w0), out=out)
            for j, wt in terms[1:]:
                cv2.scaleAdd(basis[j], wt, out, dst=out)
        return steered

    def normalise(self, resp: F32) -> tuple[NDArray[np.uint8], F32]:
        """Contrast-normalised uint8 descriptor (C, H, W) and the local energy (H, W).

        Each response is divided by sqrt(mean energy over the normalisation window + floor),
        so a gain change between cameras cancels while textureless patches stay near 128.
        """
        c, h, w = resp.shape
        flat = resp.reshape(c, -1)
        energy = np.einsum("ij,ij->j", flat, flat).reshape(h, w)
        nw = self.config.norm_window_px
        local = cv2.blur(energy, (nw, nw), borderType=cv2.BORDER_REFLECT_101)
        scale = 1.0 / np.sqrt(local + np.float32(self.config.energy_floor))
        scaled = flat * scale.reshape(1, -1)
        q = cv2.addWeighted(scaled, self.config.gain, scaled, 0.0, 128.0, dtype=cv2.CV_8U)
        return q.reshape(c, h, w), local

    def features(self, img: F32) -> tuple[NDArray[np.uint8], F32]:
        """``normalise(responses(img))``."""
        return self.normalise(self.responses(img))
