"""The flow-following slope predictor (controller kind ``lmmse``) on the paper's bench, against the integrator and PFC.

For each wind: the integrator runs on another atmosphere seed (``train_seed``) and the
predictor is trained on that run's POL slopes (measured slopes plus the mirrors' modelled
slopes, ``FastLoop.pol_slopes``; and, for comparison, on the slopes the POL modes make); then
integrator, PFC (built for the true wind, as in the paper) and the predictor run on the
scenario's own screen. Robustness: the predictor's
windows steered by a wrong wind (direction off by 15 and 30 degrees, speed x0.8 and x1.2)
against PFC built for the same wrong wind. Every number is one of the runner's three
statistics (docs/REPRODUCE.md, "Definitions").

    PYTHONPATH=. python3 -m services.offline.reproduce_lmmse --config configs/paper.toml --out DIR
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

STATS = ("rms_residual_wfs_nm", "rms_residual_wfs_mean_per_frame_nm", "rms_residual_wfs_no_reset_nm")


def _rotate(v, degrees: float, scale: float = 1.0) -> tuple[float, float]:
    a = math.radians(degrees)
    return (scale * (v[0] * math.cos(a) - v[1] * math.sin(a)), scale * (v[0] * math.sin(a) + v[1] * math.cos(a)))


def _row(label: str, s: dict) -> dict:
    return {"label": label, "stable": s["stable"], **{k: s[k] for k in STATS}}


def run(config: str, winds, frames: int, train_frames: int, train_seed: int, history: int, robustness: bool,
        log=print, test_seed: int | None = None) -> dict:
    from services.offline.runner import pfc_coefficients, run_closed_loop
    from services.assembly import lmmse_coefficients
    from services.config import load_config

    cfg = load_config(config)
    if test_seed is not None:
        from services.offline.runner import with_overrides

        cfg = with_overrides(cfg, {"bench.atmosphere.seed": int(test_seed)})
    if cfg.bench.atmosphere.seed == train_seed:
        raise ValueError(f"train and test on different screens: both seeds are {train_seed}")
    out: dict = {"config": config, "frames": frames, "train_frames": train_frames, "train_seed": train_seed,
                 "test_seed": cfg.bench.atmosphere.seed, "history_frames": history, "winds": []}
    for wind in winds:
        t0 = time.perf_counter()
        tr = run_closed_loop(cfg, "integrator", wind=wind, frames=train_frames, atmosphere_seed=train_seed,
                             progress=False, keep_pol_slopes=True)
        pol, tilt, slopes = tr.telemetry["pol"], tr.telemetry["tilt_pol_wfs"], tr.telemetry["pol_slopes"]

        def train(steer, measured=True):
            return lmmse_coefficients(cfg, pol, tilt, steer, history_frames=history,
                                      pol_slopes=slopes if measured else None,
                                      source=f"reproduce_lmmse seed {train_seed}, steered by {steer}")

        cs = train(wind)
        cs_modal = train(wind, measured=False)
        rows = {}
        rows["integrator"] = run_closed_loop(cfg, "integrator", wind=wind, frames=frames, progress=False).summary
        rows["pfc"] = run_closed_loop(cfg, "pfc", wind=wind, frames=frames, progress=False).summary
        rows["lmmse"] = run_closed_loop(cfg, "lmmse", wind=wind, frames=frames, coefficients=cs, progress=False).summary
        rows["lmmse (modal slopes)"] = run_closed_loop(cfg, "lmmse", wind=wind, frames=frames, coefficients=cs_modal,
                                                       progress=False).summary
        entry = {"wind": list(wind), "training": cs.training, "training_modal": cs_modal.training,
                 "rows": [_row(k, v) for k, v in rows.items()], "robustness": []}
        log(f"wind {wind}: " + ", ".join(f"{k} {v['rms_residual_wfs_nm']:.2f}" for k, v in rows.items())
            + f" nm ({time.perf_counter() - t0:.0f} s)")
        if robustness:
            for name, (deg, scale) in {"direction +15 deg": (15, 1.0), "direction +30 deg": (30, 1.0),
                                       "speed x0.8": (0, 0.8), "speed x1.2": (0, 1.2)}.items():
                wrong = _rotate(wind, deg, scale)
                lm = run_closed_loop(cfg, "lmmse", wind=wind, frames=frames, coefficients=train(wrong),
                                     progress=False).summary
                pf = run_closed_loop(cfg, "pfc", wind=wind, frames=frames, coefficients=pfc_coefficients(cfg, wrong),
                                     progress=False).summary
                entry["robustness"].append({"error": name, "assumed_wind": list(wrong), "lmmse": _row("lmmse", lm),
                                            "pfc": _row("pfc", pf)})
                log(f"  {name}: lmmse {lm['rms_residual_wfs_nm']:.2f}, pfc {pf['rms_residual_wfs_nm']:.2f} nm")
        out["winds"].append(entry)
    return out


def markdown(res: dict) -> str:
    lines = []
    for w in res["winds"]:
        rows = {r["label"]: r for r in w["rows"]}
        ref = rows["integrator"]
        lines.append(f"Wind {tuple(w['wind'])} subap/frame (trained on seed {res['train_seed']}, "
                     f"{res['train_frames']} frames, tested on seed {res['test_seed']}, {res['frames']} frames):\n")
        lines.append("| controller | all frames (quadrature) | mean per-frame RMS | without ±40 frames of each reset |")
        lines.append("|---|---|---|---|")
        for k, r in rows.items():
            cells = [f"{r[s]:.2f} nm ({ref[s] / r[s]:.2f})" for s in STATS]
            lines.append(f"| {k}{'' if r['stable'] else ' (unstable)'} | " + " | ".join(cells) + " |")
        lm, pf = rows["lmmse"], rows["pfc"]
        lines.append("| lmmse against PFC | " + " | ".join(f"{100 * (1 - lm[s] / pf[s]):+.1f} % lower"
                                                          for s in STATS) + " |")
        lines.append("")
        if w["robustness"]:
            lines.append("| assumed wind | lmmse (loss) | PFC (loss) |")
            lines.append("|---|---|---|")
            for e in w["robustness"]:
                a, b = e["lmmse"], e["pfc"]
                cell = lambda r, base: " / ".join(f"{r[s]:.2f} ({100 * (r[s] / base[s] - 1):+.1f} %)" for s in STATS)
                lines.append(f"| {e['error']} {tuple(round(c, 4) for c in e['assumed_wind'])} | {cell(a, lm)} | "
                             f"{cell(b, pf)} |")
            lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/paper.toml")
    p.add_argument("--out", default="lmmse-out")
    p.add_argument("--frames", type=int, default=4096)
    p.add_argument("--train-frames", type=int, default=2048)
    p.add_argument("--train-seed", type=int, default=2)
    p.add_argument("--test-seed", type=int, default=None, help="atmosphere seed of the test runs (default: the config's)")
    p.add_argument("--history", type=int, default=16)
    p.add_argument("--wind", action="append", default=None, metavar="VX,VY")
    p.add_argument("--no-robustness", action="store_true")
    args = p.parse_args(argv)
    winds = [tuple(float(c) for c in w.split(",")) for w in (args.wind or ["0.25,0", "0.1768,0.1768"])]
    res = run(args.config, winds, args.frames, args.train_frames, args.train_seed, args.history,
              not args.no_robustness, log=lambda m: print(m, flush=True), test_seed=args.test_seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "lmmse.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    md = markdown(res)
    (out / "LMMSE.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
