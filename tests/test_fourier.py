"""The Fourier conventions: frozen-flow sign, half-plane indexing, Parseval, masks."""

from __future__ import annotations

import numpy as np
import pytest

from pfc_core.fourier import (
    FAST_FFT,
    MAX_ALPHA_MAGNITUDE,
    FourierGrid,
    enforce_hermitian,
    fft2_inplace,
    from_modes,
    frozen_flow_alpha,
    frozen_flow_frequency,
    frozen_flow_phase_per_frame,
    half_shape,
    irfft2_into,
    rfft2_into,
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


# --------------------------------------------------------------------------- what the module owns
def test_frozen_flow_frequency_broadcasts_over_velocity_grids():
    n = 36
    grid = FourierGrid(n)
    vx = np.linspace(-1.0, 1.0, 5)
    vy = np.linspace(-0.5, 0.7, 3)
    v = np.stack(np.meshgrid(vx, vy), axis=-1)  # (3, 5, 2): [iy, ix] = (vx[ix], vy[iy])
    f = frozen_flow_frequency(grid.k, grid.l, v, n)
    assert f.shape == (3, 5) + grid.half_shape
    for iy in range(3):
        for ix in range(5):
            # the scalar formula, written out here on purpose: the test pins the convention
            expect = -(grid.k * vx[ix] + grid.l * vy[iy]) / n
            np.testing.assert_array_equal(f[iy, ix], expect)
            np.testing.assert_array_equal(f[iy, ix], grid.frequency((vx[ix], vy[iy])))
    # flat mode lists broadcast the same way, and a scalar mode gives one value per velocity
    k, l = grid.k.ravel(), grid.l.ravel()
    np.testing.assert_array_equal(frozen_flow_frequency(k, l, v, n), f.reshape(3, 5, -1))
    assert frozen_flow_frequency(6, 0, v, n).shape == (3, 5)
    assert frozen_flow_frequency(6, 0, (0.25, 0.0), n) == -6 * 0.25 / n
    with pytest.raises(ValueError, match=r"\(vx, vy\)"):
        frozen_flow_frequency(6, 0, (0.25, 0.0, 1.0), n)


@pytest.mark.parametrize("n", [4, 8, 36])
def test_full_plane_round_trips_against_numpy_fft2(n):
    grid = FourierGrid(n)
    rng = np.random.default_rng(n)
    a = rng.standard_normal((3, n, n))
    full = grid.full_plane(np.fft.rfft2(a))
    np.testing.assert_allclose(full, np.fft.fft2(a), rtol=0, atol=1e-10 * n * n)
    assert full.shape == (3, n, n)
    # and back: the stored half plane is the first N//2 + 1 columns
    np.testing.assert_array_equal(full[..., : n // 2 + 1], np.fft.rfft2(a))
    np.testing.assert_allclose(np.fft.ifft2(full).real, a, atol=1e-12)
    # an odd quantity (a frequency map) is negated on the mirrored side instead of conjugated
    f_half = grid.frequency((0.3, -0.2))
    f_full = grid.full_plane(f_half, odd=True)
    kf = np.fft.fftfreq(n, 1.0 / n)[None, :]
    lf = np.fft.fftfreq(n, 1.0 / n)[:, None]
    # off the Nyquist row and column (there k = N/2 and -N/2, l = N/2 and -N/2 are one entry)
    inside = (kf != -n // 2) & (lf != -n // 2)
    np.testing.assert_allclose(f_full[inside], frozen_flow_frequency(kf, lf, (0.3, -0.2), n)[inside],
                               rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="half-plane"):
        grid.full_plane(np.zeros((n, n)))


def test_frozen_flow_alpha_sign_and_nyquist():
    n = 36
    grid = FourierGrid(n)
    a = frozen_flow_alpha(grid, 0.999, velocity_subap_per_frame=(0.25, 0.0))
    row, col, _ = grid.index(6, 0)
    assert np.angle(a[row, col]) / (2 * np.pi) == pytest.approx(-6 * 0.25 / 36)
    assert np.abs(a[row, col]) == pytest.approx(0.999)
    assert np.all(a[grid.nyquist_mask].imag == 0)
    # Hermitian partner in the k = 0 column: (0, -l) is conj of (0, l).
    b = frozen_flow_alpha(grid, 0.99, velocity_subap_per_frame=(0.1, 0.3))
    assert grid.mode(b, 0, -5) == pytest.approx(np.conj(grid.mode(b, 0, 5)))
    assert grid.mode(b, 0, -5) == pytest.approx(0.99 * np.exp(2j * np.pi * 5 * 0.3 / n))
    # from per-mode frequencies: the same alphas as from the velocity they follow
    np.testing.assert_array_equal(
        frozen_flow_alpha(grid, 0.99, frequency_cycles_per_frame=grid.frequency((0.1, 0.3))), b)
    # the one clamp: no magnitude above MAX_ALPHA_MAGNITUDE, whatever the caller asks for
    c = frozen_flow_alpha(grid, 0.99999, velocity_subap_per_frame=(0.1, 0.3))
    assert np.abs(c).max() == pytest.approx(MAX_ALPHA_MAGNITUDE, abs=1e-15)
    with pytest.raises(ValueError, match="exactly one"):
        frozen_flow_alpha(grid, 0.99)
    with pytest.raises(ValueError, match="exactly one"):
        frozen_flow_alpha(grid, 0.99, velocity_subap_per_frame=(0.1, 0.0), frequency_cycles_per_frame=0.0)


def test_enforce_hermitian_is_idempotent_and_mirrors_the_edge_columns():
    n = 8
    grid = FourierGrid(n)
    rng = np.random.default_rng(1)
    a = rng.standard_normal((2, *grid.half_shape)) + 1j * rng.standard_normal((2, *grid.half_shape))
    h = enforce_hermitian(a, grid)
    np.testing.assert_array_equal(enforce_hermitian(h, grid), h)
    for col in (0, n // 2):
        np.testing.assert_array_equal(h[:, (-np.arange(n)) % n, col], np.conj(h[:, :, col]))
    assert np.all(h[:, grid.self_conjugate_mask].imag == 0)
    np.testing.assert_array_equal(h[:, :, 1 : n // 2], a[:, :, 1 : n // 2])


def test_buffer_ffts_match_numpy():
    n = 12
    rng = np.random.default_rng(2)
    a = rng.standard_normal((2, n, n))
    half = np.empty((2, n, n // 2 + 1), dtype=complex)
    out = rfft2_into(a, half)
    np.testing.assert_allclose(out, np.fft.rfft2(a), atol=1e-12)
    back = np.empty((n, n))
    np.testing.assert_allclose(irfft2_into(np.fft.rfft2(a[0]), back), a[0], atol=1e-12)
    z = a[0] + 1j * a[1]
    expect = np.fft.fft2(z)
    got = fft2_inplace(z)
    np.testing.assert_allclose(got, expect, atol=1e-12)
    if FAST_FFT:  # the fast path writes into the caller's buffers, allocating nothing of grid size
        assert out is half and got is z and irfft2_into(np.fft.rfft2(a[0]), back) is back
