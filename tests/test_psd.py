"""Welch PSDs per mode: normalisation, sign of complex peaks, AR(1) line shape, errors."""

import numpy as np
import pytest

from pfc_core.psd import PsdError, n_segments, welch_psd, window_line_kernel


def test_segment_count_and_shapes():
    assert n_segments(2048, 256) == 15
    assert n_segments(300, 256) == 1
    x = np.random.default_rng(0).standard_normal((1000, 3, 4))
    f, p = welch_psd(x, 128)
    assert f.shape == (128,) and p.shape == (128, 3, 4)
    np.testing.assert_allclose(f, np.fft.fftfreq(128))
    fs, ps = welch_psd(x, 128, shifted=True)
    assert np.all(np.diff(fs) > 0) and fs[0] == -0.5
    np.testing.assert_allclose(ps, np.fft.fftshift(p, axes=0))


def test_white_noise_sum_is_variance_and_floor_is_var_over_s():
    rng = np.random.default_rng(1)
    s2 = 7.0
    x = np.sqrt(s2 / 2) * (rng.standard_normal((8192, 40)) + 1j * rng.standard_normal((8192, 40)))
    _, p = welch_psd(x, 256)
    np.testing.assert_allclose(p.sum(axis=0).mean(), s2, rtol=0.02)
    np.testing.assert_allclose(np.median(p), s2 / 256, rtol=0.05)


def test_complex_exponential_lands_at_its_signed_frequency():
    t = np.arange(4096)
    f0 = -6 * 0.25 / 36  # the paper's mode (6, 0) at v = (0.25, 0)
    amp = 3.0
    x = amp * np.exp(2j * np.pi * f0 * t)
    f, p = welch_psd(x[:, None], 256, remove_mean=False)
    assert abs(f[np.argmax(p[:, 0])] - f0) <= 0.5 / 256
    np.testing.assert_allclose(p.sum(), amp**2, rtol=1e-6)
    # the mirror frequency holds nothing: the sign carries the direction
    i_mirror = np.argmin(np.abs(f + f0))
    assert p[i_mirror, 0] < 1e-8 * p.max()


def test_mean_removal_removes_a_constant():
    x = 5.0 + np.random.default_rng(2).standard_normal((2048, 2))
    _, p_keep = welch_psd(x, 256, remove_mean=False)
    _, p_rm = welch_psd(x, 256)
    assert p_keep[0].min() > 100 * p_rm[0].max()


def test_ar1_welch_expectation_matches_the_line_kernel():
    rng = np.random.default_rng(3)
    s, t, m = 128, 4096, 200
    a = 0.97 * np.exp(2j * np.pi * 0.1)
    w = (rng.standard_normal((t, m)) + 1j * rng.standard_normal((t, m))) / np.sqrt(2)
    x = np.empty_like(w)
    x[0] = w[0] / np.sqrt(1 - 0.97**2)
    for i in range(1, t):
        x[i] = a * x[i - 1] + w[i]
    f, p = welch_psd(x, s)
    var = 1.0 / (1.0 - 0.97**2)
    expected = var * window_line_kernel(0.97, (f - 0.1) * s, s)
    np.testing.assert_allclose(p.mean(axis=1), expected, rtol=0.08, atol=0.01 * expected.max())


def test_line_kernel_sums_to_one_and_narrows_with_alpha():
    s = 256
    off = np.arange(-s // 2, s // 2)
    for a in (0.95, 0.999):
        np.testing.assert_allclose(window_line_kernel(a, off, s).sum(), 1.0, rtol=1e-10)
    assert window_line_kernel(0.9998, 0.0, s) > window_line_kernel(0.95, 0.0, s)


@pytest.mark.parametrize(
    "x, s, match",
    [
        (np.zeros((100, 3)), 256, "too few frames"),
        (np.where(np.arange(600)[:, None] == 10, np.nan, 0.0) * np.ones((1, 2)), 256, "NaN"),
        (np.float64(1.0), 256, "time axis"),
        (np.zeros((600, 2)), 255, "even integer"),
    ],
)
def test_bad_input(x, s, match):
    with pytest.raises(PsdError, match=match):
        welch_psd(x, s)


def test_segment_validity_flags_the_segments_without_a_missing_frame():
    from pfc_core.psd import segment_validity, usable_segments

    valid = np.ones(1024, dtype=bool)
    assert segment_validity(valid, 256).all() and usable_segments(valid, 256) == n_segments(1024, 256) == 7
    valid[300] = False  # inside segments starting at 128 and 256 (each 256 long)
    np.testing.assert_array_equal(segment_validity(valid, 256), [1, 0, 0, 1, 1, 1, 1])
    valid[:] = True
    valid[383:385] = False  # frames 383, 384: segments from 128, 256 and 384
    np.testing.assert_array_equal(segment_validity(valid, 256), [1, 0, 0, 0, 1, 1, 1])


def test_missing_frames_are_left_out_exactly():
    """With a validity mask the PSD is the average of the whole-valid segments' periodograms, whatever
    the missing frames hold, and the mean removed is the valid frames' mean."""
    from pfc_core.psd import blackman_window

    rng = np.random.default_rng(5)
    s, t = 64, 640
    x = rng.standard_normal((t, 3)) + 1j * rng.standard_normal((t, 3)) + 2.0
    valid = np.ones(t, dtype=bool)
    valid[100:140] = False
    valid[500] = False
    garbage = x.copy()
    garbage[~valid] = 1e6  # finite nonsense where nothing was received
    _, p = welch_psd(garbage, s, valid=valid)
    w = blackman_window(s)
    mean = x[valid].mean(axis=0)
    starts = [i * s // 2 for i in range(n_segments(t, s)) if valid[i * s // 2: i * s // 2 + s].all()]
    assert 0 < len(starts) < n_segments(t, s)
    expected = sum(np.abs(np.fft.fft(w[:, None] * (x[a: a + s] - mean), axis=0)) ** 2 for a in starts)
    expected /= len(starts) * s * np.sum(w**2)
    np.testing.assert_allclose(p, expected, rtol=1e-9)
    # an all-valid mask is the plain estimate
    np.testing.assert_allclose(welch_psd(x, s, valid=np.ones(t, bool))[1], welch_psd(x, s)[1], rtol=1e-12)


def test_a_mask_that_leaves_no_segment_is_a_clear_error():
    x = np.zeros((256, 2))
    valid = np.ones(256, dtype=bool)
    valid[::50] = False
    with pytest.raises(PsdError, match="no 64 consecutive valid frames"):
        welch_psd(x, 64, valid=valid)
    with pytest.raises(PsdError, match="one flag per frame"):
        welch_psd(x, 64, valid=np.ones(10, bool))
