"""Per-mode layer model, DARE and PFC design (docs/METHOD.md §2 checks)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from pfc_core import transfer
from pfc_core.controllers import PredictiveController
from pfc_core.fourier import FourierGrid, from_modes
from pfc_core.kalman import (
    ModalModel,
    ModelError,
    WindLayer,
    design_dc_lqg,
    design_pfc,
    frozen_flow_model,
    solve_mode_dare,
)
from pfc_core.priors import PriorError, von_karman_mode_variance, white_noise_mode_variance


def _single_layer_model(n, alpha, drive, noise, gain=1.0):
    grid = FourierGrid(n)
    half = grid.half_shape
    # Interior entries (0 < k < N/2, l not Nyquist) have no stored partner: any complex alpha is
    # Hermitian-consistent there; elsewhere use |alpha| (real).
    interior = (grid.k > 0) & (grid.k < n // 2) & ~grid.nyquist_mask
    alphas = np.where(interior, alpha, np.abs(alpha))[None].astype(complex)
    return ModalModel(
        n=n,
        alphas=alphas,
        driving_variance=np.full((1, *half), drive),
        noise_variance=np.full(half, noise),
        measurement_gain=np.full(half, gain),
        controlled=~grid.piston_mask,
    )


def _scipy_gains(alpha, drive, noise, g):
    """Independent per-mode Kalman gain (column of the phi state) from scipy's DARE."""
    L = alpha.shape[0]
    A = np.zeros((L + 1, L + 1), dtype=complex)
    A[np.arange(L), np.arange(L)] = alpha
    A[L, :L] = 1.0
    W = np.diag(np.r_[drive, 0.0]).astype(complex)
    C = np.zeros((1, L + 1))
    C[0, L] = g
    P = solve_discrete_are(A.conj().T, C.conj().T, W, np.array([[noise]]))
    q = (C @ P @ C.conj().T).real[0, 0] + noise
    kf = (P @ C.conj().T)[:, 0] / q  # full filter gain, including the phi state
    return A, C, P, kf, q


# --------------------------------------------------------------------------- priors
def test_von_karman_prior_normalisation_and_shape():
    n, L0 = 36, 60.0
    grid = FourierGrid(n)
    var = von_karman_mode_variance(n, L0, 180.0)
    assert var.shape == grid.half_shape
    assert var[0, 0] == 0.0
    assert grid.rms_from_modes(np.sqrt(var)) == pytest.approx(180.0, rel=1e-12)
    # Spectral shape: ratio of two modes follows (f^2 + 1/L0^2)^(-11/6).
    f1, f2 = 1 / n, np.hypot(6, 3) / n
    expected = ((f2**2 + L0**-2) / (f1**2 + L0**-2)) ** (-11 / 6)
    assert grid.mode(var, 6, 3) / grid.mode(var, 1, 0) == pytest.approx(expected, rel=1e-12)
    # Isotropy and Hermitian consistency.
    assert grid.mode(var, 3, -5) == pytest.approx(grid.mode(var, 5, 3))
    assert grid.mode(var, 0, -4) == pytest.approx(grid.mode(var, 0, 4))


def test_von_karman_prior_matches_random_screens():
    """Real screens coloured by the prior (white real noise filtered by sqrt(var)) have the requested RMS."""
    n = 16
    var = von_karman_mode_variance(n, 30.0, 50.0)
    rng = np.random.default_rng(0)
    white = rng.standard_normal((2000, n, n))
    # rfft2 of unit white noise has E|X|^2 = N^2 in every mode and the right Hermitian structure.
    screens = from_modes(np.sqrt(var) * np.fft.rfft2(white) / n, n)
    assert np.sqrt(np.mean(screens**2)) == pytest.approx(50.0, rel=0.02)


def test_priors_reject_bad_input():
    with pytest.raises(PriorError, match="outer_scale"):
        von_karman_mode_variance(16, -1.0, 10.0)
    with pytest.raises(PriorError, match="total_rms"):
        von_karman_mode_variance(16, 10.0, np.nan)
    with pytest.raises(PriorError, match="phase_noise"):
        white_noise_mode_variance(16, -2.0)
    assert np.all(white_noise_mode_variance(16, 3.0) == 16**2 * 9.0)


# --------------------------------------------------------------------------- the model
def test_frozen_flow_model_variances():
    n = 16
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 40.0, 100.0)
    layers = [WindLayer((0.2, 0.0), 3.0, 0.99), WindLayer((0.0, -0.1), 1.0, 0.995)]
    model = frozen_flow_model(n, V, 5.0, layers, static_fraction=0.2, static_alpha=0.99)
    assert model.n_layers == 3
    np.testing.assert_allclose(model.open_loop_variance, V, rtol=1e-12)
    # Layer shares: 0.2 static, then 0.8 * (3/4, 1/4).
    share = model.driving_variance / (1 - np.abs(model.alphas) ** 2)
    m = ~grid.piston_mask
    np.testing.assert_allclose(share[0][m] / V[m], 0.2)
    np.testing.assert_allclose(share[1][m] / V[m], 0.6)
    np.testing.assert_allclose(share[2][m] / V[m], 0.2)
    assert np.all(model.alphas[0].imag == 0)
    assert not model.controlled[0, 0]
    # No wind layers: the static layer holds everything (DC-only LQG).
    dc = frozen_flow_model(n, V, 5.0, [], static_fraction=0.2)
    np.testing.assert_allclose(dc.open_loop_variance, V, rtol=1e-12)


def test_model_rejects_bad_input():
    n = 8
    grid = FourierGrid(n)
    V = np.ones(grid.half_shape)
    with pytest.raises(ModelError, match="open_loop_variance has shape"):
        frozen_flow_model(n, np.ones((8, 8)), 1.0, [])
    with pytest.raises(ModelError, match="static_alpha"):
        frozen_flow_model(n, V, 1.0, [], static_alpha=1.0)
    with pytest.raises(ModelError, match="alpha"):
        _single_layer_model(n, 1.0, 1.0, 1.0)
    with pytest.raises(ModelError, match="noise_variance must be >= 0"):
        frozen_flow_model(n, V, -1.0, [])
    with pytest.raises(ValueError, match="alpha_magnitude"):
        WindLayer((0.1, 0.0), 1.0, 1.2)
    with pytest.raises(ModelError, match="delay_frames"):
        design_pfc(frozen_flow_model(n, V, 1.0, []), 4)


# --------------------------------------------------------------------------- DARE
def test_random_walk_anchor():
    """L=1, alpha=1, sigma_v=0: K=1, C = 1/(1-z^-2), ETF = 1 - z^-2 (two-frame delay)."""
    model = _single_layer_model(8, 1.0 - 1e-12, 1.0, 0.0)
    sol = solve_mode_dare(model)
    c = model.controlled
    np.testing.assert_allclose(sol.gains[0][c], 1.0, atol=1e-9)
    f = np.linspace(-0.5, 0.5, 100)  # avoids the poles of C at f = 0, +-1/2
    x = np.exp(-2j * np.pi * f)
    num, den = transfer.pfc_poly(np.ones((1, 1)), np.ones((1, 1)), 2)
    np.testing.assert_allclose(transfer.controller_response(num, den, f)[:, 0], 1 / (1 - x**2 + 0j), rtol=1e-12)
    np.testing.assert_allclose(transfer.etf(num, den, 2, f)[:, 0], 1 - x**2, atol=1e-12)


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_noiseless_single_layer_etf(delay):
    """K = alpha and ETF = 1 - alpha^D z^-D; notch depth (1-|alpha|^D)^2 at the layer frequency."""
    n = 8
    alpha = 0.995 * np.exp(2j * np.pi * -0.07)
    model = _single_layer_model(n, alpha, 2.0, 0.0)
    cs = design_pfc(model, delay)
    c = cs.controlled
    np.testing.assert_allclose(cs.gains[0][c], cs.alphas[0][c], rtol=1e-12)
    assert cs.gains[0, 3, 2] == pytest.approx(alpha, rel=1e-12)
    f = np.linspace(-0.5, 0.5, 2001)
    x = np.exp(-2j * np.pi * f)
    etf = PredictiveController(cs).etf(f)[:, 3, 2]
    np.testing.assert_allclose(etf, 1 - alpha**delay * x**delay, atol=1e-10)
    depth = np.abs(PredictiveController(cs).etf(np.array([-0.07]))[0, 3, 2]) ** 2
    assert depth == pytest.approx((1 - 0.995**delay) ** 2, rel=1e-8)
    # D notches at f0 + n/D, and |ETF|^2 peaks at ~4 half-way between (D = 2: f0 +- 1/4).
    p = np.abs(etf) ** 2
    minima = np.flatnonzero((p < np.roll(p, 1)) & (p < np.roll(p, -1)))
    assert len(minima) == delay
    if delay == 2:
        peak = np.abs(PredictiveController(cs).etf(np.array([-0.07 + 0.25]))[0, 3, 2]) ** 2
        assert peak == pytest.approx((1 + 0.995**2) ** 2, rel=1e-9)
        assert peak > 3.9


def test_single_layer_closed_form_matches_scipy():
    n = 8
    rng = np.random.default_rng(1)
    for g, noise in ((1.0, 0.3), (0.6, 2.0), (1.3, 1e-4)):
        alpha = 0.99 * np.exp(1j * rng.uniform(-np.pi, np.pi))
        model = _single_layer_model(n, alpha, 0.7, noise, gain=g)
        sol = solve_mode_dare(model)
        _, _, P, kf, q = _scipy_gains(np.array([alpha]), np.array([0.7]), noise, g)
        assert sol.gains[0, 3, 2] == pytest.approx(kf[0], rel=1e-10)
        assert sol.innovation_variance[3, 2] == pytest.approx(q, rel=1e-10)
        np.testing.assert_allclose(sol.covariance[3, 2], P, rtol=1e-9, atol=1e-12)


def test_multilayer_dare_matches_scipy_and_is_hermitian():
    n = 36
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 60.0, 180.0)
    nv = white_noise_mode_variance(n, 10.0)
    layers = [WindLayer((0.25, 0.0), 1.0), WindLayer((0.05, 0.02), 0.5), WindLayer((-0.125, 0.1), 0.3, 0.9998)]
    g = 1.0 - 0.4 * (grid.k**2 + grid.l**2) / (2 * (n // 2) ** 2)
    model = frozen_flow_model(n, V, nv, layers, static_fraction=0.1, measurement_gain=g)
    sol = solve_mode_dare(model)
    assert sol.residual < 1e-10
    for k, l in ((6, 0), (1, 1), (0, 5), (17, -9), (3, -18), (18, 4)):
        row, col, _ = grid.index(k, l)
        _, _, _, kf, q = _scipy_gains(
            model.alphas[:, row, col], model.driving_variance[:, row, col], nv[row, col], g[row, col]
        )
        np.testing.assert_allclose(sol.gains[:, row, col], kf[:-1], rtol=1e-8, atol=1e-12)
        assert sol.innovation_variance[row, col] == pytest.approx(q, rel=1e-9)
    # Hermitian partners and real Nyquist gains; piston gets no gain.
    assert np.all(sol.gains[:, 0, 0] == 0)
    for k, l in ((0, 7), (18, 5)):
        assert grid.mode(sol.gains, k, -l) == pytest.approx(np.conj(grid.mode(sol.gains, k, l)))
    assert np.all(sol.gains[:, grid.nyquist_mask].imag == 0)


def test_uncontrolled_modes_get_zero_gain():
    n = 16
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 30.0, 100.0)
    controlled = ~grid.waffle_mask
    g = np.ones(grid.half_shape)
    g[3, 4] = 0.0  # a mode the loop cannot see
    cs = design_pfc(frozen_flow_model(n, V, 10.0, [WindLayer((0.2, 0.1), 1.0)], controlled=controlled,
                                      measurement_gain=g), 2)
    assert np.all(cs.gains[:, grid.waffle_mask] == 0)
    assert np.all(cs.gains[:, grid.piston_mask] == 0)
    assert np.all(cs.gains[:, 3, 4] == 0)
    assert np.count_nonzero(cs.gains[1]) > 0.9 * cs.gains[1].size


def test_design_kinds_and_dc_lqg():
    n = 16
    V = von_karman_mode_variance(n, 30.0, 100.0)
    dc = design_dc_lqg(n, V, 50.0, 0.995, 2)
    assert dc.kind == "dc-lqg" and dc.n_layers == 1 and dc.delay_frames == 2
    pfc = design_pfc(frozen_flow_model(n, V, 50.0, [WindLayer((0.2, 0.0), 1.0)]), 3, version=7, source="test")
    assert pfc.kind == "pfc" and pfc.n_layers == 2 and pfc.version == 7 and pfc.source == "test"
    assert pfc.wind_layers == (WindLayer((0.2, 0.0), 1.0),)


def test_dare_speed_target_smoke():
    """Not a timing assertion (shared machine): the 36x36, 1 static + 3 layer design runs and converges."""
    n = 36
    V = von_karman_mode_variance(n, 60.0, 180.0)
    layers = [WindLayer((0.25, 0.0), 1.0), WindLayer((0.05, 0.0), 1.0), WindLayer((0.125, 0.0), 1.0)]
    sol = solve_mode_dare(frozen_flow_model(n, V, white_noise_mode_variance(n, 10.0), layers))
    assert sol.residual < 1e-10


# --------------------------------------------------------------------------- time domain
def _simulate_truth(model, T, rng):
    """Layer states and POL measurements y[t] = g phi[t-1] + v[t] for every mode (independently)."""
    L = model.n_layers
    half = model.alphas.shape[1:]
    cn = lambda *shape: (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)  # noqa: E731
    stat = model.driving_variance / np.maximum(1 - np.abs(model.alphas) ** 2, 1e-300)
    a = np.sqrt(stat) * cn(L, *half)
    y = np.empty((T, *half), dtype=complex)
    for t in range(T):
        y[t] = model.measurement_gain * a.sum(axis=0) + np.sqrt(model.noise_variance) * cn(*half)
        a = model.alphas * a + np.sqrt(model.driving_variance) * cn(L, *half)
    return y


def _explicit_kf_residuals(model, y, delay, delta=0.0):
    """Closed loop with a textbook Kalman filter on pseudo-open-loop measurements (scipy DARE).

    The command active at frame t is (1 - delta) d[t-D] + delta d[t-D-1]. The filter runs on
    the full (L+1)-state model of every controlled mode (batched over modes), independent of
    the controller's residual-form recursion.
    """
    m = delay - 1
    T = y.shape[0]
    L = model.n_layers
    c = model.controlled
    g = model.measurement_gain[c]
    alpha = model.alphas[:, c].T  # (M, L)
    M = alpha.shape[0]
    A = np.zeros((M, L + 1, L + 1), dtype=complex)
    kf = np.zeros((M, L + 1), dtype=complex)
    for i in range(M):
        A[i], _, _, kf[i], _ = _scipy_gains(
            alpha[i], model.driving_variance[:, c][:, i], model.noise_variance[c][i], g[i]
        )
    beta = (1 - delta) * alpha**m + delta * alpha ** (m + 1)
    yc = y[:, c]
    xp = np.zeros((M, L + 1), dtype=complex)  # x[t | t-1]
    d = np.zeros((T, M), dtype=complex)
    r_c = np.zeros_like(yc)
    for t in range(T):
        active = (1 - delta) * (d[t - delay] if t >= delay else 0.0) + delta * (
            d[t - delay - 1] if t >= delay + 1 else 0.0
        )
        r_c[t] = yc[t] - g * active
        pol = r_c[t] + g * active
        xf = xp + kf * (pol - g * xp[:, L])[:, None]
        d[t] = np.sum(beta * xf[:, :L], axis=1)
        xp = np.einsum("mij,mj->mi", A, xf)
    r_out = y.copy()  # uncontrolled modes: no command, residual = measurement
    r_out[:, c] = r_c
    return r_out


@pytest.mark.parametrize("delay,delta", [(1, 0.0), (2, 0.0), (3, 0.0), (1, 0.4), (2, 0.3)])
def test_residual_recursion_equals_explicit_kalman_filter(delay, delta):
    """The residual-driven controller and a textbook KF on POL give the same residuals (machine precision)."""
    n = 8
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 20.0, 100.0)
    layers = [WindLayer((0.3, 0.1), 1.0, 0.99), WindLayer((-0.15, 0.2), 0.5, 0.995)]
    g = 1.0 - 0.3 * (grid.k**2 + grid.l**2) / (2 * (n // 2) ** 2)
    model = frozen_flow_model(n, V, 0.02 * V.max(), layers, static_fraction=0.2, static_alpha=0.99,
                              measurement_gain=g)
    rng = np.random.default_rng(10 + delay)
    T = 250
    y = _simulate_truth(model, T, rng)
    r_ref = _explicit_kf_residuals(model, y, delay, delta)
    pc = PredictiveController(design_pfc(model, delay, delay_fraction=delta))
    d_hist = np.zeros((T, *grid.half_shape), dtype=complex)
    r_pc = np.zeros_like(y)
    for t in range(T):
        active = (1 - delta) * (d_hist[t - delay] if t >= delay else 0.0) + delta * (
            d_hist[t - delay - 1] if t >= delay + 1 else 0.0
        )
        r_pc[t] = y[t] - g * active
        d_hist[t] = pc.step(r_pc[t])
    scale = np.max(np.abs(r_ref))
    assert np.max(np.abs(r_pc - r_ref)) < 1e-9 * scale
    # The comparison has teeth: the loop corrects (residual far below the open-loop measurement).
    assert np.mean(np.abs(r_pc[50:, 1, 1]) ** 2) < 0.5 * np.mean(np.abs(y[50:, 1, 1]) ** 2)


def test_one_frame_delay_residual_variance_is_innovation_variance():
    """With D = 1 (m = 0) the closed-loop residual is the innovation: var(r) = Q (Monte Carlo)."""
    n = 8
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 20.0, 100.0)
    layers = [WindLayer((0.3, 0.1), 1.0, 0.98)]
    model = frozen_flow_model(n, V, 0.05 * V.max(), layers, static_fraction=0.3, static_alpha=0.95)
    sol = solve_mode_dare(model)
    pc = PredictiveController(design_pfc(model, 1))
    rng = np.random.default_rng(3)
    T, burn = 6000, 400
    y = _simulate_truth(model, T, rng)
    d = np.zeros(grid.half_shape, dtype=complex)
    acc = np.zeros(grid.half_shape)
    for t in range(T):
        r = y[t] - d
        if t >= burn:
            acc += np.abs(r) ** 2
        d = pc.step(r).copy()
    var = acc / (T - burn)
    c = model.controlled
    ratio = var[c] / sol.innovation_variance[c]
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.015)
    assert np.all(np.abs(ratio - 1) < 0.1)
    # The innovation is far below the open-loop variance: Q is not trivially the measurement variance.
    assert np.sum(sol.innovation_variance[c]) < 0.5 * np.sum(V[c] + model.noise_variance[c])


def test_dare_falls_back_to_scipy_and_raises_when_unconverged(monkeypatch):
    """A doubling result that fails the residual check is redone per mode; if that fails, DareError."""
    from pfc_core import kalman

    n = 8
    V = von_karman_mode_variance(n, 20.0, 100.0)
    model = frozen_flow_model(n, V, 30.0, [WindLayer((0.3, 0.1), 1.0)])
    good = solve_mode_dare(model)
    monkeypatch.setattr(kalman, "_sda", lambda A, G, H: np.zeros_like(H, dtype=complex))
    fallback = solve_mode_dare(model)
    np.testing.assert_allclose(fallback.gains, good.gains, rtol=1e-8, atol=1e-12)
    monkeypatch.setattr(kalman, "_scipy_fallback", lambda A, W, g2, P, res, bad: (P, res))
    with pytest.raises(kalman.DareError, match="did not converge.*mode k="):
        solve_mode_dare(model)
