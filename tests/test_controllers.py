"""Controllers: integrator closed forms and stability, the paper's PFC notch, bumpless starts."""

from __future__ import annotations

import numpy as np
import pytest

from pfc_core import transfer
from pfc_core.controllers import ControllerError, LeakyIntegrator, PredictiveController
from pfc_core.fourier import FourierGrid
from pfc_core.kalman import WindLayer, design_dc_lqg, design_pfc, frozen_flow_model
from pfc_core.priors import von_karman_mode_variance, white_noise_mode_variance


def _closed_loop(controller, phi_seq, noise_seq, delay, g=1.0):
    """Simulate r[n] = g (phi[n] - d[n-D]) + v[n]; return residuals and commands."""
    T = phi_seq.shape[0]
    d = np.zeros_like(phi_seq)
    r = np.zeros_like(phi_seq)
    for t in range(T):
        past = d[t - delay] if t >= delay else 0.0
        r[t] = g * (phi_seq[t] - past) + noise_seq[t]
        d[t] = controller.step(r[t])
    return r, d


# --------------------------------------------------------------------------- integrator
def test_integrator_etf_closed_form():
    n = 8
    f = np.linspace(-0.5, 0.5, 333)
    for delay in (1, 2, 3):
        li = LeakyIntegrator(n, 0.3, 0.99, delay)
        etf = li.etf(f)
        expected = transfer.integrator_etf_closed_form(0.3, 0.99, delay, f)
        np.testing.assert_allclose(etf[:, 2, 1], expected, rtol=1e-12)
        # Piston is not controlled: ETF = 1 there.
        np.testing.assert_allclose(etf[:, 0, 0], 1.0)


def test_integrator_zero_db_frequency_two_frames():
    """ALGORITHMS §5 table: 0-dB rejection frequency 0.029 / 0.042 / 0.068 for g = 0.1 / 0.2 / 0.5."""
    f = np.linspace(1e-4, 0.2, 20000)
    for g, f0 in ((0.1, 0.029), (0.2, 0.042), (0.5, 0.068)):
        e = np.abs(transfer.integrator_etf_closed_form(g, 1.0, 2, f))
        assert f[np.argmax(e >= 1.0)] == pytest.approx(f0, abs=0.0015)


@pytest.mark.parametrize("gain,stable", [(0.25, True), (0.9, True), (0.99, True), (1.01, False), (1.5, False)])
def test_integrator_stability_boundary_two_frames(gain, stable):
    """Pure integrator, two-frame delay: stable for g < 1, unstable above (poles and simulation)."""
    n = 8
    li = LeakyIntegrator(n, gain, 1.0, 2)
    poles = li.closed_loop_poles()[2, 1]
    assert len(poles) == 2 and np.prod(poles) == pytest.approx(gain, rel=1e-9)  # z^2 - z + g
    assert np.sum(poles) == pytest.approx(1.0, rel=1e-9)
    assert li.is_stable() is stable
    rng = np.random.default_rng(0)
    T = 3000
    v = rng.standard_normal((T, 8, 5)) + 0j
    _, d = _closed_loop(li, np.zeros_like(v), v, 2)
    late = np.max(np.abs(d[-200:]))
    assert bool(late < 100) is stable


def test_integrator_noise_variance_closed_form():
    """g(1+g)/((1-g)(2+g)): numeric NTF norm and a Monte Carlo of the loop agree."""
    n = 8
    g = 0.4
    li = LeakyIntegrator(n, g, 1.0, 2)
    num, den = li.polynomials()
    expected = transfer.integrator_noise_variance(g)
    assert transfer.noise_power_gain(num[:, 2, 1], den[:, 2, 1], 2) == pytest.approx(expected, rel=1e-6)
    rng = np.random.default_rng(5)
    T = 20000
    v = (rng.standard_normal((T, 8, 5)) + 1j * rng.standard_normal((T, 8, 5))) / np.sqrt(2)
    _, d = _closed_loop(li, np.zeros_like(v), v, 2)
    c = li.controlled
    # True residual phase = 0 - d[n-2]: its variance per unit noise.
    var = np.mean(np.abs(d[500:, c]) ** 2)
    assert var == pytest.approx(expected, rel=0.03)
    with pytest.raises(transfer.TransferError):
        transfer.integrator_noise_variance(1.2)


def test_integrator_step_and_state():
    n = 8
    li = LeakyIntegrator(n, 0.5, 0.9, 2, per_mode_gain=np.full((8, 5), 2.0))
    r = np.ones((8, 5), dtype=complex)
    out1 = li.step(r)
    assert out1[1, 1] == pytest.approx(1.0) and out1[0, 0] == 0  # gain 0.5 * 2; piston uncontrolled
    out2 = li.step(r)
    assert out2 is out1  # buffer reused
    assert out2[1, 1] == pytest.approx(0.9 * 1.0 + 1.0)
    s = li.state()["command"]
    s[...] = 0
    assert li.step(np.zeros_like(r))[1, 1] == pytest.approx(0.9 * 1.9)
    li.reset()
    assert np.all(li.step(np.zeros_like(r)) == 0)


def test_controllers_reject_bad_input():
    with pytest.raises(ControllerError, match="leak"):
        LeakyIntegrator(8, 0.3, 1.5, 2)
    with pytest.raises(ControllerError, match="gain"):
        LeakyIntegrator(8, -0.1, 0.9, 2)
    with pytest.raises(ControllerError, match="delay_frames"):
        LeakyIntegrator(8, 0.3, 0.9, 0)
    li = LeakyIntegrator(8, 0.3, 0.9, 2)
    with pytest.raises(ControllerError, match="residual_modes has shape"):
        li.step(np.zeros((8, 8)))
    with pytest.raises(ControllerError, match="CoefficientSet"):
        PredictiveController({"alphas": 1})
    V = von_karman_mode_variance(8, 20.0, 10.0)
    pc = PredictiveController(design_dc_lqg(8, V, 1.0))
    with pytest.raises(ControllerError, match="residual_modes has shape"):
        pc.step(np.zeros((5, 8), dtype=complex))


# --------------------------------------------------------------------------- the paper's PFC notch
def test_pfc_notch_of_mode_6_0_against_integrator():
    """Mode (6, 0), v = (0.25, 0), N = 36, D = 2: notch at -0.042 cycles/frame, |ETF|^2 <= 1e-3.

    The integrator (g 0.25, leak 0.99) there has |ETF|^2 = 0.80 from its closed form (0.89 in
    amplitude); the paper quotes "0.5" for its measured curve. We pin the model value.
    """
    n = 36
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 60.0, 180.0)
    nv = white_noise_mode_variance(n, 10.0)
    model = frozen_flow_model(n, V, nv, [WindLayer((0.25, 0.0), 1.0, 0.999)], static_fraction=0.1, static_alpha=0.995)
    pfc = PredictiveController(design_pfc(model, 2))
    integ = LeakyIntegrator(n, 0.25, 0.99, 2)
    row, col, _ = grid.index(6, 0)
    f = np.linspace(-0.5, 0.5, 24001)
    num, den = pfc.polynomials()  # fine scan of one mode only (the full-plane etf() is checked below)
    p = np.abs(transfer.etf(num[:, row, col], den[:, row, col], 2, f)) ** 2
    f_notch = f[np.argmin(p)]
    assert f_notch == pytest.approx(-6 * 0.25 / 36, abs=2e-4)
    assert round(f_notch, 3) == -0.042
    f0 = np.array([-6 * 0.25 / 36])
    depth = np.abs(pfc.etf(f0)[0, row, col]) ** 2
    assert depth <= 1e-3
    e_int = np.abs(integ.etf(f0)[0, row, col]) ** 2
    assert e_int == pytest.approx(np.abs(transfer.integrator_etf_closed_form(0.25, 0.99, 2, f0)[0]) ** 2)
    assert 0.4 < e_int < 0.9
    assert e_int > 300 * depth
    # Without the layer (DC-only LQG) there is no notch: behaves like an integrator there.
    dc = PredictiveController(design_dc_lqg(n, V, nv, 0.995, 2))
    assert np.abs(dc.etf(f0)[0, row, col]) ** 2 > 0.1
    # The mirror mode (-6, 0) is stored as the conjugate: its notch is at +0.042.
    assert grid.index(-6, 0)[2] is True


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_pfc_stable_for_delays_and_reduces_residual(delay):
    """Designed PFC is stable at D=1..3 and beats the integrator on a frozen-flow mode in simulation."""
    n = 16
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 40.0, 100.0)
    nv = white_noise_mode_variance(n, 2.0)
    lay = WindLayer((0.3, 0.0), 1.0, 0.995)
    model = frozen_flow_model(n, V, nv, [lay], static_fraction=0.05)
    pfc = PredictiveController(design_pfc(model, delay))
    assert pfc.is_stable()
    integ = LeakyIntegrator(n, 0.3, 0.99, delay)
    rng = np.random.default_rng(delay)
    T = 1500
    alpha = model.alphas[1]
    # Pure frozen flow per mode: a rotating AR(1) at |alpha| = 0.995 (the model's layer).
    a = np.sqrt(V) * (rng.standard_normal(grid.half_shape) + 1j * rng.standard_normal(grid.half_shape)) / np.sqrt(2)
    phi = np.empty((T, *grid.half_shape), dtype=complex)
    for t in range(T):
        phi[t] = a
        a = alpha * a + np.sqrt((1 - 0.995**2) * V) * (
            rng.standard_normal(grid.half_shape) + 1j * rng.standard_normal(grid.half_shape)
        ) / np.sqrt(2)
    noise = np.sqrt(nv / 2) * (rng.standard_normal(phi.shape) + 1j * rng.standard_normal(phi.shape))
    r_p, _ = _closed_loop(pfc, phi, noise, delay)
    r_i, _ = _closed_loop(integ, phi, noise, delay)
    c = ~grid.piston_mask
    ep = np.sum(np.abs(r_p[300:, c]) ** 2)
    ei = np.sum(np.abs(r_i[300:, c]) ** 2)
    assert ep < 0.7 * ei


# --------------------------------------------------------------------------- bumpless starts
def test_start_from_gives_continuous_command():
    n = 16
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 40.0, 100.0)
    rng = np.random.default_rng(2)
    cmd = np.sqrt(V) * (rng.standard_normal(grid.half_shape) + 1j * rng.standard_normal(grid.half_shape))
    zero = np.zeros(grid.half_shape, dtype=complex)
    cs = design_pfc(frozen_flow_model(n, V, 50.0, [WindLayer((0.2, 0.1), 1.0)]), 2)
    pc = PredictiveController(cs)
    pc.step(np.ones_like(zero))
    pc.start_from(cmd)
    out = pc.step(zero)
    c = cs.controlled
    np.testing.assert_allclose(out[c], cs.alphas[0][c] * cmd[c], rtol=1e-12)
    assert np.max(np.abs(out[c] - cmd[c])) <= 0.01 * np.max(np.abs(cmd))
    assert out[0, 0] == 0
    st = pc.state()
    np.testing.assert_allclose(st["command"], out)
    li = LeakyIntegrator(n, 0.25, 0.99, 2)
    li.start_from(cmd)
    np.testing.assert_allclose(li.step(zero)[c], 0.99 * cmd[c])
    # A reset controller outputs nothing for zero input.
    pc.reset()
    assert np.all(pc.step(zero) == 0)


def test_predictive_step_reuses_buffer_and_matches_transfer_function():
    """Impulse response of step() equals the inverse z-transform of C(z) (all delays, fractional too)."""
    n = 8
    V = von_karman_mode_variance(n, 20.0, 10.0)
    for delay, delta in ((1, 0.0), (2, 0.0), (3, 0.0), (1, 0.5), (2, 0.25)):
        # Fast poles (0.9) so that 512 samples hold the whole impulse response.
        model = frozen_flow_model(n, V, 0.5, [WindLayer((0.3, -0.2), 1.0, 0.9)], static_alpha=0.9)
        cs = design_pfc(model, delay, delay_fraction=delta)
        pc = PredictiveController(cs)
        T = 512
        imp = np.zeros((T, 8, 5), dtype=complex)
        r = np.zeros((8, 5), dtype=complex)
        out_first = None
        for t in range(T):
            r[...] = 1.0 if t == 0 else 0.0
            out = pc.step(r)
            out_first = out if out_first is None else out_first
            assert out is out_first
            imp[t] = out
        f = np.arange(T) / T
        h = np.fft.fft(imp, axis=0)  # sum_t h[t] exp(-2 i pi f t) = C(e^{2 i pi f})
        np.testing.assert_allclose(h, pc.transfer_function(f), atol=1e-6 * np.abs(h).max())


def test_fractional_delay_etf_interpolates_and_stays_stable():
    """delta > 0: stable designs, and the notch of a noiseless layer sits where the model puts it."""
    n = 16
    grid = FourierGrid(n)
    V = von_karman_mode_variance(n, 40.0, 100.0)
    model = frozen_flow_model(n, V, white_noise_mode_variance(n, 2.0), [WindLayer((0.3, 0.0), 1.0)])
    row, col, _ = grid.index(4, 0)
    f0 = np.array([-4 * 0.3 / n])
    depth = []
    for delta in (0.0, 0.5, 0.9):
        pc = PredictiveController(design_pfc(model, 2, delay_fraction=delta))
        assert pc.is_stable() and pc.delay_fraction == delta
        depth.append(np.abs(pc.etf(f0)[0, row, col]) ** 2)
    # A fractional delay (two-tap command) cannot be inverted exactly: the notch at the layer's
    # frequency is shallower than for an integer delay, but still deep.
    assert depth[0] < min(depth[1], depth[2])
    assert max(depth) < 1e-2
    li = LeakyIntegrator(n, 0.3, 0.99, 2, delay_fraction=0.5)
    f = np.array([0.05])
    x = np.exp(-2j * np.pi * f)
    expected = (1 - 0.99 * x) / (1 - 0.99 * x + 0.3 * (0.5 * x**2 + 0.5 * x**3))
    np.testing.assert_allclose(li.etf(f)[0, row, col], expected[0], rtol=1e-12)
    with pytest.raises(ControllerError, match="delay_fraction"):
        LeakyIntegrator(n, 0.3, 0.99, 2, delay_fraction=1.0)


# --------------------------------------------------------------------------- trust boundary
def _unvalidated_sets() -> dict:
    """One hand-built (never validated) set per controller kind that takes one, each a valid set's copy."""
    from pfc_core.coefficients import CoefficientSet, TipTiltCoefficients
    from pfc_core.lmmse import LmmseCoefficients, train_lmmse

    n = 8
    V = von_karman_mode_variance(n, 20.0, 10.0)
    pfc = design_pfc(frozen_flow_model(n, V, 1.0, [WindLayer((0.25, 0.0), 1.0)]), 2)
    dc = design_dc_lqg(n, V, 1.0)
    half = FourierGrid(n).half_shape
    lm = train_lmmse(np.zeros((64, *half), complex), None, velocity_subap_per_frame=(0.5, 0.0), delay_frames=2,
                     measurement_gain=np.ones(half), history_frames=1)
    tip_tilt = TipTiltCoefficients(2, np.array([[0.99, 0.99]], complex), np.array([[0.5, 0.5]], complex))
    return {
        "pfc": CoefficientSet.from_dict(pfc.to_dict()),
        "dc-lqg": CoefficientSet.from_dict(dc.to_dict()),
        "lmmse": LmmseCoefficients.from_dict(lm.to_dict()),
        "tip-tilt-lqg": tip_tilt,
    }


def test_every_controller_kind_refuses_a_set_that_was_never_validated_and_runs_it_once_validated():
    """Validation happens where a set is made or received; a controller only checks the mark, so a
    hand-built set is an error at construction, never a loop silently running unchecked numbers."""
    from pfc_core.coefficients import CoefficientError, is_validated
    from pfc_core.controllers import TipTiltLqg
    from pfc_core.lmmse import LmmseController

    build = {"pfc": PredictiveController, "dc-lqg": PredictiveController, "lmmse": LmmseController,
             "tip-tilt-lqg": TipTiltLqg}
    for kind, cs in _unvalidated_sets().items():
        assert not is_validated(cs), kind
        with pytest.raises(CoefficientError, match="never validated"):
            build[kind](cs)
        cs.validate()
        assert is_validated(cs), kind
        ctrl = build[kind](cs)
        assert ctrl.coefficients is cs, kind


def test_the_assembly_installs_only_validated_sets_for_its_own_grid_and_delay():
    from pfc_core.coefficients import CoefficientError, CoefficientSet
    from services.assembly import build_controller, build_fast_loop, known_wind_coefficients
    from services.config import load_config_text
    from tests.test_runner import TINY

    cfg = load_config_text(TINY, "tiny")
    designed = known_wind_coefficients(cfg)
    raw = CoefficientSet.from_dict(designed.to_dict())
    with pytest.raises(CoefficientError, match="never validated"):
        build_controller(cfg, "pfc", raw)
    with pytest.raises(CoefficientError, match="never validated"):
        build_fast_loop(cfg, "pfc", raw)
    other_delay = known_wind_coefficients(cfg, delay_frames=cfg.system.delay_frames + 1)
    with pytest.raises(CoefficientError, match="delay"):
        build_controller(cfg, "pfc", other_delay)
    assert build_controller(cfg, "pfc", designed).coefficients is designed
