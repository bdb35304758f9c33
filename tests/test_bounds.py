"""The clairvoyant and causal-oracle bounds (bench_sim.bounds) and the three residual statistics."""

from __future__ import annotations

import numpy as np
import pytest

from bench_sim.analysis import residual_statistics, rms_timeline
from bench_sim.bounds import (causal_oracle_timeline, clairvoyant_timeline, predict_slopes, wfs_residual_timeline,
                              wfs_truth)
from services.assembly import build_bench, lmmse_coefficients, measurement_gain
from services.config import load_config_text
from services.offline.runner import run_closed_loop, with_overrides
from tests.test_runner import TINY

WIND = (0.25, 0.0)
FRAMES = 512


@pytest.fixture(scope="module")
def tiny():
    return load_config_text(TINY, "tiny")


@pytest.fixture(scope="module")
def truth(tiny):
    bench = build_bench(tiny, camera=False)
    s, v = wfs_truth(bench, FRAMES)
    return bench, s, v


# --------------------------------------------------------------------------- the three statistics
def test_three_statistics_on_a_synthetic_series():
    # 10 frames skipped (huge values, must not count), then alternating 3 / 4 nm, and a 100 nm spike
    # of 3 frames at a reset at frame 50 (guard 2: frames 48..52 are left out of the no-reset value)
    t = np.full(100, 1e6)
    t[10:] = np.where(np.arange(90) % 2 == 0, 3.0, 4.0)
    t[49:52] = 100.0
    t[60] = np.nan  # a missing frame is ignored, not a zero
    s = residual_statistics(t, 10, [50], guard_frames=2)
    kept = np.r_[t[10:60], t[61:]]
    assert s["quadrature_nm"] == pytest.approx(np.sqrt(np.mean(kept**2)))
    assert s["mean_per_frame_nm"] == pytest.approx(np.mean(kept))
    clean = np.r_[t[10:48], t[53:60], t[61:]]
    assert set(np.unique(clean)) == {3.0, 4.0}
    assert s["no_reset_nm"] == pytest.approx(np.sqrt(np.mean(clean**2)))
    # the values by hand: 89 frames, of which 3 are 100 nm
    n3 = np.sum(kept == 3.0)
    n4 = np.sum(kept == 4.0)
    assert s["quadrature_nm"] == pytest.approx(np.sqrt((9 * n3 + 16 * n4 + 3 * 1e4) / 89))
    assert s["mean_per_frame_nm"] == pytest.approx((3 * n3 + 4 * n4 + 300) / 89)
    # nothing left: None, not an error
    assert residual_statistics(t[:5], 10)["quadrature_nm"] is None


# --------------------------------------------------------------------------- the clairvoyant
def test_open_loop_timeline_is_the_runners(tiny, truth):
    """The bounds' WFS residual is the runner's definition: flat mirrors give the open-loop run, frame by frame."""
    bench, s, v = truth
    ol = wfs_residual_timeline(bench.reconstructor, bench.aperture, s + v, None)
    run = run_closed_loop(tiny, "integrator", wind=WIND, frames=128, open_loop=True, keep_modes=False)
    np.testing.assert_allclose(ol[:128], run.telemetry["rms_wfs_nm"], rtol=1e-5)


def test_clairvoyant_without_noise_leaves_only_what_the_mirrors_cannot_make(truth):
    bench, s, v = truth
    ftr, ap = bench.reconstructor, bench.aperture
    zero = np.zeros_like(v)
    total = wfs_residual_timeline(ftr, ap, s, None)
    # every mode the WFS sees is commandable: nothing is left
    assert np.max(clairvoyant_timeline(ftr, ap, s, zero)) < 1e-9 * np.max(total)
    # mirrors that cannot make |k| or |l| >= 5: the residual is exactly those modes of the atmosphere
    # (Parseval on the full-grid pupil, the tip/tilt mirror takes the mean slopes)
    from pfc_core.fourier import FourierGrid

    grid = FourierGrid(ftr.n)
    commandable = (np.abs(grid.k) < 5) & (np.abs(grid.l) < 5)
    fit = clairvoyant_timeline(ftr, ap, s, zero, commandable)
    modes = np.stack([ftr.reconstruct_modes(np.ascontiguousarray(f[0]), np.ascontiguousarray(f[1])) for f in s])
    expected = rms_timeline(np.where(commandable, 0, modes))
    assert ap.all()
    np.testing.assert_allclose(fit, expected, rtol=1e-9)
    assert np.all(fit > 0.05 * total)


def test_clairvoyant_is_the_reconstructed_noise(tiny, truth):
    """With every mode commandable its residual is each frame's noise through the FTR: the calibrated 3 nm."""
    bench, s, v = truth
    cl = clairvoyant_timeline(bench.reconstructor, bench.aperture, s, v)
    per_frame = [bench.wfs_measured_rms(f[0], f[1]) for f in v[:64]]
    np.testing.assert_allclose(cl[:64], per_frame, rtol=1e-9)
    assert residual_statistics(cl, 0)["quadrature_nm"] == pytest.approx(tiny.bench.wfs.noise_rms_nm, rel=0.05)


# --------------------------------------------------------------------------- the oracle's predictor
def test_predictions_are_causal_at_the_delay_and_restart_after_a_reset(tiny, truth):
    bench, s, v = truth
    resets = bench.atmosphere.reset_frames(FRAMES)
    assert list(resets) == [128, 256, 384]
    cs = lmmse_coefficients(tiny, np.zeros((FRAMES, 16, 9), np.complex64), None, WIND, pol_slopes=s.astype(np.float32))
    D, p = cs.delay_frames, cs.history_frames
    base = predict_slopes(cs, s, resets)
    k = 200
    bumped = s.copy()
    bumped[k] += 50.0 * np.random.default_rng(1).standard_normal(s[k].shape) * bench.aperture
    changed = np.flatnonzero(np.any(predict_slopes(cs, bumped, resets) != base, axis=(1, 2, 3)))
    # frame k shapes the predictions of frames k + D .. k + D + p - 1 and no other
    assert changed.min() == k + D and changed.max() == k + D + p - 1
    # a frame just before a reset shapes nothing after it: the history restarts on the new screen
    f = 256
    bumped = s.copy()
    bumped[f - 1] += 50.0
    changed = np.flatnonzero(np.any(predict_slopes(cs, bumped, resets) != base, axis=(1, 2, 3)))
    assert changed.max() == f - 1 + D  # the prediction made from frame f - 1 itself, then nothing
    # without the reset list the old screen's history is used across the jump
    changed = np.flatnonzero(np.any(predict_slopes(cs, bumped, []) != predict_slopes(cs, s, []), axis=(1, 2, 3)))
    assert changed.max() == f - 1 + D + p - 1


# --------------------------------------------------------------------------- the ordering
@pytest.fixture(scope="module")
def ordering(tiny, truth):
    bench, s, v = truth
    ftr, ap = bench.reconstructor, bench.aperture
    resets = bench.atmosphere.reset_frames(FRAMES)
    skip = 100
    stats = {"clairvoyant": residual_statistics(clairvoyant_timeline(ftr, ap, s, v), skip, resets)}
    oracle, _ = causal_oracle_timeline(ftr, ap, s, v, velocity_subap_per_frame=WIND,
                                       delay_frames=tiny.system.delay_frames, measurement_gain=measurement_gain(ftr),
                                       reset_frames=resets, geometry=tiny.system.reconstructor)
    stats["causal oracle"] = residual_statistics(oracle, skip, resets)
    for kind in ("integrator", "pfc"):
        stats[kind] = residual_statistics(run_closed_loop(tiny, kind, wind=WIND, frames=FRAMES,
                                                          keep_modes=False).telemetry["rms_wfs_nm"], skip, resets)
    # the learned predictor, trained on another screen, tested on this one
    train = run_closed_loop(tiny, "integrator", wind=WIND, frames=FRAMES, atmosphere_seed=6, keep_pol_slopes=True)
    t = train.telemetry
    cs = lmmse_coefficients(tiny, t["pol"], t["tilt_pol_wfs"], WIND, pol_slopes=t["pol_slopes"])
    stats["lmmse"] = residual_statistics(run_closed_loop(tiny, "lmmse", wind=WIND, frames=FRAMES, coefficients=cs,
                                                         keep_modes=False).telemetry["rms_wfs_nm"], skip, resets)
    return stats


@pytest.mark.parametrize("stat", ["quadrature_nm", "mean_per_frame_nm", "no_reset_nm"])
def test_bounds_are_ordered_below_every_causal_controller(ordering, stat):
    """clairvoyant <= causal oracle <= every controller, on each statistic (2 % statistical tolerance)."""
    cl, orc = ordering["clairvoyant"][stat], ordering["causal oracle"][stat]
    assert cl <= orc * 1.02, (cl, orc)
    for kind in ("integrator", "pfc", "lmmse"):
        assert orc <= ordering[kind][stat] * 1.02, (kind, orc, ordering[kind][stat])
    # and the bounds are not vacuous: the oracle sits well below the integrator
    assert orc < 0.8 * ordering["integrator"][stat]


def test_the_oracle_is_not_the_clairvoyant(ordering):
    """The plate's resets cannot be predicted: on all frames the oracle stays above the noise floor."""
    assert ordering["causal oracle"]["quadrature_nm"] > 1.1 * ordering["clairvoyant"]["quadrature_nm"]


def test_the_oracle_needs_the_loops_delay(tiny, truth):
    """Its horizon is the loop's delay: one frame more to bridge is a strictly larger residual (no-reset frames)."""
    bench, s, v = truth
    ftr, ap = bench.reconstructor, bench.aperture
    resets = bench.atmosphere.reset_frames(FRAMES)
    values = []
    for d in (1, 2, 3):
        t, info = causal_oracle_timeline(ftr, ap, s, v, velocity_subap_per_frame=WIND, delay_frames=d,
                                         measurement_gain=measurement_gain(ftr), reset_frames=resets,
                                         geometry=tiny.system.reconstructor)
        values.append(residual_statistics(t, 100, resets)["no_reset_nm"])
    assert values[0] < values[1] < values[2], values
