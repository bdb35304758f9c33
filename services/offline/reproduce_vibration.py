"""``pfc reproduce``, vibration experiment: the slow loop's vibration and aliasing analysis, and lines controlled.

The paper's telemetry post-processing runs "a vibration and aliasing analysis to
identify specific temporal frequencies which should be masked and eliminated",
and places PFC beside GPI and SPHERE, which suppress tip/tilt vibrations in the
same LQG framework. This experiment puts vibration lines on the bench
(:mod:`bench_sim.vibrations`) and runs the whole slow loop on its telemetry:

1. the integrator closes the loop for ``frames`` frames; its POL modes and the
   tilt loop's POL (removed mean slopes plus the delayed tilt command) go to
   :func:`services.assembly.identify_and_design`;
2. the wind must be found as if there were no line (no false layer), the lines
   reported at their frequency and target, alias peaks attributed to the layer;
3. PFC designed from the same identification without the lines' model, then
   with it (oscillators in the modes' model, a tilt LQG for tip/tilt lines),
   each closes the loop for ``frames`` frames: power at the line in the
   residual, total WFS residual, and the ETF at the line measured from
   telemetry (cross-spectrum of residual and open-loop series over the
   open-loop PSD) beside the model's.

Cases: the issue's tip line (5 nm, 0.07 cycles/frame, width 0.001), two lines
at once (tip and mode (6, 4)), a sweep of the tip line's frequency over
0.02-0.45, a line on mode (6, 0) 0.008 cycles/frame from its frozen-flow peak,
and a wind of 0.6 subap/frame with a line on mode (6, 4) (aliases). See docs/VIBRATIONS.md.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = ["PAPER_STATEMENT", "TARGETS", "run_case", "vibration_experiment", "vibration_report_md",
           "tilt_pol_from_residual", "default_cases"]

PAPER_STATEMENT = (
    "Rudy et al. 2015, section 3.1: the telemetry post-processing runs \"a vibration and aliasing analysis "
    "to identify specific temporal frequencies which should be masked and eliminated\"; GPI and SPHERE "
    "suppress tip/tilt vibrations in the same LQG framework."
)

#: Acceptance thresholds of the issue.
TARGETS = {
    "wind_error_max": 0.005,  # subap/frame
    "line_frequency_error_max": 0.002,  # cycles/frame
    "line_power_ratio_min": 10.0,
    "measured_etf_max": 0.1,
}


def tilt_pol_from_residual(tilt_residual: np.ndarray, gain: float, leak: float, delay_frames: int) -> np.ndarray:
    """The tilt loop's POL: removed mean slopes plus the leaky integrator's command ``D`` frames earlier.

    The tip/tilt mirror's plane is what the WFS sees of the command (the loop takes the
    woofer's mean slopes back), so ``pol[t] = r[t] + c[t - D]`` with
    ``c[t] = leak c[t-1] + gain r[t]``.
    """
    r = np.asarray(tilt_residual, dtype=float)
    c = np.zeros_like(r)
    prev = np.zeros(r.shape[1:])
    for i in range(r.shape[0]):
        prev = leak * prev + gain * r[i]
        c[i] = prev
    pol = r.copy()
    if r.shape[0] > delay_frames:
        pol[delay_frames:] += c[:-delay_frames]
    return pol


def _with(cfg, vibrations: Sequence[dict], wind=None):
    from services.config import PfcConfig

    data = cfg.model_dump()
    data["bench"]["vibrations"] = [dict(v) for v in vibrations]
    if wind is not None:
        data["bench"]["atmosphere"]["layers"][0]["velocity_subap_per_frame"] = (float(wind[0]), float(wind[1]))
    return PfcConfig.model_validate(data)


def _series(tele: dict, target, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Residual and open-loop series of a target: tilt axes (open loop: the bench's noise-free tilt) or a mode."""
    from pfc_core.fourier import FourierGrid

    if target in ("tip", "tilt"):
        ax = 0 if target == "tip" else 1
        return tele["tilt_residual"][:, ax], tele["tilt_pol"][:, ax]
    row, col, conj = FourierGrid(n).index(*target)
    r, p = tele["residual"][:, row, col], tele["pol"][:, row, col]
    return (np.conj(r), np.conj(p)) if conj else (r, p)


#: The residual's power "at the line" is summed within this distance of +-f0 (cycles/frame): the
#: lines of the experiment are 0.001 wide (FWHM), resolved by a 1024-frame Welch segment.
LINE_POWER_HALF_WIDTH = 0.001


def _line_power(x: np.ndarray, f0: float, seg: int = 1024) -> float:
    """Power of series ``x`` within :data:`LINE_POWER_HALF_WIDTH` of ``+-f0`` (two-sided Welch, Hann)."""
    from scipy.signal import welch

    f, p = welch(x, nperseg=min(seg, x.size // 2), return_onesided=False, detrend="constant")
    sel = np.abs(np.abs(f) - f0) <= LINE_POWER_HALF_WIDTH + 1e-12
    return float(p[sel].sum())


def _measured_etf(res: np.ndarray, ol: np.ndarray, f0: float, seg: int) -> float:
    """``|S_{ol,res}(f0) / S_{ol,ol}(f0)|``: the closed loop's response to the open-loop series at the line."""
    from scipy.signal import csd, welch

    f, pxx = welch(ol, nperseg=seg, return_onesided=False, detrend="constant")
    _, pxy = csd(ol, res, nperseg=seg, return_onesided=False, detrend="constant")
    i = int(np.argmin(np.abs(f - f0)))
    return float(np.abs(pxy[i]) / pxx[i])


def _model_etf(coefficients, target, f0: float, n: int) -> float:
    from pfc_core.controllers import PredictiveController, TipTiltLqg
    from pfc_core.fourier import FourierGrid

    if target in ("tip", "tilt"):
        if coefficients.tip_tilt is None:
            return float("nan")
        return float(np.abs(TipTiltLqg(coefficients.tip_tilt).etf([f0])[0, 0 if target == "tip" else 1]))
    row, col, conj = FourierGrid(n).index(*target)
    e = PredictiveController(coefficients).etf(np.array([-f0 if conj else f0]))
    return float(np.abs(e[0, row, col]))


def _without_comb(x: np.ndarray, periods: Sequence[float]) -> np.ndarray:
    """``x`` with its periodic parts of the given periods (frames) removed (the plate-reset comb)."""
    from pfc_core.vibrations import periodic_component

    y = np.asarray(x, dtype=float) - np.mean(x)
    for p in periods:
        y = y - periodic_component(y, p)[0]
    return y


def run_case(cfg, vibrations: Sequence[dict], *, frames: int = 4096, wind=None, label: str = "") -> dict[str, Any]:
    """One case: telemetry with the integrator, identification, PFC without and with the lines' model.

    ``vibrations``: ``[[bench.vibrations]]`` entries as dicts. Returns the numbers of the
    module docstring (JSON-ready).
    """
    from services.offline.runner import run_closed_loop
    from pfc_core.psd import fit_segment_length
    from pfc_core.vibrations import tilt_nm_per_slope
    from pfc_core.wind_model import coefficients_from_identification
    from services.assembly import build_aperture, identify_and_design, wind_model_options

    c = _with(cfg, vibrations, wind)
    n = c.system.grid_size
    d = c.system.delay_frames
    tt = c.bench.dm.tip_tilt
    tel = run_closed_loop(c, "integrator", frames=frames, progress=False).telemetry
    tt_pol = tilt_pol_from_residual(tel["tilt_residual"], tt.gain, tt.leak, d)
    result, outcome, timings = identify_and_design(c, tel["pol"], tip_tilt_pol=tt_pol)
    true_v = np.array(c.bench.atmosphere.layers[0].velocity_subap_per_frame)
    out: dict[str, Any] = {
        "label": label,
        "vibrations": [dict(v) for v in vibrations],
        "wind_true": true_v.tolist(),
        "message": result.message,
        "design": outcome.reason,
        "identify_s": timings["identify"],
        "design_s": timings["design"],
        "layers": [list(L.velocity_subap_per_frame) for L in result.layers],
        "alias_counts": list(result.alias_counts),
        "reported": [v.to_dict() for v in result.vibrations],
        "reset_comb_periods_frames": [float(p) for p, _ in result.reset_combs],
    }
    if result.layers:
        errs = [float(np.max(np.abs(np.array(L.velocity_subap_per_frame) - true_v))) for L in result.layers]
        out["wind_error"] = float(min(errs))
        out["false_layers"] = int(sum(e > 0.02 for e in errs))
    else:
        out["wind_error"] = None
        out["false_layers"] = 0
    lines = []
    for v in vibrations:
        tgt = v["target"] if isinstance(v["target"], str) else tuple(v["target"])
        f0 = float(v["frequency_cycles_per_frame"])
        same = [r for r in result.vibrations
                if (r.target == tgt if isinstance(tgt, str) else tuple(r.target) in (tgt, (-tgt[0], -tgt[1])))]
        err = min((abs(r.frequency_cycles_per_frame - f0) for r in same), default=None)
        lines.append({"target": tgt if isinstance(tgt, str) else list(tgt), "frequency": f0,
                      "reported_frequency_error": err,
                      "reported_rms_nm": next((r.rms_nm for r in same
                                               if abs(r.frequency_cycles_per_frame - f0) == err), None)})
    out["lines"] = lines
    if outcome.coefficients is None:
        out["refused"] = outcome.reason
        return out
    opts = wind_model_options(c)
    plain = coefficients_from_identification(result, d, model_vibrations=False, **opts).coefficients
    runs = {"pfc": run_closed_loop(c, "pfc", coefficients=plain, frames=frames, progress=False),
            "pfc_vib": run_closed_loop(c, "pfc", coefficients=outcome.coefficients, frames=frames, progress=False)}
    seg = fit_segment_length(256, frames // 2)
    skip = 200
    nm_per_slope = tilt_nm_per_slope(build_aperture(c), n)
    for name, r in runs.items():
        out[f"rms_residual_wfs_nm_{name}"] = r.summary["rms_residual_wfs_nm"]
        tr = r.telemetry["tilt_residual"][skip:]
        out[f"rms_tilt_residual_nm_{name}"] = float(np.sqrt(np.mean(np.sum(tr**2, axis=1)))) * nm_per_slope
    combs = out["reset_comb_periods_frames"]
    for ln, v in zip(lines, vibrations):
        tgt = v["target"] if isinstance(v["target"], str) else tuple(v["target"])
        f0 = float(v["frequency_cycles_per_frame"])
        pw, pw_raw = {}, {}
        for name, r in runs.items():
            res, ol = _series(r.telemetry, tgt, n)
            res, ol = res[skip:], ol[skip:]
            pw_raw[name] = _line_power(res, f0)
            if isinstance(tgt, str):
                # the plate-reset comb (periodic, a bench artefact the analysis masks) has a harmonic
                # every |v|/L: at 0.25 subap/frame one lies 0.0003 from a 0.02 line, inside the band
                # measured "at the line"; measure the line, not the comb's residual, for both runs alike
                res, ol = _without_comb(res, combs), _without_comb(ol, combs)
            pw[name] = _line_power(res, f0)
            ln[f"measured_etf_{name}"] = _measured_etf(res, ol, f0, seg)
        ln["line_power_ratio"] = pw["pfc"] / max(pw["pfc_vib"], 1e-300)
        ln["line_power_ratio_with_comb"] = pw_raw["pfc"] / max(pw_raw["pfc_vib"], 1e-300)
        ln["model_etf_pfc_vib"] = _model_etf(outcome.coefficients, tgt, f0, n)
        ln["model_etf_pfc"] = _model_etf(plain, tgt, f0, n) if not isinstance(tgt, str) else None
    return out


def default_cases(quick: bool = False) -> list[dict]:
    """The experiment's cases (``quick``: the issue's tip line only)."""
    tip = {"target": "tip", "frequency_cycles_per_frame": 0.07, "rms_nm": 5.0, "linewidth_cycles_per_frame": 0.001}
    cases = [{"label": "tip line 0.07", "vibrations": [tip]}]
    if quick:
        return cases
    cases.append({"label": "tip 0.07 + mode (6, 4) 0.23", "vibrations": [
        tip, {"target": [6, 4], "frequency_cycles_per_frame": 0.23, "rms_nm": 5.0,
              "linewidth_cycles_per_frame": 0.001}]})
    for f in (0.02, 0.15, 0.3, 0.45):
        cases.append({"label": f"tip line {f}", "vibrations": [dict(tip, frequency_cycles_per_frame=f)]})
    cases.append({"label": "mode (6, 0) line 0.008 from its frozen-flow peak", "vibrations": [
        {"target": [6, 0], "frequency_cycles_per_frame": 0.05, "rms_nm": 5.0, "linewidth_cycles_per_frame": 0.001}]})
    cases.append({"label": "wind 0.6 subap/frame, mode (6, 4) line 0.23", "vibrations": [
        {"target": [6, 4], "frequency_cycles_per_frame": 0.23, "rms_nm": 5.0, "linewidth_cycles_per_frame": 0.001}],
        "wind": (0.6, 0.0)})
    return cases


def vibration_experiment(ctx) -> dict:
    """The experiment inside ``pfc reproduce`` (``ctx``: its context: ``cfg``, ``frames``, ``quick``)."""
    frames = max(int(ctx.frames), 2048)
    cases = [run_case(ctx.cfg, c["vibrations"], frames=frames, wind=c.get("wind"), label=c["label"])
             for c in default_cases(ctx.quick)]
    return {"paper": PAPER_STATEMENT, "targets": TARGETS, "frames": frames, "cases": cases}


def _g(v, fmt: str = ".3g") -> str:
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def vibration_report_md(r: dict) -> str:
    """The experiment's section of REPORT.md."""
    L = ["## Vibration and aliasing analysis, vibration lines controlled\n", f"{r['paper']}\n",
         f"{r['frames']} frames per run; targets: wind within {TARGETS['wind_error_max']} subap/frame, no false "
         f"layer; line within {TARGETS['line_frequency_error_max']} cycles/frame on its target; line power "
         f">= {TARGETS['line_power_ratio_min']:.0f}x lower than PFC without the model; measured ETF at the line "
         f"<= {TARGETS['measured_etf_max']}.\n",
         "| case | wind error | false layers | aliases | line | freq. error | power ratio | measured ETF "
         "(no model / model) | model ETF | WFS RMS no model / model (nm) |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for c in r["cases"]:
        for i, ln in enumerate(c["lines"]):
            head = (f"| {c['label']} | {_g(c['wind_error'])} | {c['false_layers']} | "
                    f"{'/'.join(str(a) for a in c['alias_counts']) or '0'} |") if i == 0 else "| | | | |"
            L.append(f"{head} {ln['target']} @ {ln['frequency']} | {_g(ln['reported_frequency_error'])} | "
                     f"{_g(ln.get('line_power_ratio'))} | {_g(ln.get('measured_etf_pfc'))} / "
                     f"{_g(ln.get('measured_etf_pfc_vib'))} | {_g(ln.get('model_etf_pfc_vib'))} | "
                     f"{_g(c.get('rms_residual_wfs_nm_pfc'), '.2f')} / {_g(c.get('rms_residual_wfs_nm_pfc_vib'), '.2f')} |")
        if "refused" in c:
            L.append(f"\n{c['label']}: {c['refused']}\n")
    combs = [(c["label"], p) for c in r["cases"] for p in c.get("reset_comb_periods_frames", [])]
    if combs:
        L.append("\nPlate-reset comb masked on tip/tilt (confirmed on the tilt POL; tip/tilt line powers are "
                 "measured with it removed): " + "; ".join(f"{lab}: period {p:.1f} frames" for lab, p in combs) + "\n")
    return "\n".join(L) + "\n"
