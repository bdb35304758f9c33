"""Per-mode transfer functions of the AO loop, in one place.

Every controller of :mod:`pfc_core.controllers` and the stability check of
:mod:`pfc_core.coefficients` describe a controller ``C(z)`` as a ratio of two
polynomials in ``x = z^-1`` with per-mode coefficients, and use the helpers
below for the delay, the error and noise transfer functions, the closed-loop
poles and the integrator's closed forms.

Conventions
-----------
* A polynomial is an array ``p`` of shape ``(P, *modes)``:
  ``p(x) = sum_q p[q] x^q`` with ``x = z^-1`` (ascending powers of the delay
  operator). ``modes`` is usually the half plane ``(N, N//2+1)``.
* The plant seen by the wavefront sensor is
  ``r = g (phi - D(z) d) + v`` with ``D(z) = (1 - delta) z^-D + delta z^-(D+1)``
  (``D = delay_frames``, the project's timing; the paper's latency is
  ``m = D - 1``; ``delta = delay_fraction`` in [0, 1), 0 by default), ``g`` the
  measurement gain per mode (docs/METHOD.md P11) and ``d = C(z) r`` the command.
* ``ETF = 1 / (1 + g D C)``: residual (WFS-seen and true) over phase.
  ``NTF = -D C / (1 + g D C)``: true residual phase over measurement noise.
* Frequencies in cycles/frame, ``z = exp(2 i pi f)``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "TransferError",
    "poly_mul",
    "poly_add",
    "poly_eval",
    "delay_poly",
    "z_inverse",
    "closed_loop_poly",
    "closed_loop_poles",
    "is_stable",
    "etf",
    "ntf",
    "controller_response",
    "noise_power_gain",
    "leaky_integrator_poly",
    "pfc_poly",
    "pfc_betas",
    "integrator_etf_closed_form",
    "integrator_noise_variance",
]


class TransferError(ValueError):
    """Invalid transfer-function input (shapes, delays, non-finite coefficients)."""


# --------------------------------------------------------------------------- polynomials
def poly_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of two batched polynomials in ``x`` (ascending powers, axis 0)."""
    a = np.asarray(a)
    b = np.asarray(b)
    shape = np.broadcast_shapes(a.shape[1:], b.shape[1:])
    out = np.zeros((a.shape[0] + b.shape[0] - 1, *shape), dtype=np.result_type(a, b))
    for i in range(a.shape[0]):
        out[i : i + b.shape[0]] += a[i] * b
    return out


def poly_add(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum of two batched polynomials of possibly different degrees."""
    a = np.asarray(a)
    b = np.asarray(b)
    shape = np.broadcast_shapes(a.shape[1:], b.shape[1:])
    out = np.zeros((max(a.shape[0], b.shape[0]), *shape), dtype=np.result_type(a, b))
    out[: a.shape[0]] += a
    out[: b.shape[0]] += b
    return out


def z_inverse(freqs_cycles_per_frame: np.ndarray) -> np.ndarray:
    """``x = z^-1 = exp(-2 i pi f)`` for frequencies in cycles/frame."""
    return np.exp(-2j * np.pi * np.asarray(freqs_cycles_per_frame, dtype=float))


def poly_eval(p: np.ndarray, freqs_cycles_per_frame: np.ndarray) -> np.ndarray:
    """Evaluate polynomials ``(P, *modes)`` at ``z = exp(2 i pi f)``: ``(F, *modes)``."""
    p = np.asarray(p)
    x = z_inverse(np.atleast_1d(freqs_cycles_per_frame))
    x = x.reshape(x.shape + (1,) * (p.ndim - 1))
    out = np.zeros((x.shape[0], *p.shape[1:]), dtype=complex)
    # Horner in x: fewer operations and better rounding than explicit powers.
    for q in range(p.shape[0] - 1, -1, -1):
        out = out * x + p[q]
    return out


def _check_delay(delay_frames: int) -> int:
    if not isinstance(delay_frames, (int, np.integer)) or delay_frames < 1:
        raise TransferError(f"delay_frames must be an integer >= 1, got {delay_frames!r}")
    return int(delay_frames)


def _check_fraction(delay_fraction: float) -> float:
    if not (np.isfinite(delay_fraction) and 0.0 <= delay_fraction < 1.0):
        raise TransferError(f"delay_fraction must be in [0, 1), got {delay_fraction!r}")
    return float(delay_fraction)


def delay_poly(delay_frames: int, mode_shape: tuple[int, ...] = (), delay_fraction: float = 0.0) -> np.ndarray:
    """``D(x) = (1 - delta) x^D + delta x^(D+1)`` as a polynomial (``x = z^-1``)."""
    d = _check_delay(delay_frames)
    delta = _check_fraction(delay_fraction)
    p = np.zeros((d + 2 if delta else d + 1, *mode_shape))
    p[d] = 1.0 - delta
    if delta:
        p[d + 1] = delta
    return p


def _delay_response(delay_frames: int, delay_fraction: float, f: np.ndarray) -> np.ndarray:
    x = z_inverse(f)
    d = _check_delay(delay_frames)
    delta = _check_fraction(delay_fraction)
    return (1.0 - delta) * x**d + delta * x ** (d + 1)


# --------------------------------------------------------------------------- closed loop
def closed_loop_poly(num: np.ndarray, den: np.ndarray, delay_frames: int, measurement_gain=1.0,
                     delay_fraction: float = 0.0) -> np.ndarray:
    """Characteristic polynomial ``den(x) + g D(x) num(x)`` of the loop, per mode."""
    num = np.asarray(num)
    g = np.asarray(measurement_gain)
    dp = delay_poly(delay_frames, delay_fraction=delay_fraction)
    dp = dp.reshape(dp.shape + (1,) * (num.ndim - 1))
    return poly_add(den, poly_mul(dp, g * num))


#: modes per eigenvalue call in :func:`closed_loop_poles`: no single call holds the interpreter long
_EIG_BLOCK = 32


def closed_loop_poles(num: np.ndarray, den: np.ndarray, delay_frames: int, measurement_gain=1.0,
                      delay_fraction: float = 0.0) -> np.ndarray:
    """Closed-loop poles in ``z`` per mode: ``(*modes, order)`` (batched companion eigenvalues).

    The characteristic polynomial in ``x = z^-1`` is ``1 + c1 x + ... + cn x^n``
    (``den[0]`` must be non-zero; it is normalised to 1); its poles are the
    roots of ``z^n + c1 z^(n-1) + ... + cn``. Trailing zero coefficients (in
    every mode) are dropped; a mode whose order is lower simply gets poles at 0.
    """
    char = closed_loop_poly(num, den, delay_frames, measurement_gain, delay_fraction)
    lead = char[0]
    if np.any(lead == 0):
        raise TransferError("controller denominator has a zero constant term (non-causal loop)")
    c = char / lead
    n = c.shape[0] - 1
    while n > 0 and not np.any(c[n]):
        n -= 1
    mode_shape = c.shape[1:]
    if n == 0:
        return np.zeros((*mode_shape, 0), dtype=complex)
    flat = np.moveaxis(c[1 : n + 1], 0, -1).reshape(-1, n)
    if not np.all(np.isfinite(flat)):
        raise TransferError("non-finite closed-loop polynomial coefficients")
    comp = np.zeros((flat.shape[0], n, n), dtype=complex)
    comp[:, 0, :] = -flat
    if n > 1:
        idx = np.arange(n - 1)
        comp[:, idx + 1, idx] = 1.0
    # In blocks of modes: one eigvals call over every mode holds the interpreter for milliseconds,
    # and a real-time thread sharing it (the fast loop validating a new set) would wait that long.
    poles = np.empty(comp.shape[:2], dtype=complex)
    for i in range(0, comp.shape[0], _EIG_BLOCK):
        poles[i : i + _EIG_BLOCK] = np.linalg.eigvals(comp[i : i + _EIG_BLOCK])
    return poles.reshape(*mode_shape, n)


def is_stable(num, den, delay_frames: int, measurement_gain=1.0, margin: float = 1e-9,
              delay_fraction: float = 0.0) -> np.ndarray:
    """Per-mode bool: all closed-loop poles strictly inside ``|z| < 1 - margin``."""
    poles = closed_loop_poles(num, den, delay_frames, measurement_gain, delay_fraction)
    if poles.shape[-1] == 0:
        return np.ones(poles.shape[:-1], dtype=bool)
    return np.abs(poles).max(axis=-1) < 1.0 - margin


def controller_response(num, den, freqs_cycles_per_frame) -> np.ndarray:
    """``C(z)`` on a frequency grid: ``(F, *modes)``."""
    return poly_eval(num, freqs_cycles_per_frame) / poly_eval(den, freqs_cycles_per_frame)


def etf(num, den, delay_frames: int, freqs_cycles_per_frame, measurement_gain=1.0,
        delay_fraction: float = 0.0) -> np.ndarray:
    """Error transfer function ``1 / (1 + g D C)`` on a frequency grid: ``(F, *modes)``."""
    f = np.atleast_1d(np.asarray(freqs_cycles_per_frame, dtype=float))
    nu = poly_eval(num, f)
    de = poly_eval(den, f)
    zd = _delay_response(delay_frames, delay_fraction, f).reshape((-1,) + (1,) * (nu.ndim - 1))
    return de / (de + np.asarray(measurement_gain) * zd * nu)


def ntf(num, den, delay_frames: int, freqs_cycles_per_frame, measurement_gain=1.0,
        delay_fraction: float = 0.0) -> np.ndarray:
    """Noise transfer function ``-D C / (1 + g D C)`` (noise to true residual phase)."""
    f = np.atleast_1d(np.asarray(freqs_cycles_per_frame, dtype=float))
    nu = poly_eval(num, f)
    de = poly_eval(den, f)
    zd = _delay_response(delay_frames, delay_fraction, f).reshape((-1,) + (1,) * (nu.ndim - 1))
    return -zd * nu / (de + np.asarray(measurement_gain) * zd * nu)


def noise_power_gain(num, den, delay_frames: int, measurement_gain=1.0, n_freq: int = 1 << 16,
                     delay_fraction: float = 0.0) -> np.ndarray:
    """Variance of the true residual per unit white measurement noise: mean ``|NTF|^2``.

    Evaluated on ``n_freq`` uniformly spaced frequencies (exact for the
    periodic sum up to aliasing of the impulse response, negligible for
    stable loops whose poles are not within ``~10/n_freq`` of the unit circle).
    """
    f = (np.arange(n_freq) + 0.5) / n_freq - 0.5
    return np.mean(np.abs(ntf(num, den, delay_frames, f, measurement_gain, delay_fraction)) ** 2, axis=0)


# --------------------------------------------------------------------------- controllers
def leaky_integrator_poly(gain, leak) -> tuple[np.ndarray, np.ndarray]:
    """``C = g / (1 - leak x)`` as ``(num, den)``; ``gain``/``leak`` scalars or per-mode arrays."""
    gain = np.asarray(gain, dtype=float)
    leak = np.asarray(leak, dtype=float)
    shape = np.broadcast_shapes(gain.shape, leak.shape)
    num = np.broadcast_to(gain, shape)[None].astype(complex)
    den = np.stack([np.ones(shape), -np.broadcast_to(leak, shape)]).astype(complex)
    return num, den


def pfc_betas(alphas: np.ndarray, delay_frames: int, delay_fraction: float = 0.0) -> np.ndarray:
    """Prediction factors ``beta_j = (1 - delta) alpha_j^m + delta alpha_j^(m+1)``, ``m = D - 1``."""
    m = _check_delay(delay_frames) - 1
    delta = _check_fraction(delay_fraction)
    alphas = np.asarray(alphas, dtype=complex)
    return (1.0 - delta) * alphas**m + delta * alphas ** (m + 1)


def pfc_poly(alphas: np.ndarray, gains: np.ndarray, delay_frames: int, measurement_gain=1.0,
             delay_fraction: float = 0.0):
    """``(num, den)`` of the residual-driven Kalman predictor of docs/METHOD.md §2.

    With ``beta_j`` from :func:`pfc_betas` and the delay polynomial ``D(x)``::

        C(x) = [sum_j beta_j K_j / (1 - alpha_j x)]
               / [1 + g sum_j K_j (x - beta_j D(x)) / (1 - alpha_j x)]

    i.e. ``num = sum_j beta_j K_j prod_{i != j} (1 - alpha_i x)`` and
    ``den = prod_j (1 - alpha_j x) + g sum_j K_j (x - beta_j D(x)) prod_{i != j} (1 - alpha_i x)``.
    For ``delta = 0`` the factor ``(x - alpha^m x^(m+1)) / (1 - alpha x)`` is the
    polynomial ``sum_{i<m} alpha^i x^(i+1)``, and for ``D = 2`` this is the
    paper's closed form with a PLUS in the denominator.

    Parameters
    ----------
    alphas, gains : (L, *modes) complex
        Layer alphas and Kalman gains (column of the phi state).
    delay_frames : int
        Loop delay ``D`` (frames).
    measurement_gain : scalar or (*modes)
    delay_fraction : float
        Fractional part ``delta`` of the delay, in [0, 1).
    """
    alphas = np.asarray(alphas, dtype=complex)
    gains = np.asarray(gains, dtype=complex)
    if alphas.shape != gains.shape or alphas.ndim < 1:
        raise TransferError(f"alphas {alphas.shape} and gains {gains.shape} must have the same (L, ...) shape")
    beta = pfc_betas(alphas, delay_frames, delay_fraction)
    L = alphas.shape[0]
    mode_shape = alphas.shape[1:]
    one = np.ones((1, *mode_shape), dtype=complex)
    factors = [np.concatenate([one, -alphas[j][None]]) for j in range(L)]
    a_all = one
    for fct in factors:
        a_all = poly_mul(a_all, fct)
    dp = delay_poly(delay_frames, mode_shape, delay_fraction)
    x1 = np.zeros((2, *mode_shape), dtype=complex)
    x1[1] = 1.0
    g = np.asarray(measurement_gain)
    num = np.zeros((max(L, 1), *mode_shape), dtype=complex)
    den = a_all
    for j in range(L):
        others = one
        for i in range(L):
            if i != j:
                others = poly_mul(others, factors[i])
        num = poly_add(num, (beta[j] * gains[j])[None] * others)
        u_j = poly_add(x1, -beta[j][None] * dp)
        den = poly_add(den, poly_mul((g * gains[j])[None] * u_j, others))
    return num, den


# --------------------------------------------------------------------------- closed forms
def integrator_etf_closed_form(gain: float, leak: float, delay_frames: int, freqs_cycles_per_frame) -> np.ndarray:
    """``(1 - leak x) / (1 - leak x + g x^D)`` on a frequency grid (scalar loop, unit plant gain)."""
    d = _check_delay(delay_frames)
    x = z_inverse(np.atleast_1d(freqs_cycles_per_frame))
    return (1 - leak * x) / (1 - leak * x + gain * x**d)


def integrator_noise_variance(gain: float) -> float:
    """Residual variance per unit white noise, pure integrator, two-frame delay: ``g(1+g)/((1-g)(2+g))``.

    Valid for ``0 < g < 1`` (the stability range); raises otherwise.
    """
    if not 0.0 < gain < 1.0:
        raise TransferError(f"integrator with a two-frame delay is stable only for 0 < g < 1, got g={gain}")
    return gain * (1 + gain) / ((1 - gain) * (2 + gain))
