"""Fourier Wind Identification on synthetic frozen flow generated here.

Two independent forward models: a screen periodic on the grid rotated by the
exact Fourier shift, and a 36-wide window on a larger periodic screen
translating behind it (docs/METHOD.md P10: not a per-mode rotation), both with white
WFS-like noise. A third, with integer shifts by slicing, pins the sign of the
velocity without using any Fourier shift at all.
"""

import numpy as np
import pytest

import helpers
from pfc_core.fourier import FourierGrid
from pfc_core.wind_model import coefficients_from_identification, model_from_identification
from pfc_core.windid import WindIdError, identify_wind

N = 36
T = 2048
NOISE_NM = 10.0
RMS_NM = 180.0


def kolmogorov_screen(m: int, rng, outer: float = 60.0) -> np.ndarray:
    """Periodic von Karman-like screen, unit *expected* rms (so layer powers are exact shares)."""
    return helpers.von_karman_screen(m, rng, outer_scale_px=outer, unit_rms=True)


def periodic_flow(velocities, powers, rng, frames=T, noise=NOISE_NM) -> np.ndarray:
    """Screens periodic on the N grid, each rotated exactly: phi(x - v t)."""
    out = np.zeros((frames, N, N))
    fx = np.fft.rfftfreq(N)
    fy = np.fft.fftfreq(N)
    t = np.arange(frames)[:, None, None]
    for v, p in zip(velocities, powers):
        spec = np.fft.rfft2(kolmogorov_screen(N, rng)) * RMS_NM * np.sqrt(p / sum(powers))
        rot = np.exp(-2j * np.pi * (fx[None, None, :] * v[0] + fy[None, :, None] * v[1]) * t)
        out += np.fft.irfft2(spec[None] * rot, s=(N, N))
    return out + noise * rng.standard_normal(out.shape)


def windowed_plate(velocities, powers, rng, frames=T, noise=NOISE_NM, m=128, chunk=256) -> np.ndarray:
    """An N x N window on m x m periodic screens translating behind it (sub-pixel Fourier shifts)."""
    out = np.zeros((frames, N, N))
    fx = np.fft.rfftfreq(m)
    fy = np.fft.fftfreq(m)
    for v, p in zip(velocities, powers):
        spec = (np.fft.rfft2(kolmogorov_screen(m, rng)) * RMS_NM * np.sqrt(p / sum(powers))).astype(np.complex64)
        for t0 in range(0, frames, chunk):
            t = np.arange(t0, min(frames, t0 + chunk))[:, None, None]
            rot = np.exp(-2j * np.pi * (fx[None, None, :] * v[0] + fy[None, :, None] * v[1]) * t)
            rows = np.fft.ifft(spec[None] * rot.astype(np.complex64), axis=1)[:, :N, :]
            out[t0 : t0 + t.shape[0]] += np.fft.irfft(rows, n=m, axis=2)[:, :, :N]
    return out + noise * rng.standard_normal(out.shape)


def sliding_plate(rng, frames=T, noise=NOISE_NM) -> np.ndarray:
    """Integer motion toward +x by slicing (no Fourier shift): frame t at x is the plate at x - t."""
    plate = RMS_NM * kolmogorov_screen(256, rng)[:N]
    plate = np.concatenate([plate, plate], axis=1)  # periodic along x, long enough to slide
    x0 = 256 + 128
    out = np.stack([plate[:, (x0 - t) % 256 : (x0 - t) % 256 + N] for t in range(frames)])
    return out + noise * rng.standard_normal(out.shape)


def speed_error(layer, v) -> float:
    return float(np.hypot(*(np.subtract(layer.velocity_subap_per_frame, v))))


@pytest.fixture(scope="module")
def periodic_result():
    pol = periodic_flow([(0.25, 0.0)], [1.0], np.random.default_rng(10))
    return identify_wind(pol, segment_length=256)


@pytest.fixture(scope="module")
def windowed_pol():
    return windowed_plate([(0.25, 0.0)], [1.0], np.random.default_rng(11))


@pytest.fixture(scope="module")
def windowed_result(windowed_pol):
    return identify_wind(windowed_pol, segment_length=256)


@pytest.mark.parametrize("which", ["periodic_result", "windowed_result"])
def test_single_layer_recovered(which, request):
    r = request.getfixturevalue(which)
    assert r.found, r.message
    assert len(r.layers) == 1, r.message
    lay = r.layers[0]
    assert speed_error(lay, (0.25, 0.0)) <= 0.005
    assert lay.diagnostics.metric >= 0.95
    assert lay.velocity_subap_per_frame[0] > 0  # moving toward +x gives +vx
    assert 0.0 <= lay.diagnostics.metric <= 1.0 and lay.power_fraction == pytest.approx(1.0)
    # the paper's mode (6, 0): peak at -6 * 0.25 / 36 = -0.0417 cycles/frame
    g = FourierGrid(N)
    row, col, _ = g.index(6, 0)
    f = r.peak_freq[row, col]
    assert np.nanmin(np.abs(f - (-6 * 0.25 / 36))) < 0.5 / r.segment_length
    assert r.matched[0, row, col]
    # masks are consistent: matched modes are possible and counted once
    assert not np.any(r.best_matched & ~r.best_possible)
    assert not np.any(r.best_possible & ~r.counted)
    # diagnostics: metric map has the grid's shape and peaks near the wind
    assert r.metric_map.shape == (r.vy_grid.size, r.vx_grid.size)
    iy, ix = np.unravel_index(np.nanargmax(r.metric_map), r.metric_map.shape)
    assert abs(r.vx_grid[ix] - 0.25) <= 0.03 and abs(r.vy_grid[iy]) <= 0.03


def test_sign_pinned_by_slicing_without_fourier_shift():
    pol = sliding_plate(np.random.default_rng(12), frames=1024)
    r = identify_wind(pol, segment_length=128, velocity_max=1.2, velocity_step=0.03)
    assert r.found, r.message
    assert speed_error(r.layers[0], (1.0, 0.0)) <= 0.01
    # and the phase transposed (motion toward +y) gives +vy
    r2 = identify_wind(np.ascontiguousarray(pol.transpose(0, 2, 1)), segment_length=128, velocity_max=1.2,
                       velocity_step=0.03)
    assert speed_error(r2.layers[0], (0.0, 1.0)) <= 0.01


def test_modes_input_gives_the_same_answer(windowed_pol, windowed_result):
    modes = np.fft.rfft2(windowed_pol).astype(np.complex64)
    r = identify_wind(modes, segment_length=256)
    assert len(r.layers) == 1
    assert speed_error(r.layers[0], windowed_result.layers[0].velocity_subap_per_frame) < 1e-3


def test_telemetry_lost_in_bursts_still_gives_the_wind(windowed_pol, windowed_result):
    """Frames that never arrived (zeros, flagged) cost Welch segments, not the identification."""
    modes = np.fft.rfft2(windowed_pol).astype(np.complex64)
    valid = np.ones(T, dtype=bool)
    for start in (300, 900, 1500):  # three bursts of 80 lost frames
        valid[start: start + 80] = False
    # whatever the missing frames hold is never used: loud junk there, taken as data, hides the wind
    rng = np.random.default_rng(3)
    junk = 10 * np.abs(modes).max() * (rng.standard_normal(modes.shape) + 1j * rng.standard_normal(modes.shape))
    holed = np.where(valid[:, None, None], modes, junk.astype(np.complex64))
    assert not identify_wind(holed, segment_length=256).found
    r = identify_wind(holed, segment_length=256, valid=valid)
    assert r.found and len(r.layers) == 1, r.message
    assert speed_error(r.layers[0], (0.25, 0.0)) <= 0.005
    assert speed_error(r.layers[0], windowed_result.layers[0].velocity_subap_per_frame) <= 0.002
    # the services' path (assembly.identify_and_design, as the wind-ID worker calls it) passes the mask on
    from services.assembly import identify_and_design
    from services.config import load_config

    result, outcome, _ = identify_and_design(load_config("configs/paper.toml"), holed, valid=valid)
    assert result.found and outcome.coefficients is not None, result.message
    assert speed_error(result.layers[0], (0.25, 0.0)) <= 0.005
    with pytest.raises(WindIdError, match="one flag per frame"):
        identify_wind(holed, segment_length=256, valid=valid[:-1])
    with pytest.raises(WindIdError, match="without gaps"):
        identify_wind(holed, segment_length=256, valid=valid, tip_tilt_pol=np.zeros((T, 2)))


@pytest.mark.parametrize("generator", [periodic_flow, windowed_plate])
def test_two_layers_two_to_one(generator):
    v1, v2 = (0.25, 0.0), (-0.1, 0.2)
    pol = generator([v1, v2], [2.0, 1.0], np.random.default_rng(13))
    r = identify_wind(pol, segment_length=256)
    assert len(r.layers) == 2, r.message
    strong, weak = r.layers  # sorted by power share
    assert speed_error(strong, v1) <= 0.01
    assert speed_error(weak, v2) <= 0.01
    assert strong.power_fraction == pytest.approx(2 / 3, abs=0.1)
    assert strong.power_fraction + weak.power_fraction == pytest.approx(1.0)
    assert min(strong.diagnostics.metric, weak.diagnostics.metric) >= 0.7


def test_static_plate_gives_no_layer_and_no_coefficients():
    rng = np.random.default_rng(14)
    plate = RMS_NM * kolmogorov_screen(N, rng)
    pol = plate[None] + NOISE_NM * rng.standard_normal((T, N, N))
    r = identify_wind(pol, segment_length=256)
    assert not r.found and "no frozen flow" in r.message
    out = coefficients_from_identification(r, 2)
    assert out.coefficients is None and "no frozen flow" in out.reason
    with pytest.raises(WindIdError, match="no wind layer"):
        model_from_identification(r)


def test_pure_noise_gives_no_layer_and_no_coefficients():
    pol = NOISE_NM * np.random.default_rng(15).standard_normal((T, N, N))
    r = identify_wind(pol, segment_length=256)
    assert not r.found and r.message
    assert coefficients_from_identification(r, 2).coefficients is None
    # noise floor: white noise of 10 nm per point is N^2 * 100 per mode (unnormalised FFT)
    g = FourierGrid(N)
    inner = ~g.self_conjugate_mask & ~g.piston_mask
    np.testing.assert_allclose(np.median(r.noise_variance[inner]), N**2 * NOISE_NM**2, rtol=0.1)


def test_coefficients_from_identified_wind(windowed_result):
    out = coefficients_from_identification(windowed_result, 2, version=3)
    cs = out.coefficients
    assert cs is not None, out.reason
    cs.validate(n=N, delay_frames=2)
    assert cs.kind == "pfc" and cs.version == 3 and cs.n_layers == 2
    assert cs.wind_layers[0].velocity_subap_per_frame[0] == pytest.approx(0.25, abs=0.005)
    g = FourierGrid(N)
    row, col, _ = g.index(6, 0)
    # wind layer of mode (6, 0) rotates at -0.0417 cycles/frame, |alpha| from the fit
    a = cs.alphas[1, row, col]
    assert np.angle(a) / (2 * np.pi) == pytest.approx(-6 * 0.25 / 36, abs=0.5 / 256)
    assert 0.95 <= abs(a) <= 0.9998
    # static layer real; modes with no usable peak fall back to static only (zero wind power)
    assert np.all(cs.alphas[0].imag == 0)
    m = out.model
    assert np.all(m.driving_variance[1][g.nyquist_mask] == 0)
    assert np.all(m.driving_variance[0][m.controlled] > 0)
    assert not m.controlled[g.piston_mask].any()


def test_a_priori_wind_builds_a_model_without_identified_layers(windowed_result):
    from pfc_core.coefficients import WindLayer

    out = coefficients_from_identification(windowed_result, 1, layers=[WindLayer((0.25, 0.0), 1.0)])
    assert out.coefficients is not None, out.reason
    assert out.coefficients.delay_frames == 1


def test_identified_layers_are_wind_layers_with_their_diagnostics(windowed_result):
    import dataclasses

    from pfc_core.coefficients import LayerDiagnostics, WindLayer
    from pfc_core.fourier import MAX_ALPHA_MAGNITUDE
    from pfc_core.peaks import ALPHA_MIN

    lay = windowed_result.layers[0]
    assert type(lay) is WindLayer and isinstance(lay.diagnostics, LayerDiagnostics)
    d = lay.diagnostics
    assert 0 < d.n_matched <= d.n_possible and d.metric == pytest.approx(d.n_matched / d.n_possible)
    # the layer's |alpha| is the fitted median, clamped into the fitted range
    assert lay.alpha_magnitude == pytest.approx(float(np.clip(d.fitted_alpha_magnitude, ALPHA_MIN, MAX_ALPHA_MAGNITUDE)))
    # diagnostics are not part of the model: not compared, not serialised
    assert lay == dataclasses.replace(lay, diagnostics=None)
    assert WindLayer.from_dict(lay.to_dict()) == lay and "diagnostics" not in lay.to_dict()
    # the designed set carries the modelled layers; an identified layer given back as a-priori is the same model
    out = coefficients_from_identification(windowed_result, 2)
    again = coefficients_from_identification(windowed_result, 2, layers=list(windowed_result.layers))
    np.testing.assert_array_equal(out.coefficients.alphas, again.coefficients.alphas)
    np.testing.assert_array_equal(out.coefficients.gains, again.coefficients.gains)
    with pytest.raises(WindIdError, match="WindLayer"):
        model_from_identification(windowed_result, layers=[{"velocity_subap_per_frame": (0.25, 0.0)}])


def test_measurement_gain_scales_the_model(windowed_result):
    m1 = model_from_identification(windowed_result)
    m2 = model_from_identification(windowed_result, measurement_gain=0.5)
    np.testing.assert_allclose(m2.driving_variance[1], 4 * m1.driving_variance[1])
    np.testing.assert_allclose(m2.noise_variance, m1.noise_variance)


@pytest.mark.parametrize(
    "pol, kwargs, match",
    [
        (np.zeros((100, N, N)), {}, "too few frames"),
        (np.zeros((600, N, N)), {"aperture": np.zeros((N, N), bool)}, "aperture is empty"),
        (np.zeros((600, N, N)), {"aperture": np.ones((N, N - 2), bool)}, "aperture must be"),
        (np.zeros((600, N)), {}, "must be \\(T, N, N\\)"),
        (np.zeros((600, N, N - 2)), {}, "square"),
        (np.zeros((600, N, N), complex), {}, "half-plane"),
        (np.zeros((600, N, N)), {"max_layers": 6}, "max_layers"),
    ],
)
def test_bad_input_is_a_clear_error(pol, kwargs, match):
    with pytest.raises(WindIdError, match=match):
        identify_wind(pol, **kwargs)


def test_nan_frames_are_named():
    pol = np.zeros((600, N, N))
    pol[37, 3, 4] = np.nan
    with pytest.raises(WindIdError, match="NaN.*frame 37"):
        identify_wind(pol)


# --------------------------------------------------------------------------- bench simulator telemetry
@pytest.fixture(scope="module")
def bench_run():
    """A 2048-frame closed loop on the paper's bench, for the tests marked slow that use it."""
    from services.offline.runner import run_closed_loop
    from services.config import load_config

    cfg = load_config("configs/paper.toml")
    run = run_closed_loop(cfg, "integrator", wind=(0.25, 0.0), frames=2048, progress=False)
    return cfg, run


@pytest.mark.slow
def test_bench_closed_loop_telemetry(bench_run):
    cfg, run = bench_run
    r = identify_wind(run.telemetry["pol"], segment_length=256)
    assert r.found, r.message
    lay = r.layers[0]
    assert speed_error(lay, (0.25, 0.0)) <= 0.005
    assert lay.diagnostics.metric >= 0.95


@pytest.mark.slow
def test_end_to_end_identified_pfc_close_to_true_wind_pfc(bench_run):
    from services.offline.runner import run_closed_loop
    from services import assembly

    cfg, run = bench_run
    r = identify_wind(run.telemetry["pol"], segment_length=256)
    ftr = assembly.build_reconstructor(cfg)
    out = coefficients_from_identification(
        r, cfg.system.delay_frames, controlled=ftr.controlled, measurement_gain=assembly.measurement_gain(ftr)
    )
    assert out.coefficients is not None, out.reason
    frames = 2048
    rms = {}
    for name, kw in {
        "integrator": dict(controller="integrator"),
        "true": dict(controller="pfc"),
        "identified": dict(controller="pfc", coefficients=out.coefficients),
    }.items():
        res = run_closed_loop(cfg, wind=(0.25, 0.0), frames=frames, progress=False, **kw)
        rms[name] = res.summary["rms_residual_wfs_nm"]
        if name == "identified":
            assert res.summary["stable"], (res.summary["unstable_modes"][:8], rms)
    gain_true = rms["integrator"] - rms["true"]
    gain_id = rms["integrator"] - rms["identified"]
    assert gain_true > 0
    assert gain_id >= 0.9 * gain_true, rms


# --------------------------------------------------------------------------- command line
def _write_recording(path, modes):
    from services.recording import RecordingWriter

    cfg_text = open("configs/paper.toml").read()
    with RecordingWriter(path, cfg_text, "test", {"pol": (modes.shape[1:], np.complex64)}) as w:
        w.append_block("pol", np.arange(modes.shape[0]), modes)


def test_cli_windid_writes_figures_and_a_loadable_coefficient_set(tmp_path, windowed_pol, capsys):
    import json

    from services.cli import main
    from services.wire import load_coefficients

    rec = tmp_path / "rec.h5"
    _write_recording(rec, np.fft.rfft2(windowed_pol).astype(np.complex64))
    out = tmp_path / "out"
    assert main(["windid", str(rec), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["found"] and len(summary["layers"]) == 1
    assert summary["layers"][0]["velocity_subap_per_frame"][0] == pytest.approx(0.25, abs=0.005)
    for name in ("metric_matching.png", "metric_map.png", "windid.json"):
        assert (out / name).stat().st_size > 1000
    cs = load_coefficients(out / "coefficients.msgpack", n=N, delay_frames=2)
    assert cs.kind == "pfc"


def test_cli_windid_on_noise_says_so_and_writes_no_coefficients(tmp_path, capsys):
    from services.cli import main

    rec = tmp_path / "noise.h5"
    noise = NOISE_NM * np.random.default_rng(16).standard_normal((1024, N, N))
    _write_recording(rec, np.fft.rfft2(noise).astype(np.complex64))
    out = tmp_path / "out"
    assert main(["windid", str(rec), "--out", str(out)]) == 1
    text = capsys.readouterr().out
    assert "no frozen flow" in text and "no coefficient set" in text
    assert not (out / "coefficients.msgpack").exists()
    assert (out / "metric_matching.png").exists()
