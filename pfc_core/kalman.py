"""Per-mode frozen-flow layer model, vectorised DARE and the PFC design.

Every Fourier mode (half plane ``(N, N//2+1)``) is modelled as a sum of ``L``
independent AR(1) layers (docs/METHOD.md §2), layer 0 the static one::

    a_j[t+1] = alpha_j a_j[t] + w_j[t],   phi[t] = sum_j a_j[t],   w_j ~ CN(0, sigma_j^2)

measured as ``y[t] = g phi[t-1] + v[t]`` (``g`` the loop's measurement gain
per mode, docs/METHOD.md P11; ``v ~ CN(0, sigma_v^2)``). The minimal state
``x = [a_1 .. a_L, phi[t-1]]`` gives an ``(L+1)``-state Kalman filter per mode.
Its steady-state prediction covariance ``P`` solves the DARE, solved here for
all modes at once (closed form for ``L = 1``, a batched structured doubling
iteration otherwise, scipy per mode as a fallback, and a residual check).
The gains are the COLUMN of the phi state: ``K_j = g p_{j,phi} / Q`` with
``Q = g^2 p_{phi,phi} + sigma_v^2``.

Variances are in the units of the modes (unnormalised FFT of nm maps, nm^2);
only ``sigma_j^2 / sigma_v^2`` matters for the gains.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pfc_core.coefficients import CoefficientError, CoefficientSet, TipTiltCoefficients, WindLayer
from pfc_core.fourier import MAX_ALPHA_MAGNITUDE, FourierGrid, enforce_hermitian, frozen_flow_alpha

__all__ = [
    "WindLayer",
    "ModalModel",
    "ModelError",
    "DareError",
    "DareSolution",
    "frozen_flow_alpha",
    "frozen_flow_model",
    "static_model",
    "solve_mode_dare",
    "solve_layer_dare",
    "oscillator_alphas",
    "VibrationLine",
    "add_vibration_layers",
    "design_tip_tilt",
    "design_pfc",
    "design_dc_lqg",
    "MAX_ALPHA_MAGNITUDE",
]

class ModelError(ValueError):
    """An inconsistent layer model (shapes, variances, alphas)."""


class DareError(ValueError):
    """The per-mode Riccati equation did not converge to a valid solution."""


def _half(arr, shape, name, dtype=float) -> np.ndarray:
    a = np.asarray(arr, dtype=dtype)
    if a.ndim == 0:
        a = np.full(shape, a, dtype=dtype)
    if a.shape != shape:
        raise ModelError(f"{name} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"{name} contains non-finite values")
    return a


@dataclass(frozen=True, eq=False)
class ModalModel:
    """Per-mode layer model on the half plane; layer 0 is the static layer.

    Attributes
    ----------
    n : int
        Grid size ``N``.
    alphas : (L, N, N//2+1) complex
        AR(1) coefficients per layer and mode, ``|alpha| < 1``.
    driving_variance : (L, N, N//2+1) float
        ``sigma_j^2`` per layer and mode (mode units squared).
    noise_variance : (N, N//2+1) float
        Measurement noise ``sigma_v^2`` per mode (same units).
    measurement_gain : (N, N//2+1) float
        ``g`` per mode (reconstructor and DM response to the true phase).
    controlled : (N, N//2+1) bool
        Modes that get non-zero gains.
    wind_layers : tuple of WindLayer
        Metadata: the frozen-flow layers (excluding the static one).
    """

    n: int
    alphas: np.ndarray
    driving_variance: np.ndarray
    noise_variance: np.ndarray
    measurement_gain: np.ndarray
    controlled: np.ndarray
    wind_layers: tuple[WindLayer, ...] = ()

    def __post_init__(self) -> None:
        grid = FourierGrid(self.n)
        half = grid.half_shape
        a = np.asarray(self.alphas, dtype=complex)
        if a.ndim != 3 or a.shape[1:] != half or a.shape[0] < 1:
            raise ModelError(f"alphas has shape {a.shape}, expected (L>=1, {half[0]}, {half[1]})")
        w = np.asarray(self.driving_variance, dtype=float)
        if w.shape != a.shape:
            raise ModelError(f"driving_variance has shape {w.shape}, expected {a.shape} like alphas")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(w))):
            raise ModelError("alphas and driving_variance must be finite")
        if np.any(np.abs(a) >= 1.0):
            raise ModelError(f"|alpha| must be < 1 (max {np.abs(a).max():.6g}); clamp identified values")
        if np.any(w < 0):
            raise ModelError("driving_variance must be >= 0")
        nv = _half(self.noise_variance, half, "noise_variance")
        if np.any(nv < 0):
            raise ModelError("noise_variance must be >= 0")
        g = _half(self.measurement_gain, half, "measurement_gain")
        c = np.asarray(self.controlled)
        if c.shape != half:
            raise ModelError(f"controlled has shape {c.shape}, expected {half}")
        object.__setattr__(self, "alphas", a)
        object.__setattr__(self, "driving_variance", w)
        object.__setattr__(self, "noise_variance", nv)
        object.__setattr__(self, "measurement_gain", g)
        object.__setattr__(self, "controlled", c.astype(bool))
        object.__setattr__(self, "wind_layers", tuple(self.wind_layers))

    @property
    def n_layers(self) -> int:
        """``L``, including the static layer."""
        return self.alphas.shape[0]

    @property
    def open_loop_variance(self) -> np.ndarray:
        """Stationary variance of phi per mode: ``sum_j sigma_j^2 / (1 - |alpha_j|^2)``."""
        return np.sum(self.driving_variance / (1.0 - np.abs(self.alphas) ** 2), axis=0)


def _default_controlled(grid: FourierGrid, controlled) -> np.ndarray:
    if controlled is None:
        return ~grid.piston_mask
    c = np.asarray(controlled)
    if c.shape != grid.half_shape:
        raise ModelError(f"controlled has shape {c.shape}, expected {grid.half_shape}")
    return c.astype(bool) & ~grid.piston_mask


def frozen_flow_model(
    n: int,
    open_loop_variance,
    noise_variance,
    layers: Sequence[WindLayer],
    *,
    static_fraction: float = 0.1,
    static_alpha: float = 0.995,
    controlled=None,
    measurement_gain=None,
) -> ModalModel:
    """Static layer plus one frozen-flow layer per :class:`WindLayer`.

    Parameters
    ----------
    n : int
        Grid size ``N``.
    open_loop_variance : (N, N//2+1) float
        ``V(k, l)``, expected ``|phi(k,l)|^2`` of the open-loop modes (e.g.
        :func:`pfc_core.priors.von_karman_mode_variance`).
    noise_variance : float or (N, N//2+1)
        ``sigma_v^2`` per mode, same normalisation.
    layers : sequence of WindLayer
        Frozen-flow layers; their ``power_fraction`` are relative shares of
        ``(1 - static_fraction) V``. With no layers the static layer carries
        all of ``V`` (the DC-only LQG model).
    static_fraction : float
        Share ``c_0`` of ``V`` in the static layer, in [0, 1].
    static_alpha : float
        Real alpha of the static layer (0.99–0.995 typical), in (0, 1).
    controlled : (N, N//2+1) bool, optional
        Modes to control; piston is never controlled. Default: all but piston.
    measurement_gain : float or (N, N//2+1), optional
        Loop gain per mode (default 1).

    Returns
    -------
    ModalModel
        Driving variances ``sigma_j^2 = (1 - |alpha_j|^2) c_j V``.
    """
    grid = FourierGrid(n)
    half = grid.half_shape
    v = _half(open_loop_variance, half, "open_loop_variance")
    if np.any(v < 0):
        raise ModelError("open_loop_variance must be >= 0")
    if not 0.0 <= static_fraction <= 1.0:
        raise ModelError(f"static_fraction must be in [0, 1], got {static_fraction}")
    if not 0.0 < static_alpha < 1.0:
        raise ModelError(f"static_alpha must be in (0, 1), got {static_alpha}")
    layers = tuple(layers)
    for lay in layers:
        if not isinstance(lay, WindLayer):
            raise ModelError(f"layers must be WindLayer instances, got {type(lay).__name__}")
    shares = np.array([lay.power_fraction for lay in layers], dtype=float)
    if layers and shares.sum() <= 0:
        raise ModelError("the wind layers' power_fraction sum to zero")
    c0 = static_fraction if layers else 1.0
    fractions = [c0] + ([] if not layers else list((1.0 - c0) * shares / shares.sum()))
    alphas = [np.full(half, static_alpha, dtype=complex)]
    for lay in layers:
        alphas.append(frozen_flow_alpha(grid, lay.alpha_magnitude, velocity_subap_per_frame=lay.velocity_subap_per_frame))
    alphas = np.stack(alphas)
    drive = (1.0 - np.abs(alphas) ** 2) * np.asarray(fractions)[:, None, None] * v
    g = np.ones(half) if measurement_gain is None else _half(measurement_gain, half, "measurement_gain")
    return ModalModel(
        n=n,
        alphas=alphas,
        driving_variance=drive,
        noise_variance=_half(noise_variance, half, "noise_variance"),
        measurement_gain=g,
        controlled=_default_controlled(grid, controlled),
        wind_layers=layers,
    )


def static_model(n, open_loop_variance, noise_variance, *, static_alpha=0.995, controlled=None, measurement_gain=None):
    """The DC-only LQG model: one static layer holding all of ``V``."""
    return frozen_flow_model(
        n, open_loop_variance, noise_variance, (), static_alpha=static_alpha,
        controlled=controlled, measurement_gain=measurement_gain,
    )


# --------------------------------------------------------------------------- DARE
@dataclass(frozen=True, eq=False)
class DareSolution:
    """Steady-state Kalman filter per mode.

    Attributes
    ----------
    gains : (L, N, N//2+1) complex
        ``K_j = g p_{j,phi} / Q`` (zero for uncontrolled modes).
    innovation_variance : (N, N//2+1) float
        ``Q = g^2 p_{phi,phi} + sigma_v^2``: the variance of the residual for a
        one-frame delay (``D = 1``).
    covariance : (N, N//2+1, L+1, L+1) complex
        Prediction-error covariance ``P`` (zeros for uncontrolled modes).
    residual : float
        Largest relative DARE residual over the modes.
    """

    gains: np.ndarray
    innovation_variance: np.ndarray
    covariance: np.ndarray
    residual: float


def _dare_residual(A, W, g2, R, P) -> np.ndarray:
    """Relative residual of ``P = A P A^H + W - A P C^H S^-1 C P A^H``, ``C = [0.. g]``, ``S = g^2 p + R``."""
    L1 = P.shape[-1]
    AP = A @ P
    APAh = AP @ np.conj(np.swapaxes(A, -1, -2))
    col = AP[..., :, L1 - 1]  # A P C^H / g
    s = g2 * P[..., L1 - 1, L1 - 1].real + R
    corr = g2[..., None, None] * col[..., :, None] * np.conj(col[..., None, :]) / s[..., None, None]
    res = APAh + W - corr - P
    scale = np.linalg.norm(P, axis=(-2, -1)) + np.linalg.norm(W, axis=(-2, -1)) + 1e-300
    return np.linalg.norm(res, axis=(-2, -1)) / scale


def _sda(A, G, H, max_iter=80, tol=1e-13):
    """Batched structured doubling for ``X = Ab^H X (I + G X)^-1 Ab + H`` with ``Ab = A^H``.

    Quadratic convergence; each step doubles the horizon of the Riccati
    recursion, so ``|alpha| -> 1`` costs ``log2`` iterations, not thousands.
    Converged modes leave the active set (most converge in a few steps; the
    low-SNR modes with ``|alpha| -> 1`` set the iteration count).
    """
    Ak = np.conj(np.swapaxes(A, -1, -2)).copy()
    Gk = G.astype(complex)
    Hk = H.astype(complex)
    out = Hk.copy()
    active = np.arange(A.shape[0])
    n = A.shape[-1]
    eye = np.eye(n)
    for _ in range(max_iter):
        akh = np.conj(np.swapaxes(Ak, -1, -2))
        # One batched solve for both right-hand sides of (I + G H)^-1 [A, G A^H].
        x = np.linalg.solve(eye + Gk @ Hk, np.concatenate([Ak, Gk @ akh], axis=-1))
        x_a, x_g = x[..., :n], x[..., n:]
        h_new = Hk + akh @ (Hk @ x_a)
        delta = np.linalg.norm(h_new - Hk, axis=(-2, -1)) / (np.linalg.norm(h_new, axis=(-2, -1)) + 1e-300)
        done = ~(delta >= tol)  # NaN counts as done: the residual check reports it
        if np.any(done):
            out[active[done]] = h_new[done]
            keep = ~done
            active = active[keep]
            if active.size == 0:
                break
            Ak, Gk, x_a, x_g, h_new = Ak[keep], Gk[keep], x_a[keep], x_g[keep], h_new[keep]
        Gk = Gk + Ak @ x_g
        Ak = Ak @ x_a
        Hk = h_new
    else:
        out[active] = Hk
    # The covariance is Hermitian; remove rounding asymmetry.
    return 0.5 * (out + np.conj(np.swapaxes(out, -1, -2)))


def _scalar_dare(alpha, w, g2_over_r):
    """Closed form of the one-layer DARE (R = 1): prediction variance ``p`` of the AR(1) state.

    ``g^2 p^2 + (1 - |alpha|^2 - g^2 w) p - w = 0`` with the numerically
    stable choice of root (``R = 0`` is the limit ``p = w``).
    """
    b = 1.0 - np.abs(alpha) ** 2 - g2_over_r * w
    disc = np.sqrt(b * b + 4.0 * g2_over_r * w)
    with np.errstate(divide="ignore", invalid="ignore"):
        p_pos = 2.0 * w / (b + disc)  # stable for b > 0
        p_neg = (disc - b) / (2.0 * g2_over_r)  # stable for b <= 0
    return np.where(b > 0, p_pos, p_neg)


def solve_layer_dare(alpha: np.ndarray, wvar: np.ndarray, r: np.ndarray, gm: np.ndarray, tol: float = 1e-8):
    """Steady-state Kalman filter of ``M`` independent sums of ``L`` AR(1) layers (the DARE core).

    Parameters
    ----------
    alpha, wvar : (M, L)
        Layer alphas (``|alpha| < 1``) and driving variances per series.
    r, gm : (M,)
        Measurement noise variance and measurement gain per series.
    tol : float
        Residual above which the scipy fallback is tried.

    Returns
    -------
    gains : (M, L) complex
        ``K_j = g p_{j,phi} / Q``.
    q : (M,) float
        Innovation variance ``Q``.
    P : (M, L+1, L+1) complex
        Prediction-error covariance.
    residual : (M,) float
        Relative DARE residual per series (the caller checks it).
    """
    alpha = np.asarray(alpha, dtype=complex)
    wvar = np.asarray(wvar, dtype=float)
    r = np.asarray(r, dtype=float)
    gm = np.asarray(gm, dtype=float)
    L = alpha.shape[1]
    # Only sigma^2 / sigma_v^2 matters: normalise R to 1 for conditioning. R = 0 is
    # floored far below any physical noise (the multi-layer filter needs R > 0).
    total = np.sum(wvar, axis=1)
    r_eff = np.maximum(r, 1e-14 * total)
    w_n = wvar / r_eff[:, None]
    g2 = gm**2
    M = alpha.shape[0]
    A = np.zeros((M, L + 1, L + 1), dtype=complex)
    idx = np.arange(L)
    A[:, idx, idx] = alpha
    A[:, L, :L] = 1.0
    W = np.zeros((M, L + 1, L + 1), dtype=complex)
    W[:, idx, idx] = w_n
    if L == 1:
        # Closed form, absolute units (R may be 0: noiseless limit p = sigma^2).
        a0 = alpha[:, 0]
        w0 = wvar[:, 0]
        pos = r > 0
        rr = np.where(pos, r, 1.0)
        p22 = np.where(pos, _scalar_dare(a0, w0 / rr, g2) * rr, w0)
        P_abs = np.zeros((M, 2, 2), dtype=complex)
        P_abs[:, 1, 1] = p22
        P_abs[:, 0, 1] = a0 * p22
        P_abs[:, 1, 0] = np.conj(a0) * p22
        P_abs[:, 0, 0] = w0 + np.abs(a0) ** 2 * p22
        q_abs = g2 * p22 + r
        gains_sel = (gm * a0 * p22 / q_abs)[:, None]
        W_abs = np.zeros((M, 2, 2), dtype=complex)
        W_abs[:, 0, 0] = w0
        res = _dare_residual(A, W_abs, g2, r, P_abs)
    else:
        # Solve the L-state DARE of a[t] observed through c = g 1^T (R = 1), then lift to the
        # (L+1)-state P of x = [a[t], phi[t-1]]: P_aa = A S A^H + W, P_a,phi = A S 1,
        # P_phi,phi = 1^T S 1. The lifted P is checked against the full DARE below.
        Aa = A[:, :L, :L]
        G = g2[:, None, None] * np.ones((1, L, L))
        S = _sda(Aa, G, W[:, :L, :L])
        s1 = S.sum(axis=-1)
        P = np.zeros((M, L + 1, L + 1), dtype=complex)
        P[:, :L, :L] = Aa @ S @ np.conj(np.swapaxes(Aa, -1, -2)) + W[:, :L, :L]
        P[:, :L, L] = alpha * s1
        P[:, L, :L] = np.conj(P[:, :L, L])
        P[:, L, L] = s1.sum(axis=-1).real
        res = _dare_residual(A, W, g2, np.ones(M), P)
        bad = ~(res < tol) | ~np.all(np.isfinite(P), axis=(-2, -1))
        if np.any(bad):
            P, res = _scipy_fallback(A, W, g2, P, res, bad)
        q = g2 * P[:, L, L].real + 1.0
        gains_sel = gm[:, None] * P[:, :L, L] / q[:, None]
        P_abs = P * r_eff[:, None, None]
        q_abs = q * r_eff
    return gains_sel, q_abs, P_abs, res


def solve_mode_dare(model: ModalModel, *, tol: float = 1e-8) -> DareSolution:
    """Steady-state Kalman gains of every controlled mode of ``model``.

    Raises
    ------
    DareError
        If some mode's solution does not satisfy the DARE to ``tol``
        (relative), even after the per-mode scipy fallback.
    """
    L = model.n_layers
    half = FourierGrid(model.n).half_shape
    g = model.measurement_gain
    sel = model.controlled & (g != 0) & (np.sum(model.driving_variance, axis=0) > 0)
    gains = np.zeros((L, *half), dtype=complex)
    q_out = np.array(model.noise_variance, dtype=float)
    cov = np.zeros((*half, L + 1, L + 1), dtype=complex)
    if not np.any(sel):
        return DareSolution(gains, q_out, cov, 0.0)
    alpha = model.alphas[:, sel].T  # (M, L)
    wvar = model.driving_variance[:, sel].T
    r = model.noise_variance[sel]
    gm = g[sel]
    gains_sel, q_abs, P_abs, res = solve_layer_dare(alpha, wvar, r, gm, tol)
    worst = float(np.max(res, initial=0.0))
    if not worst < tol or not np.all(np.isfinite(gains_sel)):
        i = int(np.argmax(res))
        kk, ll = FourierGrid(model.n).k[sel][i], FourierGrid(model.n).l[sel][i]
        raise DareError(f"DARE did not converge: relative residual {worst:.3g} at mode k={kk}, l={ll}")
    gains[:, sel] = gains_sel.T
    q_out[sel] = q_abs
    cov[sel] = P_abs
    grid = FourierGrid(model.n)
    gains = enforce_hermitian(gains, grid)
    gains[:, grid.nyquist_mask] = gains[:, grid.nyquist_mask].real
    return DareSolution(gains, q_out, cov, worst)


def _scipy_fallback(A, W, g2, P, res, bad):
    from scipy.linalg import solve_discrete_are

    L1 = A.shape[-1]
    P = P.copy()
    res = res.copy()
    for i in np.flatnonzero(bad):
        c = np.zeros((L1, 1), dtype=complex)
        c[-1, 0] = np.sqrt(g2[i])
        try:
            p = solve_discrete_are(np.conj(A[i].T), c, W[i], np.ones((1, 1)))
        except (np.linalg.LinAlgError, ValueError):
            continue
        p = 0.5 * (p + np.conj(p.T))
        r_i = _dare_residual(A[i : i + 1], W[i : i + 1], g2[i : i + 1], np.ones(1), p[None])[0]
        if r_i < res[i] or not np.isfinite(res[i]):
            P[i], res[i] = p, r_i
    return P, res


# --------------------------------------------------------------------------- design
def design_pfc(
    model: ModalModel, delay_frames: int, *, delay_fraction: float = 0.0, version: int = 0, source: str = ""
) -> CoefficientSet:
    """Coefficient set of the Kalman predictor for ``model`` and a loop delay of ``delay_frames``.

    The delay does not enter the estimator, only the prediction; the set
    carries the alphas and gains, the controller applies ``beta_j = alpha_j^m``
    with ``m = delay_frames - 1``. A model with only the static layer gives
    ``kind = "dc-lqg"``. ``delay_fraction`` (in [0, 1)) adds a fractional
    part to the delay (``beta_j = (1-delta) alpha^m + delta alpha^(m+1)``).
    The set is validated (including closed-loop stability) before it is
    returned.
    """
    if not isinstance(delay_frames, (int, np.integer)) or not 1 <= delay_frames <= 3:
        raise ModelError(f"delay_frames must be 1, 2 or 3, got {delay_frames!r}")
    sol = solve_mode_dare(model)
    grid = FourierGrid(model.n)
    cs = CoefficientSet(
        version=int(version),
        kind="dc-lqg" if model.n_layers == 1 else "pfc",
        n=int(model.n),
        delay_frames=int(delay_frames),
        alphas=enforce_hermitian(model.alphas, grid),
        gains=sol.gains,
        controlled=model.controlled.copy(),
        measurement_gain=model.measurement_gain.copy(),
        wind_layers=model.wind_layers,
        source=source,
        delay_fraction=float(delay_fraction),
    )
    cs.validate()
    return cs


def design_dc_lqg(
    n: int,
    open_loop_variance,
    noise_variance,
    static_alpha: float = 0.995,
    delay_frames: int = 2,
    *,
    delay_fraction: float = 0.0,
    controlled=None,
    measurement_gain=None,
    version: int = 0,
    source: str = "",
) -> CoefficientSet:
    """"DC-only" LQG: the Kalman predictor of a single static layer per mode."""
    model = static_model(
        n, open_loop_variance, noise_variance, static_alpha=static_alpha,
        controlled=controlled, measurement_gain=measurement_gain,
    )
    return design_pfc(model, delay_frames, delay_fraction=delay_fraction, version=version, source=source)


# --------------------------------------------------------------------------- vibration lines
@dataclass(frozen=True)
class VibrationLine:
    """A vibration line on one target, as modelled by the Kalman filter.

    Attributes
    ----------
    frequency_cycles_per_frame : float
        Line frequency ``f0`` in (0, 1/2).
    pole_radius : float
        Oscillator pole radius ``r`` in (0, 1): ``exp(-pi FWHM)`` for a Lorentzian line.
    target : "tip", "tilt" or (k, l)
        Tilt axis or Fourier mode.
    variance : float
        Line variance: in the units of the modes (``|mode|^2``, true phase) for a Fourier
        mode, (nm/subap)^2 of mean slope for tip/tilt.
    """

    frequency_cycles_per_frame: float
    pole_radius: float
    target: object
    variance: float

    def __post_init__(self) -> None:
        if not 0.0 < self.frequency_cycles_per_frame < 0.5:
            raise ModelError(f"vibration frequency must be in (0, 1/2) cycles/frame, got {self.frequency_cycles_per_frame}")
        if not 0.0 < self.pole_radius < 1.0:
            raise ModelError(f"oscillator pole radius must be in (0, 1), got {self.pole_radius}")
        if not (np.isfinite(self.variance) and self.variance >= 0):
            raise ModelError(f"vibration variance must be finite and >= 0, got {self.variance}")
        t = self.target
        if not (t in ("tip", "tilt") or (isinstance(t, tuple) and len(t) == 2)):
            raise ModelError(f"vibration target must be 'tip', 'tilt' or (k, l), got {t!r}")


def oscillator_alphas(frequency_cycles_per_frame: float, pole_radius: float) -> np.ndarray:
    """The damped oscillator as two AR(1) layers: ``alpha = r exp(+-2 i pi f0)``.

    Their product ``(1 - alpha_+ x)(1 - alpha_- x) = 1 - 2 r cos(2 pi f0) x + r^2 x^2`` is the
    characteristic polynomial of the real second-order AR ``a[t+1] = 2 r cos(2 pi f0) a[t] -
    r^2 a[t-1] + w[t]``: the same poles, so the same spectral line (Lorentzian of full width
    ``-ln(r) / pi`` at ``+-f0``).
    """
    w = 2.0 * np.pi * float(frequency_cycles_per_frame)
    return float(pole_radius) * np.exp(np.array([1j * w, -1j * w]))


def _line_layer_pair(line: VibrationLine) -> tuple[np.ndarray, np.ndarray]:
    """Alphas and driving variances of the oscillator's two layers (half the variance each)."""
    a = oscillator_alphas(line.frequency_cycles_per_frame, line.pole_radius)
    return a, (1.0 - line.pole_radius**2) * 0.5 * line.variance * np.ones(2)


def add_vibration_layers(model: ModalModel, lines: Sequence[VibrationLine]) -> ModalModel:
    """``model`` plus an oscillator (two conjugate AR(1) layers) per vibration line on a Fourier mode.

    Lines on different modes share layer slots, so a few lines cost two layers each at most
    (in practice two in all). Elsewhere the new layers have zero variance (and alpha 0), so
    the other modes' gains are those of ``model``. The static layer is left as it is: the
    caller accounts for the lines' variance in it.

    Raises
    ------
    ModelError
        For a target off the grid, on a Nyquist mode (coefficients there must be real) or on
        a mode that is not controlled.
    """
    grid = FourierGrid(model.n)
    n = model.n
    alphas = list(model.alphas)
    drive = list(model.driving_variance)
    used: list[set] = []  # per extra slot pair: the (row, col) entries it holds
    for line in lines:
        if not isinstance(line.target, tuple):
            raise ModelError(f"line target {line.target!r} is not a Fourier mode (tip/tilt have their own loop)")
        k, l = (int(x) for x in line.target)
        try:
            row, col, _ = grid.index(k, l)
        except ValueError as exc:
            raise ModelError(str(exc)) from None
        if col in (0, n // 2) and row > n // 2:
            row = n - row  # the stored partner of a k = 0 or N/2 mode (enforce_hermitian mirrors it)
        if grid.nyquist_mask[row, col]:
            raise ModelError(f"vibration on Nyquist mode ({k}, {l}): its coefficients must be real, not modelled")
        if not model.controlled[row, col]:
            raise ModelError(f"vibration on mode ({k}, {l}), which is not controlled")
        slot = next((i for i, u in enumerate(used) if (row, col) not in u), None)
        if slot is None:
            used.append(set())
            slot = len(used) - 1
            for _ in range(2):
                alphas.append(np.zeros(grid.half_shape, dtype=complex))
                drive.append(np.zeros(grid.half_shape))
        used[slot].add((row, col))
        a, w = _line_layer_pair(line)
        j = model.n_layers + 2 * slot
        for i in range(2):
            alphas[j + i][row, col] = a[i]
            drive[j + i][row, col] = w[i]
    if not used:
        return model
    return ModalModel(
        n=n,
        alphas=enforce_hermitian(np.stack(alphas), grid),
        driving_variance=enforce_hermitian(np.stack(drive), grid).real,
        noise_variance=model.noise_variance,
        measurement_gain=model.measurement_gain,
        controlled=model.controlled,
        wind_layers=model.wind_layers,
    )


def design_tip_tilt(
    total_variance,
    noise_variance,
    lines: Sequence[VibrationLine],
    delay_frames: int,
    *,
    static_alpha: float | Sequence[float] = 0.995,
    min_static_snr: float = 1.0,
    line_weight: float | Sequence[float] = 1.0,
):
    """Kalman predictor of the two tilt axes: a static layer and an oscillator per line.

    Parameters
    ----------
    total_variance, noise_variance : (2,) float
        Open-loop variance of the mean slopes (tip, tilt) and of their measurement noise,
        (nm/subap)^2.
    lines : sequence of VibrationLine
        Lines with target ``"tip"`` or ``"tilt"`` (variance in (nm/subap)^2).
    delay_frames : int
        Loop delay ``D``.
    static_alpha : float or (2,) float
        Real alpha of the static layer (one per axis when two are given).
    min_static_snr : float
        The static layer keeps at least this many noise variances (integral action).
    line_weight : float or (2,) float
        The oscillators' driving variance is their line's variance times this (per axis): a
        weight above 1 deepens the notch at the lines beyond the minimum-variance design, at a
        small cost elsewhere (:func:`pfc_core.wind_model.coefficients_from_identification` uses it
        when the minimum-variance notch is too shallow). The static layer still carries the
        measured variance minus the lines' own.

    Returns
    -------
    pfc_core.coefficients.TipTiltCoefficients
        Validated (stable closed loop per axis).
    """
    tv = np.broadcast_to(np.asarray(total_variance, dtype=float), (2,))
    nv = np.broadcast_to(np.asarray(noise_variance, dtype=float), (2,))
    if not (np.all(np.isfinite(tv)) and np.all(tv >= 0) and np.all(np.isfinite(nv)) and np.all(nv >= 0)):
        raise ModelError("tip/tilt variances must be finite and >= 0")
    sa = np.broadcast_to(np.asarray(static_alpha, dtype=float), (2,))
    if not np.all((sa > 0.0) & (sa < 1.0)):
        raise ModelError(f"static_alpha must be in (0, 1), got {static_alpha}")
    lw = np.broadcast_to(np.asarray(line_weight, dtype=float), (2,))
    if not np.all(np.isfinite(lw) & (lw > 0)):
        raise ModelError(f"line_weight must be finite and > 0, got {line_weight}")
    axis = {"tip": 0, "tilt": 1}
    n_per = [0, 0]
    for ln in lines:
        if ln.target not in axis:
            raise ModelError(f"line target {ln.target!r} is not tip or tilt")
        n_per[axis[ln.target]] += 1
    n_pairs = max(n_per)
    L = 1 + 2 * n_pairs
    alpha = np.zeros((2, L), dtype=complex)
    wvar = np.zeros((2, L))
    alpha[:, 0] = sa
    line_var = np.zeros(2)
    slot = [0, 0]
    for ln in lines:
        ax = axis[ln.target]
        a, w = _line_layer_pair(ln)
        j = 1 + 2 * slot[ax]
        alpha[ax, j : j + 2] = a
        wvar[ax, j : j + 2] = w * lw[ax]
        line_var[ax] += ln.variance
        slot[ax] += 1
    static_var = np.maximum(tv - line_var, min_static_snr * nv)
    wvar[:, 0] = (1.0 - sa**2) * static_var
    r = np.maximum(nv, 1e-14 * np.maximum(static_var, 1e-300))
    gains, _, _, res = solve_layer_dare(alpha, wvar, r, np.ones(2))
    if not np.all(res < 1e-8) or not np.all(np.isfinite(gains)):
        raise DareError(f"tip/tilt DARE did not converge: relative residual {np.nanmax(res):.3g}")
    # the conjugate layers' gains are conjugates up to rounding; make the command exactly real
    for ax in range(2):
        for p in range(n_per[ax]):
            j = 1 + 2 * p
            g = 0.5 * (gains[ax, j] + np.conj(gains[ax, j + 1]))
            gains[ax, j], gains[ax, j + 1] = g, np.conj(g)
    gains[:, 0] = gains[:, 0].real
    cs = TipTiltCoefficients(int(delay_frames), alpha.T.copy(), gains.T.copy(), tuple(lines))
    try:
        cs.validate()
    except CoefficientError as exc:
        raise ModelError(str(exc)) from None
    return cs
