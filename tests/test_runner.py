"""The offline runner and the telemetry analysis on a tiny scenario (N = 16, a few hundred frames)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench_sim.analysis import etf_disagreement, measured_etf, rms_timeline, temporal_psd
from services.offline.runner import run_closed_loop, with_overrides
from services.config import ConfigError, load_config_text
from services.recording import open_recording

TINY = """
[system]
grid_size = 16
pupil_diameter_subap = 16.0
delay_frames = 2

[bench.atmosphere]
total_rms_nm = 100.0
plate_length_subap = 32
outer_scale_subap = 30.0
seed = 5

[[bench.atmosphere.layers]]
velocity_subap_per_frame = [0.25, 0.0]
power_fraction = 1.0

[bench.wfs]
oversampling = 2
noise_rms_nm = 3.0

[bench.camera]
stack_every_frames = 25
padding = 2
"""


@pytest.fixture(scope="module")
def tiny():
    return load_config_text(TINY, "tiny")


@pytest.fixture(scope="module")
def still_runs(tiny):
    """Open and closed loop (integrator) on a still plate, 300 frames."""
    open_ = run_closed_loop(tiny, "integrator", wind=(0.0, 0.0), frames=300, open_loop=True)
    closed = run_closed_loop(tiny, "integrator", wind=(0.0, 0.0), frames=300)
    return open_, closed


SUMMARY_FIELDS = (
    "rms_total_wfs_nm", "rms_residual_wfs_nm", "rms_residual_true_nm", "strehl_peak", "strehl_marechal",
    "far_field_rms_nm", "clip_counts", "frames_per_s", "stable", "diverged_at_frame", "unstable_modes",
    "scenario", "software_version", "frames", "controller",
    "rms_residual_wfs_mean_per_frame_nm", "rms_residual_wfs_no_reset_nm", "plate_reset_frames",
)


def test_summary_fields_and_calibrated_open_loop(still_runs, tiny):
    open_, closed = still_runs
    for r in (open_, closed):
        missing = [f for f in SUMMARY_FIELDS if f not in r.summary]
        assert not missing, missing
        json.dumps(r.summary)  # JSON-able as written by `pfc bench run`
        assert r.summary["scenario"]["grid_size"] == 16
        assert r.summary["software_version"].startswith("pfc-rtc")
    # Open loop on a still plate: the WFS sees the calibrated total (atmosphere + noise),
    # and the residual is the total.
    s = open_.summary
    assert s["controller"] == "open-loop"
    # (the total takes its tilt from noise-free open-loop slopes, the residual from the noisy ones)
    assert s["rms_total_wfs_nm"] == pytest.approx(s["rms_residual_wfs_nm"], rel=2e-3)
    assert s["rms_residual_wfs_nm"] == pytest.approx(np.hypot(100.0, 3.0), rel=0.05)


def test_integrator_converges_on_a_still_plate(still_runs):
    open_, closed = still_runs
    rms = closed.telemetry["rms_wfs_nm"]
    assert rms[0] == pytest.approx(open_.telemetry["rms_wfs_nm"][0], rel=1e-6)  # same bench, same first frame
    # Leaky integrator (g 0.25, leak 0.99, delay 2) on a constant phase: the steady-state
    # error is (1 - leak) / (1 - leak + g) ~ 4 % of the phase, plus noise (~3 nm and its
    # propagation) -- far below the 100 nm total, and the tail is flat.
    tail = rms[200:]
    assert np.sqrt(np.mean(tail**2)) < 12.0
    assert closed.summary["rms_residual_wfs_nm"] < 0.15 * open_.summary["rms_residual_wfs_nm"]
    assert closed.summary["stable"] and closed.summary["diverged_at_frame"] is None
    # The true residual includes what the WFS cannot see, so it is never below the WFS one by much
    assert closed.summary["rms_residual_true_nm"] > 0.5 * closed.summary["rms_residual_wfs_nm"]
    assert 0 < closed.summary["strehl_peak"] <= 1.0


def test_same_seed_same_result(tiny):
    a = run_closed_loop(tiny, "integrator", frames=120)
    b = run_closed_loop(tiny, "integrator", frames=120)
    np.testing.assert_array_equal(a.telemetry["residual"], b.telemetry["residual"])
    assert a.summary["rms_residual_wfs_nm"] == b.summary["rms_residual_wfs_nm"]
    c = run_closed_loop(with_overrides(tiny, {"bench.wfs.seed": 99}), "integrator", frames=120)
    assert not np.array_equal(a.telemetry["residual"], c.telemetry["residual"])


def test_three_statistics_and_plate_resets(tiny):
    # 0.25 subap/frame on a 32-subaperture plate: a reset every 128 frames.
    r = run_closed_loop(tiny, "integrator", frames=400)
    s = r.summary
    assert s["plate_reset_frames"] == [128, 256, 384]
    rms = r.telemetry["rms_wfs_nm"]
    skip = s["skip_frames"]
    assert s["rms_residual_wfs_nm"] == pytest.approx(np.sqrt(np.mean(rms[skip:] ** 2)))
    assert s["rms_residual_wfs_mean_per_frame_nm"] == pytest.approx(np.mean(rms[skip:]))
    keep = np.ones(rms.size, bool)
    keep[:skip] = False
    for f in (128, 256, 384):
        keep[f - 40 : f + 41] = False
    assert s["rms_residual_wfs_no_reset_nm"] == pytest.approx(np.sqrt(np.mean(rms[keep] ** 2)))
    # Jensen: the mean of the per-frame RMS never exceeds their quadrature
    assert s["rms_residual_wfs_mean_per_frame_nm"] <= s["rms_residual_wfs_nm"]
    # the resets are the frames the integrator cannot follow: leaving them out lowers the residual
    assert s["rms_residual_wfs_no_reset_nm"] < s["rms_residual_wfs_nm"]
    assert run_closed_loop(tiny, "integrator", wind=(0.0, 0.0), frames=200).summary["plate_reset_frames"] == []


def test_atmosphere_seed_changes_the_screen_only(tiny):
    a = run_closed_loop(tiny, "integrator", frames=120, open_loop=True)
    b = run_closed_loop(tiny, "integrator", frames=120, open_loop=True, atmosphere_seed=6)
    assert b.summary["scenario"]["seeds"]["atmosphere"] == 6
    assert not np.allclose(a.telemetry["pol"], b.telemetry["pol"])
    # same statistics: the total is calibrated whatever the screen
    assert b.summary["rms_total_wfs_nm"] == pytest.approx(a.summary["rms_total_wfs_nm"], rel=0.25)


def test_diverging_run_is_reported_not_raised(tiny):
    # Integrator gain 1.9 with a two-frame delay is far outside its stability region (g < 1).
    hot = with_overrides(tiny, {"controller.integrator.gain": 1.9, "controller.integrator.leak": 1.0})
    r = run_closed_loop(hot, "integrator", frames=400)
    assert r.summary["stable"] is False
    assert r.summary["diverged_at_frame"] is not None and r.summary["frames"] < 400


def test_recording_written_by_the_runner(tiny, tmp_path):
    path = tmp_path / "telemetry.h5"
    r = run_closed_loop(tiny, "integrator", frames=64, record=path)
    rec = open_recording(path)
    frames, res = rec.stream("residual")
    assert res.shape == (64, 16, 9) and res.dtype == np.complex64
    np.testing.assert_array_equal(frames, np.arange(64))
    np.testing.assert_array_equal(res, r.telemetry["residual"])
    assert rec.config().system.grid_size == 16
    assert rec.metadata["summary"]["frames"] == 64


def test_bad_arguments_name_the_problem(tiny):
    with pytest.raises(ValueError, match="controller must be one of"):
        run_closed_loop(tiny, "pid", frames=10)
    with pytest.raises(ConfigError, match="unknown configuration field 'system.nope'"):
        with_overrides(tiny, {"system.nope": 1})
    with pytest.raises(ConfigError, match="delay_frames"):
        run_closed_loop(tiny, "integrator", delay_frames=7, frames=10)
    with pytest.raises(ConfigError, match="noise_rms_nm"):
        load_config_text(TINY.replace("noise_rms_nm = 3.0", "noise_rms_nm = -1.0"))
    with pytest.raises(ConfigError, match="pupil_diameter_subap"):
        load_config_text(TINY.replace("pupil_diameter_subap = 16.0", "pupil_diameter_subap = 20.0"))


# --------------------------------------------------------------------------- analysis
def test_measured_etf_of_a_known_filter_matches_its_closed_form():
    # "open loop": white complex noise; "closed loop": the same through e[n] = x[n] - 0.9 x[n-2],
    # whose power ETF is |1 - 0.9 exp(-4 i pi f)|^2 (zeros at f = 0 and 1/2 -> depth 0.01).
    rng = np.random.default_rng(3)
    x = rng.normal(size=16384) + 1j * rng.normal(size=16384)
    e = x.copy()
    e[2:] -= 0.9 * x[:-2]
    f, m = measured_etf(e[2:], x[2:], 256)
    model = np.abs(1 - 0.9 * np.exp(-4j * np.pi * f)) ** 2
    assert np.all(np.diff(f) > 0) and f[0] == -0.5
    assert etf_disagreement(f, m, model, fmax=0.5) < 1.25
    assert m[np.argmin(np.abs(f))] < 0.03  # the notch at f = 0 is resolved


def test_psd_peak_sign_follows_the_rotation():
    t = np.arange(2048)
    f0 = -6 * 0.25 / 36  # the paper's mode (6, 0) at 0.25 subap/frame
    f, p = temporal_psd(np.exp(2j * np.pi * f0 * t), 256)
    assert abs(f[np.argmax(p)] - f0) <= 1 / 256


def test_rms_timeline_parseval_and_aperture():
    rng = np.random.default_rng(1)
    maps = rng.normal(size=(5, 16, 16))
    modes = np.fft.rfft2(maps)
    ref = maps.reshape(5, -1).std(axis=1)
    np.testing.assert_allclose(rms_timeline(modes), ref, rtol=1e-10)
    ap = np.zeros((16, 16), bool)
    ap[4:12, 4:12] = True
    np.testing.assert_allclose(rms_timeline(modes, ap), maps[:, 4:12, 4:12].reshape(5, -1).std(axis=1), rtol=1e-10)


# --------------------------------------------------------------------------- budget
def test_mirror_fit_reproduces_mirror_surfaces_and_leaves_the_rest():
    from bench_sim.budget import mirror_fit, time_delay_term
    from bench_sim.mirrors import box_upsampler

    n, os_ = 8, 2
    m = n * os_ + 1
    rng = np.random.default_rng(0)
    u = box_upsampler(n, os_)
    pos = np.arange(m) / os_ - n / 2
    plane = np.broadcast_to(pos[None, :], (m, m))  # a tilt: not a periodic tweeter surface
    surf = u @ rng.normal(size=(n, n)) @ u.T + 3.0 * plane
    fit = mirror_fit(surf[None], n, os_, plane[None])
    np.testing.assert_allclose(fit[0], surf, atol=1e-6 * np.abs(surf).max())
    # without the tilt mirror the plane cannot be fitted: a residual remains
    assert np.abs(mirror_fit(surf[None], n, os_)[0] - surf).max() > 0.1
    assert time_delay_term(5.0, 3.0) == pytest.approx(4.0)
    assert time_delay_term(3.0, 5.0) is None  # still plate worse than moving: undefined, not 0
