"""Phase plates: statistics, scaling, reproducibility, translation, reset period."""

import numpy as np
import pytest

from bench_sim.atmosphere import AtmosphereError, PhasePlate, fft_screen
from services.assembly import build_bench
from bench_sim.wfs import ShackHartmann
from pfc_core.fourier import FourierGrid
from services.config import load_config_text


def _radial_psd(screens):
    n = screens.shape[-1]
    p = np.mean(np.abs(np.fft.fft2(screens)) ** 2, axis=0)
    f = np.fft.fftfreq(n)
    fr = np.hypot(f[:, None], f[None, :])
    bins = np.arange(1, n // 2) / n
    idx = np.digitize(fr.ravel(), bins)
    prof = np.bincount(idx, p.ravel(), minlength=len(bins) + 1) / np.maximum(
        np.bincount(idx, minlength=len(bins) + 1), 1)
    centres = 0.5 * (bins[:-1] + bins[1:])
    return centres, prof[1:len(bins)]


def test_kolmogorov_psd_slope():
    rng = np.random.default_rng(0)
    s = np.stack([fft_screen((128, 128), 1.0, np.inf, rng, subharmonic_levels=0) for _ in range(8)])
    f, prof = _radial_psd(s)
    sel = (f > 0.03) & (f < 0.3)
    slope = np.polyfit(np.log(f[sel]), np.log(prof[sel]), 1)[0]
    assert slope == pytest.approx(-11 / 3, abs=0.15)


def _structure_function(screens, lags):
    return np.array([np.mean((screens[:, :, r:] - screens[:, :, :-r]) ** 2) for r in lags])


def test_structure_function_kolmogorov_and_von_karman():
    rng = np.random.default_rng(1)
    lags = np.array([2, 4, 8, 16])
    kol = np.stack([fft_screen((256, 256), 1.0, np.inf, rng, subharmonic_levels=3) for _ in range(6)])
    d = _structure_function(kol, lags)
    slope = np.polyfit(np.log(lags), np.log(d), 1)[0]
    # Kolmogorov D(r) ~ r^(5/3); subharmonics keep the low-frequency power.
    assert slope == pytest.approx(5 / 3, abs=0.12)
    # A short outer scale saturates the structure function at large lags.
    vk = np.stack([fft_screen((256, 256), 1.0, 10.0, rng, subharmonic_levels=3) for _ in range(6)])
    big = np.array([32, 64])
    dv = _structure_function(vk, big)
    assert np.log(dv[1] / dv[0]) / np.log(2) < 0.5


def test_subharmonics_restore_low_order_power():
    rng = np.random.default_rng(2)
    lags = [48]
    plain = np.stack([fft_screen((64, 64), 1.0, np.inf, rng, subharmonic_levels=0) for _ in range(20)])
    sub = np.stack([fft_screen((64, 64), 1.0, np.inf, rng, subharmonic_levels=3) for _ in range(20)])
    assert _structure_function(sub, lags)[0] > 1.3 * _structure_function(plain, lags)[0]


def test_same_seed_same_plate():
    a = PhasePlate(16, 2, 40, (0.1, 0.0), "reset", 30.0, seed=5)
    b = PhasePlate(16, 2, 40, (0.1, 0.0), "reset", 30.0, seed=5)
    c = PhasePlate(16, 2, 40, (0.1, 0.0), "reset", 30.0, seed=6)
    assert np.array_equal(a.raw, b.raw)
    assert not np.allclose(a.raw, c.raw)


def _plate_with_slopes(n, os_, length, v, boundary):
    p = PhasePlate(n, os_, length, v, boundary, 30.0, seed=3)
    p.prepare_slopes(ShackHartmann(n, os_).slope_field)
    return p


@pytest.mark.parametrize("boundary", ["reset", "wrap"])
@pytest.mark.parametrize("v, frames, shift", [((0.25, 0.0), 4, (0, 1)), ((0.1, 0.0), 20, (0, 2)),
                                               ((0.06, -0.08), 50, (-4, 3)), ((-0.3, 0.4), 10, (4, -3))])
def test_translation_moves_the_plate_any_direction(boundary, v, frames, shift):
    """phi(x - v t): after t frames the pattern has moved by v t (exact at whole subapertures)."""
    n = 12
    p = _plate_with_slopes(n, 4, 48, v, boundary)
    dy, dx = shift
    s0 = p.slopes(0)[0]
    st = p.slopes(frames)[0]
    ys, xs = slice(max(dy, 0), n + min(dy, 0)), slice(max(dx, 0), n + min(dx, 0))
    yo, xo = slice(max(-dy, 0), n + min(-dy, 0)), slice(max(-dx, 0), n + min(-dx, 0))
    np.testing.assert_allclose(st[ys, xs], s0[yo, xo], atol=1e-9)
    # Same for the fine phase the camera sees.
    f0, ft = p.window_phase(0), p.window_phase(frames)
    m = f0.shape[0]
    o = 4
    fys = slice(max(dy, 0) * o, m + min(dy, 0) * o)
    fxs = slice(max(dx, 0) * o, m + min(dx, 0) * o)
    fyo = slice(max(-dy, 0) * o, m + min(-dy, 0) * o)
    fxo = slice(max(-dx, 0) * o, m + min(-dx, 0) * o)
    np.testing.assert_allclose(ft[fys, fxs], f0[fyo, fxo], atol=1e-9)


def test_subpixel_position_is_between_neighbours():
    """At half a fine sample the slopes are the mean of the two neighbouring positions."""
    p = _plate_with_slopes(12, 4, 48, (0.125, 0.0), "reset")
    s1 = p.slopes(1)[0]  # half a fine sample (1/8 subap) from frame 0
    np.testing.assert_allclose(s1, 0.5 * (p.slopes(0)[0] + p.slopes(2)[0]), atol=1e-9)


@pytest.mark.parametrize("v, period", [((0.25, 0.0), 640), ((0.5, 0.0), 320), ((0.0, -0.25), 640)])
def test_reset_period_is_plate_length_over_speed(v, period):
    p = _plate_with_slopes(36, 2, 160, v, "reset")
    assert p.period_frames == pytest.approx(period)
    s0 = p.slopes(0)[0]
    np.testing.assert_allclose(p.slopes(period)[0], s0, atol=1e-12)
    step = (p.window_phase(period - 1) - p.window_phase(period)).std()
    typical = (p.window_phase(period - 2) - p.window_phase(period - 1)).std()
    assert step > 5 * typical  # the spike: the plate jumps back by its whole travel


def test_reset_window_is_never_periodic():
    """The travel stays inside the plate: no position repeats within one period."""
    p = _plate_with_slopes(36, 2, 160, (0.25, 0.0), "reset")
    s0 = p.slopes(0)[0]
    # After 36 subapertures of travel (144 frames) the window sees fresh turbulence.
    assert np.corrcoef(s0.ravel(), p.slopes(144)[0].ravel())[0, 1] < 0.3


def test_wrap_run_mode_6_0_peaks_at_paper_frequency():
    """Mode (6, 0) of the reconstructed measured slopes at 0.25 subap/frame peaks at -6*0.25/36."""
    cfg = load_config_text(
        "[bench.atmosphere]\nboundary='wrap'\n[bench.wfs]\noversampling=2\nnoise_rms_nm=0.0\n", "wrap")
    bench = build_bench(cfg, camera=False)
    rec = bench.reconstructor
    grid = FourierGrid(36)
    frames = 640
    series = np.empty(frames, dtype=complex)
    for t in range(frames):
        series[t] = grid.mode(rec.reconstruct_modes(*bench.open_loop_slopes(t)), 6, 0)
    spec = np.abs(np.fft.fft((series - series.mean()) * np.hanning(frames))) ** 2
    freqs = np.fft.fftfreq(frames)
    peak = freqs[np.argmax(spec)]
    assert peak == pytest.approx(-6 * 0.25 / 36, abs=1.0 / frames)
    assert peak < 0


def test_calibration_scales_to_total_rms():
    cfg = load_config_text(
        "[system]\ngrid_size=16\npupil_diameter_subap=16\n[bench.atmosphere]\ntotal_rms_nm=120\n"
        "plate_length_subap=40\n[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[0.2, 0.1]\n"
        "power_fraction=0.7\n[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[-0.1, 0.0]\n"
        "power_fraction=0.3\n[bench.wfs]\noversampling=2\n", "two layers")
    bench = build_bench(cfg, camera=False)
    for plate, share in zip(bench.atmosphere.layers, (0.7, 0.3)):
        ms = np.mean([bench.wfs_measured_rms(*plate.slopes(int(t))) ** 2 for t in plate.calibration_frames()])
        assert np.sqrt(ms) == pytest.approx(120 * np.sqrt(share), rel=1e-9)
    # Independent layers: the total is close to the configured one on average.
    frames = np.arange(0, 400, 10)
    tot = np.sqrt(np.mean([bench.wfs_measured_rms(*bench.open_loop_slopes(t)) ** 2 for t in frames]))
    assert tot == pytest.approx(120, rel=0.25)


def test_still_plate_measures_total_exactly():
    cfg = load_config_text("[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[0.0, 0.0]\n"
                           "[bench.wfs]\noversampling=2\n", "still")
    bench = build_bench(cfg, camera=False)
    assert bench.wfs_measured_rms(*bench.open_loop_slopes(0)) == pytest.approx(180.0, rel=1e-9)
    assert bench.wfs_measured_rms(*bench.open_loop_slopes(500)) == pytest.approx(180.0, rel=1e-9)


def test_bad_plate_arguments():
    with pytest.raises(AtmosphereError, match="boundary"):
        PhasePlate(16, 2, 40, (0.1, 0), "bounce")
    with pytest.raises(AtmosphereError, match="smaller than the pupil"):
        PhasePlate(16, 2, 10, (0.1, 0), "wrap")
    with pytest.raises(AtmosphereError, match="velocity"):
        PhasePlate(16, 2, 40, (np.nan, 0), "reset")


def test_inner_scale_follows_the_tatarskii_cut_off():
    # Same random draws with and without an inner scale: the PSD ratio must be
    # exp(-(f / f_m)^2) with f_m = 5.92 / (2 pi l0), and untouched at low f.
    shape, spacing, l0 = (256, 256), 0.25, 2.0
    plain = fft_screen(shape, spacing, 100.0, np.random.default_rng(7), subharmonic_levels=0)
    cut = fft_screen(shape, spacing, 100.0, np.random.default_rng(7), subharmonic_levels=0, inner_scale_subap=l0)
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(256, spacing), np.fft.fftfreq(256, spacing), indexing="ij"))
    ratio = np.abs(np.fft.fft2(cut)) ** 2 / np.maximum(np.abs(np.fft.fft2(plain)) ** 2, 1e-300)
    fm = 5.92 / (2 * np.pi * l0)
    sel = (f > 0) & (f < 1.5)
    np.testing.assert_allclose(ratio[sel], np.exp(-((f[sel] / fm) ** 2)), rtol=1e-6)


@pytest.mark.parametrize(
    "boundary, v, length, period",
    [("reset", (0.25, 0.0), 160, 640), ("reset", (0.3, 0.4), 40, 80), ("reset", (0.3, 0.0), 160, 1600),
     ("wrap", (0.2, 0.1), 40, 400), ("wrap", (-0.25, 0.0), 40, 160), ("reset", (0.0, 0.0), 40, 1),
     ("reset", (0.1 * np.sqrt(2), 0.0), 40, None)],
)
def test_repeat_period_of_the_window(boundary, v, length, period):
    p = PhasePlate(16, 2, length, v, boundary, 30.0, seed=1)
    assert p.repeat_frames() == period
    if period is not None:
        for f in (0, 7, period // 3):
            np.testing.assert_allclose(p.origin_fine(f + period), p.origin_fine(f), atol=1e-9)
        if period > 1:  # and no shorter period: the window is elsewhere half-way through
            assert not np.allclose(p.origin_fine(period // 2), p.origin_fine(0), atol=1e-9)


_TWO_LAYERS = (
    "[system]\ngrid_size=16\npupil_diameter_subap=16\n[bench.atmosphere]\nplate_length_subap=40\n"
    "boundary='{boundary}'\nstatic_aberration_rms_nm={static}\n"
    "[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[{v}]\npower_fraction=0.7\n"
    "[[bench.atmosphere.layers]]\nvelocity_subap_per_frame=[-0.25, 0.0]\npower_fraction=0.3\n"
    "[bench.wfs]\noversampling=2\nnoise_rms_nm=0\n"
)


@pytest.mark.parametrize("boundary, v, static, period",
                         [("wrap", "0.2, 0.1", 0.0, 800), ("reset", "0.3, 0.4", 20.0, 160)])
def test_slope_table_equals_the_per_frame_gather(boundary, v, static, period):
    """The tabulated open-loop slopes are the plates' bilinear gathers, over and past a period
    (wrap: lcm of 200, 400 and 160 frames; reset: lcm of 40 / 0.5 and 40 / 0.25)."""
    cfg = load_config_text(_TWO_LAYERS.format(boundary=boundary, v=v, static=static), "table")
    bench = build_bench(cfg, camera=False)
    atm = bench.atmosphere
    assert atm.table_frames == period and atm.table_nbytes == period * 2 * 16 * 16 * 8
    out = np.empty((2, 16, 16))
    for f in [0, 1, 5, period - 1, period, period + 3, 3 * period + 17, 10**6 + 1]:
        ref = sum(np.stack(p.slopes(f)) for p in list(atm.layers) + ([atm.static] if atm.static else []))
        # equal to the rounding of the window position (~1e-10 subap at frame 1e6)
        np.testing.assert_allclose(np.stack(atm.slopes(f)), ref, rtol=1e-8, atol=1e-8)
        sx, sy = atm.slopes(f, out=out)
        assert np.shares_memory(sx, out) and np.shares_memory(sy, out)
        np.testing.assert_allclose(out, ref, rtol=1e-8, atol=1e-8)
    # Too big for the budget: no table, the same slopes gathered per frame.
    small = build_bench(cfg, camera=False, open_loop_table_max_bytes=period * 2 * 16 * 16 * 8 - 1).atmosphere
    assert small.table_frames is None and small.table_nbytes == 0
    for f in [0, 3, period + 3]:
        np.testing.assert_allclose(np.stack(small.slopes(f)), np.stack(atm.slopes(f)), rtol=1e-12, atol=1e-9)


def test_no_table_without_a_repeat_period():
    # A reset plate moving along (0.2, 0.1): speed sqrt(0.05), no whole number of frames per travel.
    cfg = load_config_text(_TWO_LAYERS.format(boundary="reset", v="0.2, 0.1", static=0.0), "irrational")
    atm = build_bench(cfg, camera=False).atmosphere
    assert atm.repeat_frames() is None and atm.table_frames is None
