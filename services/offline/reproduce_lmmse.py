"""Experiment 8 of ``pfc reproduce``: the learned predictor (kind ``lmmse``) against the integrator, PFC and the bounds.

For each wind (along x, and the same speed on the diagonal) the integrator runs on
*another* atmosphere seed (always: ``train_seed`` defaults to the scenario's seed + 1
and may never equal it) and the predictor is trained on that run's POL slopes (measured
slopes plus the mirrors' modelled slopes, ``FastLoop.pol_slopes``; in the full run also on
the slopes the POL modes make, "modal"). Then, on the scenario's own screen: integrator,
PFC built for the true wind (as in the paper), the predictor, and the two bounds of
:mod:`bench_sim.bounds` on the same screen, noise, delay and resets (the clairvoyant: the
reconstructed WFS noise; the causal oracle: the predictor fitted in sample on the noise-free
slopes, causal at the loop's delay). Robustness: the predictor's windows steered by a wrong
wind (direction off by 15 and 30 degrees, speed x0.8 and x1.2) against PFC built for the
same wrong wind. Every number is one of the runner's three statistics
(docs/REPRODUCE.md, "Definitions").

Its jobs run in ``pfc reproduce``'s process pool (:func:`predictor_jobs`); this module also
runs them alone, writing ``LMMSE.md`` and ``lmmse.json``:

    PYTHONPATH=. python3 -m services.offline.reproduce_lmmse --config configs/paper.toml --out DIR
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["STATS", "WINDS", "ERRORS", "TARGETS", "predictor_jobs", "train_seed_for", "trained_set", "bounds_run",
           "predictor_experiment", "predictor_report_md", "run"]

#: The runner's three statistics (docs/REPRODUCE.md), in the order the tables show them.
STATS = ("rms_residual_wfs_nm", "rms_residual_wfs_mean_per_frame_nm", "rms_residual_wfs_no_reset_nm")
_STAT_OF_BOUNDS = dict(zip(STATS, ("quadrature_nm", "mean_per_frame_nm", "no_reset_nm")))
STAT_NAMES = ("all frames (quadrature)", "mean per-frame RMS", "without ±40 frames of each reset")
#: The two test winds (subap/frame): along x, and the same speed at 45 degrees.
WINDS = ((0.25, 0.0), (0.1768, 0.1768))
#: Wind errors of the robustness test: (direction error in degrees, speed factor).
ERRORS = {"direction +15 deg": (15.0, 1.0), "direction +30 deg": (30.0, 1.0), "speed x0.8": (0.0, 0.8),
          "speed x1.2": (0.0, 1.2)}
#: The issue's targets for the predictor (issue 12): ratio to the integrator, reduction against PFC.
TARGETS = {"ratio_all_min": 2.4, "ratio_mean_per_frame_min": 3.0, "ratio_no_reset_min": 3.0,
           "below_pfc_all_min": 0.15, "below_pfc_other_min": 0.20}
#: Training run length and history of the predictor.
TRAIN_FRAMES = 2048
HISTORY_FRAMES = 16


def _rotate(v, degrees: float, scale: float = 1.0) -> tuple[float, float]:
    a = math.radians(degrees)
    return (scale * (v[0] * math.cos(a) - v[1] * math.sin(a)), scale * (v[0] * math.sin(a) + v[1] * math.cos(a)))


def _wkey(wind) -> str:
    return f"{wind[0]:g},{wind[1]:g}"


def train_seed_for(cfg, train_seed: int | None = None) -> int:
    """The atmosphere seed the predictor trains on: given, or the scenario's + 1; never the scenario's own."""
    test = int(cfg.bench.atmosphere.seed)
    seed = test + 1 if train_seed is None else int(train_seed)
    if seed == test:
        raise ValueError(f"train and test on different screens: both seeds are {seed}")
    return seed


# --------------------------------------------------------------------------- jobs (run in pool workers)
#: Per-process cache of training runs: (wind, seed, frames) -> (pol, tilt_pol_wfs, pol_slopes).
_TRAINING: dict = {}


def trained_set(cfg, wind, steer=None, *, train_seed: int, train_frames: int = TRAIN_FRAMES,
                history: int = HISTORY_FRAMES, measured: bool = True):
    """The predictor trained on an integrator run of ``wind`` on screen ``train_seed``, windows steered by ``steer``.

    The training run is kept per process, so the robustness sets of one wind share it.
    """
    from services.assembly import lmmse_coefficients
    from services.offline.runner import run_closed_loop

    key = (tuple(map(float, wind)), int(train_seed), int(train_frames))
    if key not in _TRAINING:
        t = run_closed_loop(cfg, "integrator", wind=wind, frames=train_frames, atmosphere_seed=train_seed,
                            progress=False, keep_pol_slopes=True, keep_modes=True).telemetry
        _TRAINING.clear()  # one wind at a time is enough, and keeps a worker's memory bounded
        _TRAINING[key] = (t["pol"], t["tilt_pol_wfs"], t["pol_slopes"])
    pol, tilt, slopes = _TRAINING[key]
    steer = tuple(wind) if steer is None else tuple(steer)
    return lmmse_coefficients(cfg, pol, tilt, steer, history_frames=history, pol_slopes=slopes if measured else None,
                              source=f"reproduce: seed {train_seed}, {train_frames} frames, steered by {steer}")


def bounds_run(cfg, wind, frames: int) -> dict[str, Any]:
    """The clairvoyant and causal-oracle timelines and statistics for ``wind`` on the scenario's screen."""
    from bench_sim.analysis import residual_statistics
    from bench_sim.bounds import causal_oracle_timeline, clairvoyant_timeline, wfs_truth
    from services.assembly import build_bench, measurement_gain
    from services.offline.runner import _wind_overrides, with_overrides

    t0 = time.perf_counter()
    c = with_overrides(cfg, _wind_overrides(cfg, wind))
    bench = build_bench(c, camera=False)
    s, v = wfs_truth(bench, frames)
    ftr, ap = bench.reconstructor, bench.aperture
    resets = bench.atmosphere.reset_frames(frames)
    skip = min(100, frames // 10)  # the runner's default
    clair = clairvoyant_timeline(ftr, ap, s, v)
    oracle, info = causal_oracle_timeline(ftr, ap, s, v, velocity_subap_per_frame=tuple(wind),
                                          delay_frames=c.system.delay_frames, measurement_gain=measurement_gain(ftr),
                                          reset_frames=resets, geometry=c.system.reconstructor)
    return {"kind": "bounds", "wind": list(map(float, wind)), "frames": int(frames), "skip_frames": skip,
            "plate_reset_frames": [int(f) for f in resets], "oracle_training": info,
            "clairvoyant": {"rms_wfs_nm": clair, **residual_statistics(clair, skip, resets)},
            "causal_oracle": {"rms_wfs_nm": oracle, **residual_statistics(oracle, skip, resets)},
            "elapsed_s": time.perf_counter() - t0}


def predictor_jobs(cfg, quick: bool, *, train_seed: int | None = None, train_frames: int | None = None,
                   frames: int | None = None, robustness: bool = True) -> list:
    """The experiment's jobs for ``pfc reproduce``'s pool (:class:`services.offline.reproduce.Job`).

    Keys: ``lmmse_{w}`` (predictor), ``lmmse_modal_{w}``, ``bounds_{w}``, ``int_{w}`` / ``pfc_{w}`` for
    the diagonal wind (the x wind's are experiment 1's ``int_0.25`` / ``pfc_0.25``),
    ``robust_lmmse_{w}_{error}`` / ``robust_pfc_{w}_{error}`` (for the x wind's direction errors PFC's
    are experiment 4's ``wrong_dir_15`` / ``wrong_dir_30``). Quick: the x wind only, no robustness, no modal set.
    """
    from services.offline.reproduce import Job

    seed = train_seed_for(cfg, train_seed)
    tf = int(train_frames or (min(TRAIN_FRAMES, max(256, int(frames or 512))) if quick else TRAIN_FRAMES))
    train = {"train_seed": seed, "train_frames": tf}
    jobs = []
    for wind in WINDS[:1] if quick else WINDS:
        w = _wkey(wind)
        # the costly ones first: a pool started on them balances better
        jobs.append(Job(f"bounds_{w}", "bounds", {"wind": wind}))
        jobs.append(Job(f"lmmse_{w}", "lmmse", {"wind": wind, **train}))
        if not quick:
            jobs.append(Job(f"lmmse_modal_{w}", "lmmse", {"wind": wind, "measured": False, **train}))
        if wind != (0.25, 0.0):
            jobs.append(Job(f"int_{w}", "integrator", {"wind": wind}))
            jobs.append(Job(f"pfc_{w}", "pfc", {"wind": wind}))
        if quick or not robustness:
            continue
        for name, (deg, scale) in ERRORS.items():
            wrong = _rotate(wind, deg, scale)
            jobs.append(Job(f"robust_lmmse_{w}_{name}", "lmmse", {"wind": wind, "steer": wrong, **train}))
            if _pfc_robust_key(wind, name) is None:
                jobs.append(Job(f"robust_pfc_{w}_{name}", "pfc", {"wind": wind, "filter_wind": wrong}))
    return jobs


def _pfc_robust_key(wind, error: str) -> str | None:
    """Experiment 4's run of PFC built for this wrong wind, where it has one (one place for each run)."""
    if tuple(wind) == (0.25, 0.0) and error in ("direction +15 deg", "direction +30 deg"):
        return f"wrong_dir_{error.split('+')[1].split()[0]}"
    return None


def lmmse_run_kwargs(cfg, kwargs: dict) -> dict:
    """Turn a predictor job's keywords into :func:`run_closed_loop`'s: train the set (in the worker)."""
    kw = dict(kwargs)
    wind = kw["wind"]
    cs = trained_set(cfg, wind, kw.pop("steer", None), train_seed=kw.pop("train_seed"),
                     train_frames=kw.pop("train_frames"), measured=kw.pop("measured", True))
    kw["coefficients"] = cs
    return kw


# --------------------------------------------------------------------------- the experiment from the runs
def _row(label: str, s: dict) -> dict:
    return {"label": label, "stable": bool(s.get("stable", True)), **{k: s[k] for k in STATS}}


def _bound_row(label: str, b: dict) -> dict:
    return {"label": label, "stable": True, **{k: b[_STAT_OF_BOUNDS[k]] for k in STATS}}


def predictor_experiment(runs: dict, bounds: dict, *, train_seed: int, test_seed: int, frames: int,
                         train_frames: int) -> dict:
    """Tables (and acceptance) from the pool's results: ``runs`` (key -> {"summary", ...}), ``bounds`` (key -> bounds_run)."""
    out: dict[str, Any] = {"train_seed": train_seed, "test_seed": test_seed, "frames": frames,
                           "train_frames": train_frames, "history_frames": HISTORY_FRAMES, "targets": TARGETS,
                           "winds": []}
    for wind in WINDS:
        w = _wkey(wind)
        if f"lmmse_{w}" not in runs:
            continue
        ik, pk = ("int_0.25", "pfc_0.25") if wind == (0.25, 0.0) else (f"int_{w}", f"pfc_{w}")
        rows = [_row("integrator", runs[ik]["summary"]), _row("PFC", runs[pk]["summary"]),
                _row("lmmse", runs[f"lmmse_{w}"]["summary"])]
        if f"lmmse_modal_{w}" in runs:
            rows.append(_row("lmmse (modal slopes)", runs[f"lmmse_modal_{w}"]["summary"]))
        b = bounds.get(f"bounds_{w}")
        if b is not None:
            rows += [_bound_row("causal oracle", b["causal_oracle"]), _bound_row("clairvoyant", b["clairvoyant"])]
        byl = {r["label"]: r for r in rows}
        integ, pfc, lm = byl["integrator"], byl["PFC"], byl["lmmse"]
        for r in rows:
            r["ratio_to_integrator"] = {s: _div(integ[s], r[s]) for s in STATS}
            for bound in ("causal oracle", "clairvoyant"):
                if bound in byl:  # how far above the bound, relative
                    r[f"over_{bound.replace(' ', '_')}"] = {s: _div(r[s], byl[bound][s], minus_one=True) for s in STATS}
        below = {s: _div(pfc[s] - lm[s], pfc[s]) for s in STATS}
        ratio = lm["ratio_to_integrator"]
        entry = {"wind": list(wind), "rows": rows, "lmmse_below_pfc": below,
                 "training": runs[f"lmmse_{w}"]["summary"].get("lmmse_training"), "robustness": [],
                 "met": {
                     "ratio_all_frames": _ge(ratio[STATS[0]], TARGETS["ratio_all_min"]),
                     "ratio_mean_per_frame": _ge(ratio[STATS[1]], TARGETS["ratio_mean_per_frame_min"]),
                     "ratio_no_reset": _ge(ratio[STATS[2]], TARGETS["ratio_no_reset_min"]),
                     "below_pfc_all_frames": _ge(below[STATS[0]], TARGETS["below_pfc_all_min"]),
                     "below_pfc_mean_per_frame": _ge(below[STATS[1]], TARGETS["below_pfc_other_min"]),
                     "below_pfc_no_reset": _ge(below[STATS[2]], TARGETS["below_pfc_other_min"]),
                 }}
        if b is not None:
            controllers = [r for r in rows if r["label"] not in ("causal oracle", "clairvoyant")]
            entry["bounds_ordered"] = all(
                byl["clairvoyant"][s] <= byl["causal oracle"][s] <= min(r[s] for r in controllers) for s in STATS)
            entry["oracle_training"] = b.get("oracle_training")
        for name, (deg, scale) in ERRORS.items():
            lk, pk2 = f"robust_lmmse_{w}_{name}", _pfc_robust_key(wind, name) or f"robust_pfc_{w}_{name}"
            if lk not in runs or pk2 not in runs:
                continue
            a, p = _row("lmmse", runs[lk]["summary"]), _row("PFC", runs[pk2]["summary"])
            entry["robustness"].append({
                "error": name, "assumed_wind": list(_rotate(wind, deg, scale)), "lmmse": a, "pfc": p,
                "lmmse_loss": {s: _div(a[s], lm[s], minus_one=True) for s in STATS},
                "pfc_loss": {s: _div(p[s], pfc[s], minus_one=True) for s in STATS}})
        out["winds"].append(entry)
    return out


def _div(a, b, minus_one: bool = False):
    if a is None or not b:
        return None
    return a / b - 1.0 if minus_one else a / b


def _ge(v, target) -> bool:
    return v is not None and v >= target


def acceptance(r: dict) -> dict[str, bool]:
    """The predictor's claims for the report's acceptance table (every wind run must meet each)."""
    winds = r["winds"]
    if not winds:
        return {}
    out = {f"lmmse_{k}_every_wind": all(w["met"][k] for w in winds) for k in winds[0]["met"]}
    out["bounds_ordered_every_wind"] = all(w.get("bounds_ordered", False) for w in winds)
    out["lmmse_trained_on_another_seed"] = r["train_seed"] != r["test_seed"]
    return out


def _cell(r: dict, s: str) -> str:
    v = r[s]
    if v is None:
        return "n/a"
    txt = f"{v:.2f} nm ({r['ratio_to_integrator'][s]:.2f})"
    o = r.get("over_causal_oracle", {}).get(s)
    if o is not None and r["label"] not in ("causal oracle", "clairvoyant"):
        txt += f", +{100 * o:.0f} %" if o >= 0 else f", {100 * o:.0f} %"
    return txt


def predictor_report_md(r: dict, figure: str | None = None) -> str:
    """The experiment's section of REPORT.md (and the whole of LMMSE.md)."""
    L = ["## 8. The learned predictor (kind `lmmse`) against the integrator, PFC and the bounds\n",
         f"Trained on atmosphere seed {r['train_seed']} ({r['train_frames']} frames of integrator POL slopes), "
         f"tested on seed {r['test_seed']}, {r['frames']} frames per run, p = {r['history_frames']} frames of "
         "history. The bounds run on the test screen's own atmosphere, WFS noise, delay and plate resets: "
         "*clairvoyant* = a command equal to the frame's own noise-free atmosphere, so only the reconstructed WFS "
         "noise is left; *causal oracle* = the same slope predictor fitted in sample on the noise-free slopes of "
         "the test run, predicting frame n from frames <= n - D (docs/REPRODUCE.md, \"The bounds\"). Each cell: "
         "the statistic, its ratio to the integrator in brackets, and how far above the causal oracle it is.\n"]
    if figure:
        L.append(f"![residual per controller]({figure})\n")
    for w in r["winds"]:
        L.append(f"Wind {tuple(w['wind'])} subap/frame:\n")
        L.append("| controller | " + " | ".join(STAT_NAMES) + " |")
        L.append("|---|---|---|---|")
        for row in w["rows"]:
            L.append(f"| {row['label']}{'' if row['stable'] else ' (unstable)'} | "
                     + " | ".join(_cell(row, s) for s in STATS) + " |")
        L.append("| lmmse below PFC | " + " | ".join(
            "n/a" if w["lmmse_below_pfc"][s] is None else f"{100 * w['lmmse_below_pfc'][s]:.1f} %" for s in STATS)
            + " |")
        L.append("")
        met = ", ".join(f"{k.replace('_', ' ')}: {'yes' if v else '**no**'}" for k, v in w["met"].items())
        L.append(f"Targets (ratio ≥ {TARGETS['ratio_all_min']} / {TARGETS['ratio_mean_per_frame_min']} / "
                 f"{TARGETS['ratio_no_reset_min']}, below PFC ≥ {100 * TARGETS['below_pfc_all_min']:.0f} / "
                 f"{100 * TARGETS['below_pfc_other_min']:.0f} / {100 * TARGETS['below_pfc_other_min']:.0f} %): {met}"
                 + (f"; bounds ordered: {'yes' if w['bounds_ordered'] else '**no**'}" if "bounds_ordered" in w else "")
                 + "\n")
        if w["robustness"]:
            L.append("Robustness (windows / filter built for a wrong wind; all / mean per-frame / no-reset in nm, "
                     "loss against each one's true-wind run):\n")
            L.append("| assumed wind | lmmse (loss) | PFC (loss) |")
            L.append("|---|---|---|")
            for e in w["robustness"]:
                def cell(row, loss):
                    return " / ".join(f"{row[s]:.2f} ({100 * loss[s]:+.1f} %)" for s in STATS) + (
                        "" if row["stable"] else " (unstable)")
                L.append(f"| {e['error']} {tuple(round(c, 4) for c in e['assumed_wind'])} | "
                         f"{cell(e['lmmse'], e['lmmse_loss'])} | {cell(e['pfc'], e['pfc_loss'])} |")
            L.append("")
    return "\n".join(L) + "\n"


def predictor_figure(runs: dict, bounds: dict, out: Path, caption: str, name: str = "fig8_predictor.png") -> str | None:
    """Per-frame WFS residual of every controller and both bounds, one panel per wind (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullFormatter, ScalarFormatter

    winds = [w for w in WINDS if f"lmmse_{_wkey(w)}" in runs]
    if not winds:
        return None
    fig, axes = plt.subplots(len(winds), 1, figsize=(9, 3.0 * len(winds)), squeeze=False, sharex=True)
    for ax, wind in zip(axes[:, 0], winds):
        w = _wkey(wind)
        ik, pk = ("int_0.25", "pfc_0.25") if wind == (0.25, 0.0) else (f"int_{w}", f"pfc_{w}")
        curves = []
        b = bounds.get(f"bounds_{w}")
        if b is not None:  # drawn first, under the controllers: each controller is read against them
            for label, k, c in (("clairvoyant", "clairvoyant", "0.6"), ("causal oracle", "causal_oracle", "black")):
                curves.append((label, b[k]["rms_wfs_nm"], {s: b[k][_STAT_OF_BOUNDS[s]] for s in STATS}, c))
        curves += [("integrator", runs[ik]["rms_wfs_nm"], runs[ik]["summary"], "tab:green"),
                   ("PFC", runs[pk]["rms_wfs_nm"], runs[pk]["summary"], "tab:blue"),
                   ("lmmse", runs[f"lmmse_{w}"]["rms_wfs_nm"], runs[f"lmmse_{w}"]["summary"], "tab:red")]
        for label, t, s, c in curves:
            ax.plot(t, color=c, lw=0.7, label=f"{label}: " + " / ".join(
                "n/a" if s[x] is None else f"{s[x]:.1f}" for x in STATS) + " nm")
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(FixedLocator([2, 5, 10, 20, 35, 50, 100, 200, 500]))
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_ylabel("RMS residual (WFS) [nm]")
        ax.set_title(f"wind {wind} subap/frame; legend: all frames / mean per frame / without resets", fontsize=8)
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1, 0].set_xlabel("frame")
    fig.suptitle("Learned predictor (trained on another screen) against the integrator, PFC and the bounds\n"
                 + caption, fontsize=9)
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


# --------------------------------------------------------------------------- alone
def run(config: str, *, frames: int = 4096, train_seed: int | None = None, test_seed: int | None = None,
        quick: bool = False, workers: int | None = None, out: Path | None = None, robustness: bool = True) -> dict:
    """The experiment alone (its jobs, plus integrator and PFC along x and experiment 4's two PFC runs)."""
    from services.config import load_config
    from services.offline.reproduce import Job, run_jobs
    from services.offline.runner import with_overrides

    cfg = load_config(config)
    if test_seed is not None:
        cfg = with_overrides(cfg, {"bench.atmosphere.seed": int(test_seed)})
    seed = train_seed_for(cfg, train_seed)
    jobs = predictor_jobs(cfg, quick, train_seed=seed, frames=frames, robustness=robustness)
    jobs += [Job("int_0.25", "integrator", {"wind": (0.25, 0.0)}), Job("pfc_0.25", "pfc", {"wind": (0.25, 0.0)})]
    if not quick and robustness:
        for deg in (15, 30):
            a = math.radians(deg)
            jobs.append(Job(f"wrong_dir_{deg}", "pfc", {"wind": (0.25, 0.0),
                                                       "filter_wind": (0.25 * math.cos(a), 0.25 * math.sin(a))}))
    runs, bounds = run_jobs(jobs, cfg, frames, workers)
    tf = next(j.kwargs["train_frames"] for j in jobs if j.controller == "lmmse")
    res = predictor_experiment(runs, bounds, train_seed=seed, test_seed=int(cfg.bench.atmosphere.seed),
                               frames=frames, train_frames=tf)
    res["acceptance"] = acceptance(res)
    if out is not None:
        res["figure"] = predictor_figure(runs, bounds, out, f"{Path(config).name}, {frames} frames/run")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/paper.toml")
    p.add_argument("--out", default="lmmse-out")
    p.add_argument("--frames", type=int, default=4096)
    p.add_argument("--train-seed", type=int, default=None, help="atmosphere seed of the training run "
                   "(default: the test seed + 1; never the test seed)")
    p.add_argument("--test-seed", type=int, default=None, help="atmosphere seed of the test runs (default: the config's)")
    p.add_argument("--quick", action="store_true", help="the x wind only, no robustness")
    p.add_argument("--no-robustness", action="store_true", help="no wrong-wind runs")
    p.add_argument("--workers", type=int, default=None)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = run(args.config, frames=args.frames, train_seed=args.train_seed, test_seed=args.test_seed,
              quick=args.quick, workers=args.workers, out=out, robustness=not args.no_robustness)
    res["wall_s"] = time.perf_counter() - t0
    from services.offline.reproduce import _jsonable

    (out / "lmmse.json").write_text(json.dumps(_jsonable(res), indent=2) + "\n")
    md = predictor_report_md(res, res.get("figure"))
    (out / "LMMSE.md").write_text(md)
    print(md)
    print(f"{res['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
