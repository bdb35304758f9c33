"""Geometric Shack–Hartmann: tilt, Fried geometry, slope fields, noise."""

import numpy as np
import pytest

from bench_sim.wfs import ShackHartmann, WfsError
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


def test_bad_input():
    with pytest.raises(WfsError, match="aperture"):
        ShackHartmann(8, 2, np.ones((8, 8)))
    with pytest.raises(WfsError, match="no illuminated"):
        ShackHartmann(8, 2, np.zeros((8, 8), bool))
    with pytest.raises(WfsError, match="slope_noise_rms"):
        ShackHartmann(8, 2, slope_noise_rms=-1)
    with pytest.raises(WfsError, match="fine phase"):
        ShackHartmann(8, 2).slopes(np.zeros((16, 16)))
