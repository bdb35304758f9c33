"""`pfc reproduce --quick` on a tiny scenario writes the report, the results and every figure."""

from __future__ import annotations

import json

import pytest

from services.cli import main
from tests.test_runner import TINY

FIGURES = ("fig1_rms_timelines.png", "fig2_etf.png", "fig3_psd.png", "fig4_wrong_wind.png",
           "fig5_delays.png", "fig6_psf_profile.png", "fig8_predictor.png")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("reproduce")
    cfg = d / "tiny.toml"
    cfg.write_text(TINY)
    out = d / "out"
    rc = main(["reproduce", "--config", str(cfg), "--out", str(out), "--quick", "--frames", "128", "--workers", "2"])
    return rc, out


def test_quick_reproduce_writes_report_results_and_figures(quick_run):
    rc, out = quick_run
    assert rc == 0
    for name in FIGURES:
        p = out / name
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    report = (out / "REPORT.md").read_text()
    for needle in ("Calibration", "Integrator versus PFC", "Error transfer functions", "Temporal PSDs",
                   "wrong wind", "Delays", "Error budget", "16x16 phase grid", "pfc-rtc", "Acceptance",
                   "learned predictor", "causal oracle", "clairvoyant"):
        assert needle in report, needle
    res = json.loads((out / "results.json").read_text())
    assert res["scenario"]["grid_size"] == 16
    assert res["software_version"].startswith("pfc-rtc")
    assert res["frames_per_run"] == 128
    # every run's summary carries the scenario and the software version
    assert all(r["software_version"].startswith("pfc-rtc") for r in res["runs"].values())
    assert set(res["acceptance"]) >= {"calibration_total_180nm", "ratio_integrator_over_pfc_ge_3",
                                      "etf_6_0_notch_le_1e-2", "direction_errors_le_45deg_stable"}
    # calibration is measured, not copied: the tiny scenario's total is its own 100 nm
    assert res["calibration"]["plate_still_total_wfs_nm"] == pytest.approx(100.0, rel=0.03)


def test_quick_reproduce_shows_the_predictor_against_the_bounds(quick_run):
    """Experiment 8: the predictor, trained on another screen, beside integrator, PFC and both bounds."""
    _, out = quick_run
    e8 = json.loads((out / "results.json").read_text())["experiment8"]
    assert e8["train_seed"] != e8["test_seed"] == 5
    (wind,) = e8["winds"]
    rows = {r["label"]: r for r in wind["rows"]}
    assert set(rows) == {"integrator", "PFC", "lmmse", "causal oracle", "clairvoyant"}
    stats = ("rms_residual_wfs_nm", "rms_residual_wfs_mean_per_frame_nm", "rms_residual_wfs_no_reset_nm")
    for r in rows.values():
        assert all(r[s] is not None and r[s] > 0 for s in stats), r
        assert r["ratio_to_integrator"]["rms_residual_wfs_nm"] == pytest.approx(
            rows["integrator"]["rms_residual_wfs_nm"] / r["rms_residual_wfs_nm"])
    # the clairvoyant is the calibrated WFS noise (3 nm), the oracle between it and every controller
    assert rows["clairvoyant"]["rms_residual_wfs_nm"] == pytest.approx(3.0, rel=0.1)
    assert wind["bounds_ordered"]
    acc = json.loads((out / "results.json").read_text())["acceptance"]
    assert acc["bounds_ordered_every_wind"] and acc["lmmse_trained_on_another_seed"]
    # the predictor's set was trained in the worker, on the training run's frames
    run = json.loads((out / "results.json").read_text())["runs"]["lmmse_0.25,0"]
    assert run["controller"] == "lmmse" and run["lmmse_training"]["frames"] == e8["train_frames"]
    assert run["lmmse_steered_by"] == [0.25, 0.0]


def test_bench_run_cli_writes_summary_and_telemetry(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "run"
    rc = main(["bench", "run", "--config", str(cfg), "--controller", "integrator", "--frames", "64",
               "--wind", "0.1,0.05", "--out", str(out), "--json", "--no-progress"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 64 and s["scenario"]["layers"][0]["velocity_subap_per_frame"] == [0.1, 0.05]
    from services.recording import open_recording

    rec = open_recording(out / "telemetry.h5")
    assert rec.config().bench.atmosphere.layers[0].velocity_subap_per_frame == (0.1, 0.05)


def test_bad_scenario_fails_at_start_naming_the_field(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(TINY.replace("[bench.wfs]", "[bench.wfs]\nnoise_rmss_nm = 1.0"))
    assert main(["bench", "run", "--config", str(cfg), "--frames", "10"]) == 2
    err = capsys.readouterr().err
    assert "bench.wfs.noise_rmss_nm" in err


def test_modal_psd_units_obey_parseval_against_the_map_variance():
    """fig. 3's PSD in nm²/(cycles/frame): twice its integral (mode + Hermitian partner) is the variance
    of the map the mode makes, computed on the map itself."""
    import numpy as np

    from bench_sim.analysis import temporal_psd
    from services.offline.reproduce import modal_psd_nm2_per_cpf

    n, seg, frames, k = 16, 64, 512, 3
    amplitude_nm, f_cpf = 7.0, -5 / seg  # a frozen-flow-like component moving toward +x
    t = np.arange(frames)[:, None, None]
    x = np.arange(n)[None, None, :]
    maps = 2 * amplitude_nm * np.cos(2 * np.pi * k * x / n - 2 * np.pi * f_cpf * t) * np.ones((1, n, 1))
    grid_variance = float(np.mean(maps**2))
    modes = np.fft.rfft2(maps)[:, 0, k]  # unnormalised, as the telemetry
    f, p = temporal_psd(modes, seg)
    s = modal_psd_nm2_per_cpf(p, n, seg)
    df = 1.0 / seg
    assert np.isclose(2 * s.sum() * df, grid_variance, rtol=1e-9), (2 * s.sum() * df, grid_variance)
    # the power sits at the component's frequency: X(t) = N² A exp(-2 pi i f t) for this wave
    assert np.isclose(f[np.argmax(s)], -f_cpf)
    # white noise: the integral estimates the amplitude's mean square
    rng = np.random.default_rng(0)
    noise = (rng.normal(size=8192) + 1j * rng.normal(size=8192)) * n**2  # |X/N²|² has mean 2
    _, pn = temporal_psd(noise, seg)
    assert abs(modal_psd_nm2_per_cpf(pn, n, seg).sum() * df - 2.0) < 0.1
