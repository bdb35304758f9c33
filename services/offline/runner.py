"""The offline closed-loop experiment runner: the simulated bench driven by the real FastLoop.

One process, lockstep: for each frame the bench is measured, the *same*
:class:`pfc_core.loop.FastLoop` the fast-loop service runs (built by
:func:`services.assembly.build_fast_loop`) computes the commands, the bench
applies them and advances. Nothing about control is implemented here.

What is measured per frame
--------------------------
* ``rms_wfs_nm`` — RMS over the pupil of the phase the loop reconstructs from
  the slopes (the residual the WFS sees; what the paper quotes).
* ``rms_pol_nm`` — the same for the pseudo-open-loop phase (the WFS-measured
  total, atmosphere plus noise, as if uncorrected).
* ``rms_true_nm`` — RMS of the bench's true residual phase on its fine grid
  (atmosphere minus both mirrors; includes fitting and aliasing, which the WFS
  cannot see), when the bench exposes it.

Time averages skip the first ``skip_frames`` frames (loop convergence) and are
``sqrt(mean(rms^2))``. A run whose residual grows without bound is stopped and
reported as unstable rather than raising.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from bench_sim.analysis import RESET_GUARD_FRAMES, residual_statistics, rms_timeline, time_rms
from pfc_core.aperture import masked_rms
from pfc_core.fourier import FourierGrid, from_modes
from pfc_core.kinds import CONTROLLER_KINDS
from services.config import ConfigError, PfcConfig, dump_config_toml

__all__ = ["RunResult", "run_closed_loop", "with_overrides", "scenario_description", "CONTROLLERS"]

CONTROLLERS = CONTROLLER_KINDS

#: A run is declared diverged when the WFS residual (over the grid, tilt
#: excluded) exceeds this multiple of its open-loop value in the first frames
#: (before any command lands), or is not finite. The POL cannot be the
#: reference: when the mirrors clip it no longer equals the open-loop phase.
DIVERGENCE_FACTOR = 4.0
#: A mode is flagged unstable when its residual power over the last quarter of
#: the run exceeds its pseudo-open-loop power by this factor.
MODE_GROWTH_FACTOR = 10.0
#: ... over at least this many frames (shorter runs skip the per-mode check).
MODE_CHECK_MIN_FRAMES = 128


@dataclass
class RunResult:
    """Outcome of one run.

    Attributes
    ----------
    summary : dict
        JSON-able: RMS values (nm), Strehl, clipping counts, frames/s,
        stability, scenario, software version (see :func:`run_closed_loop`).
    telemetry : dict[str, np.ndarray]
        ``frame`` (T,), ``rms_wfs_nm``, ``rms_pol_nm``, ``rms_true_nm`` (T,)
        float, ``tilt_residual`` / ``tilt_pol`` (T, 2) mean x/y slopes
        (nm/subap) that the FTR's tip/tilt management took out, and when kept ``residual`` / ``pol`` (T, N, N//2+1) complex64
        half-plane modes.
    camera : dict
        Far-field results from the bench's camera (PSF, radial profile) when
        available.
    """

    summary: dict
    telemetry: dict[str, np.ndarray] = field(default_factory=dict)
    camera: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- config helpers
def with_overrides(cfg: PfcConfig, overrides: Mapping[str, Any]) -> PfcConfig:
    """A re-validated copy of ``cfg`` with dotted-path fields replaced.

    ``with_overrides(cfg, {"system.delay_frames": 3})``. Unknown paths raise
    :class:`ConfigError` naming the path.
    """
    data = cfg.model_dump()
    for path, value in overrides.items():
        node = data
        parts = path.split(".")
        for p in parts[:-1]:
            if not isinstance(node, dict) or p not in node:
                raise ConfigError(f"unknown configuration field {path!r}")
            node = node[p]
        if not isinstance(node, dict) or parts[-1] not in node:
            raise ConfigError(f"unknown configuration field {path!r}")
        node[parts[-1]] = value
    try:
        return PfcConfig.model_validate(data)
    except Exception as exc:  # pydantic ValidationError -> the project's error type
        raise ConfigError(f"invalid override {dict(overrides)!r}: {exc}") from None


def _wind_overrides(cfg: PfcConfig, wind: Sequence[float] | None) -> dict:
    if wind is None:
        return {}
    if len(wind) != 2 or not all(math.isfinite(float(w)) for w in wind):
        raise ConfigError(f"wind must be two finite numbers VX,VY in subap/frame, got {wind!r}")
    layers = [l.model_dump() for l in cfg.bench.atmosphere.layers]
    if len(layers) != 1:
        raise ConfigError(
            f"--wind sets the velocity of a single-layer atmosphere; bench.atmosphere.layers has {len(layers)} layers"
        )
    layers[0]["velocity_subap_per_frame"] = (float(wind[0]), float(wind[1]))
    return {"bench.atmosphere.layers": layers}


def scenario_description(cfg: PfcConfig) -> dict:
    """The scenario's key parameters, for every output (JSON-able)."""
    s, a = cfg.system, cfg.bench.atmosphere
    return {
        "grid_size": s.grid_size,
        "mode_numbers_refer_to": f"{s.grid_size}x{s.grid_size} phase grid",
        "pupil": f"{s.pupil_shape} {s.pupil_diameter_subap:g} subap",
        "delay_frames": s.delay_frames,
        "reconstructor": s.reconstructor,
        "atmosphere_enabled": a.enabled,
        "layers": [
            {"velocity_subap_per_frame": list(l.velocity_subap_per_frame), "power_fraction": l.power_fraction}
            for l in a.layers
        ],
        "total_rms_nm": a.total_rms_nm,
        "outer_scale_subap": a.outer_scale_subap,
        "plate_length_subap": a.plate_length_subap,
        "boundary": a.boundary,
        "wfs_noise_rms_nm": cfg.bench.wfs.noise_rms_nm,
        "wfs_oversampling": cfg.bench.wfs.oversampling,
        "seeds": {"atmosphere": a.seed, "wfs": cfg.bench.wfs.seed},
    }


# --------------------------------------------------------------------------- the run
def run_closed_loop(
    cfg: PfcConfig,
    controller: str = "integrator",
    *,
    wind: Sequence[float] | None = None,
    filter_wind: Sequence[float] | None = None,
    delay_frames: int | None = None,
    frames: int | None = None,
    coefficients=None,
    atmosphere_seed: int | None = None,
    open_loop: bool = False,
    record: str | Path | None = None,
    keep_modes: bool = True,
    skip_frames: int | None = None,
    progress: bool | Callable[[int, int, float], None] | None = None,
    true_every: int | None = None,
    keep_pol_slopes: bool = False,
    config_text: str | None = None,
    label: str = "",
) -> RunResult:
    """Run the bench in closed (or open) loop with the project's FastLoop.

    Parameters
    ----------
    cfg : PfcConfig
        The scenario.
    controller : {"integrator", "dc-lqg", "pfc"}
    wind : (vx, vy), optional
        Override the (single) atmospheric layer's velocity, subap/frame.
    filter_wind : (vx, vy), optional
        Wind the PFC filter is designed for (default: the bench's true layers,
        as in the paper); ignored when ``coefficients`` is given.
    delay_frames : int, optional
        Override ``system.delay_frames`` (1..3).
    frames : int, optional
        Frames to run (default 4096, the paper's run length).
    atmosphere_seed : int, optional
        Override ``bench.atmosphere.seed`` (another phase screen, same statistics):
        a learned predictor is tested on a screen it was not trained on.
    coefficients : CoefficientSet, optional
        Use this coefficient set for "pfc" / "dc-lqg" instead of building one.
    open_loop : bool
        Leave the loop open (no correction): the reference for ETF measurements.
    record : path, optional
        Write the telemetry to this HDF5 file (:mod:`services.recording`).
    keep_modes : bool
        Keep the residual and POL half-plane modes in ``RunResult.telemetry``.
    skip_frames : int, optional
        Frames excluded from time averages (default: 100, or T/10 if shorter).
    progress : bool or callable
        ``True`` prints progress to stderr about once a second; a callable gets
        ``(frame, frames, frames_per_s)``; default: on for runs > 2000 frames
        when stderr is a terminal.
    keep_pol_slopes : bool
        Keep the loop's POL slopes (measured + the mirrors' modelled slopes,
        :attr:`pfc_core.loop.FastLoop.pol_slopes`) in ``telemetry["pol_slopes"]`` (T, 2, N, N)
        float32 and in the recording: what a slope-domain predictor trains on. Only on the
        loop's general path (not with the fused PFC frame, where they are not kept).
    true_every : int, optional
        Sample the (costly, fine-grid) true residual every this many frames
        (default: the camera's ``stack_every_frames``).
    config_text : str, optional
        TOML text recorded with the telemetry (default: the dumped config).
    label : str
        Free text stored in the summary.

    Returns
    -------
    RunResult
    """
    from services.assembly import build_bench
    from services.assembly import build_fast_loop

    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    over = _wind_overrides(cfg, wind)
    if delay_frames is not None:
        over["system.delay_frames"] = int(delay_frames)
    if atmosphere_seed is not None:
        over["bench.atmosphere.seed"] = int(atmosphere_seed)
    if over:
        cfg = with_overrides(cfg, over)
    n_frames = 4096 if frames is None else int(frames)
    if n_frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    skip = min(100, n_frames // 10) if skip_frames is None else int(skip_frames)

    coeffs = coefficients
    if controller == "pfc" and coeffs is None:
        coeffs = pfc_coefficients(cfg, filter_wind)

    bench = build_bench(cfg)
    loop = build_fast_loop(cfg, controller, coeffs)
    if open_loop:
        loop.open_loop()  # flat mirrors, controller not stepped: residual = POL = open-loop phase
    keep_slopes = bool(keep_pol_slopes) and not loop._fused
    loop.record_pol_slopes = keep_slopes
    pol_slopes = np.zeros((n_frames if keep_slopes else 0, 2, cfg.system.grid_size, cfg.system.grid_size),
                          np.float32)
    grid = FourierGrid(cfg.system.grid_size)
    half = grid.half_shape

    residual = np.zeros((n_frames, *half), np.complex64)
    pol = np.zeros((n_frames, *half), np.complex64)
    rms_true = np.full(n_frames, np.nan)
    # Mean slopes (nm/subap) the FTR removed (tip/tilt management): residual and open-loop.
    tilt_res = np.zeros((n_frames, 2))
    tilt_pol = np.zeros((n_frames, 2))
    tilt_cmd = np.zeros((n_frames, 2))  # the tilt loop's command (what the WFS sees of the tilt mirror)
    manage_tt = bool(getattr(loop.reconstructor, "tip_tilt", False))
    ap_mask = bench.aperture
    n_ap = float(ap_mask.sum())
    # Per-frame divergence watch through Parseval (cheap; over the whole grid).
    weight = np.where(grid.piston_mask, 0.0, grid.mode_weight) / float(grid.n) ** 4
    res_power = np.zeros(half)  # per-mode residual power over the last quarter
    pol_power = np.zeros(half)
    last_quarter = n_frames - max(1, n_frames // 4)

    true_every = max(1, int(true_every or cfg.bench.camera.stack_every_frames))
    show = _progress_fn(progress, n_frames)
    diverged_at: int | None = None
    open_level = 0.0
    watch_from = 4 * cfg.system.delay_frames + 10
    t0 = time.perf_counter()
    t_show = t0
    done = 0
    for i in range(n_frames):
        sx, sy = bench.measure()
        out = loop.step(sx, sy)
        bench.apply(out.woofer_command, out.tweeter_command, out.tip_tilt_command)
        r_modes = out.residual_modes
        p_modes = out.pol_modes
        residual[i] = r_modes
        pol[i] = p_modes
        if keep_slopes:
            pol_slopes[i] = loop.pol_slopes
        if manage_tt:
            tilt_res[i] = loop.reconstructor.last_tip_tilt
            ox, oy = bench.open_loop_slopes()
            tilt_pol[i] = (ox.sum() / n_ap, oy.sum() / n_ap)
            tilt_cmd[i] = out.tip_tilt_state
        if i % true_every == 0:
            rms_true[i] = bench.true_residual_rms()
        if i >= last_quarter:
            res_power += r_modes.real**2 + r_modes.imag**2
            pol_power += p_modes.real**2 + p_modes.imag**2
        if i == skip - 1:
            bench.camera.reset()  # the far-field stack starts after the loop has converged
        bench.advance()
        done = i + 1
        rw = float(np.sqrt(np.vdot(weight, r_modes.real**2 + r_modes.imag**2).real))
        if i < cfg.system.delay_frames:
            open_level = max(open_level, rw)  # no command has landed yet: the open-loop residual
        if not math.isfinite(rw) or (i > watch_from and rw > DIVERGENCE_FACTOR * max(open_level, 1e-9)):
            diverged_at = i
            break
        if show is not None:
            now = time.perf_counter()
            if now - t_show >= 1.0:
                t_show = now
                show(done, n_frames, done / (now - t0))
    elapsed = time.perf_counter() - t0
    if show is not None:
        show(done, n_frames, done / max(elapsed, 1e-9))

    residual, pol, rms_true = residual[:done], pol[:done], rms_true[:done]
    rms_wfs = _wfs_rms(residual, tilt_res[:done] if manage_tt else None, loop.reconstructor, ap_mask)
    rms_pol = _wfs_rms(pol, tilt_pol[:done] if manage_tt else None, loop.reconstructor, ap_mask)
    tele = {"frame": np.arange(done), "rms_wfs_nm": rms_wfs, "rms_pol_nm": rms_pol, "rms_true_nm": rms_true,
            "tilt_residual": tilt_res[:done], "tilt_pol": tilt_pol[:done],
            "tilt_pol_wfs": _measured_tilt_pol(tilt_res[:done], tilt_cmd[:done], cfg.system.delay_frames)}
    if keep_modes:
        tele["residual"] = residual
        tele["pol"] = pol
    if keep_slopes:
        tele["pol_slopes"] = pol_slopes[:done]

    # The per-mode check needs enough frames for a power estimate per mode.
    mode_check = diverged_at is None and not open_loop and done - last_quarter >= MODE_CHECK_MIN_FRAMES
    unstable_modes = _unstable_modes(grid, res_power, pol_power, loop) if mode_check else []
    stable = diverged_at is None and not unstable_modes
    skip_eff = min(skip, max(done - 1, 0))
    camera = _camera_results(bench)
    resets = bench.atmosphere.reset_frames(done)
    stats = residual_statistics(rms_wfs, skip_eff, resets)
    summary: dict[str, Any] = {
        "label": label,
        "controller": "open-loop" if open_loop else controller,
        "controller_requested": controller,
        "open_loop": bool(open_loop),
        "frames": done,
        "frames_requested": n_frames,
        "skip_frames": skip_eff,
        "rms_total_wfs_nm": _safe_rms(rms_pol, skip_eff),
        "rms_residual_wfs_nm": _safe_rms(rms_wfs, skip_eff),
        "rms_residual_wfs_mean_per_frame_nm": stats["mean_per_frame_nm"],
        "rms_residual_wfs_no_reset_nm": stats["no_reset_nm"],
        "plate_reset_frames": [int(f) for f in resets],
        "reset_guard_frames": RESET_GUARD_FRAMES,
        "rms_residual_true_nm": _safe_rms(rms_true, skip_eff),
        "strehl_peak": camera.get("strehl_peak"),
        "strehl_marechal": camera.get("strehl_marechal"),
        "far_field_rms_nm": camera.get("far_field_rms_nm"),
        "camera_exposures": camera.get("exposures", 0),
        "clip_counts": {"mirrors": {k: int(v) for k, v in bench.clip_counts.items()},
                        "dm_chain": _clip_counts(loop)},
        "frames_per_s": done / max(elapsed, 1e-9),
        "elapsed_s": elapsed,
        "stable": bool(stable),
        "diverged_at_frame": diverged_at,
        "unstable_modes": unstable_modes,
        "mode_check": bool(mode_check),
        "coefficient_version": getattr(coeffs, "version", None),
        "filter_wind": None if filter_wind is None else [float(filter_wind[0]), float(filter_wind[1])],
        "scenario": scenario_description(cfg),
        "software_version": _software_version(),
    }
    result = RunResult(summary=summary, telemetry=tele, camera=camera)
    if record:
        _record(Path(record), cfg, config_text, result, residual, pol, coeffs)
    return result


def pfc_coefficients(cfg: PfcConfig, filter_wind: Sequence[float] | None = None):
    """The PFC coefficient set built for a known wind (the paper's method, via services.assembly).

    ``filter_wind`` (subap/frame) replaces the wind the filter assumes
    (one layer); default: ``controller.lqg.known_wind`` if set, else the
    bench's true layers.
    """
    from services.assembly import known_wind_coefficients
    from services.config import LayerConfig

    layers = None if filter_wind is None else [
        LayerConfig(velocity_subap_per_frame=(float(filter_wind[0]), float(filter_wind[1])), power_fraction=1.0)]
    return known_wind_coefficients(cfg, layers)


# --------------------------------------------------------------------------- helpers
def _wfs_rms(modes: np.ndarray, tilt: np.ndarray | None, reconstructor, aperture: np.ndarray,
             block: int = 512) -> np.ndarray:
    """Per-frame WFS-measured RMS (nm): the bench's definition (pupil piston removed, tilt plane included).

    ``modes`` are the FTR's half-plane modes; ``tilt`` the mean slopes its
    tip/tilt management removed (None: not managed), put back as the
    reconstructor's own plane.
    """
    if tilt is None:
        out = np.empty(modes.shape[0])
        for s in range(0, modes.shape[0], block):
            out[s : s + block] = rms_timeline(modes[s : s + block], None if aperture.all() else aperture)
        return out
    n = modes.shape[-2]
    out = np.empty(modes.shape[0])
    for s in range(0, modes.shape[0], block):
        maps = from_modes(modes[s : s + block], n) + reconstructor.tip_tilt_plane(tilt[s : s + block, 0],
                                                                                tilt[s : s + block, 1])
        out[s : s + block] = masked_rms(maps, aperture)
    return out


def _measured_tilt_pol(tilt_residual: np.ndarray, tilt_command: np.ndarray, delay_frames: int) -> np.ndarray:
    """The tilt POL as the loop measures it: removed mean slopes plus the tilt command in force (nm/subap)."""
    out = np.array(tilt_residual, dtype=float)
    out[delay_frames:] += tilt_command[: max(0, out.shape[0] - delay_frames)]
    return out


def _camera_results(bench) -> dict:
    cam = bench.camera
    if cam.exposures == 0:
        return {}
    radius, profile = cam.profile()
    return {"strehl_peak": cam.strehl_peak(), "strehl_marechal": cam.strehl_marechal(),
            "far_field_rms_nm": cam.rms_nm(), "exposures": cam.exposures,
            "profile_radius_lambda_over_d": radius, "profile": profile}


def _clip_counts(loop) -> dict:
    chain = getattr(loop, "dm_chain", None)
    counts = getattr(chain, "clip_counts", None) or {}
    return {str(k): int(v) for k, v in counts.items()}


def _unstable_modes(grid: FourierGrid, res_power, pol_power, loop) -> list[list[int]]:
    """Modes whose closed-loop residual power exceeds their open-loop power by MODE_GROWTH_FACTOR."""
    controlled = getattr(getattr(loop, "reconstructor", None), "controlled", None)
    bad = res_power > MODE_GROWTH_FACTOR * np.maximum(pol_power, 1e-30)
    bad &= res_power > 1e-6 * res_power.sum()
    if controlled is not None:
        bad &= np.asarray(controlled, bool)
    bad &= ~grid.duplicate_mask
    rows, cols = np.nonzero(bad)
    return [[int(grid.k[r, c]), int(grid.l[r, c])] for r, c in zip(rows, cols)][:50]


def _safe_rms(timeline: np.ndarray, skip: int) -> float | None:
    t = timeline[skip:]
    t = t[np.isfinite(t)]
    return time_rms(t) if t.size else None


def _software_version() -> str:
    from services.recording import software_version

    return software_version()


def _progress_fn(progress, n_frames: int):
    if callable(progress):
        return progress
    if progress is None:
        progress = n_frames > 2000 and sys.stderr.isatty()
    if not progress:
        return None

    def show(done: int, total: int, fps: float) -> None:
        eta = (total - done) / max(fps, 1e-9)
        end = "\n" if done >= total else ""
        print(f"\r  frame {done}/{total}  {fps:7.0f} frames/s  eta {eta:5.1f} s", end=end, file=sys.stderr, flush=True)

    return show


def _record(path: Path, cfg: PfcConfig, config_text: str | None, result: RunResult, residual, pol, coeffs) -> None:
    from services.recording import RecordingWriter

    n = cfg.system.grid_size
    half = (n, n // 2 + 1)
    streams = {
        "residual": (half, np.complex64, {"units": "nm, half-plane modes (unnormalised rfft2)", "layout": "[l, k]"}),
        "pol": (half, np.complex64, {"units": "nm, half-plane modes (unnormalised rfft2)", "layout": "[l, k]"}),
        "rms": ((3,), np.float32, {"units": "nm", "layout": "rms_wfs_nm, rms_pol_nm, rms_true_nm"}),
        "tilt_pol": ((2,), np.float64, {"units": "nm/subap", "layout": "mean x, y open-loop slopes (noise-free)"}),
        "tilt_pol_wfs": ((2,), np.float64, {"units": "nm/subap",
                                            "layout": "mean x, y slopes removed + tilt command in force"}),
        "tilt_residual": ((2,), np.float64, {"units": "nm/subap", "layout": "mean x, y slopes the FTR removed"}),
    }
    if "pol_slopes" in result.telemetry:
        streams["pol_slopes"] = ((2, n, n), np.float32, {"units": "nm/subap",
                                                         "layout": "x, y: measured + modelled mirror slopes"})
    text = config_text if config_text is not None else dump_config_toml(cfg)
    t = result.telemetry
    path.parent.mkdir(parents=True, exist_ok=True)
    with RecordingWriter(path, text, result.summary["software_version"], streams,
                         chunk_frames=cfg.recorder.chunk_frames, metadata={"summary": result.summary}) as w:
        frames = t["frame"]
        w.append_block("residual", frames, residual)
        w.append_block("pol", frames, pol)
        w.append_block("rms", frames, np.stack([t["rms_wfs_nm"], t["rms_pol_nm"], t["rms_true_nm"]], axis=1))
        w.append_block("tilt_pol", frames, t["tilt_pol"])
        w.append_block("tilt_pol_wfs", frames, t["tilt_pol_wfs"])
        w.append_block("tilt_residual", frames, t["tilt_residual"])
        if "pol_slopes" in t:
            w.append_block("pol_slopes", frames, t["pol_slopes"])
        if coeffs is not None:
            w.add_coefficients(coeffs)
