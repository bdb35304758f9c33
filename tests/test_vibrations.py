"""Vibration lines: bench physics, line and alias analysis, oscillator models, tilt LQG (docs/VIBRATIONS.md)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.signal import lfilter

from bench_sim.vibrations import VibrationLines, oscillator_pole_radius
from pfc_core import transfer
from pfc_core.coefficients import TipTiltCoefficients
from pfc_core.controllers import PredictiveController, TipTiltLqg
from pfc_core.fourier import FourierGrid, frozen_flow_frequency
from pfc_core.kalman import (
    ModelError,
    VibrationLine,
    add_vibration_layers,
    design_pfc,
    design_tip_tilt,
    frozen_flow_model,
    oscillator_alphas,
    solve_mode_dare,
)
from pfc_core.vibrations import alias_frequencies, mirrored_peaks
from pfc_core.wind_model import coefficients_from_identification
from pfc_core.windid import identify_wind
from services.config import ConfigError, dump_config_toml, load_config_text
from tests.test_windid import N, periodic_flow

VIB = """
[[bench.vibrations]]
target = "tip"
frequency_cycles_per_frame = 0.07
rms_nm = 5.0
linewidth_cycles_per_frame = 0.001
"""


# --------------------------------------------------------------------------- config
def test_config_accepts_lines_and_round_trips():
    cfg = load_config_text(VIB + '\n[[bench.vibrations]]\ntarget = [6, -4]\nfrequency_cycles_per_frame = 0.23\n'
                           'rms_nm = 2.0\n', "vib")
    v = cfg.bench.vibrations
    assert v[0].target == "tip" and v[1].target == (6, -4) and v[1].linewidth_cycles_per_frame == 0.0
    again = load_config_text(dump_config_toml(cfg), "dumped")
    assert again.bench.vibrations == cfg.bench.vibrations


@pytest.mark.parametrize("entry, field", [
    ('target = [19, 0]\nfrequency_cycles_per_frame = 0.1\nrms_nm = 1.0', "bench.vibrations.0.target"),
    ('target = [0, 0]\nfrequency_cycles_per_frame = 0.1\nrms_nm = 1.0', "piston"),
    ('target = "focus"\nfrequency_cycles_per_frame = 0.1\nrms_nm = 1.0', "bench.vibrations.0.target"),
    ('target = "tip"\nfrequency_cycles_per_frame = 0.5\nrms_nm = 1.0', "bench.vibrations.0.frequency_cycles_per_frame"),
    ('target = "tip"\nfrequency_cycles_per_frame = 0.0\nrms_nm = 1.0', "bench.vibrations.0.frequency_cycles_per_frame"),
    ('target = "tip"\nfrequency_cycles_per_frame = 0.1\nrms_nm = -1.0', "bench.vibrations.0.rms_nm"),
    ('target = "tip"\nfrequency_cycles_per_frame = 0.1\nrms_nm = 1.0\nlinewidth_cycles_per_frame = -0.1',
     "bench.vibrations.0.linewidth_cycles_per_frame"),
    ('target = "tip"\nfrequency_cycles_per_frame = 0.1\nrms_nm = 1.0\nphase = 2', "bench.vibrations.0.phase"),
])
def test_config_rejects_bad_lines_naming_the_field(entry, field):
    with pytest.raises(ConfigError, match=field.replace("[", r"\[")):
        load_config_text("[system]\ngrid_size = 36\npupil_diameter_subap = 36.0\n[[bench.vibrations]]\n" + entry, "bad")


# --------------------------------------------------------------------------- bench physics
class _Cfg:
    def __init__(self, **kw):
        self.__dict__.update(dict(seed=5, linewidth_cycles_per_frame=0.0) | kw)


def _lines(configs, n=16, os_=2):
    """VibrationLines on a plain Fried-geometry WFS: slopes of the fine phase, RMS of the slopes' plane/mode."""
    from bench_sim.wfs import ShackHartmann

    ap = np.ones((n, n), dtype=bool)
    wfs = ShackHartmann(n, os_, ap)

    def measured(sx, sy):  # the RMS over the grid of the phase whose slopes these are (least squares)
        from pfc_core.ftr import FourierReconstructor

        rec = FourierReconstructor(n, "fried", aperture=ap, tip_tilt=True)
        ph = rec.reconstruct(sx, sy)
        return float(np.sqrt(np.mean((ph - ph.mean()) ** 2)))

    return VibrationLines(configs, n, os_, wfs.slopes, measured), measured


def test_pure_line_has_the_configured_rms_and_frequency():
    lines, measured = _lines([_Cfg(target="tip", frequency_cycles_per_frame=0.07, rms_nm=5.0)])
    a = lines.amplitude_series(4000)[0]
    # sqrt(2) * 5 nm * cos(2 pi f t + phase): RMS 5 nm over whole periods, up to the partial one
    assert np.sqrt(np.mean(a**2)) == pytest.approx(5.0, rel=0.01)
    spec = np.abs(np.fft.rfft(a)) ** 2
    assert np.fft.rfftfreq(a.size)[np.argmax(spec)] == pytest.approx(0.07, abs=1.0 / a.size)
    sx, sy = lines.slopes(123)
    assert np.allclose(sx, sx[0, 0]) and np.allclose(sy, 0.0)  # a plane: the same x slope everywhere
    assert measured(sx, sy) == pytest.approx(abs(a[123]), rel=1e-9)


def test_mode_line_is_a_real_cosine_of_that_mode():
    lines, measured = _lines([_Cfg(target=(3, -2), frequency_cycles_per_frame=0.2, rms_nm=2.0)])
    ph = lines.phase(7)
    a = lines.amplitudes(7)[0]
    m = ph.shape[0] - 1
    modes = np.fft.rfft2(ph[:m:2, :m:2])  # the subaperture-corner samples
    p = np.abs(modes) ** 2
    row, col, _ = FourierGrid(16).index(3, -2)
    assert p[row, col] / p.sum() > 0.999
    assert measured(*lines.slopes(7)) == pytest.approx(abs(a), rel=1e-6)


def test_same_seed_same_lines_and_blocks_continue_the_walk():
    cfg = [_Cfg(target="tilt", frequency_cycles_per_frame=0.3, rms_nm=1.0, linewidth_cycles_per_frame=0.01)]
    a, _ = _lines(cfg)
    b, _ = _lines(cfg)
    x = a.amplitude_series(20000)
    y = np.array([b.amplitudes(t)[0] for t in range(20000)])  # frame by frame, across table blocks
    assert np.array_equal(x[0], y)
    c, _ = _lines([_Cfg(target="tilt", frequency_cycles_per_frame=0.3, rms_nm=1.0, linewidth_cycles_per_frame=0.01,
                        seed=6)])
    assert not np.allclose(c.amplitude_series(100), x[:, :100])


def test_phase_random_walk_gives_the_lorentzian_width():
    lw, f0 = 0.01, 0.1
    lines, _ = _lines([_Cfg(target="tip", frequency_cycles_per_frame=f0, rms_nm=1.0, linewidth_cycles_per_frame=lw)])
    a = lines.amplitude_series(1 << 18)[0]
    for tau in (10, 30):
        c = np.mean(a[:-tau] * a[tau:]) / np.mean(a**2)
        # autocorrelation cos(2 pi f tau) exp(-pi lw tau); the statistical error is ~0.01 here
        assert c == pytest.approx(np.cos(2 * np.pi * f0 * tau) * np.exp(-np.pi * lw * tau), abs=0.04)
    assert oscillator_pole_radius(lw) == pytest.approx(np.exp(-np.pi * lw))


# --------------------------------------------------------------------------- oscillator model
def test_oscillator_layers_are_the_second_order_ar():
    f0, r = 0.13, 0.995
    a = oscillator_alphas(f0, r)
    poly = np.polynomial.polynomial.polyfromroots(1.0 / a)  # roots of 1 - alpha x at x = 1/alpha
    poly = poly / poly[0]
    assert np.allclose(poly, [1.0, -2 * r * np.cos(2 * np.pi * f0), r**2])


def _tt(lines, total=(10.0, 10.0), noise=(0.1, 0.1), d=2, sa=0.995):
    return design_tip_tilt(np.array(total), np.array(noise), lines, d, static_alpha=sa)


def test_tip_tilt_lqg_notches_the_line_only_on_its_axis():
    f0 = 0.2
    tt = _tt([VibrationLine(f0, 0.999, "tip", 1.0)])
    e = np.abs(TipTiltLqg(tt).etf([f0, -f0]))
    assert e[0, 0] < 0.05 and e[1, 0] < 0.05 and e[0, 1] > 0.5
    num, den = tt.polynomials()
    assert np.abs(num.imag).max() < 1e-12 and np.abs(den.imag).max() < 1e-12  # a real controller
    assert np.all(transfer.is_stable(num, den, 2, 1.0))


def test_tip_tilt_lqg_step_is_its_transfer_function():
    tt = _tt([VibrationLine(0.07, 0.997, "tip", 0.5), VibrationLine(0.3, 0.99, "tilt", 0.2)], d=3)
    ctrl = TipTiltLqg(tt)
    rng = np.random.default_rng(0)
    r = rng.standard_normal((300, 2))
    out = np.array([ctrl.step(*r[i]).copy() for i in range(300)])
    num, den = tt.polynomials()
    for ax in range(2):
        ref = lfilter(num[:, ax].real, den[:, ax].real, r[:, ax])
        assert np.allclose(out[:, ax], ref, atol=1e-10)


def test_tip_tilt_line_weight_deepens_the_notch_and_alphas_are_per_axis():
    line = [VibrationLine(0.02, 0.997, "tip", 0.2)]

    def design(w):
        return design_tip_tilt(np.array([40.0, 40.0]), np.array([0.1, 0.1]), line, 2, static_alpha=(0.99, 0.995),
                               line_weight=(w, 1.0))

    base, heavy = design(1.0), design(8.0)
    assert heavy.alphas[0].real.tolist() == [0.99, 0.995]
    e0 = np.abs(TipTiltLqg(base).etf([0.02]))[0, 0]
    e1 = np.abs(TipTiltLqg(heavy).etf([0.02]))[0, 0]
    assert e1 < 0.5 * e0, (e0, e1)
    assert np.allclose(heavy.gains[:, 1], base.gains[:, 1])  # the tilt axis (weight 1) is unchanged
    assert heavy.lines == tuple(line)  # the metadata keep the identified variance, not the weighted one
    with pytest.raises(ModelError, match="line_weight"):
        design_tip_tilt(np.array([1.0, 1.0]), np.array([0.1, 0.1]), line, 2, line_weight=0.0)


def test_tip_tilt_design_refuses_a_mode_target():
    with pytest.raises(ModelError, match="not tip or tilt"):
        _tt([VibrationLine(0.1, 0.99, (3, 1), 1.0)])


def _model(n=16):
    grid = FourierGrid(n)
    v = np.where(grid.piston_mask, 0.0, 1e6)
    from pfc_core.coefficients import WindLayer

    return frozen_flow_model(n, v, 1e3, [WindLayer((0.25, 0.0), 1.0, 0.999)])


def test_vibration_layers_notch_their_mode_and_leave_the_others_alone():
    base = _model()
    lines = [VibrationLine(0.23, 0.998, (3, 2), 1e6), VibrationLine(0.11, 0.998, (0, -5), 1e6),
             VibrationLine(0.31, 0.998, (5, 5), 1e6)]
    m = add_vibration_layers(base, lines)
    assert m.n_layers == base.n_layers + 2  # three lines on three modes share one oscillator slot
    cs = design_pfc(m, 2)  # validated: Hermitian, stable
    grid = FourierGrid(16)
    e = PredictiveController(cs).etf(np.array([0.23, -0.23, 0.11, -0.11]))
    r, c, _ = grid.index(3, 2)
    assert np.abs(e[:2, r, c]).max() < 0.05
    for k, l in ((0, 5), (0, -5)):  # both stored partners of a k = 0 mode
        r, c, _ = grid.index(k, l)
        assert np.abs(e[2:, r, c]).max() < 0.05
    g0 = solve_mode_dare(base).gains
    g1 = solve_mode_dare(m).gains
    other = np.ones(grid.half_shape, bool)
    for k, l in ((3, 2), (0, 5), (0, -5), (5, 5)):
        other[grid.index(k, l)[:2]] = False
    assert np.allclose(g1[: base.n_layers][:, other], g0[:, other], rtol=1e-6, atol=1e-12)


def test_vibration_on_a_nyquist_mode_is_refused():
    with pytest.raises(ModelError, match="Nyquist"):
        add_vibration_layers(_model(), [VibrationLine(0.2, 0.99, (8, 3), 1.0)])


def test_coefficient_set_carries_the_tilt_lqg_through_the_wire_format():
    from services.wire import decode_coefficients, encode_coefficients

    cs = dataclasses.replace(design_pfc(_model(), 2), tip_tilt=_tt([VibrationLine(0.07, 0.997, "tip", 0.5)]))
    cs.validate()
    back = decode_coefficients(encode_coefficients(cs))
    assert isinstance(back.tip_tilt, TipTiltCoefficients)
    assert np.array_equal(back.tip_tilt.gains, cs.tip_tilt.gains)
    bad = dataclasses.replace(cs, tip_tilt=TipTiltCoefficients(3, cs.tip_tilt.alphas, cs.tip_tilt.gains))
    with pytest.raises(ValueError, match="delay"):
        bad.validate()


def test_fast_loop_runs_the_tilt_lqg_of_the_set_and_drops_it_on_swap():
    from services.assembly import build_fast_loop
    from tests.test_runner import TINY

    cfg = load_config_text(TINY, "tiny")
    from services.offline.runner import pfc_coefficients

    plain = pfc_coefficients(cfg)
    tt = _tt([VibrationLine(0.07, 0.997, "tip", 0.5)])
    with_tilt = dataclasses.replace(plain, tip_tilt=tt)
    with_tilt.validate()  # a new set: accepted before a controller may run it
    loop = build_fast_loop(cfg, "pfc", with_tilt)
    assert isinstance(loop.tip_tilt_controller, TipTiltLqg) and not loop._fused
    ref = TipTiltLqg(tt)
    rng = np.random.default_rng(1)
    for _ in range(5):
        t = rng.standard_normal(2)
        sx = np.full((16, 16), t[0])
        sy = np.full((16, 16), t[1])
        out = loop.step(sx, sy)
        assert np.allclose(out.tip_tilt_state, ref.step(*loop.reconstructor.last_tip_tilt))
    loop.set_controller(PredictiveController(plain))
    assert loop.tip_tilt_controller is None


# --------------------------------------------------------------------------- analysis
def test_mirrored_peaks_pairs_opposite_frequencies_only():
    pf = np.array([[0.1, -0.1004, 0.3], [0.1, 0.2, np.nan], [0.002, -0.002, np.nan]])
    m = mirrored_peaks(pf, tol=0.002, low_cut=0.01)
    assert m.tolist() == [[True, True, False], [False, False, False], [False, False, False]]


def test_alias_frequencies_fold_the_modes_beyond_nyquist():
    n, v = 36, (0.25, 0.1)
    fa = alias_frequencies(np.array([17]), np.array([-3]), v, n)[:, 0]
    f = frozen_flow_frequency(17, -3, v, n)
    shifts = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]
    for got, (a, b) in zip(fa, shifts):
        want = ((f - a * v[0] - b * v[1]) + 0.5) % 1.0 - 0.5  # (k + aN, l + bN) rotates by a vx + b vy more
        assert got == pytest.approx(want, abs=1e-12)
    # mode 17 at 0.25 subap/frame: its alias k = 17 - 36 = -19 turns at +19 * 0.25 / 36
    assert fa[shifts.index((-1, 0))] == pytest.approx(frozen_flow_frequency(-19, -3, v, n))


@pytest.fixture(scope="module")
def synthetic():
    """Frozen flow at (0.25, 0) plus a 0.2 cycles/frame line on mode (5, 3) (a real cosine times a(t))."""
    rng = np.random.default_rng(3)
    pol = periodic_flow([(0.25, 0.0)], [1.0], rng)
    t = np.arange(pol.shape[0])
    y, x = np.mgrid[0:N, 0:N]
    pattern = np.cos(2 * np.pi * (5 * x + 3 * y) / N)
    pol += 5.0 * np.sqrt(2) * np.cos(2 * np.pi * 0.2 * t + 0.3)[:, None, None] * pattern / pattern.std()
    return pol


def test_line_on_a_mode_is_reported_masked_and_modelled(synthetic):
    res = identify_wind(synthetic, segment_length=256)
    assert len(res.layers) == 1
    assert np.hypot(*np.subtract(res.layers[0].velocity_subap_per_frame, (0.25, 0.0))) < 0.005
    (line,) = res.vibrations
    assert line.target == (5, 3)
    assert line.frequency_cycles_per_frame == pytest.approx(0.2, abs=0.002)
    assert line.rms_nm == pytest.approx(5.0, rel=0.15)
    out = coefficients_from_identification(res, 2)
    assert out.coefficients is not None and "oscillator" in out.reason
    r, c, _ = FourierGrid(N).index(5, 3)
    e = PredictiveController(out.coefficients).etf(np.array([0.2, -0.2]))
    assert np.abs(e[:, r, c]).max() < 0.1
    plain = coefficients_from_identification(res, 2, model_vibrations=False).coefficients
    assert np.abs(PredictiveController(plain).etf(np.array([0.2]))[0, r, c]) > 0.5


def test_without_the_analysis_the_line_is_not_reported(synthetic):
    res = identify_wind(synthetic, segment_length=256, detect_vibrations=False)
    assert res.vibrations == () and len(res.layers) == 1


def test_tilt_series_line_is_reported_on_its_axis(synthetic):
    rng = np.random.default_rng(4)
    t = np.arange(synthetic.shape[0])
    tt = 0.3 * rng.standard_normal((t.size, 2))
    tt[:, 1] += 0.5 * np.sqrt(2) * np.cos(2 * np.pi * 0.33 * t)
    res = identify_wind(synthetic, segment_length=256, tip_tilt_pol=tt)
    tilt = [v for v in res.vibrations if isinstance(v.target, str)]
    assert [v.target for v in tilt] == ["tilt"]
    assert tilt[0].frequency_cycles_per_frame == pytest.approx(0.33, abs=0.002)
    assert tilt[0].rms_nm == pytest.approx(0.5 * np.sqrt(np.mean((np.arange(N) - (N - 1) / 2) ** 2)), rel=0.15)
    out = coefficients_from_identification(res, 2)
    assert out.coefficients.tip_tilt is not None
    e = np.abs(TipTiltLqg(out.coefficients.tip_tilt).etf([0.33]))
    assert e[0, 1] < 0.1 and e[0, 0] > 0.5


# --------------------------------------------------------------------------- tip/tilt detection floor
def test_welch_dof_is_the_spread_of_a_white_bin():
    """On white noise a Welch bin is its mean times chi^2_nu / nu: its relative variance is 2 / nu."""
    from pfc_core.psd import welch_dof, welch_psd

    assert welch_dof(4096, 256) == pytest.approx(1.98 * 31, rel=0.01)  # 31 half-overlapped Blackman segments
    x = np.random.default_rng(5).standard_normal((4096, 400))
    _, p = welch_psd(x, 256)
    rel = p[1:128] / p[1:128].mean(axis=1, keepdims=True)  # positive bins, away from 0 and 1/2
    assert np.var(rel) == pytest.approx(2.0 / welch_dof(4096, 256), rel=0.1)


def test_line_threshold_follows_the_false_alarm_and_the_record_length():
    from pfc_core.vibrations import line_threshold
    from pfc_core.windid import WindIdError

    base = line_threshold(4096, 256, 240, 1e-3)
    assert 2.0 < base < 2.6
    assert line_threshold(4096, 256, 240, 1e-6) > base > line_threshold(4096, 256, 240, 0.1)
    assert line_threshold(2048, 256, 240, 1e-3) > base > line_threshold(16384, 256, 240, 1e-3)
    with pytest.raises(WindIdError, match="line_false_alarm"):
        line_threshold(4096, 256, 240, 0.0)


def _tilt_lines(res):
    return [(v.target, round(v.frequency_cycles_per_frame, 4), round(v.rms_nm, 2))
            for v in res.vibrations if isinstance(v.target, str)]


@pytest.fixture(scope="module")
def flow_only():
    """Pure frozen flow at (0.25, 0) (2048 frames), for tilt series of every kind below."""
    return np.fft.rfft2(periodic_flow([(0.25, 0.0)], [1.0], np.random.default_rng(8))).astype(np.complex64)


def test_white_noise_on_tip_tilt_gives_no_line(flow_only):
    """Before the floor, white noise alone gave a chance line of a few tenths of a nm now and then
    (one seed in ten at 4096 frames); the peak must now exceed its local continuum by the factor
    the estimate's degrees of freedom set for a 1e-3 false-alarm probability."""
    for seed in range(12):
        tt = 0.3 * np.random.default_rng(100 + seed).standard_normal((flow_only.shape[0], 2))
        res = identify_wind(flow_only, segment_length=256, tip_tilt_pol=tt)
        assert _tilt_lines(res) == [], seed
        assert len(res.layers) == 1


def _plate_tilt(rng, frames: int, v: float = 0.25, m: int = 1024) -> np.ndarray:
    """Mean slopes (tip, tilt) of an N x N window on an m x m screen translating at (v, 0), plus noise.

    The window's mean x slope is ``(P(x + N - 1) - P(x)) / (N - 1)`` with ``P`` the screen's
    average over the window's rows, its mean y slope the window average of
    ``(phi(N - 1, x) - phi(0, x)) / (N - 1)``: two 1-D profiles, shifted in Fourier (what
    ``tests.test_windid.windowed_plate`` computes frame by frame, at a fraction of the cost).
    The screen moves m / v = 4096 frames before it repeats: no period within the record.
    """
    from tests.test_windid import RMS_NM, kolmogorov_screen

    phi = RMS_NM * kolmogorov_screen(m, rng)
    p_rows = phi[:N].mean(axis=0)
    q = np.convolve(np.tile(phi[N - 1] - phi[0], 2), np.ones(N) / N, mode="valid")[:m]  # window average
    k = np.fft.fftfreq(m) * m
    shift = np.exp(2j * np.pi * np.outer(v * np.arange(frames), k) / m)  # profile at x + v t
    tip = (shift * (np.fft.fft(p_rows) * (np.exp(2j * np.pi * k * (N - 1) / m) - 1.0))).real.sum(axis=1) / m
    tilt = (shift * np.fft.fft(q)).real.sum(axis=1) / m
    return np.stack([tip, tilt], axis=1) / (N - 1) + 0.3 * rng.standard_normal((frames, 2))


def test_frozen_flow_tilt_gives_no_line(flow_only):
    """A frozen-flow tilt: a steep continuum (a window on a plate, no period within the record) and
    a red one (AR(1), 0.995), with noise: no line, whatever the continuum's slope."""
    from scipy.signal import lfilter

    t = flow_only.shape[0]
    for seed in range(3):
        plate = _plate_tilt(np.random.default_rng(300 + seed), t)
        assert _tilt_lines(identify_wind(flow_only, segment_length=256, tip_tilt_pol=plate)) == [], seed
    for seed in range(6):
        rng = np.random.default_rng(200 + seed)
        red = lfilter([1.0], [1.0, -0.995], rng.standard_normal((t, 2)), axis=0) + 0.3 * rng.standard_normal((t, 2))
        assert _tilt_lines(identify_wind(flow_only, segment_length=256, tip_tilt_pol=red)) == [], seed


def test_tip_line_at_007_stands_out_of_the_continuum(flow_only):
    """The issue's 5 nm tip line at 0.07 cycles/frame (0.48 nm/subap RMS on this grid), linewidth 0.001,
    on a frozen-flow tilt and noise: found on tip, at its frequency; a stricter false-alarm
    probability keeps it, and one small enough to demand more than the line has drops it."""
    t = np.arange(flow_only.shape[0])
    rng = np.random.default_rng(11)
    amp = 5.0 / np.sqrt(np.mean((np.arange(N) - (N - 1) / 2) ** 2))  # nm over the pupil -> nm/subap
    theta = 2 * np.pi * 0.07 * t + np.cumsum(rng.normal(0.0, np.sqrt(2 * np.pi * 0.001), t.size))
    tt = _plate_tilt(rng, t.size)
    tt[:, 0] += amp * np.sqrt(2) * np.cos(theta)
    for p_fa in (1e-3, 1e-6):
        ((target, f, rms),) = _tilt_lines(identify_wind(flow_only, segment_length=256, tip_tilt_pol=tt,
                                                        line_false_alarm=p_fa))
        assert target == "tip" and f == pytest.approx(0.07, abs=0.002) and rms == pytest.approx(5.0, rel=0.3)
    assert _tilt_lines(identify_wind(flow_only, segment_length=256, tip_tilt_pol=tt, line_false_alarm=1e-300)) == []


# --------------------------------------------------------------------------- plate-reset comb
def _comb(period: float, rms: float, rng, t: np.ndarray) -> np.ndarray:
    """(T, 2) real series of period ``period`` frames: random harmonics falling as h^-1.5 (a reset plate's tilt)."""
    h = np.arange(1, int(period // 2))
    c = (rng.standard_normal((h.size, 2)) + 1j * rng.standard_normal((h.size, 2))) / h[:, None] ** 1.5
    x = np.real(np.exp(2j * np.pi * np.outer(t, h) / period) @ c)
    return rms * x / x.std(axis=0)


def test_periodic_component_finds_a_fractional_period_and_spares_a_line():
    t = np.arange(4096)
    rng = np.random.default_rng(0)
    comb = _comb(800 / 3, 4.0, rng, t)  # 160 subap / 0.6 subap/frame: not a whole number of frames
    line = 0.5 * np.sqrt(2) * np.cos(2 * np.pi * 0.0213 * t)
    x = comb + line[:, None] + 0.3 * rng.standard_normal((t.size, 2))
    from pfc_core.vibrations import periodic_component, reset_comb_period

    period, share = reset_comb_period(x, 160 / 0.606)  # the guess from a wind 1 % off
    assert period == pytest.approx(800 / 3, abs=1.0 / 15) and share > 0.95
    left = x - periodic_component(x, period)[0]
    assert np.std(left - line[:, None] - (x - comb - line[:, None])) < 0.1 * np.std(comb)  # the comb is gone
    assert np.dot(left[:, 0], line) / np.dot(line, line) == pytest.approx(1.0, abs=0.1)  # the line is not


def test_reset_comb_period_is_found_when_the_guess_fits_one_period_fewer():
    """T = 8 periods exactly; a guess 0.3 % long fits only 7: the search must still reach the true period."""
    from pfc_core.vibrations import reset_comb_period

    t = np.arange(4096)
    rng = np.random.default_rng(2)
    x = _comb(512.0, 4.0, rng, t) + 0.3 * rng.standard_normal((t.size, 2))
    period, share = reset_comb_period(x, 512 * 1.003)
    assert period == pytest.approx(512.0, abs=1.0 / 8) and share > 0.99


def test_reset_comb_period_refuses_a_series_without_one():
    from pfc_core.vibrations import reset_comb_period

    walk = np.cumsum(np.random.default_rng(1).standard_normal((4096, 2)), axis=0)
    period, share = reset_comb_period(walk, 640.0)
    assert period is None and share < 0.5
    assert reset_comb_period(walk, 2000.0) == (None, 0.0)  # fewer than three periods: not tried


def test_plate_reset_comb_is_masked_not_reported(synthetic):
    """A reset plate's tilt comb (period 40 / 0.25 = 160 frames) makes 'lines' at its harmonics; with the
    plate length the slow loop confirms the comb on the data, removes it and reports no line."""
    t = np.arange(synthetic.shape[0])
    rng = np.random.default_rng(1)
    tt = _comb(160.0, 4.0, rng, t) + 0.3 * rng.standard_normal((t.size, 2))
    bare = identify_wind(synthetic, segment_length=256, tip_tilt_pol=tt)
    harmonics = [v for v in bare.vibrations if isinstance(v.target, str)]
    assert harmonics and bare.reset_combs == ()
    for v in harmonics:  # every one of them is a harmonic of 1/160, to the Welch resolution
        assert abs(v.frequency_cycles_per_frame * 160 - round(v.frequency_cycles_per_frame * 160)) * 256 / 160 < 1
    masked = identify_wind(synthetic, segment_length=256, tip_tilt_pol=tt, plate_length_subap=40)
    assert [v for v in masked.vibrations if isinstance(v.target, str)] == []
    ((period, share),) = masked.reset_combs
    assert period == pytest.approx(160.0, abs=0.1) and share > 0.95
    assert "plate-reset comb masked" in masked.message


def test_line_between_comb_harmonics_is_found_and_notched(synthetic):
    """A tip line 0.0013 cycles/frame from a harmonic of a strong comb (period 400 frames) is buried in it
    unless the comb is masked; then it is found, and the tilt predictor's notch is at least 0.05 deep."""
    t = np.arange(synthetic.shape[0])
    rng = np.random.default_rng(3)
    tt = _comb(400.0, 4.0, rng, t) + 0.3 * rng.standard_normal((t.size, 2))
    tt[:, 0] += 0.5 * np.sqrt(2) * np.cos(2 * np.pi * 0.0213 * t)
    bare = identify_wind(synthetic, segment_length=256, tip_tilt_pol=tt)
    assert not [v for v in bare.vibrations if isinstance(v.target, str)]
    res = identify_wind(synthetic, segment_length=256, tip_tilt_pol=tt, plate_length_subap=100)
    (line,) = [v for v in res.vibrations if isinstance(v.target, str)]
    assert line.target == "tip" and line.frequency_cycles_per_frame == pytest.approx(0.0213, abs=0.002)
    assert line.rms_nm == pytest.approx(0.5 * np.sqrt(np.mean((np.arange(N) - (N - 1) / 2) ** 2)), rel=0.2)
    tilt = coefficients_from_identification(res, 2).coefficients.tip_tilt
    e = np.abs(TipTiltLqg(tilt).etf([line.frequency_cycles_per_frame]))
    assert e[0, 0] <= 0.05 and e[0, 1] > 0.2  # the notch on tip only (the tilt's static layer gives ~0.3 here)


# --------------------------------------------------------------------------- closed loop on the paper's bench
@pytest.fixture(scope="module")
def paper():
    from services.config import load_config

    return load_config("configs/paper.toml")


TIP = {"target": "tip", "frequency_cycles_per_frame": 0.07, "rms_nm": 5.0, "linewidth_cycles_per_frame": 0.001}


def _report(r):
    """Print the case's numbers (shown by ``pytest -rA``; docs/REPRODUCE.md quotes them)."""
    keep = ("label", "wind_error", "false_layers", "alias_counts", "rms_residual_wfs_nm_pfc", "rms_residual_wfs_nm_pfc_vib")
    print({k: r.get(k) for k in keep}, r["message"])
    for ln in r["lines"]:
        print(ln)


def _check_controlled(r, etf_max=0.1, ratio_min=10.0):
    _report(r)
    assert r["false_layers"] == 0 and r["wind_error"] < 0.005, r["message"]
    for ln in r["lines"]:
        assert ln["reported_frequency_error"] is not None and ln["reported_frequency_error"] < 0.002, r["message"]
        assert ln["line_power_ratio"] >= ratio_min, ln
        assert ln["measured_etf_pfc_vib"] <= etf_max, ln
        # the measured ETF agrees with the model's (within 50 %: telemetry estimate, finite run)
        assert ln["measured_etf_pfc_vib"] == pytest.approx(ln["model_etf_pfc_vib"], rel=0.5), ln
    assert r["rms_residual_wfs_nm_pfc_vib"] < r["rms_residual_wfs_nm_pfc"]


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_paper_tip_line_is_found_and_controlled(paper):
    from services.offline.reproduce_vibration import run_case

    r = run_case(paper, [TIP])
    assert [v["target"] for v in r["reported"]] == ["tip"]
    _check_controlled(r)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_paper_two_lines_tip_and_a_mode(paper):
    from services.offline.reproduce_vibration import run_case

    mode = {"target": [6, 4], "frequency_cycles_per_frame": 0.23, "rms_nm": 5.0, "linewidth_cycles_per_frame": 0.001}
    r = run_case(paper, [TIP, mode])
    assert sorted(str(v["target"]) for v in r["reported"]) == ["[6, 4]", "tip"]
    _check_controlled(r)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("f0", [0.15, 0.3, 0.45])
def test_paper_tip_line_anywhere_in_band(paper, f0):
    from services.offline.reproduce_vibration import run_case

    _check_controlled(run_case(paper, [dict(TIP, frequency_cycles_per_frame=f0)]))


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_paper_tip_line_among_the_plate_reset_harmonics(paper):
    """At 0.02 cycles/frame a 5 nm tip line sits among the plate's reset harmonics (every 0.25 / 160 =
    1/640 cycles/frame, one 0.0003 away) and the tilt's continuum: the slow loop masks the comb it
    expects from the identified wind (confirmed on the data), finds the line on tip and no harmonic,
    and the tilt predictor controls it (docs/VIBRATIONS.md)."""
    from services.offline.reproduce_vibration import run_case

    r = run_case(paper, [dict(TIP, frequency_cycles_per_frame=0.02)])
    assert [v["target"] for v in r["reported"]] == ["tip"], r["reported"]
    assert r["reset_comb_periods_frames"] == [pytest.approx(640.0, abs=1.0)]
    _check_controlled(r)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_paper_line_near_a_frozen_flow_peak(paper):
    """Mode (6, 0) turns at -0.0417 cycles/frame; a line at +-0.05 has its -0.05 image 2 bins from that peak.

    The wind is still found without a false layer; the line is found from its mirror image
    (the one under the frozen-flow peak is hidden) and reported on the right mode.
    """
    from services.offline.reproduce_vibration import run_case

    line = {"target": [6, 0], "frequency_cycles_per_frame": 0.05, "rms_nm": 5.0, "linewidth_cycles_per_frame": 0.001}
    r = run_case(paper, [line])
    _report(r)
    assert r["false_layers"] == 0 and r["wind_error"] < 0.005, r["message"]
    assert r["lines"][0]["reported_frequency_error"] is not None and r["lines"][0]["reported_frequency_error"] < 0.002


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_paper_wind_faster_than_nyquist_aliases_recognised(paper):
    """0.6 subap/frame: aliases are attributed to the layer, the wind is found, the mode line too, and
    nothing else: the plate's reset comb (period 160 / 0.6 = 266.7 frames, harmonics every 0.00375
    cycles/frame in the tilt) is masked, so none of its harmonics is reported as a tip/tilt line."""
    from services.offline.reproduce_vibration import run_case

    line = {"target": [6, 4], "frequency_cycles_per_frame": 0.23, "rms_nm": 5.0, "linewidth_cycles_per_frame": 0.001}
    r = run_case(paper, [line], wind=(0.6, 0.0))
    _report(r)
    assert "refused" in r or (r["false_layers"] == 0 and r["wind_error"] < 0.005), r["message"]
    assert sum(r["alias_counts"]) > 0
    assert [v["target"] for v in r["reported"]] == [[6, 4]], r["reported"]  # no false line, on a mode or tip/tilt
    assert r["reset_comb_periods_frames"] == [pytest.approx(800 / 3, abs=0.5)]
    assert r["lines"][0]["reported_frequency_error"] < 0.002


def test_cli_windid_json_lists_the_lines_beside_the_layers(tmp_path, synthetic, capsys):
    import json

    from services.cli import main
    from tests.test_windid import _write_recording

    rec = tmp_path / "rec.h5"
    _write_recording(rec, np.fft.rfft2(synthetic).astype(np.complex64))
    assert main(["windid", str(rec), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["layers"]) == 1
    (line,) = summary["vibrations"]
    assert line["target"] == [5, 3]
    assert line["frequency_cycles_per_frame"] == pytest.approx(0.2, abs=0.002)
    assert line["rms_nm"] == pytest.approx(5.0, rel=0.15)
    assert summary["alias_counts"] and summary["alias_counts"][0] >= 0
