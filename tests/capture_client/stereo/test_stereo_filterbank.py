"""Filter bank: steering is exact, basis kernels have the analytic moments, responses are
the convolutions with the steered kernels, normalisation survives gain/offset changes."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from capture_client.stereo.filterbank import (
    FilterBankConfig,
    SteerableFilterBank,
    gaussian_derivative_1d,
    rotated_derivative_kernel,
    steering_coefficients,
)


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("theta_deg", [0.0, 17.0, 45.0, 60.0, 90.0, 123.0, 135.0, 250.0])
def test_steered_equals_directly_rotated_analytic(order: int, theta_deg: float) -> None:
    sigma, r = 2.0, 5
    w = steering_coefficients(order, theta_deg)
    steered = sum(w[a] * np.outer(gaussian_derivative_1d(order - a, sigma, r, exact_moments=False),
                                  gaussian_derivative_1d(a, sigma, r, exact_moments=False))
                  for a in range(order + 1))
    direct = rotated_derivative_kernel(order, theta_deg, sigma, r)
    assert np.abs(steered - direct).max() < 1e-4
    assert np.abs(direct).max() > 1e-3          # not a trivially zero kernel


def test_bank_channels_are_the_thesis_nine() -> None:
    bank = SteerableFilterBank()
    assert bank.channels == 9 and bank.radius_px == 5      # 11x11 taps at sigma 2
    # every steered kernel is the steering combination of the bank's separable basis
    k = bank.steered_kernel_2d(6)                           # G3 at 45 deg
    w = steering_coefficients(3, 45.0)
    idx = {(a, b): j for j, (_s, a, b) in enumerate(bank.basis)}
    ref = sum(w[a] * bank.basis_kernel_2d(idx[(a, 3 - a)]) for a in range(4))
    assert np.abs(k - ref).max() < 1e-12


@pytest.mark.parametrize("order", [0, 1, 2, 3])
@pytest.mark.parametrize("sigma,radius", [(2.0, 5), (1.0, 3), (3.0, 8)])
def test_basis_kernel_moments_are_analytic(order: int, sigma: float, radius: int) -> None:
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = gaussian_derivative_1d(order, sigma, radius)
    for j in range(order + 1):
        want = 0.0 if j < order else (-1) ** order * math.factorial(order)
        assert abs(np.sum(x**j * k) - want) < 1e-9, (order, j)
    # parity: odd orders antisymmetric, even symmetric
    assert np.allclose(k, (-1) ** order * k[::-1])


def test_2d_basis_moments_of_the_bank() -> None:
    bank = SteerableFilterBank()
    r = bank.radius_px
    x = np.arange(-r, r + 1, dtype=np.float64)
    X, Y = np.meshgrid(x, x)
    for j, (_s, a, b) in enumerate(bank.basis):
        k = bank.basis_kernel_2d(j)
        # the moment x^a y^b is a! b! (-1)^(a+b); all lower total-degree moments vanish
        assert abs(np.sum(X**a * Y**b * k) - (-1) ** (a + b) * math.factorial(a)
                   * math.factorial(b)) < 1e-9
        for p in range(a + b):
            for q in range(a + b - p):
                assert abs(np.sum(X**p * Y**q * k)) < 1e-9


def test_responses_are_convolutions_with_steered_kernels() -> None:
    rng = np.random.default_rng(3)
    img = (rng.random((40, 52)) * 255).astype(np.float32)
    bank = SteerableFilterBank()
    resp = bank.responses(img)
    assert resp.shape == (9, 40, 52) and resp.dtype == np.float32
    for c in range(bank.channels):
        k = bank.steered_kernel_2d(c)
        ref = cv2.filter2D(img, cv2.CV_32F, k[::-1, ::-1].astype(np.float32),
                           borderType=cv2.BORDER_REFLECT_101)
        assert np.abs(ref - resp[c]).max() < 1e-3


def test_derivative_of_a_ramp() -> None:
    """Convolution convention: G1 at 0 deg of I = 3x is +3 (the x derivative)."""
    img = np.tile(np.arange(60, dtype=np.float32) * 3.0, (30, 1))
    resp = SteerableFilterBank().responses(img)
    assert abs(float(resp[0, 15, 30]) - 3.0) < 1e-4       # G1 along x
    assert abs(float(resp[1, 15, 30])) < 1e-4             # G1 along y
    assert np.abs(resp[2:, 15, 20:40]).max() < 1e-3       # higher orders kill a ramp


def test_normalisation_survives_gain_and_offset() -> None:
    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.standard_normal((64, 64)).astype(np.float32), (0, 0), 1.2)
    img = 128 + 40 * img / img.std()
    bank = SteerableFilterBank()
    q1, _ = bank.features(img)
    q2, _ = bank.features(img * 0.6 + 40)
    diff = np.abs(q1.astype(int) - q2.astype(int))
    assert np.median(diff) <= 1 and np.percentile(diff, 99) <= 5


def test_textureless_is_finite_and_near_zero() -> None:
    bank = SteerableFilterBank()
    for value in (0.0, 128.0, 255.0):
        q, e = bank.features(np.full((20, 30), value, np.float32))
        assert np.all(q == 128) and np.all(np.abs(e) < 1e-6)


def test_extra_scale_adds_channels() -> None:
    bank = SteerableFilterBank(FilterBankConfig(sigmas_px=(2.0, 1.0)))
    assert bank.channels == 18 and bank.radius_px == 5
