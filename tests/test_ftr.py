"""Fourier transform reconstructor and apertures: exactness, scale, transfer, noise, slope management."""

from __future__ import annotations

import numpy as np
import pytest

import helpers
from pfc_core.aperture import ApertureError, fried_phase_points, masked_rms, pupil_mask, touches_edge
from pfc_core.fourier import FourierGrid, to_modes
from pfc_core.ftr import FourierReconstructor, FTRInputError, forward_slopes, slope_filters


def _waffle(n):
    y, x = np.mgrid[0:n, 0:n]
    return (-1.0) ** (x + y)


def _random_phase(n, seed):
    p = np.random.default_rng(seed).standard_normal((n, n))
    return p - p.mean()


def _smooth_phase(n, seed, kmax=4):
    """Low-order periodic phase (band-limited), built in space."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:n, 0:n].astype(float)
    p = np.zeros((n, n))
    for k in range(0, kmax + 1):
        for l in range(-kmax, kmax + 1):
            if (k, l) == (0, 0):
                continue
            p += rng.standard_normal() * np.cos(2 * np.pi * (k * x + l * y) / n + rng.uniform(0, 2 * np.pi))
    return p


def _kolmogorov_screen(m, rng):
    """Periodic Kolmogorov phase on an m x m grid (PSD ~ f^-11/3, no piston), arbitrary units."""
    return helpers.von_karman_screen(m, rng)


# --------------------------------------------------------------------------- apertures
def test_pupil_mask_square_fills_and_circle_geometry():
    assert pupil_mask(36, 36, "square").all()
    sq = pupil_mask(48, 40, "square")
    assert sq.sum() == 40 * 40 and not touches_edge(sq)
    assert sq[4:44, 4:44].all()
    c = pupil_mask(48, 40)
    assert c[24].sum() == 40 and c[:, 24].sum() == 40
    assert c.sum() == pytest.approx(np.pi * 20**2, rel=0.02)
    np.testing.assert_array_equal(c, c[::-1])
    np.testing.assert_array_equal(c, c[:, ::-1])
    np.testing.assert_array_equal(c, c.T)
    assert not touches_edge(c)
    ob = pupil_mask(48, 40, obstruction=0.3)
    assert not ob[24, 24] and ob[24, 5]
    assert ob.sum() == pytest.approx(np.pi * (20**2 - 6**2), rel=0.04)


def test_pupil_mask_rejects_bad_input():
    with pytest.raises(ApertureError, match="larger than the grid"):
        pupil_mask(36, 40)
    with pytest.raises(ApertureError, match="shape"):
        pupil_mask(36, 30, "hexagonal")
    with pytest.raises(ApertureError, match="obstruction"):
        pupil_mask(36, 30, obstruction=1.0)
    with pytest.raises(ApertureError, match="positive"):
        pupil_mask(36, 0)


def test_fried_phase_points_are_subap_corners():
    ap = np.zeros((8, 8), bool)
    ap[3, 4] = True
    pts = fried_phase_points(ap)
    assert set(zip(*np.nonzero(pts))) == {(3, 4), (3, 5), (4, 4), (4, 5)}


def test_masked_rms_stack_and_piston():
    rng = np.random.default_rng(0)
    ap = pupil_mask(16, 12)
    a = rng.standard_normal((3, 16, 16)) + 5.0
    got = masked_rms(a, ap)
    for i in range(3):
        v = a[i][ap]
        assert got[i] == pytest.approx(np.std(v))
    assert masked_rms(a[0], ap, remove_piston=False) == pytest.approx(np.sqrt(np.mean(a[0][ap] ** 2)))
    with pytest.raises(ApertureError):
        masked_rms(a, ap.astype(int))
    with pytest.raises(ApertureError):
        masked_rms(a[:, :8], ap)


# --------------------------------------------------------------------------- filters and forward models
@pytest.mark.parametrize("geometry", ["hudgin", "fried"])
def test_filters_match_independent_spatial_forward_model(geometry):
    n = 12
    grid = FourierGrid(n)
    p = _random_phase(n, 1)
    sx, sy = forward_slopes(p, geometry)
    gx, gy = slope_filters(grid, geometry)
    np.testing.assert_allclose(to_modes(sx), gx * to_modes(p), atol=1e-10)
    np.testing.assert_allclose(to_modes(sy), gy * to_modes(p), atol=1e-10)


def test_fried_forward_model_by_hand():
    n = 6
    p = _random_phase(n, 2)
    sx, sy = forward_slopes(p, "fried")
    y, x = 2, n - 1  # wraps around in x
    assert sx[y, x] == pytest.approx(0.5 * ((p[y, 0] - p[y, x]) + (p[y + 1, 0] - p[y + 1, x])))
    assert sy[y, x] == pytest.approx(0.5 * ((p[y + 1, x] - p[y, x]) + (p[y + 1, 0] - p[y, 0])))


def test_modhud_filter_zeroed_on_nyquist_lines_and_forward_is_real():
    n = 16
    grid = FourierGrid(n)
    gx, gy = slope_filters(grid, "mod-hud")
    assert np.all(gx[grid.l == -n // 2] == 0)
    assert np.all(gy[grid.k == n // 2] == 0)
    sx, sy = forward_slopes(_random_phase(n, 3), "mod-hud")
    assert sx.dtype == float and sx.shape == (n, n)
    # irfft2 of a Hermitian-consistent product: transforming back reproduces it exactly
    np.testing.assert_allclose(to_modes(sx), gx * to_modes(_random_phase(n, 3)), atol=1e-10)


# --------------------------------------------------------------------------- exact recovery and scale
@pytest.mark.parametrize("n", [16, 36])
@pytest.mark.parametrize("geometry", ["hudgin", "fried", "mod-hud"])
def test_exact_recovery_own_geometry(geometry, n):
    p = _random_phase(n, 10 + n)
    r = FourierReconstructor(n, geometry)
    sx, sy = r.slopes(p)
    est = r.reconstruct(sx, sy)
    target = p.copy()
    if geometry != "hudgin":
        w = _waffle(n)
        target -= np.mean(target * w) * w  # waffle is invisible to Fried-type filters
    np.testing.assert_allclose(est, target, atol=1e-10)
    assert abs(est.mean()) < 1e-12
    modes = r.reconstruct_modes(sx, sy)
    assert modes.shape == (n, n // 2 + 1)
    assert np.all(modes[~r.controlled] == 0)
    expected_unseen = 1 if geometry == "hudgin" else 2
    assert (~r.controlled).sum() == expected_unseen


@pytest.mark.parametrize("geometry,true_geometry", [("hudgin", "hudgin"), ("fried", "fried"), ("mod-hud", "fried")])
def test_regression_slope_against_independent_forward_model(geometry, true_geometry):
    # A global factor (e.g. 2) would be invisible to reconstruct(invert(phi)) round trips.
    n = 36
    p = _smooth_phase(n, 4)
    sx, sy = forward_slopes(p, true_geometry)  # spatial-domain model, no FFT
    est = FourierReconstructor(n, geometry).reconstruct(sx, sy)
    slope = np.sum(est * p) / np.sum(p * p)
    assert slope == pytest.approx(1.0, abs=0.02)
    # Units, written out by hand: a 3 nm cosine along x (then along y) has the same
    # difference slopes for Hudgin and Fried, and mod-hud passes l = 0 / k = 0 with gain 1.
    y, x = np.mgrid[0:n, 0:n]
    wave = 3.0 * np.cos(2 * np.pi * 5 * x / n)
    diff = 3.0 * (np.cos(2 * np.pi * 5 * (x + 1) / n) - np.cos(2 * np.pi * 5 * x / n))
    r = FourierReconstructor(n, geometry)
    np.testing.assert_allclose(r.reconstruct(diff, np.zeros((n, n))), wave, atol=1e-10)
    np.testing.assert_allclose(r.reconstruct(np.zeros((n, n)), diff.T), wave.T, atol=1e-10)


def test_reconstruct_modes_fast_path_consistent():
    n = 36
    r = FourierReconstructor(n, "mod-hud")
    sx, sy = r.slopes(_random_phase(n, 5))
    m1 = r.reconstruct_modes(sx, sy)
    m1_copy = m1.copy()
    m2 = r.reconstruct_modes(2 * sx, 2 * sy, check=False)
    np.testing.assert_array_equal(m1, m1_copy)  # a new array each call, not an aliased buffer
    np.testing.assert_allclose(m2, 2 * m1_copy, atol=1e-10)
    np.testing.assert_allclose(to_modes(r.reconstruct(sx, sy)), m1_copy, atol=1e-9)


# --------------------------------------------------------------------------- transfer
def test_modhud_on_fried_transfer_real_in_unit_interval():
    n = 36
    r = FourierReconstructor(n, "mod-hud")
    g = r.grid
    t = r.transfer("fried")
    assert np.abs(t.imag).max() < 1e-12
    assert t.real.min() >= -1e-12 and t.real.max() <= 1 + 1e-12
    assert g.mode(t, 1, 0).real > 0.99 and g.mode(t, 0, 1).real > 0.99 and g.mode(t, 1, 1).real > 0.99
    assert t[g.waffle_mask][0] == 0
    assert g.mode(t, n // 2, -n // 2 + 1).real < 0.1  # falls towards waffle
    # closed form away from the zeroed Nyquist lines
    a, b = g.theta_x, g.theta_y
    sa, sb = np.sin(a / 2) ** 2, np.sin(b / 2) ** 2
    inner = ~g.nyquist_mask & r.controlled
    closed = (sa * np.cos(b / 2) + sb * np.cos(a / 2)) / np.where(r.controlled, sa + sb, 1.0)
    np.testing.assert_allclose(t.real[inner], closed[inner], atol=1e-12)
    # and it predicts what reconstruct does with true Fried slopes
    p = _random_phase(n, 6)
    np.testing.assert_allclose(r.reconstruct_modes(*forward_slopes(p, "fried")), t * to_modes(p), atol=1e-9)


@pytest.mark.parametrize("geometry", ["hudgin", "fried", "mod-hud"])
def test_own_transfer_is_one_on_controlled_modes(geometry):
    r = FourierReconstructor(16, geometry)
    t = r.transfer(geometry)
    np.testing.assert_allclose(t[r.controlled], 1.0, atol=1e-12)
    assert np.all(t[~r.controlled] == 0)


# --------------------------------------------------------------------------- noise
@pytest.mark.parametrize("geometry", ["hudgin", "fried", "mod-hud"])
def test_noise_variance_per_mode_monte_carlo(geometry):
    n, trials, sigma = 16, 4000, 2.5
    r = FourierReconstructor(n, geometry)
    rng = np.random.default_rng(11)
    sx = sigma * rng.standard_normal((trials, n, n))
    sy = sigma * rng.standard_normal((trials, n, n))
    modes = to_modes(r.reconstruct(sx, sy))
    measured = np.mean(np.abs(modes) ** 2, axis=0)
    model = r.noise_variance_per_mode(sigma)
    assert np.all(model[~r.controlled] == 0) and np.all(measured[~r.controlled] < 1e-18)
    ratio = measured[r.controlled] / model[r.controlled]
    assert np.median(np.abs(ratio - 1)) < 0.03
    assert np.abs(ratio - 1).max() < 0.12  # ~5 sigma for 4000 draws (self-conjugate modes are real)
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.01)
    # per-point variance over the grid
    per_point = np.mean(r.reconstruct(sx[:500], sy[:500]) ** 2)
    assert np.sqrt(per_point) == pytest.approx(r.phase_noise_rms(sigma), rel=0.02)


@pytest.mark.parametrize("n", [36, 48, 64])
def test_per_point_noise_closed_forms(n):
    for geometry in ("mod-hud", "hudgin"):
        var = FourierReconstructor(n, geometry).phase_noise_rms(1.0) ** 2
        assert var == pytest.approx(np.log(n) / (2 * np.pi) + 0.05, rel=0.02)
    var_f = FourierReconstructor(n, "fried").phase_noise_rms(1.0) ** 2
    assert var_f == pytest.approx(np.log(n) / np.pi - 0.02, rel=0.02)


def test_slope_noise_for_phase_rms_is_the_inverse():
    r = FourierReconstructor(36, "mod-hud")
    s = r.slope_noise_for_phase_rms(10.0)
    assert r.phase_noise_rms(s) == pytest.approx(10.0, rel=1e-12)
    assert s == pytest.approx(10.0 / np.sqrt(np.log(36) / (2 * np.pi) + 0.05), rel=0.02)
    with pytest.raises(FTRInputError):
        r.phase_noise_rms(-1.0)
    with pytest.raises(FTRInputError):
        r.slope_noise_for_phase_rms(float("nan"))


# --------------------------------------------------------------------------- finite aperture
def test_slope_management_closes_line_integrals_and_ignores_outside():
    n = 24
    ap = pupil_mask(n, 18, obstruction=0.25)
    r = FourierReconstructor(n, "mod-hud", aperture=ap)
    assert r.slope_management
    rng = np.random.default_rng(1)
    sx, sy = rng.standard_normal((2, n, n))
    px, py, _ = r.prepare_slopes(sx, sy)
    np.testing.assert_allclose(px.sum(axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(py.sum(axis=0), 0, atol=1e-12)
    np.testing.assert_array_equal(px[ap], sx[ap])
    # only the two edge entries per line are set outside the aperture
    assert np.count_nonzero(px[~ap]) == 2 * ap.any(axis=1).sum()
    # values outside the aperture (even NaN) do not matter
    sx_nan = np.where(ap, sx, np.nan)
    sy_nan = np.where(ap, sy, np.inf)
    np.testing.assert_allclose(r.reconstruct(sx_nan, sy_nan), r.reconstruct(sx, sy), atol=1e-12)
    # the single-frame fast path equals the vectorised path on stacks
    stack = r.reconstruct(np.stack([sx, 2 * sx]), np.stack([sy, 2 * sy]))
    np.testing.assert_allclose(stack[0], r.reconstruct(sx, sy), atol=1e-12)
    np.testing.assert_allclose(stack[1], 2 * r.reconstruct(sx, sy), atol=1e-12)


def _aperture_errors(n=48, diameter=40, seeds=range(8), **kwargs):
    ap = pupil_mask(n, diameter)
    pts = fried_phase_points(ap)
    r = FourierReconstructor(n, "mod-hud", aperture=ap, **kwargs)
    errs = []
    for seed in seeds:
        big = _kolmogorov_screen(2 * n, np.random.default_rng(seed))  # not periodic on the N grid
        sx, sy = forward_slopes(big, "fried")
        phase, sx, sy = big[:n, :n], sx[:n, :n], sy[:n, :n]
        est = r.reconstruct(sx, sy)
        errs.append(masked_rms(est - phase, pts) / masked_rms(phase, pts))
    return float(np.mean(errs))


def test_slope_management_lowers_on_aperture_error_on_kolmogorov_phase():
    unmanaged = _aperture_errors(slope_management=False)
    managed = _aperture_errors()
    managed_tt = _aperture_errors(tip_tilt=True)
    # measured (8 screens 96x96, N=48, 40-across circular): 0.55 -> 0.22 -> 0.14
    assert unmanaged > 0.35
    assert managed < 0.25 and managed < 0.5 * unmanaged
    assert managed_tt < managed


def test_tip_tilt_management_recovers_a_plane_on_the_aperture():
    n = 32
    ap = pupil_mask(n, 26)
    r = FourierReconstructor(n, "fried", aperture=ap, tip_tilt=True)
    y, x = np.mgrid[0:n, 0:n].astype(float)
    plane = 0.7 * x - 0.3 * y
    sx, sy = forward_slopes(plane, "fried")  # wraps at the grid edge, outside the aperture
    est = r.reconstruct(sx, sy)
    assert masked_rms(est - plane, fried_phase_points(ap)) < 1e-10
    assert r.last_tip_tilt == pytest.approx((0.7, -0.3))


def test_full_square_aperture_means_no_management():
    n = 36
    r = FourierReconstructor(n, "mod-hud", aperture=pupil_mask(n, 36, "square"))
    assert not r.slope_management and r.aperture is None
    p = _random_phase(n, 8)
    sx, sy = r.slopes(p)
    np.testing.assert_allclose(r.reconstruct(sx, sy), FourierReconstructor(n).reconstruct(sx, sy))


# --------------------------------------------------------------------------- invalid input
def test_invalid_inputs_raise_clear_errors():
    n = 16
    r = FourierReconstructor(n)
    good = np.zeros((n, n))
    with pytest.raises(FTRInputError, match=r"sx must have shape \(16, 16\)"):
        r.reconstruct_modes(np.zeros((n, n + 1)), good)
    with pytest.raises(FTRInputError, match="sy must have shape"):
        r.reconstruct_modes(good, np.zeros((2, n, n)))
    bad = good.copy()
    bad[3, 4] = np.nan
    with pytest.raises(FTRInputError, match="sy contains 1 NaN"):
        r.reconstruct(good, bad)
    bad[3, 4] = np.inf
    with pytest.raises(FTRInputError, match="sx contains 1 NaN/inf"):
        r.reconstruct_modes(bad, good)
    with pytest.raises(FTRInputError, match="real numeric"):
        r.reconstruct(good + 0j, good)
    with pytest.raises(FTRInputError, match="differ"):
        r.reconstruct(np.zeros((2, n, n)), np.zeros((3, n, n)))
    with pytest.raises(FTRInputError, match="phase must have shape"):
        r.slopes(np.zeros((n, 3)))
    with pytest.raises(FTRInputError, match="geometry"):
        FourierReconstructor(n, "shack")
    with pytest.raises(FTRInputError, match="even"):
        FourierReconstructor(15)
    with pytest.raises(FTRInputError, match="boolean"):
        FourierReconstructor(n, aperture=np.ones((n, n)))
    with pytest.raises(FTRInputError, match="shape"):
        FourierReconstructor(n, aperture=np.ones((n, n - 2), bool))
    with pytest.raises(FTRInputError, match="empty"):
        FourierReconstructor(n, aperture=np.zeros((n, n), bool))
    with pytest.raises(FTRInputError, match="touches the grid edge"):
        FourierReconstructor(n, aperture=pupil_mask(n, 16))  # circle touching all four edges
    with pytest.raises(FTRInputError, match="touches the grid edge"):
        FourierReconstructor(n, aperture=pupil_mask(n, 16, "square"), slope_management=True)
    with pytest.raises(FTRInputError, match="needs an aperture"):
        FourierReconstructor(n, slope_management=True)
    with pytest.raises(FTRInputError, match="true_geometry|geometry"):
        r.transfer("pyramid")
    # an edge-touching aperture is allowed without management
    r2 = FourierReconstructor(n, aperture=pupil_mask(n, 16), slope_management=False)
    assert r2.reconstruct(good, good).shape == (n, n)
    assert issubclass(FTRInputError, ValueError)
