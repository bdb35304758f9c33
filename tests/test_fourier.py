"""The Fourier conventions: frozen-flow sign, half-plane indexing, Parseval, masks."""

from __future__ import annotations

import numpy as np
import pytest

from pfc_core.fourier import (
    FourierGrid,
    from_modes,
    frozen_flow_frequency,
    frozen_flow_phase_per_frame,
    half_shape,
    to_modes,
)


def _sinusoid_screen(n, comps, vx, vy, t):
    """Frozen-flow screen phi(x - vx t, y - vy t) evaluated directly in space (no FFT)."""
    y, x = np.mgrid[0:n, 0:n].astype(float)
    out = np.zeros((n, n))
    for k, l, amp, psi in comps:
        out += amp * np.cos(2 * np.pi * (k * (x - vx * t) + l * (y - vy * t)) / n + psi)
    return out


def test_paper_frequency_number():
    # Paper: mode (6, 0), v = (0.25, 0) subap/frame, N = 36 -> -0.0417 cycles/frame.
    f = frozen_flow_frequency(6, 0, (0.25, 0.0), 36)
    assert f == pytest.approx(-1.0 / 24.0, rel=1e-12)
    assert round(f, 4) == -0.0417
    assert frozen_flow_phase_per_frame(6, 0, (0.25, 0.0), 36) == pytest.approx(-2 * np.pi / 24)


def test_integer_shift_rotates_modes_with_negative_sign():
    # A screen moving toward +x by one subaperture per frame is np.roll(+1) on the x axis.
    n = 16
    grid = FourierGrid(n)
    rng = np.random.default_rng(3)
    screen = rng.standard_normal((n, n))
    m0 = to_modes(screen)
    for shift_y, shift_x in [(0, 1), (2, 0), (1, 3)]:
        moved = np.roll(screen, (shift_y, shift_x), axis=(0, 1))  # phi(x - sx, y - sy)
        expected = m0 * np.exp(-2j * np.pi * (grid.k * shift_x + grid.l * shift_y) / n)
        np.testing.assert_allclose(to_modes(moved), expected, atol=1e-10)
        rot = np.exp(2j * np.pi * grid.frequency((shift_x, shift_y)))
        np.testing.assert_allclose(to_modes(moved), m0 * rot, atol=1e-10)


def test_translating_screen_temporal_peak_of_mode_6_0():
    # Sub-pixel motion at the paper's 0.25 subap/frame; screen built in space, independent of FFT.
    n, v, frames = 36, 0.25, 240
    grid = FourierGrid(n)
    rng = np.random.default_rng(7)
    others = [
        (int(rng.integers(0, 10)), int(rng.integers(-9, 10)), float(rng.uniform(0.2, 1)), float(rng.uniform(0, 6)))
        for _ in range(8)
    ]
    comps = [(6, 0, 1.0, 0.3)] + [c for c in others if abs(c[0]) != 6 or c[1] != 0]
    series = np.array([grid.mode(to_modes(_sinusoid_screen(n, comps, v, 0.0, t)), 6, 0) for t in range(frames)])
    spec = np.abs(np.fft.fft(series)) ** 2
    freqs = np.fft.fftfreq(frames)
    peak = freqs[np.argmax(spec)]
    assert peak == pytest.approx(frozen_flow_frequency(6, 0, (v, 0.0), n), abs=1e-12)
    assert peak == pytest.approx(-0.0417, abs=1e-4)
    # and the rotation per frame is exp(-i 2 pi k v / N)
    ratio = series[1:] / series[:-1]
    np.testing.assert_allclose(ratio, np.exp(-2j * np.pi * 6 * v / n), atol=1e-9)
    # The conjugate partner (-6, 0) turns the other way.
    conj_series = np.array([grid.mode(to_modes(_sinusoid_screen(n, comps, v, 0.0, t)), -6, 0) for t in range(4)])
    np.testing.assert_allclose(conj_series[1] / conj_series[0], np.exp(+2j * np.pi * 6 * v / n), atol=1e-9)


def test_diagonal_wind_sign_in_y():
    n = 24
    grid = FourierGrid(n)
    comps = [(2, 3, 1.0, 0.1), (0, -5, 0.5, 1.0)]
    m0 = to_modes(_sinusoid_screen(n, comps, 0.1, -0.3, 0))
    m1 = to_modes(_sinusoid_screen(n, comps, 0.1, -0.3, 1))
    for k, l in [(2, 3), (0, -5), (0, 5), (-2, -3)]:
        expected = np.exp(-2j * np.pi * (k * 0.1 + l * -0.3) / n)
        assert grid.mode(m1, k, l) / grid.mode(m0, k, l) == pytest.approx(expected, abs=1e-9)


def test_index_and_mode_match_full_fft():
    n = 10
    grid = FourierGrid(n)
    rng = np.random.default_rng(1)
    a = rng.standard_normal((3, n, n))
    full = np.fft.fft2(a)
    half = to_modes(a)
    assert half.shape == (3,) + half_shape(n) == (3,) + grid.half_shape
    for k in range(-n // 2, n // 2 + 1):
        for l in range(-n // 2, n // 2 + 1):
            np.testing.assert_allclose(grid.mode(half, k, l), full[:, l % n, k % n], atol=1e-10)
    assert grid.index(-3, 2) == ((-2) % n, 3, True)
    assert grid.index(3, -2) == (n - 2, 3, False)
    with pytest.raises(ValueError, match="outside"):
        grid.index(n // 2 + 1, 0)


def test_k_l_theta_layout():
    grid = FourierGrid(8)
    assert grid.k.shape == grid.l.shape == (8, 5)
    np.testing.assert_array_equal(grid.k[0], np.arange(5))
    np.testing.assert_array_equal(grid.l[:, 0], [0, 1, 2, 3, -4, -3, -2, -1])
    np.testing.assert_allclose(grid.theta_x, 2 * np.pi * grid.k / 8)
    np.testing.assert_allclose(grid.theta_y, 2 * np.pi * grid.l / 8)


def test_rms_from_modes_parseval():
    n = 12
    grid = FourierGrid(n)
    rng = np.random.default_rng(2)
    a = rng.standard_normal((4, n, n)) + 3.0
    rms = grid.rms_from_modes(to_modes(a))
    expected = np.sqrt(np.mean((a - a.mean(axis=(-2, -1), keepdims=True)) ** 2, axis=(-2, -1)))
    np.testing.assert_allclose(rms, expected, rtol=1e-12)
    rms_all = grid.rms_from_modes(to_modes(a), exclude_piston=False)
    np.testing.assert_allclose(rms_all, np.sqrt(np.mean(a**2, axis=(-2, -1))), rtol=1e-12)


def test_roundtrip_to_from_modes():
    n = 14
    a = np.random.default_rng(5).standard_normal((2, n, n))
    np.testing.assert_allclose(from_modes(to_modes(a), n), a, atol=1e-12)


def test_masks():
    n = 8
    grid = FourierGrid(n)
    assert grid.piston_mask.sum() == 1 and grid.piston_mask[0, 0]
    # the waffle pattern (-1)^(x+y) lives only in the waffle entry
    y, x = np.mgrid[0:n, 0:n]
    w = to_modes((-1.0) ** (x + y))
    assert np.abs(w[~grid.waffle_mask]).max() < 1e-10
    assert abs(w[grid.waffle_mask][0]) == pytest.approx(n * n)
    # Nyquist: k = N/2 column or l = -N/2 row
    assert grid.nyquist_mask.sum() == n + (n // 2 + 1) - 1
    # self-conjugate entries are exactly those where the rfft of any real map is real
    a = np.random.default_rng(0).standard_normal((n, n))
    is_real = np.abs(to_modes(a).imag) < 1e-12
    np.testing.assert_array_equal(is_real, grid.self_conjugate_mask)
    # counting real degrees of freedom over the non-duplicated entries gives N^2
    dof = np.where(grid.self_conjugate_mask, 1, 2)[~grid.duplicate_mask].sum()
    assert dof == n * n


def test_grid_rejects_bad_sizes():
    for bad in (7, 2, 0, 12.0):
        with pytest.raises(ValueError, match="even integer"):
            FourierGrid(bad)
