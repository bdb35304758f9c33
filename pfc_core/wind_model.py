"""From the wind identification to the controller: the per-mode Kalman model and the PFC coefficients.

:func:`model_from_identification` turns a :class:`pfc_core.windid_result.WindIdResult`
(its per-mode peak fits, noise floors and vibration lines) into the
:class:`pfc_core.kalman.ModalModel` of the identified (or a-priori) layers;
:func:`coefficients_from_identification` designs and validates the PFC set (with
a tilt predictor for tip/tilt lines, :func:`design_tilt_lqg`), or says why not.

Why a module of its own and not part of :mod:`pfc_core.kalman`: the Kalman design
is generic (any layer model, whatever found it: priors, an a-priori wind, a fit)
and must not depend on the identification; this module is the one place that
reads the identification's diagnostics (which peak of which mode belongs to
which layer, its fitted ``|alpha|`` and variance) and maps them onto the model.
Nor part of :mod:`pfc_core.windid`: identification is numerics on telemetry and
needs no controller design (docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np

from pfc_core import transfer
from pfc_core.coefficients import CoefficientError, CoefficientSet, TipTiltCoefficients, WindLayer
from pfc_core.fourier import MAX_ALPHA_MAGNITUDE, FourierGrid, enforce_hermitian, frozen_flow_alpha
from pfc_core.kalman import (
    DareError,
    ModalModel,
    ModelError,
    VibrationLine,
    add_vibration_layers,
    design_pfc,
    design_tip_tilt,
)
from pfc_core.peaks import ALPHA_MIN
from pfc_core.windid import match_peaks
from pfc_core.windid_result import IdentifiedVibration, WindIdError, WindIdResult

__all__ = [
    "DesignOutcome",
    "model_from_identification",
    "coefficients_from_identification",
    "design_tilt_lqg",
    "TIP_TILT_STATIC_ALPHAS",
    "TIP_TILT_LINE_ETF",
    "TIP_TILT_MAX_LINE_WEIGHT",
    "LINE_MIN_WIDTH_BINS",
]


class DesignOutcome(NamedTuple):
    """Result of :func:`coefficients_from_identification`.

    ``coefficients`` is a validated set, or ``None`` with ``reason`` saying why
    (nothing identified, design or stability check failed).
    """

    coefficients: CoefficientSet | None
    reason: str
    model: ModalModel | None


def _model_layers(result: WindIdResult, layers: Sequence[WindLayer] | None,
                  default_alpha_magnitude: float) -> tuple[WindLayer, ...]:
    """The layers to model: ``result.layers`` or the given ones.

    An identified layer (one with ``diagnostics``) is modelled with its fitted median
    ``|alpha|`` clamped to ``[ALPHA_MIN, MAX_ALPHA_MAGNITUDE]``, or ``default_alpha_magnitude``
    where no matched mode gave one; an a-priori layer as it is.
    """
    out = []
    for lay in result.layers if layers is None else layers:
        if not isinstance(lay, WindLayer):
            raise WindIdError(f"layers must be WindLayer instances, got {type(lay).__name__}")
        if lay.diagnostics is not None:
            fitted = lay.diagnostics.fitted_alpha_magnitude
            mag = fitted if np.isfinite(fitted) else default_alpha_magnitude
            lay = dataclasses.replace(lay, alpha_magnitude=float(np.clip(mag, ALPHA_MIN, MAX_ALPHA_MAGNITUDE)))
        out.append(lay)
    return tuple(out)


#: The modelled line is at least this wide (FWHM, in Welch PSD bins): its frequency is known to a
#: small fraction of a bin (refined on the whole series), and a notch narrower than that error
#: would miss the line.
LINE_MIN_WIDTH_BINS = 0.25


def _line_radius(vb: IdentifiedVibration, result: WindIdResult) -> float:
    """Oscillator pole radius of an identified line: its fit, widened to the frequency's uncertainty."""
    widest = float(np.exp(-np.pi * LINE_MIN_WIDTH_BINS / result.segment_length))
    return float(min(vb.alpha_magnitude, widest))


def model_from_identification(
    result: WindIdResult,
    *,
    layers: Sequence[WindLayer] | None = None,
    controlled: np.ndarray | None = None,
    measurement_gain: np.ndarray | float | None = None,
    static_alpha: float = 0.995,
    default_alpha_magnitude: float = 0.999,
    max_fit_residual: float = 0.5,
    min_static_snr: float = 1.0,
    vibrations: bool = True,
) -> ModalModel:
    """Per-mode Kalman model (static layer + one layer per wind) from the fits.

    Per mode and wind layer, the non-static peak that lies within the match
    tolerance of the layer's predicted frequency gives ``|alpha|`` (clamped to
    ``[0.95, 0.9998]``), ``arg alpha = 2 pi f_peak`` and the layer variance
    (the fitted line's variance); each peak serves one layer, best layer
    first. Where no peak matches, the fit is poor (unexplained local power
    above ``max_fit_residual``), or the mode is a Nyquist mode, the wind layer
    gets zero power there and the mode falls back to the static layer only
    (docs/METHOD.md P12). The static layer (real ``static_alpha``) carries the rest of
    the measured signal variance plus the mean power removed before the PSD
    (docs/METHOD.md P8), and at least ``min_static_snr`` times the noise variance, so
    every controlled mode keeps integral action. The noise variance per mode
    is ``S x floor``. Measured variances are divided by ``g^2`` when a
    measurement gain is given (the model's states are true phase, docs/METHOD.md P11).

    Parameters
    ----------
    result : WindIdResult
        From :func:`pfc_core.windid.identify_wind`.
    layers : sequence of WindLayer, optional
        Winds to model instead of ``result.layers`` (a-priori ones, or a choice of the
        identified ones); the per-mode fits are still used where peaks match them.
    controlled : (N, N//2+1) bool, optional
        The reconstructor's controlled modes (default: all but piston).
    measurement_gain : float or (N, N//2+1), optional
        Loop gain per mode (default 1).
    static_alpha, default_alpha_magnitude : float
        Static layer alpha; ``|alpha|`` of wind layers where a mode has no fit.
    max_fit_residual : float
        Peak fits leaving more than this fraction of the local power
        unexplained are not trusted.
    min_static_snr : float
        Floor of the static layer's variance, in units of the noise variance.
    vibrations : bool
        Model the identified vibration lines on Fourier modes (``result.vibrations``): a
        damped oscillator (two conjugate AR(1) layers, :func:`pfc_core.kalman.add_vibration_layers`)
        with the line's frequency, fitted pole radius and variance; the static layer then
        carries the rest. Lines on Nyquist or uncontrolled modes are left out.

    Returns
    -------
    pfc_core.kalman.ModalModel

    Raises
    ------
    WindIdError
        If there is no layer to model.
    """
    wind = _model_layers(result, layers, default_alpha_magnitude)
    if not wind:
        raise WindIdError(f"no wind layer to model: {result.message}")
    n = result.n
    grid = FourierGrid(n)
    half = grid.half_shape
    m_all = half[0] * half[1]
    if controlled is None:
        ctrl = ~grid.piston_mask
    else:
        ctrl = np.asarray(controlled, dtype=bool)
        if ctrl.shape != half:
            raise WindIdError(f"controlled must have shape {half}, got {ctrl.shape}")
        ctrl = ctrl & ~grid.piston_mask
    if measurement_gain is None:
        g = np.ones(half)
    else:
        g = np.broadcast_to(np.asarray(measurement_gain, dtype=float), half).copy()
        if not np.all(np.isfinite(g)):
            raise WindIdError("measurement_gain must be finite")
    g2 = np.where(np.abs(g) > 1e-6, g**2, 1.0)

    p = result.peak_freq.shape[-1]
    pf = result.peak_freq.reshape(m_all, p)
    pa = result.peak_alpha.reshape(m_all, p)
    pp = result.peak_power.reshape(m_all, p)
    pr = result.peak_fit_residual.reshape(m_all, p)
    kk, ll = grid.k.ravel(), grid.l.ravel()
    trusted_mode = (ctrl & ~grid.nyquist_mask).ravel()
    taken = np.zeros(pf.shape, dtype=bool)

    alphas = [np.full(m_all, static_alpha, dtype=complex)]
    drive = [None]
    line_total = np.zeros(m_all)
    for lay in wind:
        v = lay.velocity_subap_per_frame
        fj = np.where(taken, np.nan, pf)
        fpred, _, within, ip, _ = match_peaks(fj, kk, ll, n, v, result.tolerance_cycles, 0.0)
        rows = np.arange(m_all)
        good = within & trusted_mode & (pr[rows, ip] <= max_fit_residual)
        taken[rows[good], ip[good]] = True
        mag = np.where(good, np.clip(pa[rows, ip], ALPHA_MIN, MAX_ALPHA_MAGNITUDE), lay.alpha_magnitude)
        mag = np.nan_to_num(mag, nan=lay.alpha_magnitude)
        # the fitted peak's frequency where one matched, the layer's own elsewhere
        f_use = np.nan_to_num(np.where(good, pf[rows, ip], fpred))
        alpha = frozen_flow_alpha(grid, mag.reshape(half), frequency_cycles_per_frame=f_use.reshape(half))
        var = np.where(good, pp[rows, ip], 0.0) / g2.ravel()
        line_total += var
        alphas.append(alpha.ravel())
        drive.append((1.0 - mag**2) * var)

    vib_lines = []
    if vibrations:
        for vb in result.vibrations:
            if isinstance(vb.target, str):
                continue
            k0, l0 = vb.target
            row, col, _ = grid.index(k0, l0)
            if grid.nyquist_mask[row, col] or not ctrl[row, col]:
                continue
            var = vb.variance / g2[row, col]
            vib_lines.append(VibrationLine(vb.frequency_cycles_per_frame, _line_radius(vb, result), (k0, l0), var))
            line_total[row * half[1] + col] += var
    noise = result.noise_variance.ravel()
    measured = (result.signal_variance + result.mean_power).ravel() / g2.ravel()
    static_var = np.maximum(measured - line_total, 0.0)
    static_var = np.maximum(static_var, min_static_snr * noise / g2.ravel())
    drive[0] = (1.0 - static_alpha**2) * static_var

    alphas_a = np.stack(alphas).reshape((-1,) + half)
    drive_a = np.stack(drive).reshape((-1,) + half)
    # the (0, l) / (0, -l) entries were fitted independently; make partners exact mirrors
    alphas_a = enforce_hermitian(alphas_a, grid)
    drive_a = enforce_hermitian(drive_a, grid).real
    noise_h = enforce_hermitian(result.noise_variance, grid).real
    g = enforce_hermitian(g, grid).real
    drive_a = np.where(ctrl[None], drive_a, 0.0)
    model = ModalModel(
        n=n,
        alphas=alphas_a,
        driving_variance=drive_a,
        noise_variance=noise_h,
        measurement_gain=g,
        controlled=ctrl,
        wind_layers=wind,
    )
    if vib_lines:
        model = add_vibration_layers(model, vib_lines)
    return model


#: Static-layer alphas tried for the tilt predictor (the tilt's spectrum is not an AR(1); the
#: one that predicts the least residual on the measured tilt PSD is kept, per axis).
TIP_TILT_STATIC_ALPHAS = (0.99, 0.995, 0.998, 0.999)
#: The tilt predictor's notch at a line must be at least this deep (model ETF); the
#: oscillators' weight is doubled (up to ``TIP_TILT_MAX_LINE_WEIGHT``) until it is.
TIP_TILT_LINE_ETF = 0.05
TIP_TILT_MAX_LINE_WEIGHT = 16.0


def design_tilt_lqg(result: WindIdResult, lines: Sequence[IdentifiedVibration], delay_frames: int,
                    static_alphas: float | Sequence[float] = TIP_TILT_STATIC_ALPHAS) -> TipTiltCoefficients:
    """The tilt loop's Kalman predictor for the identified tip/tilt lines, tuned on the measured tilt.

    The tilt's open-loop spectrum is steep (and, on the bench, a comb of plate-reset lines), so
    no single AR(1) static layer fits it: per axis, among ``static_alphas``, the design kept is
    the one whose ETF gives the least residual ``sum_f |ETF(f)|^2 S_pol(f)`` on the measured
    tilt POL PSD (``result.tip_tilt_psd``; the measured POL contains the noise, so this is the
    WFS-measured residual). Where the minimum-variance notch at a line is shallower than
    :data:`TIP_TILT_LINE_ETF` (a line the static layer already half rejects, low in the band,
    or a weak one), the line's oscillators are weighted up, doubling to
    :data:`TIP_TILT_MAX_LINE_WEIGHT`, until it is: the issue wants the line removed, not only
    the variance minimised, and the narrow notch costs little elsewhere.

    Returns
    -------
    TipTiltCoefficients
    """
    vl = [VibrationLine(vb.frequency_cycles_per_frame, _line_radius(vb, result), vb.target, vb.variance)
          for vb in lines]
    alphas = tuple(np.atleast_1d(np.asarray(static_alphas, dtype=float)))
    psd = result.tip_tilt_psd
    on_axis = [[ln.frequency_cycles_per_frame for ln in vl if ln.target == name] for name in ("tip", "tilt")]
    # the ETF of each candidate on the PSD's bins and at the lines, from one evaluation of its
    # polynomials (design_tip_tilt has validated it; TipTiltLqg.etf is this same expression)
    f_eval = np.concatenate([np.asarray(result.freqs, dtype=float), on_axis[0], on_axis[1]])
    n_f = np.size(result.freqs)
    at_line = [slice(n_f, n_f + len(on_axis[0])), slice(n_f + len(on_axis[0]), f_eval.size)]
    best: list[tuple[float, float, float]] = [(np.inf, alphas[0], 1.0), (np.inf, alphas[0], 1.0)]
    for a in alphas:
        done = [False, False]
        w = 1.0
        while not all(done):
            tt = design_tip_tilt(result.tip_tilt_variance, result.tip_tilt_noise_variance, vl, delay_frames,
                                 static_alpha=a, line_weight=w)
            num, den = tt.polynomials()
            e = transfer.etf(num, den, tt.delay_frames, f_eval, 1.0)
            pred = (np.sum(np.abs(e[:n_f]) ** 2 * psd, axis=0) if psd is not None else np.zeros(2))
            for ax in range(2):
                if done[ax]:
                    continue
                deep = not on_axis[ax] or np.abs(e[at_line[ax], ax]).max() <= TIP_TILT_LINE_ETF
                if deep or w >= TIP_TILT_MAX_LINE_WEIGHT:
                    done[ax] = True
                    if pred[ax] < best[ax][0]:
                        best[ax] = (float(pred[ax]), float(a), w)
            w *= 2.0
    return design_tip_tilt(result.tip_tilt_variance, result.tip_tilt_noise_variance, vl, delay_frames,
                           static_alpha=(best[0][1], best[1][1]), line_weight=(best[0][2], best[1][2]))


def coefficients_from_identification(
    result: WindIdResult,
    delay_frames: int,
    *,
    layers: Sequence[WindLayer] | None = None,
    version: int = 0,
    source: str = "windid",
    model_vibrations: bool = True,
    tip_tilt_static_alpha: float | Sequence[float] = TIP_TILT_STATIC_ALPHAS,
    **model_options,
) -> DesignOutcome:
    """Design and validate the PFC coefficient set for the identified (or given) winds.

    Parameters
    ----------
    result : WindIdResult
        From :func:`pfc_core.windid.identify_wind`.
    delay_frames : int
        Loop delay ``D`` (1..3) the set is designed for.
    layers : optional
        A-priori winds instead of the identified ones (see
        :func:`model_from_identification`).
    version, source :
        Stamped on the set.
    model_vibrations : bool
        Model the identified vibration lines: oscillators in the Fourier modes' model and,
        for lines on tip/tilt (when the identification had the tilt POL), a Kalman predictor
        of the tilt loop carried by the set (``CoefficientSet.tip_tilt``,
        :func:`pfc_core.kalman.design_tip_tilt`).
    tip_tilt_static_alpha : float or sequence of float
        Static layer alpha(s) tried for that tilt predictor, the best kept per axis on the
        measured tilt PSD (:func:`design_tilt_lqg`): the tilt's open-loop power is far more
        concentrated at low frequencies than a Fourier mode's.
    **model_options :
        Passed to :func:`model_from_identification` (``controlled``,
        ``measurement_gain``, ``static_alpha``, ...).

    Returns
    -------
    DesignOutcome
        ``(coefficients, reason, model)``; ``coefficients`` is ``None`` when
        nothing was identified or the design failed validation, and
        ``reason`` then says why. A returned set has passed
        ``CoefficientSet.validate`` (shapes, |alpha| < 1, Hermitian, Nyquist
        real, closed-loop stability per mode for ``delay_frames``).
    """
    if layers is None and not result.found:
        return DesignOutcome(None, f"no coefficient set: {result.message}", None)
    try:
        model = model_from_identification(result, layers=layers, vibrations=model_vibrations, **model_options)
    except (WindIdError, ModelError) as exc:
        return DesignOutcome(None, f"no coefficient set: model not built: {exc}", None)
    try:
        cs = design_pfc(model, int(delay_frames), version=version, source=source)
        tt_lines = [vb for vb in result.vibrations if isinstance(vb.target, str)] if model_vibrations else []
        if tt_lines and result.tip_tilt_variance is not None:
            cs = dataclasses.replace(cs, tip_tilt=design_tilt_lqg(result, tt_lines, int(delay_frames),
                                                                  tip_tilt_static_alpha))
        cs.validate(n=result.n, delay_frames=int(delay_frames))
    except (CoefficientError, DareError, ModelError) as exc:
        return DesignOutcome(None, f"no coefficient set: design rejected: {exc}", model)
    names = ", ".join(
        f"({w.velocity_subap_per_frame[0]:+.4f}, {w.velocity_subap_per_frame[1]:+.4f})" for w in model.wind_layers
    )
    n_vib = model.n_layers - 1 - len(model.wind_layers)
    extra = ""
    if n_vib > 0:
        extra += f", {n_vib // 2} oscillator slot(s) for vibration lines"
    if cs.tip_tilt is not None:
        sa = cs.tip_tilt.alphas[0].real
        extra += f", tip/tilt LQG with {len(cs.tip_tilt.lines)} line(s) (static alpha {sa[0]:g}/{sa[1]:g})"
    return DesignOutcome(
        cs, f"designed PFC for {len(model.wind_layers)} layer(s) {names} subap/frame, delay {delay_frames}{extra}", model)
