"""``pfc reproduce``: the paper's experiments on the simulated bench, beside the paper's numbers.

Experiments (Rudy et al. 2015, sections 2-4; docs/REPRODUCE.md):

0. Calibration, fixed before any controller is compared: plate still, loop
   open -> WFS-measured total (paper 180 nm); no atmosphere -> WFS noise
   (10 nm); integrator g 0.25 / leak 0.99 at 0.25 subap/frame, two-frame delay
   -> WFS-measured residual (35.0 nm, +-15 %).
1. Integrator versus PFC built for the true wind at 0.05, 0.125, 0.25
   subap/frame: RMS residual timelines, RMS and Strehl table.
2. ETFs measured from telemetry (closed-loop PSD / open-loop PSD) beside the
   model: mode (5, 5) with DC-only LQG, mode (6, 0) with PFC.
3. Temporal PSDs of modes k = 3, 6, 9, l = 0 without and with PFC.
4. PFC filters built for a wrong wind (magnitude; direction errors 15-180 deg).
5. Delays of 1, 2, 3 frames for integrator and PFC.
6. The error budget (the paper's table 2).
7. Vibration and aliasing analysis, lines controlled (services/offline/reproduce_vibration.py).
8. The learned predictor (kind ``lmmse``, trained on another atmosphere seed) against the
   integrator, PFC and the clairvoyant and causal-oracle bounds on the same screen, with its
   robustness to wind errors (services/offline/reproduce_lmmse.py).

Independent runs go to a process pool (both cores). Every output names the
scenario, the grid the mode numbers refer to and the software version.
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfc_core.fourier import frozen_flow_frequency

__all__ = ["PAPER", "reproduce", "Job", "run_jobs"]

#: The paper's numbers the report compares against.
PAPER = {
    "total_rms_nm": 180.0,
    "noise_rms_nm": 10.0,
    "integrator_rms_nm": 35.0,
    "pfc_rms_nm": 11.2,
    "ratio": 3.1,
    "integrator_strehl": 0.479,
    "pfc_strehl": 0.520,
    "etf_integrator_at_wind": 0.5,
    "etf_pfc_at_wind": 1e-3,
    "time_delay_integrator_nm": 40.5,
    "time_delay_pfc_nm": 8.1,
    "winds": (0.05, 0.125, 0.25),
}

#: Acceptance thresholds of the issue.
TARGETS = {
    "calibration_tolerance": 0.15,
    "ratio_min": 3.0,
    "delay_removed_min": 0.80,
    "etf_notch_max": 1e-2,
    "etf_agreement_factor": 2.0,
    "etf_fmax": 0.2,
    "direction_stable_up_to_deg": 45.0,
}

MODES_KEPT = ((5, 5), (6, 0), (3, 0), (9, 0))


@dataclass(frozen=True)
class Job:
    """One independent run: a key and the keyword arguments of :func:`run_closed_loop`."""

    key: str
    controller: str
    kwargs: dict = field(default_factory=dict)
    overrides: dict = field(default_factory=dict)


def _limit_threads() -> None:
    # Each worker is one core; BLAS/FFT threads would oversubscribe the machine.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _run_job(args: tuple) -> tuple[str, dict]:
    """Worker: run one job, return the compact result (summary, timelines, a few mode series)."""
    _limit_threads()
    from services.offline.runner import run_closed_loop, with_overrides
    from pfc_core.fourier import FourierGrid

    job, cfg, frames = args
    if job.overrides:
        cfg = with_overrides(cfg, job.overrides)
    kwargs, training = job.kwargs, None
    if job.controller == "bounds":  # not a run: the clairvoyant and causal oracle of this screen
        from services.offline.reproduce_lmmse import bounds_run

        return job.key, bounds_run(cfg, kwargs["wind"], frames)
    if job.controller == "lmmse":  # the predictor is trained here, on another screen (reproduce_lmmse)
        from services.offline.reproduce_lmmse import lmmse_run_kwargs

        kwargs = lmmse_run_kwargs(cfg, kwargs)
        training = kwargs["coefficients"].training
    res = run_closed_loop(cfg, job.controller, frames=frames, keep_modes=True, progress=False,
                          label=job.key, **kwargs)
    if training is not None:
        res.summary["lmmse_training"] = training
        res.summary["lmmse_steered_by"] = list(kwargs["coefficients"].velocity_subap_per_frame)
    t = res.telemetry
    grid = FourierGrid(cfg.system.grid_size)
    series = {}
    for k, l in MODES_KEPT:
        if max(abs(k), abs(l)) < grid.n // 2:
            series[f"{k},{l}"] = np.asarray(grid.mode(t["residual"], k, l))
    out = {
        "summary": res.summary,
        "rms_wfs_nm": t["rms_wfs_nm"],
        "rms_true_nm": t["rms_true_nm"],
        "rms_pol_nm": t["rms_pol_nm"],
        "series": series,
        "profile": (res.camera.get("profile_radius_lambda_over_d"), res.camera.get("profile")),
    }
    return job.key, out


def _jobs(quick: bool, cfg=None, frames: int | None = None) -> list[Job]:
    from services.offline.reproduce_lmmse import predictor_jobs

    winds = (0.25,) if quick else PAPER["winds"]
    # experiment 8's jobs first: the longest ones, so that the pool ends balanced
    jobs = [] if cfg is None else predictor_jobs(cfg, quick, frames=frames)
    jobs += [
        Job("cal_still_open", "integrator", {"wind": (0.0, 0.0), "open_loop": True}),
        Job("cal_noatm_open", "integrator", {"open_loop": True}, {"bench.atmosphere.enabled": False}),
        Job("open_0.25", "integrator", {"wind": (0.25, 0.0), "open_loop": True}),
        Job("dclqg_0.25", "dc-lqg", {"wind": (0.25, 0.0)}),
        Job("int_still", "integrator", {"wind": (0.0, 0.0)}),
        Job("pfc_still", "pfc", {"wind": (0.0, 0.0)}),
    ]
    for v in winds:
        jobs.append(Job(f"int_{v}", "integrator", {"wind": (v, 0.0)}))
        jobs.append(Job(f"pfc_{v}", "pfc", {"wind": (v, 0.0)}))
    wrong = [("mag_x0.5", (0.125, 0.0)), ("mag_x2", (0.5, 0.0))]
    for deg in ((45, 180) if quick else (15, 30, 45, 90, 180)):
        a = math.radians(deg)
        wrong.append((f"dir_{deg}", (0.25 * math.cos(a), 0.25 * math.sin(a))))
    for name, fw in wrong:
        jobs.append(Job(f"wrong_{name}", "pfc", {"wind": (0.25, 0.0), "filter_wind": fw}))
    for d in (1, 3):  # with the configured delay (2): fig. 5 always shows 1, 2 and 3
        jobs.append(Job(f"int_delay{d}", "integrator", {"wind": (0.25, 0.0), "delay_frames": d}))
        jobs.append(Job(f"pfc_delay{d}", "pfc", {"wind": (0.25, 0.0), "delay_frames": d}))
    return jobs


def _model_etf(cfg, controller: str, wind, mode, freqs, delay_frames=None) -> np.ndarray:
    """Model power ETF ``|ETF|^2`` of one mode, from the controller the loop actually runs."""
    from services.offline.runner import pfc_coefficients, with_overrides
    from pfc_core.fourier import FourierGrid
    from services.assembly import build_fast_loop

    over = {"bench.atmosphere.layers": [{"velocity_subap_per_frame": tuple(wind), "power_fraction": 1.0}]}
    if delay_frames:
        over["system.delay_frames"] = delay_frames
    c = with_overrides(cfg, over)
    coeffs = pfc_coefficients(c) if controller == "pfc" else None
    loop = build_fast_loop(c, controller, coeffs)
    e = loop.controller.etf(np.asarray(freqs))
    grid = FourierGrid(c.system.grid_size)
    return np.abs(grid.mode(e, *mode)) ** 2


# --------------------------------------------------------------------------- main entry
def reproduce(config: str | Path, out_dir: str | Path, *, frames: int | None = None, quick: bool = False,
              workers: int | None = None) -> Path:
    """Run the experiments and write ``REPORT.md``, ``results.json`` and the figures.

    Parameters
    ----------
    config : path
        The scenario (``configs/paper.toml``).
    out_dir : path
        Output directory (created).
    frames : int, optional
        Frames per run (default 4096, the paper's; 512 with ``quick``).
    quick : bool
        Fewer cases and short runs: a smoke test of the whole chain.
    workers : int, optional
        Processes (default: ``min(2, cpu_count)``).

    Returns
    -------
    Path of ``REPORT.md``.
    """
    from services.offline.runner import scenario_description
    from services.config import load_config
    from services.recording import software_version

    t_start = time.perf_counter()
    config = Path(config)
    cfg = load_config(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_frames = int(frames or (512 if quick else 4096))
    jobs = _jobs(quick, cfg, n_frames)
    n_workers = int(workers or min(2, os.cpu_count() or 1))
    runs, bounds = run_jobs(jobs, cfg, n_frames, n_workers)
    t_runs = time.perf_counter() - t_start
    bench_fps = _speed_benchmark(cfg, min(n_frames, 1024))

    ctx = _Context(cfg=cfg, config_path=config, out=out, runs=runs, frames=n_frames, quick=quick,
                   scenario=scenario_description(cfg), version=software_version())
    results: dict[str, Any] = {
        "scenario": ctx.scenario,
        "config_file": str(config),
        "software_version": ctx.version,
        "frames_per_run": n_frames,
        "quick": quick,
        "workers": n_workers,
    }
    results["calibration"] = _calibration(ctx)
    results["experiment1"] = _experiment1(ctx)
    results["experiment2"] = _experiment2(ctx)
    results["experiment3"] = _experiment3(ctx)
    results["experiment4"] = _experiment4(ctx)
    results["experiment5"] = _experiment5(ctx)
    results["experiment6"] = _experiment6(ctx)
    results["profile_figure"] = _psf_profiles(ctx)
    from services.offline.reproduce_vibration import vibration_experiment, vibration_report_md  # docs/VIBRATIONS.md

    results["experiment_vibration"] = vibration_experiment(ctx)
    from services.offline import reproduce_lmmse as e8

    lm_jobs = [j for j in jobs if j.controller == "lmmse"]
    results["experiment8"] = e8.predictor_experiment(
        runs, bounds, train_seed=lm_jobs[0].kwargs["train_seed"], test_seed=int(cfg.bench.atmosphere.seed),
        frames=n_frames, train_frames=lm_jobs[0].kwargs["train_frames"])
    results["experiment8"]["figure"] = e8.predictor_figure(runs, bounds, out, ctx.caption())
    results["experiment8"]["bounds_wall_s"] = {k: b["elapsed_s"] for k, b in bounds.items()}
    fps = [r["summary"]["frames_per_s"] for r in runs.values()]
    results["speed"] = {
        "runs": len(runs),
        "frames_total": int(sum(r["summary"]["frames"] for r in runs.values())),
        "benchmark_frames_per_s": bench_fps,
        "runner_frames_per_s_median": float(np.median(fps)),
        "runner_frames_per_s_min": float(np.min(fps)),
        "runs_wall_s": t_runs,
        "total_wall_s": time.perf_counter() - t_start,
    }
    results["acceptance"] = _acceptance(results)
    results["acceptance"].update(e8.acceptance(results["experiment8"]))
    results["runs"] = {k: r["summary"] for k, r in runs.items()}
    (out / "results.json").write_text(json.dumps(_jsonable(results), indent=2) + "\n")
    report = out / "REPORT.md"
    report.write_text(_report_md(ctx, results) + "\n" + vibration_report_md(results["experiment_vibration"]) + "\n"
                      + e8.predictor_report_md(results["experiment8"], results["experiment8"]["figure"]))
    return report


def run_jobs(jobs: list[Job], cfg, frames: int, workers: int | None = None) -> tuple[dict, dict]:
    """Run independent jobs on a process pool: ``(runs, bounds)``, each keyed by the job's key.

    ``runs`` holds the closed-loop runs (summary, timelines, a few mode series); ``bounds`` the
    clairvoyant / causal-oracle results (:func:`services.offline.reproduce_lmmse.bounds_run`).
    """
    n_workers = int(workers or min(2, os.cpu_count() or 1))
    runs: dict[str, dict] = {}
    bounds: dict[str, dict] = {}
    args = [(j, cfg, frames) for j in jobs]
    if n_workers > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("fork")) as ex:
            results = list(ex.map(_run_job, args))
    else:
        results = [_run_job(a) for a in args]
    for key, res in results:
        (bounds if res.get("kind") == "bounds" else runs)[key] = res
    return runs, bounds


def _speed_benchmark(cfg, frames: int) -> dict[str, float]:
    """Runner frames/s, one process, after the pool has finished (integrator and PFC, camera on)."""
    from services.offline.runner import run_closed_loop

    return {c: float(run_closed_loop(cfg, c, frames=frames, keep_modes=False, progress=False).summary["frames_per_s"])
            for c in ("integrator", "pfc")}


@dataclass
class _Context:
    cfg: Any
    config_path: Path
    out: Path
    runs: dict
    frames: int
    quick: bool
    scenario: dict
    version: str

    def s(self, key: str) -> dict:
        return self.runs[key]["summary"]

    def caption(self) -> str:
        n = self.cfg.system.grid_size
        return f"{self.config_path.name}, N={n} grid, {self.frames} frames/run, {self.version}"

    def save_figure(self, fig, name: str) -> None:
        """Lay out, write ``DIR/name`` and free the figure (every PNG of the report)."""
        import matplotlib.pyplot as plt

        fig.tight_layout()
        fig.savefig(self.out / name, dpi=110)
        plt.close(fig)


# --------------------------------------------------------------------------- experiments
def _within(value, target, tol) -> bool:
    return value is not None and abs(value - target) <= tol * target


def _calibration(ctx: _Context) -> dict:
    tol = TARGETS["calibration_tolerance"]
    total = ctx.s("cal_still_open")["rms_total_wfs_nm"]
    noise = ctx.s("cal_noatm_open")["rms_residual_wfs_nm"]
    integ = ctx.s("int_0.25")["rms_residual_wfs_nm"]
    target_total = ctx.cfg.bench.atmosphere.total_rms_nm
    target_noise = ctx.cfg.bench.wfs.noise_rms_nm
    return {
        "plate_still_total_wfs_nm": total, "target_total_nm": target_total,
        "plate_still_ok": _within(total, target_total, 0.02),
        "no_atmosphere_noise_wfs_nm": noise, "target_noise_nm": target_noise,
        "noise_ok": _within(noise, target_noise, 0.05) if target_noise else noise is not None and noise < 1e-6,
        "integrator_0.25_wfs_nm": integ, "paper_integrator_nm": PAPER["integrator_rms_nm"],
        "integrator_ok": _within(integ, PAPER["integrator_rms_nm"], tol),
        "integrator_true_nm": ctx.s("int_0.25")["rms_residual_true_nm"],
    }


def _experiment1(ctx: _Context) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    winds = [v for v in PAPER["winds"] if f"int_{v}" in ctx.runs]
    rows = []
    fig, axes = plt.subplots(len(winds), 1, figsize=(9, 2.6 * len(winds)), squeeze=False, sharex=True)
    for ax, v in zip(axes[:, 0], winds):
        ri, rp = ctx.runs[f"int_{v}"], ctx.runs[f"pfc_{v}"]
        si, sp = ri["summary"], rp["summary"]
        ax.plot(ri["rms_wfs_nm"], color="tab:green", lw=0.8,
                label=f"integrator g=0.25 leak=0.99: {_f(si['rms_residual_wfs_nm'])} nm")
        ax.plot(rp["rms_wfs_nm"], color="tab:blue", lw=0.8, label=f"PFC (true wind): {_f(sp['rms_residual_wfs_nm'])} nm")
        ax.set_ylabel("RMS residual (WFS) [nm]")
        ax.set_yscale("log")
        # plain numbers on the log axis (10, 20, 50, ... nm), not 2 x 10^1
        from matplotlib.ticker import FixedLocator, NullFormatter, ScalarFormatter

        ax.yaxis.set_major_locator(FixedLocator([5, 10, 20, 35, 50, 100, 200, 500, 1000]))
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_title(f"wind {v} subap/frame, delay {ctx.cfg.system.delay_frames} frames", fontsize=9)
        ax.legend(fontsize=8, loc="upper right")
        ratio = _ratio(si["rms_residual_wfs_nm"], sp["rms_residual_wfs_nm"])
        rows.append({
            "wind_subap_per_frame": v,
            "integrator_wfs_nm": si["rms_residual_wfs_nm"], "pfc_wfs_nm": sp["rms_residual_wfs_nm"],
            "integrator_true_nm": si["rms_residual_true_nm"], "pfc_true_nm": sp["rms_residual_true_nm"],
            "ratio_wfs": ratio,
            "integrator_strehl_peak": si["strehl_peak"], "pfc_strehl_peak": sp["strehl_peak"],
            "integrator_strehl_marechal": si["strehl_marechal"], "pfc_strehl_marechal": sp["strehl_marechal"],
            "integrator_stable": si["stable"], "pfc_stable": sp["stable"],
        })
    axes[-1, 0].set_xlabel("frame")
    fig.suptitle("RMS residual wavefront error (paper Fig. 'RMS residual': 35.0 nm -> 11.2 nm at 0.25)\n"
                 + ctx.caption(), fontsize=9)
    ctx.save_figure(fig, "fig1_rms_timelines.png")
    return {"figure": "fig1_rms_timelines.png", "rows": rows,
            "paper": {"integrator_nm": 35.0, "pfc_nm": 11.2, "ratio": 3.1, "strehl": [0.479, 0.520]}}


def _segment(frames: int) -> int:
    return int(min(256, 1 << int(np.floor(np.log2(max(16, frames // 8))))))


def _experiment2(ctx: _Context) -> dict:
    import matplotlib.pyplot as plt

    from bench_sim.analysis import etf_disagreement, measured_etf

    seg = _segment(ctx.frames)
    open_ = ctx.runs["open_0.25"]["series"]
    res: dict[str, Any] = {"segment_length": seg, "figure": "fig2_etf.png"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    wind = (0.25, 0.0)
    n = ctx.cfg.system.grid_size
    f_wind = float(frozen_flow_frequency(6, 0, wind, n))  # the paper's mode (6, 0)
    cases = [("5,5", "dclqg_0.25", "dc-lqg", axes[0], "DC-only LQG"), ("6,0", "pfc_0.25", "pfc", axes[1], "PFC")]
    for mode, key, ctrl, ax, name in cases:
        if mode not in open_:
            continue
        f, m = measured_etf(ctx.runs[key]["series"][mode], open_[mode], seg)
        k, l = (int(x) for x in mode.split(","))
        try:
            model = _model_etf(ctx.cfg, ctrl, wind, (k, l), f)
        except Exception as exc:  # noqa: BLE001 - report, do not lose the run
            model = None
            res[f"model_error_{mode}"] = repr(exc)
        ax.semilogy(f, m, color="tab:blue" if ctrl == "pfc" else "tab:green", lw=1.0, label=f"measured, {name}")
        if model is not None:
            ax.semilogy(f, model, color="tab:red", lw=1.0, label=f"model, {name}")
        entry: dict[str, Any] = {"mode": [k, l], "controller": ctrl}
        if ctrl == "pfc":
            fi, mi = measured_etf(ctx.runs["int_0.25"]["series"][mode], open_[mode], seg)
            ax.semilogy(fi, mi, color="tab:green", lw=0.8, alpha=0.7, label="measured, integrator")
            ax.axvline(f_wind, color="tab:red", ls=":", lw=1, label=f"wind {f_wind:.3f} cycles/frame")
            j = int(np.argmin(np.abs(f - f_wind)))
            near = slice(max(0, j - 1), j + 2)
            entry.update({
                "wind_frequency": f_wind,
                "measured_at_wind": float(m[j]), "measured_min_near_wind": float(np.min(m[near])),
                "model_at_wind": None if model is None else float(model[j]),
                "integrator_measured_at_wind": float(mi[j]),
                "paper_pfc_at_wind": PAPER["etf_pfc_at_wind"], "paper_integrator_at_wind": PAPER["etf_integrator_at_wind"],
            })
            excl = [(0.0, 2.5 / seg), (f_wind, 2.5 / seg)]
        else:
            excl = [(0.0, 2.5 / seg)]
        if model is not None:
            entry["max_disagreement_factor_below_0.2"] = etf_disagreement(
                f, m, model, fmax=TARGETS["etf_fmax"], exclude=excl)
        res[mode] = entry
        ax.set_xlabel("temporal frequency [cycles/frame]")
        ax.set_ylabel("power ETF (PSD closed / PSD open)")
        ax.set_title(f"mode (k={k}, l={l}) on the N={n} grid, wind 0.25 subap/frame", fontsize=9)
        ax.set_xlim(-0.5, 0.5)
        ax.legend(fontsize=7)
    fig.suptitle("Error transfer functions from telemetry vs model (paper: PFC notch 0.5 -> 1e-3 at -0.042)\n"
                 + ctx.caption(), fontsize=9)
    ctx.save_figure(fig, "fig2_etf.png")
    return res


def modal_psd_nm2_per_cpf(power_per_bin: np.ndarray, n: int, segment_length: int) -> np.ndarray:
    """Power per bin of an unnormalised-FFT mode series -> PSD of its amplitude in nm²/(cycles/frame).

    A half-plane mode ``X`` of the unnormalised ``rfft2`` of an N x N map in
    nm is ``N²`` times the complex amplitude of that Fourier component, so
    the amplitude's power is ``|X|² / N⁴`` (nm²). Dividing the power per bin
    (whose sum estimates the variance, :func:`bench_sim.analysis.temporal_psd`)
    by the bin width ``1/segment_length`` cycles/frame gives a density.
    Two-sided convention (complex series, frequencies in [-1/2, 1/2)):
    ``sum(S) / segment_length`` = mean square of the amplitude, and by
    Parseval the grid variance carried by the mode and its Hermitian partner
    is twice that (once for a self-conjugate mode).
    """
    return np.asarray(power_per_bin) * segment_length / float(n) ** 4


def _experiment3(ctx: _Context) -> dict:
    import matplotlib.pyplot as plt

    from bench_sim.analysis import temporal_psd

    seg = _segment(ctx.frames)
    n = ctx.cfg.system.grid_size
    modes = [m for m in ("3,0", "6,0", "9,0") if m in ctx.runs["int_0.25"]["series"]]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    res: dict[str, Any] = {"figure": "fig3_psd.png", "modes": {}}
    colors = ("tab:blue", "tab:orange", "tab:purple")
    for ax, key, title in ((axes[0], "int_0.25", "integrator (no PFC)"), (axes[1], "pfc_0.25", "PFC")):
        for mode, c in zip(modes, colors):
            f, p = temporal_psd(ctx.runs[key]["series"][mode], seg)
            k = int(mode.split(",")[0])
            ax.semilogy(f, modal_psd_nm2_per_cpf(p, n, seg), color=c, lw=0.9, label=f"k={k}, l=0")
            expect = float(frozen_flow_frequency(k, 0, (0.25, 0.0), n))
            ax.axvline(expect, color=c, ls=":", lw=0.8)
            if key == "int_0.25":
                fo, po = temporal_psd(ctx.runs["open_0.25"]["series"][mode], seg)
                res["modes"][mode] = {
                    "expected_peak": expect,
                    "open_loop_peak": float(fo[np.argmax(po)]),
                    "closed_loop_integrator_peak": float(f[np.argmax(p)]),
                }
            else:
                j = int(np.argmin(np.abs(f - expect)))
                fi, pi = temporal_psd(ctx.runs["int_0.25"]["series"][mode], seg)
                res["modes"][mode]["pfc_power_at_peak_over_integrator"] = float(p[j] / max(pi[j], 1e-300))
        ax.set_xlabel("temporal frequency [cycles/frame]")
        ax.set_title(f"{title}, wind 0.25 subap/frame (N={n})", fontsize=9)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("residual PSD [nm$^2$/(cycles/frame)]")
    fig.supxlabel("two-sided PSD of the mode's complex amplitude X/N$^2$ in nm (X: unnormalised FFT); its integral "
                  "over -0.5..0.5 cycles/frame is the amplitude's mean square,\nso the mode and its Hermitian "
                  "partner carry twice that of the grid variance. Dotted lines: frozen-flow frequency -k v / N.",
                  fontsize=7)
    fig.suptitle("Temporal PSDs of modes k=3,6,9, l=0 (paper: frozen-flow peaks at -0.021, -0.042, -0.062)\n"
                 + ctx.caption(), fontsize=9)
    ctx.save_figure(fig, "fig3_psd.png")
    return res


def _experiment4(ctx: _Context) -> dict:
    import matplotlib.pyplot as plt

    keys = [k for k in ctx.runs if k.startswith("wrong_")]
    integ = ctx.s("int_0.25")["rms_residual_wfs_nm"]
    pfc = ctx.s("pfc_0.25")["rms_residual_wfs_nm"]
    rows = []
    for k in keys:
        s = ctx.s(k)
        name = k[len("wrong_"):]
        rows.append({"case": name, "filter_wind": s["filter_wind"], "stable": s["stable"],
                     "rms_wfs_nm": s["rms_residual_wfs_nm"], "rms_true_nm": s["rms_residual_true_nm"],
                     "unstable_modes": s["unstable_modes"][:10]})
    true_v = np.array([0.25, 0.0])  # the wind of every wrong-wind run (see _jobs)
    header = ["filter wind\n[subap/frame]", "direction error\n[deg]", "magnitude\n/ true",
              "RMS residual\n(WFS) [nm]", "vs integrator", "stable"]

    def row_cells(v, rms, stable):
        v = np.asarray(v, dtype=float)
        ang = math.degrees(math.atan2(v[1], v[0]) - math.atan2(true_v[1], true_v[0]))
        ang = (ang + 180.0) % 360.0 - 180.0
        ang = 180.0 if abs(abs(ang) - 180.0) < 1e-9 else ang
        return [f"({_f(v[0] + 0.0, 3)}, {_f(v[1] + 0.0, 3)})", f"{ang + 0.0:.0f}",
                f"{np.hypot(*v) / np.hypot(*true_v):.2f}", _f(rms),
                _vs_integrator(integ, rms), "yes" if stable else "UNSTABLE"]

    cells = [row_cells(true_v, pfc, ctx.s("pfc_0.25")["stable"])]
    cells += [row_cells(r["filter_wind"], r["rms_wfs_nm"], r["stable"]) for r in
              sorted(rows, key=lambda r: (abs(math.atan2(r["filter_wind"][1], r["filter_wind"][0])),
                                          np.hypot(*r["filter_wind"])))]
    cells.append(["integrator", "-", "-", _f(integ), "x1.00", "yes"])
    fig, ax = plt.subplots(figsize=(8.5, 1.0 + 0.3 * (len(cells) + 2)))
    ax.axis("off")
    table = ax.table(cellText=cells, colLabels=header, loc="center", cellLoc="center",
                     colWidths=[0.2, 0.15, 0.12, 0.17, 0.2, 0.14])
    table.auto_set_font_size(False)
    table.set_fontsize(10)
    table.scale(1.0, 1.5)
    for j in range(len(header)):
        table[0, j].set_height(table[0, j].get_height() * 1.7)
    for j in range(len(header)):
        table[0, j].set_facecolor("0.85")
        table[0, j].set_text_props(fontweight="bold")
    for i, c in enumerate(cells, start=1):
        if c[-1] == "UNSTABLE":
            for j in range(len(header)):
                table[i, j].set_facecolor("#f4b6b6")
            table[i, len(header) - 1].set_text_props(color="darkred", fontweight="bold")
        elif i == 1:
            for j in range(len(header)):
                table[i, j].set_facecolor("#cfe2f3")
    ax.set_title("PFC built for a wrong wind; true wind (0.25, 0) subap/frame "
                 "(blue: built for the true wind; red rows: unstable)\npaper: stable up to 45 deg of direction "
                 "error, degrading towards the integrator\n" + ctx.caption(), fontsize=8)
    ctx.save_figure(fig, "fig4_wrong_wind.png")
    return {"figure": "fig4_wrong_wind.png", "rows": rows, "integrator_nm": integ, "pfc_true_wind_nm": pfc}


def _experiment5(ctx: _Context) -> dict:
    import matplotlib.pyplot as plt

    d0 = ctx.cfg.system.delay_frames
    rows = []
    for d in (1, 2, 3):
        ki, kp = (f"int_delay{d}", f"pfc_delay{d}") if d != d0 else ("int_0.25", "pfc_0.25")
        if ki not in ctx.runs:
            continue
        si, sp = ctx.s(ki), ctx.s(kp)
        rows.append({"delay_frames": d, "integrator_wfs_nm": si["rms_residual_wfs_nm"], "integrator_stable": si["stable"],
                     "pfc_wfs_nm": sp["rms_residual_wfs_nm"], "pfc_stable": sp["stable"],
                     "ratio": _ratio(si["rms_residual_wfs_nm"], sp["rms_residual_wfs_nm"])})
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["integrator_wfs_nm"] or np.nan for r in rows], 0.4, color="tab:green", label="integrator")
    ax.bar(x + 0.2, [r["pfc_wfs_nm"] or np.nan for r in rows], 0.4, color="tab:blue", label="PFC")
    ax.set_xticks(x, [f"{r['delay_frames']} frame{'s' if r['delay_frames'] > 1 else ''}" for r in rows])
    for xi, r in zip(x, rows):
        for dx, key in ((-0.2, "integrator"), (0.2, "pfc")):
            v = r[f"{key}_wfs_nm"]
            label = f"{_f(v)}" if r[f"{key}_stable"] else "UNSTABLE"
            ax.annotate(label, (xi + dx, v if v else 0.0), ha="center", va="bottom", fontsize=8,
                        xytext=(0, 2), textcoords="offset points",
                        color="black" if r[f"{key}_stable"] else "tab:red")
    ax.set_xlabel("loop delay")
    ax.margins(y=0.15)
    ax.set_ylabel("RMS residual (WFS) [nm]")
    ax.set_title("Delay 1-3 frames, wind 0.25 subap/frame (paper: stable for 1, 2, 3)\n" + ctx.caption(), fontsize=8)
    ax.legend(fontsize=8)
    ctx.save_figure(fig, "fig5_delays.png")
    return {"figure": "fig5_delays.png", "rows": rows}


def _experiment6(ctx: _Context) -> dict:
    from services.assembly import build_bench
    from bench_sim.budget import error_budget, fitting_and_aliasing, time_delay_term

    bench = build_bench(ctx.cfg, camera=False)
    period = bench.atmosphere.max_period_frames or 1.0
    frames = np.linspace(0, max(0.0, period - 1), 6).astype(int)
    phases = np.stack([bench.atmosphere.phase(int(f)) for f in frames])
    extra = [bench.woofer.influence_fine]
    tt = getattr(bench, "tip_tilt", None)  # a tip/tilt mirror, when the bench has one
    if tt is not None and hasattr(tt, "surface"):
        extra.append(np.stack([tt.surface(np.array([1.0, 0.0])), tt.surface(np.array([0.0, 1.0]))]))
    fit, alias = fitting_and_aliasing(phases, n=bench.n, oversampling=bench.os, wfs=bench.wfs,
                                      reconstructor=bench.reconstructor, extra_influence=np.concatenate(extra),
                                      fine_pupil=bench.fine_pupil, aperture=bench.aperture)
    sensing = ctx.s("cal_noatm_open")["rms_residual_wfs_nm"] or 0.0
    out: dict[str, Any] = {"fitting_nm": fit, "aliasing_nm": alias, "sensing_nm": sensing,
                           "paper_fitting_rule_nm": 0.0441 * ctx.s("cal_still_open")["rms_total_wfs_nm"],
                           "paper_aliasing_rule_nm": 0.4 * 0.0441 * ctx.s("cal_still_open")["rms_total_wfs_nm"]}
    for ctrl, moving, still in (("integrator", "int_0.25", "int_still"), ("pfc", "pfc_0.25", "pfc_still")):
        sm, ss = ctx.s(moving), ctx.s(still)
        delay = time_delay_term(sm["rms_residual_wfs_nm"] or 0.0, ss["rms_residual_wfs_nm"] or 0.0)
        b = error_budget(ctx.cfg, ctrl, sensing_nm=sensing, time_delay_nm=delay, fitting_nm=fit, aliasing_nm=alias)
        d = b.to_dict()
        d.update({"measured_rms_wfs_nm": sm["rms_residual_wfs_nm"], "measured_rms_true_nm": sm["rms_residual_true_nm"],
                  "measured_far_field_rms_nm": sm["far_field_rms_nm"], "measured_strehl_peak": sm["strehl_peak"],
                  "measured_strehl_marechal": sm["strehl_marechal"], "still_plate_wfs_nm": ss["rms_residual_wfs_nm"]})
        out[ctrl] = d
    ti = out["integrator"]["terms"][3]["value_nm"]
    tp = out["pfc"]["terms"][3]["value_nm"]
    ok = math.isfinite(ti) and math.isfinite(tp) and ti > 0
    out["time_delay_removed_fraction"] = (ti - tp) / ti if ok else None
    return out


def _psf_profiles(ctx: _Context) -> dict:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    out = {}
    for key, name, c in (("int_0.25", "integrator", "tab:green"), ("pfc_0.25", "PFC", "tab:blue")):
        r, p = ctx.runs[key]["profile"]
        s = ctx.s(key)
        if r is None:
            continue
        ax.semilogy(r, p, color=c, label=f"{name}: Strehl {_f(s['strehl_peak'], 3)} (peak), "
                                         f"{_f(s['strehl_marechal'], 3)} (Marechal)")
        out[name] = {"strehl_peak": s["strehl_peak"], "strehl_marechal": s["strehl_marechal"]}
    ax.set_xlim(0, 8)
    shown = [p[np.asarray(r) <= 8] for key in ("int_0.25", "pfc_0.25")
             for r, p in [ctx.runs[key]["profile"]] if r is not None]
    shown = np.concatenate([np.asarray(v, dtype=float) for v in shown]) if shown else np.array([])
    shown = shown[np.isfinite(shown) & (shown > 0)]
    if shown.size:  # the axis spans the data (the profile's far wing sets the bottom), not matplotlib's decades
        ax.set_ylim(shown.min() / 1.5, shown.max() * 1.5)
    ax.set_xlabel("radius [lambda/D]")
    ax.set_ylabel("PSF intensity / diffraction-limited peak")
    ax.set_title(f"Stacked far-field PSF, wind 0.25 (paper: Strehl 0.479 -> 0.520)\n{ctx.caption()}", fontsize=7)
    ax.legend(fontsize=7)
    ctx.save_figure(fig, "fig6_psf_profile.png")
    out["figure"] = "fig6_psf_profile.png"
    return out


def _acceptance(r: dict) -> dict:
    cal = r["calibration"]
    row = next((x for x in r["experiment1"]["rows"] if x["wind_subap_per_frame"] == 0.25), None)
    e2 = r["experiment2"].get("6,0", {})
    e4 = r["experiment4"]["rows"]
    dirs_ok = [x["stable"] for x in e4 if x["case"].startswith("dir_")
               and float(x["case"][4:]) <= TARGETS["direction_stable_up_to_deg"]]
    frac = r["experiment6"].get("time_delay_removed_fraction")
    notch = e2.get("measured_min_near_wind")
    agree = e2.get("max_disagreement_factor_below_0.2")
    return {
        "calibration_total_180nm": bool(cal["plate_still_ok"]),
        "calibration_noise_10nm": bool(cal["noise_ok"]),
        "calibration_integrator_35nm_15pct": bool(cal["integrator_ok"]),
        "ratio_integrator_over_pfc_ge_3": bool(row and row["ratio_wfs"] and row["ratio_wfs"] >= TARGETS["ratio_min"]),
        "pfc_removes_80pct_time_delay": bool(frac is not None and frac >= TARGETS["delay_removed_min"]),
        "etf_6_0_notch_le_1e-2": bool(notch is not None and notch <= TARGETS["etf_notch_max"]),
        "etf_6_0_within_x2_below_0.2": bool(agree is not None and agree <= TARGETS["etf_agreement_factor"]),
        "direction_errors_le_45deg_stable": bool(dirs_ok) and all(dirs_ok),
        "runner_ge_500_frames_per_s": min(r["speed"]["benchmark_frames_per_s"].values()) >= 500,
        "reproduce_le_10_min": r["speed"]["total_wall_s"] <= 600,
    }


# --------------------------------------------------------------------------- report
def _f(v, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    r = round(float(v), nd) if isinstance(v, float) else v
    return f"{(r if r != 0 else 0 * r + 0.0):.{nd}f}"  # never "-0.0"


def _e(v) -> str:
    return "n/a" if v is None else f"{v:.2e}"


def _vs_integrator(integ, rms) -> str:
    r = _ratio(integ, rms)
    if r is None:
        return "n/a"
    return f"x{_f(r, 2)} lower" if r >= 1 else f"x{_f(1 / r, 2)} higher"


def _ratio(a, b):
    return a / b if a is not None and b else None


def _yes(b) -> str:
    return "yes" if b else "**no**"


def _report_md(ctx: _Context, r: dict) -> str:
    sc = r["scenario"]
    cal, e1, e2, e3, e4, e5, e6 = (r[k] for k in ("calibration", "experiment1", "experiment2", "experiment3",
                                                  "experiment4", "experiment5", "experiment6"))
    L: list[str] = []
    a = L.append
    a("# Reproduction of Rudy et al. 2015 (Predictive Fourier Control, lab demonstration) on the simulated bench\n")
    a(f"- scenario: `{ctx.config_path}` — grid N = {sc['grid_size']} (mode numbers refer to the "
      f"{sc['mode_numbers_refer_to']}), pupil {sc['pupil']}, delay {sc['delay_frames']} frames, "
      f"reconstructor {sc['reconstructor']}, plate {sc['plate_length_subap']} subap ({sc['boundary']}), "
      f"outer scale {sc['outer_scale_subap']} subap, WFS noise {sc['wfs_noise_rms_nm']} nm, "
      f"oversampling {sc['wfs_oversampling']}, seeds {sc['seeds']}")
    a(f"- software: {r['software_version']}")
    a(f"- {r['frames_per_run']} frames per run{' (QUICK mode: fewer cases, short runs)' if r['quick'] else ''}; "
      f"{r['speed']['runs']} runs on {r['workers']} processes; runs {r['speed']['runs_wall_s']:.0f} s, "
      f"total {r['speed']['total_wall_s']:.0f} s")
    b = r["speed"]["benchmark_frames_per_s"]
    a(f"- runner speed (one process, after the pool, camera stacking every {ctx.cfg.bench.camera.stack_every_frames} "
      f"frames and true-residual sampling included): integrator {b['integrator']:.0f} frames/s, PFC {b['pfc']:.0f} "
      f"frames/s; inside the pool median {r['speed']['runner_frames_per_s_median']:.0f} frames/s per process "
      f"(min {r['speed']['runner_frames_per_s_min']:.0f}; the machine's other load counts)")
    a("- RMS values are time RMS of per-frame RMS over the pupil (piston removed), after the first "
      f"{ctx.s('int_0.25')['skip_frames']} frames. *WFS* = the phase the loop reconstructs from the slopes "
      "(what the paper quotes); *true* = the bench's fine-grid residual phase (includes fitting and aliasing, "
      "which the WFS cannot see), sampled every camera frame.\n")

    a("## Acceptance summary\n")
    a("| claim | met |\n|---|---|")
    for k, v in r["acceptance"].items():
        a(f"| {k.replace('_', ' ')} | {_yes(v)} |")
    a("")

    a("## 0. Calibration (fixed before any controller is compared)\n")
    a("| quantity | simulation | paper / target | ok |\n|---|---|---|---|")
    a(f"| WFS-measured total, plate still, loop open | {_f(cal['plate_still_total_wfs_nm'])} nm | "
      f"{_f(cal['target_total_nm'])} nm | {_yes(cal['plate_still_ok'])} |")
    a(f"| WFS-measured noise, no atmosphere | {_f(cal['no_atmosphere_noise_wfs_nm'])} nm | "
      f"{_f(cal['target_noise_nm'])} nm | {_yes(cal['noise_ok'])} |")
    a(f"| integrator g 0.25 leak 0.99, 0.25 subap/frame, WFS residual | {_f(cal['integrator_0.25_wfs_nm'])} nm "
      f"(true {_f(cal['integrator_true_nm'])} nm) | 35.0 nm ± 15 % | {_yes(cal['integrator_ok'])} |\n")

    a("## 1. Integrator versus PFC built for the true wind\n")
    a(f"![RMS residual timelines]({e1['figure']})\n")
    a("| wind [subap/frame] | integrator WFS / true [nm] | PFC WFS / true [nm] | ratio (WFS) | "
      "Strehl peak int / PFC | Strehl Maréchal int / PFC | stable int / PFC |\n|---|---|---|---|---|---|---|")
    for x in e1["rows"]:
        a(f"| {x['wind_subap_per_frame']} | {_f(x['integrator_wfs_nm'])} / {_f(x['integrator_true_nm'])} | "
          f"{_f(x['pfc_wfs_nm'])} / {_f(x['pfc_true_nm'])} | {_f(x['ratio_wfs'], 2)} | "
          f"{_f(x['integrator_strehl_peak'], 3)} / {_f(x['pfc_strehl_peak'], 3)} | "
          f"{_f(x['integrator_strehl_marechal'], 3)} / {_f(x['pfc_strehl_marechal'], 3)} | "
          f"{x['integrator_stable']} / {x['pfc_stable']} |")
    a("| paper, 0.25 | 35.0 (WFS) | 11.2 (WFS) | 3.1 | — | 0.479 / 0.520 | stable |\n")

    a("## 2. Error transfer functions from telemetry\n")
    a(f"![ETFs]({e2['figure']})\n")
    a(f"Welch PSDs, segments of {e2['segment_length']} frames; measured ETF = PSD(closed) / PSD(open) of the "
      "WFS-measured residual mode (a power ratio, compared with |ETF_model|²).\n")
    m55, m60 = e2.get("5,5", {}), e2.get("6,0", {})
    a("| quantity | simulation | paper / target |\n|---|---|---|")
    a(f"| (5,5) DC-LQG: worst measured/model factor, abs(f) < 0.2 (DC notch excluded) | "
      f"{_f(m55.get('max_disagreement_factor_below_0.2'), 2)} | model matches roll-off, gain, bandwidth |")
    a(f"| (6,0) PFC: measured ETF at the wind frequency ({_f(m60.get('wind_frequency'), 4)} cycles/frame), "
      f"min of 3 bins | {_e(m60.get('measured_min_near_wind'))} | ≤ 1e-2 (paper 1e-3) |")
    a(f"| (6,0) PFC: model ETF at that bin | {_e(m60.get('model_at_wind'))} | — |")
    a(f"| (6,0) integrator: measured ETF at the wind frequency | {_e(m60.get('integrator_measured_at_wind'))} | 0.5 |")
    a(f"| (6,0) PFC: worst measured/model factor, abs(f) < 0.2 outside the wind and DC notches | "
      f"{_f(m60.get('max_disagreement_factor_below_0.2'), 2)} | ≤ 2 |\n")
    for k in ("model_error_5,5", "model_error_6,0"):
        if k in e2:
            a(f"- model ETF unavailable for {k[-3:]}: `{e2[k]}`")

    a("## 3. Temporal PSDs of modes k = 3, 6, 9, l = 0\n")
    a(f"![PSDs]({e3['figure']})\n")
    a("| mode | expected frozen-flow peak [cycles/frame] | open-loop peak | PFC/integrator power at the peak |\n"
      "|---|---|---|---|")
    for mode, x in e3["modes"].items():
        a(f"| ({mode}) | {x['expected_peak']:.4f} | {x['open_loop_peak']:.4f} | "
          f"{_e(x.get('pfc_power_at_peak_over_integrator'))} |")
    a("\nPaper: peaks at ≈ −0.021, −0.042, −0.062 cycles/frame, suppressed by PFC.\n")

    a("## 4. Filters built for a wrong wind (true wind 0.25 subap/frame along +x)\n")
    a(f"![wrong wind]({e4['figure']})\n")
    a(f"Integrator: {_f(e4['integrator_nm'])} nm; PFC for the true wind: {_f(e4['pfc_true_wind_nm'])} nm.\n")
    a("| filter | filter wind [subap/frame] | stable | RMS WFS [nm] | RMS true [nm] | unstable modes (k,l) |\n"
      "|---|---|---|---|---|---|")
    for x in e4["rows"]:
        fw = x["filter_wind"]
        a(f"| {x['case']} | ({fw[0]:.3f}, {fw[1]:.3f}) | {x['stable']} | {_f(x['rms_wfs_nm'])} | "
          f"{_f(x['rms_true_nm'])} | {x['unstable_modes'] or '—'} |")
    a("\nPaper: wrong magnitude or direction errors up to 45° stayed stable and degraded to the integrator's "
      "performance; large direction errors made specific modes unstable.\n")

    a("## 5. Delays of 1, 2 and 3 frames (wind 0.25 subap/frame)\n")
    a(f"![delays]({e5['figure']})\n")
    a("| delay [frames] | integrator WFS [nm] | stable | PFC WFS [nm] | stable | ratio |\n|---|---|---|---|---|---|")
    for x in e5["rows"]:
        a(f"| {x['delay_frames']} | {_f(x['integrator_wfs_nm'])} | {x['integrator_stable']} | {_f(x['pfc_wfs_nm'])} | "
          f"{x['pfc_stable']} | {_f(x['ratio'], 2)} |")
    a("\nPaper: stable for delays of 1, 2 and 3 frames.\n")

    a("## 6. Error budget (the paper's table 2)\n")
    bi, bp = e6["integrator"], e6["pfc"]
    a("| term | integrator (sim) | integrator (paper) | PFC (sim) | PFC (paper) | seen by WFS | estimated from |\n"
      "|---|---|---|---|---|---|---|")
    for ti, tp in zip(bi["terms"], bp["terms"]):
        a(f"| {ti['name'].replace('_', ' ')} | {_f(ti['value_nm'])} nm | {_f(ti['paper_nm'])} nm | "
          f"{_f(tp['value_nm'])} nm | {_f(tp['paper_nm'])} nm | {'yes' if ti['seen_by_wfs'] else 'no'} | {ti['method']} |")
    a(f"| RMS wavefront error, WFS terms | {_f(bi['rms_wfs_nm'])} nm | 41.7 nm | {_f(bp['rms_wfs_nm'])} nm | 12.9 nm | | |")
    a(f"| RMS far-field wavefront error | {_f(bi['rms_far_field_nm'])} nm | 78.8 nm | {_f(bp['rms_far_field_nm'])} nm | "
      "68.1 nm | | |")
    a(f"| predicted Strehl (Maréchal, {bi['wavelength_nm']:g} nm) | {_f(bi['predicted_strehl'], 3)} | 0.471 | "
      f"{_f(bp['predicted_strehl'], 3)} | 0.522 | | |")
    a(f"| measured RMS (WFS) | {_f(bi['measured_rms_wfs_nm'])} nm | 35.0 nm | {_f(bp['measured_rms_wfs_nm'])} nm | "
      "11.2 nm | | |")
    a(f"| measured RMS (true residual) | {_f(bi['measured_rms_true_nm'])} nm | — | {_f(bp['measured_rms_true_nm'])} nm | "
      "— | | |")
    a(f"| measured far-field RMS (camera) | {_f(bi['measured_far_field_rms_nm'])} nm | 77.1 nm | "
      f"{_f(bp['measured_far_field_rms_nm'])} nm | 68.5 nm | | |")
    a(f"| measured Strehl (Maréchal / peak) | {_f(bi['measured_strehl_marechal'], 3)} / {_f(bi['measured_strehl_peak'], 3)} "
      f"| 0.479 | {_f(bp['measured_strehl_marechal'], 3)} / {_f(bp['measured_strehl_peak'], 3)} | 0.520 | | |")
    frac = e6.get("time_delay_removed_fraction")
    a(f"\nTime-delay term removed by PFC: {_f(None if frac is None else 100 * frac)} % (paper: 80 %). "
      f"Still-plate WFS residual: integrator {_f(bi['still_plate_wfs_nm'])} nm, PFC {_f(bp['still_plate_wfs_nm'])} nm. "
      f"The paper's rules give fitting 0.0441 σ_atm = {_f(e6['paper_fitting_rule_nm'])} nm and aliasing "
      f"0.4 σ_fit = {_f(e6['paper_aliasing_rule_nm'])} nm for this σ_atm.\n")
    a(f"![PSF radial profile]({r['profile_figure']['figure']})\n")
    a("## Files\n")
    a("- `results.json`: every number above, plus each run's full summary (scenario, software version, "
      "clipping counts, frames/s, stability).")
    a("- `fig1_rms_timelines.png`, `fig2_etf.png`, `fig3_psd.png`, `fig4_wrong_wind.png`, `fig5_delays.png`, "
      "`fig6_psf_profile.png`, `fig8_predictor.png` (experiment 8, below the vibration analysis).")
    return "\n".join(L) + "\n"


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
