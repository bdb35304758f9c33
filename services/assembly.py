"""Configuration -> objects: the one place where the bench and the loop are built.

Everything numerical is built here from one :class:`services.config.PfcConfig`
so that the offline experiment and the real-time services run the same bench
and the same loop:

* :func:`build_bench` — the simulated bench, given the same pupil, FTR and
  woofer model as the loop (:mod:`bench_sim` never reads the config into
  pfc_core objects itself).
* :func:`build_reconstructor` — the FTR for the pupil of ``system`` (tip/tilt
  managed, as the bench's calibration FTR, so the loop can close a tilt loop on
  the woofer).
* :func:`build_woofer`, :func:`build_dm_chain` — mirrors of ``bench.dm``.
* :func:`build_controller` — any of :data:`pfc_core.kinds.CONTROLLER_KINDS`.
* :func:`known_wind_coefficients` — the paper's PFC for an a-priori wind.
* :func:`build_fast_loop` — all of the above in a :class:`pfc_core.loop.FastLoop`.

Model used for the Kalman designs (the plant the loop really has, docs/METHOD.md P11):
open-loop variance per mode from the von Kármán prior scaled to
``bench.atmosphere.total_rms_nm``; noise per mode from the FTR noise model
``N^2 s^2 / |G|^2`` with the slope noise ``s`` that gives
``bench.wfs.noise_rms_nm`` of phase noise; measurement gain = the FTR's
transfer on Fried (Shack-Hartmann) slopes.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from bench_sim.atmosphere import TABLE_MAX_BYTES
from bench_sim.bench import Bench
from pfc_core.aperture import pupil_mask
from pfc_core.calibration import InteractionModel, PokePlan, config_fingerprint
from pfc_core.coefficients import CoefficientSet, WindLayer, require_validated
from pfc_core.controllers import Controller, LeakyIntegrator, PredictiveController
from pfc_core.dm import WooferModel
from pfc_core.dm_chain import DmChain
from pfc_core.ftr import FourierReconstructor
from pfc_core.kalman import design_dc_lqg, design_pfc, frozen_flow_model
from pfc_core.kinds import CONTROLLER_KINDS
from pfc_core.lmmse import LmmseCoefficients, LmmseController
from pfc_core.loop import FastLoop
from pfc_core.priors import von_karman_mode_variance
from services.config import LayerConfig, PfcConfig

__all__ = [
    "AssemblyError",
    "CONTROLLER_KINDS",
    "build_aperture",
    "build_reconstructor",
    "build_woofer",
    "build_dm_chain",
    "measurement_gain",
    "lmmse_coefficients",
    "mode_priors",
    "build_controller",
    "default_coefficients",
    "known_wind_coefficients",
    "build_fast_loop",
    "calibration_identity",
    "build_mirror_model",
    "poke_plan",
    "load_interaction_model",
    "wind_model_options",
    "identify_and_design",
]


# Relative floor on the noise variance per mode: keeps the DARE well posed
# when the configured WFS noise is 0 (a noiseless bench).
_NOISE_FLOOR = 1e-9


class AssemblyError(ValueError):
    """A configuration or argument that cannot be turned into a loop."""


def _check_cfg(cfg) -> PfcConfig:
    if not isinstance(cfg, PfcConfig):
        raise AssemblyError(f"expected a services.config.PfcConfig, got {type(cfg).__name__}")
    return cfg


def build_aperture(cfg: PfcConfig) -> np.ndarray:
    """Illuminated subapertures (N, N) bool of ``cfg.system`` (the bench's pupil)."""
    s = _check_cfg(cfg).system
    return pupil_mask(s.grid_size, s.pupil_diameter_subap, s.pupil_shape, s.central_obstruction)


def build_reconstructor(cfg: PfcConfig) -> FourierReconstructor:
    """The loop's FTR: ``system.reconstructor`` geometry, the pupil, slope management when needed, tip/tilt managed."""
    s = _check_cfg(cfg).system
    return FourierReconstructor(s.grid_size, s.reconstructor, aperture=build_aperture(cfg), tip_tilt=True)


def build_woofer(cfg: PfcConfig) -> WooferModel:
    """Woofer geometry of ``bench.dm.woofer`` over the pupil of ``system``."""
    s = _check_cfg(cfg).system
    w = cfg.bench.dm.woofer
    return WooferModel(
        s.grid_size,
        w.actuators_across,
        s.pupil_diameter_subap,
        w.modes_kept,
        pupil_shape=s.pupil_shape,
        obstruction=s.central_obstruction,
    )


def build_dm_chain(cfg: PfcConfig, woofer: WooferModel | None = None) -> DmChain:
    """Leak-matched differentiators + per-DM integrators with the configured leaks and strokes."""
    dm = _check_cfg(cfg).bench.dm
    return DmChain(
        build_woofer(cfg) if woofer is None else woofer,
        woofer_leak=dm.woofer.leak,
        tweeter_leak=dm.tweeter.leak,
        woofer_stroke_nm=dm.woofer.stroke_nm,
        tweeter_stroke_nm=dm.tweeter.stroke_nm,
    )


def build_bench(cfg: PfcConfig, *, camera: bool = True,
                open_loop_table_max_bytes: int = TABLE_MAX_BYTES) -> Bench:
    """The simulated bench of ``cfg``, given the same pupil, FTR and woofer model the loop is built with.

    Parameters
    ----------
    cfg : PfcConfig
        The system and bench sections are used.
    camera : bool
        Stack far-field exposures as the bench runs (the offline runner's Strehl).
    open_loop_table_max_bytes : int
        Largest open-loop slope table to build (0: gather every frame).
    """
    return Bench(_check_cfg(cfg), aperture=build_aperture(cfg), reconstructor=build_reconstructor(cfg),
                 woofer_model=build_woofer(cfg), camera=camera,
                 open_loop_table_max_bytes=open_loop_table_max_bytes)


def measurement_gain(reconstructor: FourierReconstructor) -> np.ndarray:
    """Real per-mode response of the FTR to the true phase seen by Fried (Shack-Hartmann) slopes.

    Exactly real and in [0, 1] for mod-hud and Fried; for a Hudgin FTR on
    Fried slopes the response is complex and its real part is used.
    """
    return np.ascontiguousarray(reconstructor.transfer("fried").real)


def mode_priors(cfg: PfcConfig, reconstructor: FourierReconstructor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(open_loop_variance, noise_variance)`` per half-plane mode, nm^2 (unnormalised FFT).

    Von Kármán with the bench's outer scale scaled to ``total_rms_nm``; the
    noise from the FTR model for the slope noise that gives ``noise_rms_nm``
    of reconstructed phase noise (floored at 1e-9 of the mean prior).
    """
    cfg = _check_cfg(cfg)
    ftr = build_reconstructor(cfg) if reconstructor is None else reconstructor
    atm = cfg.bench.atmosphere
    v = von_karman_mode_variance(cfg.system.grid_size, atm.outer_scale_subap, atm.total_rms_nm)
    slope_noise = ftr.slope_noise_for_phase_rms(cfg.bench.wfs.noise_rms_nm)
    noise = ftr.noise_variance_per_mode(slope_noise)
    floor = _NOISE_FLOOR * max(float(np.mean(v)), 1.0)
    return v, np.maximum(noise, floor)


def _layers(cfg: PfcConfig, layers: Sequence[WindLayer | LayerConfig] | None) -> tuple[WindLayer, ...]:
    """The wind layers to design for: :class:`WindLayer` as given, a config :class:`LayerConfig`
    with ``controller.lqg.layer_alpha_magnitude``; default ``controller.lqg.known_wind``, else
    ``bench.atmosphere.layers``."""
    lqg = cfg.controller.lqg
    if layers is None:
        layers = lqg.known_wind or cfg.bench.atmosphere.layers
    out = []
    for lay in layers:
        if isinstance(lay, LayerConfig):
            lay = WindLayer(tuple(float(c) for c in lay.velocity_subap_per_frame), float(lay.power_fraction),
                            lqg.layer_alpha_magnitude)
        elif not isinstance(lay, WindLayer):
            raise AssemblyError(f"a wind layer is a WindLayer or a config LayerConfig, got {type(lay).__name__}")
        out.append(lay)
    if not out:
        raise AssemblyError("no wind layer: set controller.lqg.known_wind or bench.atmosphere.layers")
    return tuple(out)


def known_wind_coefficients(
    cfg: PfcConfig,
    layers: Sequence[WindLayer | LayerConfig] | None = None,
    delay_frames: int | None = None,
    *,
    version: int = 0,
) -> CoefficientSet:
    """PFC coefficients for an a-priori wind (the paper's known-wind filter).

    Parameters
    ----------
    cfg : PfcConfig
    layers : sequence of WindLayer or LayerConfig, optional
        Default ``controller.lqg.known_wind`` or else ``bench.atmosphere.layers``.
        ``|alpha|`` of config layers is ``controller.lqg.layer_alpha_magnitude``.
    delay_frames : int, optional
        Default ``system.delay_frames``.
    version : int
        Version stamped on the set.

    Returns
    -------
    CoefficientSet
        Validated (shapes, |alpha| < 1, closed-loop stability for the delay).
    """
    cfg = _check_cfg(cfg)
    ftr = build_reconstructor(cfg)
    v, noise = mode_priors(cfg, ftr)
    lqg = cfg.controller.lqg
    wind = _layers(cfg, layers)
    model = frozen_flow_model(
        cfg.system.grid_size,
        v,
        noise,
        wind,
        static_fraction=lqg.static_power_fraction,
        static_alpha=lqg.static_alpha,
        controlled=ftr.controlled,
        measurement_gain=measurement_gain(ftr),
    )
    delay = cfg.system.delay_frames if delay_frames is None else int(delay_frames)
    speeds = ", ".join(f"({w.velocity_subap_per_frame[0]:g}, {w.velocity_subap_per_frame[1]:g})" for w in wind)
    return design_pfc(model, delay, version=version, source=f"known wind {speeds} subap/frame")


def default_coefficients(cfg: PfcConfig, kind: str) -> CoefficientSet:
    """The set a ``pfc`` or ``dc-lqg`` controller runs before the wind ID has sent one.

    ``"pfc"``: :func:`known_wind_coefficients` (the bench's own layers);
    ``"dc-lqg"``: the static layer designed from the priors
    (``controller.lqg.static_alpha``). A design takes seconds: the fast-loop
    service makes them in a worker process, off the loop's interpreter.
    """
    cfg = _check_cfg(cfg)
    if kind == "pfc":
        return known_wind_coefficients(cfg)
    if kind != "dc-lqg":
        raise AssemblyError(f"no default coefficient set for controller kind {kind!r}")
    ftr = build_reconstructor(cfg)
    v, noise = mode_priors(cfg, ftr)
    return design_dc_lqg(
        cfg.system.grid_size, v, noise, cfg.controller.lqg.static_alpha, cfg.system.delay_frames,
        controlled=ftr.controlled, measurement_gain=measurement_gain(ftr), source="priors (dc-lqg)",
    )


def lmmse_coefficients(cfg: PfcConfig, pol_modes: np.ndarray, tilt_pol: np.ndarray | None,
                       velocity_subap_per_frame, *, history_frames: int = 16, ridge: float = 1e-3,
                       version: int = 0, source: str = "", pol_slopes: np.ndarray | None = None) -> LmmseCoefficients:
    """Train the flow-following slope predictor (:func:`pfc_core.lmmse.train_lmmse`) for the configured loop.

    The loop's delay (the horizon), reconstructor geometry, pupil and measurement gain come from
    ``cfg``; the POL modes ``(T, N, N//2+1)`` and tilt POL ``(T, 2)`` (nm/subap, None: no tilt) from
    telemetry; the wind that steers the windows from the wind ID (or a known wind). With
    ``pol_slopes`` (T, 2, N, N), the loop's measured POL slopes (``FastLoop.pol_slopes``), it is
    trained on those and runs on them ("measured"); else on the slopes the modes make. Validated.
    """
    from pfc_core.lmmse import train_lmmse

    cfg = _check_cfg(cfg)
    ftr = build_reconstructor(cfg)
    cs = train_lmmse(
        pol_modes, tilt_pol, velocity_subap_per_frame=velocity_subap_per_frame,
        delay_frames=cfg.system.delay_frames, measurement_gain=measurement_gain(ftr),
        history_frames=history_frames, geometry=cfg.system.reconstructor, aperture=build_aperture(cfg),
        ridge=ridge, version=version, source=source, slopes=pol_slopes,
    )
    cs.validate(n=cfg.system.grid_size, delay_frames=cfg.system.delay_frames)
    return cs


def build_controller(cfg: PfcConfig, kind: str, coefficients: CoefficientSet | None = None) -> Controller:
    """A controller of ``kind`` for the configured loop.

    ``"integrator"``: ``controller.integrator`` gain and leak on the FTR's
    controlled modes. ``"dc-lqg"``: the given coefficients, else designed from
    the priors (static layer, ``controller.lqg.static_alpha``). ``"pfc"``: the
    given coefficients, else :func:`known_wind_coefficients`. A given set must
    have been validated where it was made or received, and be for this grid and
    delay (:func:`pfc_core.coefficients.require_validated`); it is not validated again.
    """
    cfg = _check_cfg(cfg)
    if kind not in CONTROLLER_KINDS:
        raise AssemblyError(f"unknown controller kind {kind!r}; expected one of {CONTROLLER_KINDS}")
    n, delay = cfg.system.grid_size, cfg.system.delay_frames
    if kind == "integrator":
        if coefficients is not None:
            raise AssemblyError("the integrator takes no coefficient set")
        ftr = build_reconstructor(cfg)
        ic = cfg.controller.integrator
        return LeakyIntegrator(n, ic.gain, ic.leak, delay, controlled=ftr.controlled, measurement_gain=measurement_gain(ftr))
    if kind == "lmmse":
        if not isinstance(coefficients, LmmseCoefficients):
            raise AssemblyError("the lmmse controller needs a trained coefficient set (pfc design lmmse RECORDING)")
        require_validated(coefficients, n=n, delay_frames=delay)
        return LmmseController(coefficients)
    if coefficients is None:
        coefficients = default_coefficients(cfg, kind)
    if not isinstance(coefficients, CoefficientSet):
        raise AssemblyError(f"coefficients must be a CoefficientSet, got {type(coefficients).__name__}")
    if coefficients.kind != kind:
        raise AssemblyError(f"coefficient set is of kind {coefficients.kind!r}, not {kind!r}")
    require_validated(coefficients, n=n, delay_frames=delay)
    return PredictiveController(coefficients)


def build_fast_loop(
    cfg: PfcConfig,
    controller=None,
    coefficients: CoefficientSet | None = None,
    *,
    tip_tilt_mirror: bool = True,
) -> FastLoop:
    """The complete fast loop for ``cfg``.

    Parameters
    ----------
    cfg : PfcConfig
    controller : str or Controller, optional
        A kind (``"integrator" | "dc-lqg" | "pfc"``), a ready controller, or
        None for ``controller.initial``.
    coefficients : CoefficientSet, optional
        For ``"dc-lqg"`` / ``"pfc"`` (default: designed from the config).
    tip_tilt_mirror : bool
        Send the tip/tilt loop to a tip/tilt mirror (default; forward
        ``LoopOutput.tip_tilt_command`` to it) instead of the woofer. The tilt
        integrator uses ``bench.dm.tip_tilt`` gain and leak when the config has
        that section, else ``controller.integrator``.
    """
    cfg = _check_cfg(cfg)
    ftr = build_reconstructor(cfg)
    if controller is None:
        controller = cfg.controller.initial
    if isinstance(controller, str):
        ctrl = build_controller(cfg, controller, coefficients)
    elif coefficients is not None:
        raise AssemblyError("pass coefficients with a controller kind, not with a ready controller")
    else:
        ctrl = controller
    tt = getattr(cfg.bench.dm, "tip_tilt", None) or cfg.controller.integrator
    mirror_model = None
    if cfg.fastloop.calibration:
        mirror_model = load_interaction_model(cfg, cfg.fastloop.calibration,
                                              tip_tilt_mirror=tip_tilt_mirror).mirror_slope_model()
    return FastLoop(
        ftr,
        ctrl,
        build_dm_chain(cfg),
        cfg.system.delay_frames,
        measurement_gain=measurement_gain(ftr),
        tip_tilt_gain=tt.gain,
        tip_tilt_leak=tt.leak,
        tip_tilt_mirror=tip_tilt_mirror,
        mirror_model=mirror_model,
    )


def build_mirror_model(cfg: PfcConfig, *, tip_tilt_mirror: bool = True):
    """The interaction model :func:`build_fast_loop` gives its loop (:class:`pfc_core.lmmse.MirrorSlopeModel`).

    The calibration file's (``fastloop.calibration``) when there is one, else the loop's own
    mirror models. The telemetry publisher rebuilds the POL slopes with it, off the frame path.
    """
    cfg = _check_cfg(cfg)
    if cfg.fastloop.calibration:
        return load_interaction_model(cfg, cfg.fastloop.calibration, tip_tilt_mirror=tip_tilt_mirror).mirror_slope_model()
    return FastLoop.default_mirror_model(build_reconstructor(cfg), build_dm_chain(cfg))


def calibration_identity(cfg: PfcConfig, *, tip_tilt_mirror: bool = True) -> dict:
    """What an interaction model depends on: grid, pupil, delay, the mirrors' actuators.

    Not the atmosphere, the noise, strokes, leaks or the controller: a file stays valid
    while those change. Hashed into the file's fingerprint (:func:`pfc_core.calibration.config_fingerprint`).
    """
    s, dm = _check_cfg(cfg).system, cfg.bench.dm
    return {
        "grid_size": s.grid_size, "pupil_diameter_subap": s.pupil_diameter_subap, "pupil_shape": s.pupil_shape,
        "central_obstruction": s.central_obstruction, "delay_frames": s.delay_frames,
        "woofer_actuators_across": dm.woofer.actuators_across, "tip_tilt_mirror": bool(tip_tilt_mirror),
        "wfs_oversampling": cfg.bench.wfs.oversampling,
    }


def poke_plan(cfg: PfcConfig) -> PokePlan:
    """The :class:`pfc_core.calibration.PokePlan` of ``calibration`` for this system."""
    c = _check_cfg(cfg).calibration
    d = cfg.system.delay_frames
    r = c.tweeter_radius
    return PokePlan(
        n=cfg.system.grid_size, n_act=build_woofer(cfg).n_actuators, delay_frames=d,
        woofer_amplitude_nm=c.woofer_amplitude_nm, tweeter_amplitude_nm=c.tweeter_amplitude_nm,
        tip_tilt_amplitude_nm=c.tip_tilt_amplitude_nm,
        settle_frames=d + 1 if c.settle_frames is None else c.settle_frames,  # a frame late is not a poke lost
        average_frames=c.average_frames, code_spread=c.code_spread, tweeter_radius=r,
        tweeter_spacing=2 * r + 1 if c.tweeter_spacing is None else c.tweeter_spacing,
    )


def load_interaction_model(cfg: PfcConfig, path, *, tip_tilt_mirror: bool = True) -> InteractionModel:
    """The interaction model in ``path``, checked against this configuration.

    Raises :class:`pfc_core.calibration.CalibrationError` naming the file and what differs
    (grid, actuators, delay, or which fingerprinted field) for a file made for another system.
    """
    from services.calibration_file import read_interaction_model  # noqa: PLC0415 - file I/O only when asked

    model = read_interaction_model(path)
    identity = calibration_identity(cfg, tip_tilt_mirror=tip_tilt_mirror)
    model.check_system(cfg.system.grid_size, build_woofer(cfg).n_actuators, cfg.system.delay_frames,
                       config_fingerprint(identity), identity, what=f"calibration file {path}")
    return model


def wind_model_options(cfg: PfcConfig) -> dict:
    """What the wind-ID Kalman model must know of the real loop (docs/METHOD.md P11).

    Its controlled modes and measurement gain (from the loop's own FTR) and the
    static layer's alpha of ``controller.lqg``.
    """
    ftr = build_reconstructor(_check_cfg(cfg))
    return {
        "controlled": np.asarray(ftr.controlled, dtype=bool),
        "measurement_gain": measurement_gain(ftr),
        "static_alpha": cfg.controller.lqg.static_alpha,
    }


def tip_tilt_static_alphas(cfg: PfcConfig) -> tuple[float, ...]:
    """Static alphas the tilt predictor's design may pick: none closer to 1 than the tilt loop's own leak."""
    from pfc_core.wind_model import TIP_TILT_STATIC_ALPHAS

    top = min(cfg.bench.dm.tip_tilt.leak, 0.9999)
    return tuple(a for a in TIP_TILT_STATIC_ALPHAS if a <= top) or (top,)


def reset_plate_length(cfg: PfcConfig) -> float | None:
    """The bench plate's travel before it jumps back (subapertures), or None when it wraps.

    The slow loop masks the comb of tilt lines this reset makes (docs/VIBRATIONS.md); it is
    confirmed on the telemetry before anything is removed, so telemetry from anything but
    such a plate is left as it is.
    """
    atm = cfg.bench.atmosphere
    return float(atm.plate_length_subap) if atm.boundary == "reset" else None


def identify_and_design(cfg: PfcConfig, pol: np.ndarray, *, version: int = 0, source: str = "windid",
                        segment_length: int | None = None, tip_tilt_pol: np.ndarray | None = None,
                        valid: np.ndarray | None = None):
    """Fourier Wind Identification on POL telemetry, then the validated coefficient set, per ``cfg.windid``.

    The one path used by ``pfc windid`` and the wind-ID service.

    Parameters
    ----------
    pol : (T, N, N) real phase or (T, N, N//2+1) complex modes
    version : int
        Version stamped on the coefficient set.
    segment_length : int, optional
        Welch segment length (default ``windid.segment_length``), reduced to
        fit the recording (:func:`pfc_core.psd.fit_segment_length`).
    tip_tilt_pol : (T, 2) float, optional
        Pseudo-open-loop mean slopes (nm/subap) of the same frames: vibration lines on tip/tilt
        are searched there and, with ``windid.model_vibrations``, controlled by a tilt LQG
        carried by the set.
    valid : (T,) bool, optional
        The frames that really arrived (default: all); see :func:`pfc_core.windid.identify_wind`.

    Returns
    -------
    result : pfc_core.windid.WindIdResult
    outcome : pfc_core.wind_model.DesignOutcome
        ``coefficients`` (None when nothing was found or the design failed) and ``reason``.
    timings_s : dict
        ``identify`` and ``design`` wall times.
    """
    import time

    from pfc_core.psd import fit_segment_length
    from pfc_core.wind_model import coefficients_from_identification
    from pfc_core.windid import identify_wind

    w = _check_cfg(cfg).windid
    opts = wind_model_options(cfg)
    seg = fit_segment_length(segment_length or w.segment_length, np.shape(pol)[0])
    t0 = time.perf_counter()
    result = identify_wind(
        pol,
        segment_length=seg,
        max_layers=w.max_layers,
        frame_rate_hz=cfg.system.frame_rate_hz,
        velocity_max=w.velocity_max_subap_per_frame,
        metric_threshold=w.metric_threshold,
        controlled=opts["controlled"],
        aperture=build_aperture(cfg),
        tip_tilt_pol=tip_tilt_pol,
        plate_length_subap=reset_plate_length(cfg),
        line_false_alarm=w.line_false_alarm,
        valid=valid,
    )
    t1 = time.perf_counter()
    outcome = coefficients_from_identification(result, cfg.system.delay_frames, version=version, source=source,
                                               model_vibrations=w.model_vibrations,
                                               tip_tilt_static_alpha=tip_tilt_static_alphas(cfg), **opts)
    t2 = time.perf_counter()
    return result, outcome, {"identify": t1 - t0, "design": t2 - t1}
