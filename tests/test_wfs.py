"""Geometric Shack–Hartmann: tilt, Fried geometry, slope fields, noise."""

import numpy as np
import pytest

from bench_sim.wfs import NoisePool, ShackHartmann, WfsError
from pfc_core.aperture import pupil_mask


def _fine_coords(n, os_):
    pos = np.arange(n * os_ + 1) / os_
    return np.meshgrid(pos, pos, indexing="ij")  # y, x in subapertures


@pytest.mark.parametrize("os_", [2, 3, 4])
def test_tilt_gives_slope_in_nm_per_subap(os_):
    n = 8
    wfs = ShackHartmann(n, os_)
    y, x = _fine_coords(n, os_)
    sx, sy = wfs.slopes(30.0 * x - 12.5 * y + 7.0)
    np.testing.assert_allclose(sx, 30.0, atol=1e-10)
    np.testing.assert_allclose(sy, -12.5, atol=1e-10)


@pytest.mark.parametrize("os_", [2, 4, 5])
def test_bilinear_corner_phase_gives_fried_slopes(os_):
    """SH of a phase bilinear between the corners is the Fried model of the corner values."""
    n = 10
    rng = np.random.default_rng(0)
    corners = rng.standard_normal((n + 1, n + 1)) * 50
    # Bilinear interpolation of the corner values onto the fine grid.
    u = np.zeros((n * os_ + 1, n + 1))
    for r in range(n * os_ + 1):
        j, f = divmod(r, os_)
        u[r, j] += 1 - f / os_
        if f:
            u[r, j + 1] += f / os_
    fine = u @ corners @ u.T
    sx, sy = ShackHartmann(n, os_).slopes(fine)
    c = corners
    fx = 0.5 * ((c[:-1, 1:] - c[:-1, :-1]) + (c[1:, 1:] - c[1:, :-1]))
    fy = 0.5 * ((c[1:, :-1] - c[:-1, :-1]) + (c[1:, 1:] - c[:-1, 1:]))
    np.testing.assert_allclose(sx, fx, atol=1e-9)
    np.testing.assert_allclose(sy, fy, atol=1e-9)


def test_slope_is_the_mean_gradient_over_the_subaperture():
    """A bump vanishing on a subaperture's edges averages to no slope; a ramp inside one does not."""
    n, o = 6, 4
    wfs = ShackHartmann(n, o)
    y, x = _fine_coords(n, o)
    bump = np.exp(-((x - 2.5) ** 2 + (y - 3.5) ** 2) / 0.01) * 100
    sx, sy = wfs.slopes(bump)
    assert np.abs(sx).max() < 1e-6 and np.abs(sy).max() < 1e-6
    # Phase rising by 40 nm across x in [2, 3] only (flat elsewhere): subaps of column 2 see 40 nm.
    ramp = 40.0 * np.clip(x - 2.0, 0.0, 1.0)
    sx, sy = wfs.slopes(ramp)
    np.testing.assert_allclose(sx[:, 2], 40.0)
    assert np.abs(np.delete(sx, 2, axis=1)).max() < 1e-12 and np.abs(sy).max() < 1e-12


@pytest.mark.parametrize("periodic", [False, True])
def test_slope_field_matches_window_slopes(periodic):
    n, o = 5, 3
    wfs = ShackHartmann(n, o)
    rng = np.random.default_rng(1)
    plate = rng.standard_normal((40, 44))
    fx, fy = wfs.slope_field(plate, periodic)
    m = wfs.fine_size
    for (a, b) in [(0, 0), (7, 3), (11, 20)]:
        sx, sy = wfs.slopes(plate[a : a + m, b : b + m])
        np.testing.assert_allclose(fx[a : a + n * o : o, b : b + n * o : o], sx, atol=1e-12)
        np.testing.assert_allclose(fy[a : a + n * o : o, b : b + n * o : o], sy, atol=1e-12)
    if periodic:
        # Wrapped corner: the field at the last sample uses the plate's start.
        assert fx.shape == plate.shape
        big = np.tile(plate, (2, 2))
        sx, _ = wfs.slopes(big[38 : 38 + m, 40 : 40 + m])
        wrapped = np.roll(np.roll(fx, -38, axis=0), -40, axis=1)
        np.testing.assert_allclose(wrapped[: n * o : o, : n * o : o], sx, atol=1e-12)


def test_outside_aperture_is_zero_and_noise_has_the_set_rms():
    n = 24
    ap = pupil_mask(n, 20, "circular")
    wfs = ShackHartmann(n, 2, ap, slope_noise_rms=3.0)
    y, x = _fine_coords(n, 2)
    sx, sy = wfs.slopes(5.0 * x)
    assert np.all(sx[~ap] == 0) and np.allclose(sx[ap], 5.0)
    rng = np.random.default_rng(2)
    noise = np.stack([np.stack(wfs.noise(rng)) for _ in range(200)])
    assert np.all(noise[..., ~ap] == 0)
    assert noise[..., ap].std() == pytest.approx(3.0, rel=0.02)


def test_separable_factors_give_the_slopes_of_a_product_surface():
    n, os_ = 10, 3
    wfs = ShackHartmann(n, os_)
    rng = np.random.default_rng(4)
    prof = rng.standard_normal((3, n * os_ + 1))
    mean, diff = wfs.separable_factors(prof)
    for a in range(3):
        for b in range(3):
            sx, sy = wfs.slopes(np.outer(prof[a], prof[b]), masked=False)
            np.testing.assert_allclose(sx, np.outer(mean[a], diff[b]), atol=1e-12)
            np.testing.assert_allclose(sy, np.outer(diff[a], mean[b]), atol=1e-12)


def _pool_frames(pool, frames):
    out = np.full((len(frames), 2, pool.n, pool.n), np.nan)
    for i, f in enumerate(frames):
        pool.write(f, out[i])
    return out


@pytest.mark.parametrize("diameter", [20, 24])
def test_noise_pool_is_white_with_the_set_rms_and_zero_off_the_aperture(diameter):
    n = 24
    ap = pupil_mask(n, diameter, "circular" if diameter < n else "square")
    pool = NoisePool(ap, 3.0, seed=5, pool_frames=64)   # small pool: most frames overlap others
    v = _pool_frames(pool, range(3000))
    assert np.all(v[..., ~ap] == 0)
    on = v[..., ap]                                     # (frames, 2, subapertures)
    for axis in range(2):
        assert on[:, axis].std() == pytest.approx(3.0, rel=0.01)
    assert abs(on.mean()) < 4 * 3.0 / np.sqrt(on.size)
    # Uncorrelated in time (each subaperture, lags 1-5; and the mean slope, which sees every
    # overlap of two frames' runs), between axes and between neighbours.
    z = on / 3.0
    bound = 4 / np.sqrt(z[:, 0].size)
    for lag in range(1, 6):
        assert abs(np.mean(z[lag:] * z[:-lag])) < bound
    tilt = z.mean(axis=2)                               # (frames, 2), unit variance after scaling
    tilt /= tilt.std(axis=0)
    for lag in range(1, 6):
        assert abs(np.mean(tilt[lag:] * tilt[:-lag])) < 4 / np.sqrt(len(tilt))
    # Within a frame the products repeat with the pool's values: the pool's size sets the bound.
    within = 4 / np.sqrt(pool.pool.size)
    assert abs(np.mean(z[:, 0] * z[:, 1])) < within
    assert abs(np.mean(v[:, 0, :, 1:] * v[:, 0, :, :-1])) / 9.0 < within


def test_noise_pool_is_a_function_of_seed_and_frame():
    ap = np.ones((8, 8), bool)
    a, b = NoisePool(ap, 1.0, seed=[2, 7]), NoisePool(ap, 1.0, seed=[2, 7])
    other = NoisePool(ap, 1.0, seed=[3, 7])
    forward = _pool_frames(a, range(20))
    backward = _pool_frames(b, range(19, -1, -1))[::-1]
    np.testing.assert_array_equal(forward, backward)       # any call order, same noise per frame
    np.testing.assert_array_equal(forward[4], np.stack(a.frame(4)))
    assert not np.array_equal(forward[0], forward[1])
    assert not np.array_equal(forward[0], _pool_frames(other, [0])[0])
    np.testing.assert_array_equal(_pool_frames(NoisePool(ap, 0.0, seed=1), [3]), 0.0)
    with pytest.raises(WfsError, match="C-contiguous"):
        a.write(0, np.zeros((2, 8, 16))[:, :, ::2])


def test_bad_input():
    with pytest.raises(WfsError, match="aperture"):
        ShackHartmann(8, 2, np.ones((8, 8)))
    with pytest.raises(WfsError, match="no illuminated"):
        ShackHartmann(8, 2, np.zeros((8, 8), bool))
    with pytest.raises(WfsError, match="slope_noise_rms"):
        ShackHartmann(8, 2, slope_noise_rms=-1)
    with pytest.raises(WfsError, match="fine phase"):
        ShackHartmann(8, 2).slopes(np.zeros((16, 16)))
