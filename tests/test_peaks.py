"""The line fit beside the PSD estimator: frequency, |alpha| and variance of AR(1) lines."""

from __future__ import annotations

import numpy as np
import pytest

from pfc_core.fourier import MAX_ALPHA_MAGNITUDE
from pfc_core.peaks import ALPHA_MIN, Peaks, alpha_grid, find_peaks
from pfc_core.psd import welch_psd, wrap_frequency

S = 256


def _ar1_lines(rng, t: int, lines, noise: float) -> np.ndarray:
    """(T, M) complex series, one AR(1) line (f0, |alpha|, variance) per column, plus white noise."""
    out = np.empty((t, len(lines)), dtype=complex)
    for m, (f0, mag, var) in enumerate(lines):
        alpha = mag * np.exp(2j * np.pi * f0)  # the reference process, written out on purpose
        drive = np.sqrt(var * (1 - mag**2) / 2) * (rng.standard_normal(t) + 1j * rng.standard_normal(t))
        a = np.empty(t, dtype=complex)
        a[0] = np.sqrt(var / 2) * (rng.standard_normal() + 1j * rng.standard_normal())
        for i in range(1, t):
            a[i] = alpha * a[i - 1] + drive[i]
        out[:, m] = a
    return out + noise * (rng.standard_normal(out.shape) + 1j * rng.standard_normal(out.shape)) / np.sqrt(2)


def test_alpha_grid_spans_the_fitted_range_up_to_the_one_clamp():
    grid = alpha_grid()
    assert grid[0] == pytest.approx(ALPHA_MIN) and grid[-1] == pytest.approx(MAX_ALPHA_MAGNITUDE)
    assert np.all(np.diff(grid) > 0)


def test_find_peaks_recovers_ar1_lines():
    rng = np.random.default_rng(5)
    lines = [(0.1, 0.99, 100.0), (-0.23, 0.995, 50.0), (0.0417, 0.98, 200.0)]
    x = _ar1_lines(rng, 8192, lines, noise=1.0)
    freqs, psd = welch_psd(x, S, remove_mean=True)
    band = np.abs(freqs) >= 3.0 / 8.0
    floor = np.median(psd[band], axis=0)
    peaks = find_peaks(psd - floor[None, :], S, 3, 5.0, 3, band)
    assert isinstance(peaks, Peaks) and peaks.freq.shape == (3, 3)
    for m, (f0, mag, var) in enumerate(lines):
        strongest = int(np.nanargmax(np.where(peaks.found[m], peaks.power[m], -1.0)))
        assert abs(wrap_frequency(peaks.freq[m, strongest] - f0)) < 0.2 / S
        assert ALPHA_MIN <= peaks.alpha[m, strongest] <= MAX_ALPHA_MAGNITUDE
        assert abs(peaks.alpha[m, strongest] - mag) < 0.01
        assert peaks.power[m, strongest] == pytest.approx(var, rel=0.35)
        assert peaks.residual[m, strongest] < 0.5
    # the table's conventions: NaN frequency and |alpha|, zero power where no line was found
    empty = ~peaks.found
    assert np.all(peaks.power[empty] == 0) and np.all(np.isnan(peaks.alpha[empty]))


def test_masked_keeps_only_the_chosen_entries():
    p = Peaks(np.array([[0.1, np.nan]]), np.array([[0.99, np.nan]]), np.array([[5.0, 0.0]]), np.array([[0.1, np.nan]]))
    m = p.masked(np.array([[False, True]]))
    assert not m.found.any() and np.all(m.power == 0) and np.all(np.isnan(m.alpha)) and np.all(np.isnan(m.residual))
    np.testing.assert_array_equal(p.masked(p.found).freq, p.freq)
