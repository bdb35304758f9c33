"""Per-mode controllers with one interface: leaky integrator, DC-only LQG and PFC.

All controllers work on the half plane ``(N, N//2+1)``: ``step`` takes the
residual modes ``r[n]`` measured at frame ``n`` and returns the position
command ``d[n]`` that becomes active at frame ``n + D`` (``D = delay_frames``,
see docs/ARCHITECTURE.md). The plant assumed by the transfer functions is
``r = g (phi - z^-D d) + v``.

``step`` runs every frame: no allocation, in-place ufuncs, the returned array
is an internal buffer that is overwritten by the next call (copy it to keep
it).
"""

from __future__ import annotations

import numpy as np

from pfc_core import _kernels, transfer
from pfc_core.coefficients import CoefficientSet, TipTiltCoefficients, require_validated
from pfc_core.fourier import FourierGrid
from pfc_core.fused import FusedPredictor

__all__ = ["Controller", "ControllerError", "LeakyIntegrator", "PredictiveController", "TipTiltLqg"]


class ControllerError(ValueError):
    """Invalid controller parameters or input."""


class Controller:
    """Base class: the common interface and the transfer-function views.

    Subclasses set ``kind``, ``n``, ``delay_frames``, ``measurement_gain``
    and ``controlled`` and implement :meth:`step`, :meth:`reset`,
    :meth:`start_from`, :meth:`state` and :meth:`polynomials`.
    """

    kind: str = ""
    n: int
    delay_frames: int
    delay_fraction: float = 0.0
    measurement_gain: np.ndarray
    controlled: np.ndarray

    def step(self, residual_modes: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def reset(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def start_from(self, command_modes: np.ndarray) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def state(self) -> dict[str, np.ndarray]:  # pragma: no cover - interface
        raise NotImplementedError

    def polynomials(self) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - interface
        """``(num, den)`` of ``C(z)`` in ``x = z^-1``, shape ``(P, N, N//2+1)``."""
        raise NotImplementedError

    # -------------------------------------------------------------- transfer views
    def transfer_function(self, freqs_cycles_per_frame) -> np.ndarray:
        """Controller ``C(z)`` on a frequency grid: ``(F, N, N//2+1)`` (zero where uncontrolled)."""
        num, den = self.polynomials()
        return transfer.controller_response(num, den, freqs_cycles_per_frame)

    def etf(self, freqs_cycles_per_frame) -> np.ndarray:
        """Model error transfer function ``1 / (1 + g D C)``: ``(F, N, N//2+1)``."""
        num, den = self.polynomials()
        return transfer.etf(num, den, self.delay_frames, freqs_cycles_per_frame, self.measurement_gain,
                            self.delay_fraction)

    def ntf(self, freqs_cycles_per_frame) -> np.ndarray:
        """Noise transfer function ``-D C / (1 + g D C)``: ``(F, N, N//2+1)``."""
        num, den = self.polynomials()
        return transfer.ntf(num, den, self.delay_frames, freqs_cycles_per_frame, self.measurement_gain,
                            self.delay_fraction)

    def closed_loop_poles(self) -> np.ndarray:
        """Closed-loop poles per mode ``(N, N//2+1, order)`` for the controller's delay."""
        num, den = self.polynomials()
        return transfer.closed_loop_poles(num, den, self.delay_frames, self.measurement_gain, self.delay_fraction)

    def is_stable(self) -> bool:
        """True if every controlled mode's closed loop has all poles inside the unit circle."""
        num, den = self.polynomials()
        ok = transfer.is_stable(
            num[:, self.controlled], den[:, self.controlled], self.delay_frames,
            self.measurement_gain[self.controlled], delay_fraction=self.delay_fraction,
        )
        return bool(np.all(ok))

    def stability_radius(self) -> float:
        """Largest closed-loop pole modulus over the controlled modes (< 1: stable; 1 - it: the margin)."""
        num, den = self.polynomials()
        c = self.controlled
        if not np.any(c):
            return 0.0
        poles = transfer.closed_loop_poles(num[:, c], den[:, c], self.delay_frames, self.measurement_gain[c],
                                           self.delay_fraction)
        return float(np.abs(poles).max()) if poles.size else 0.0

    def _check_input(self, a: np.ndarray, name: str) -> None:
        if a.shape != self._half:
            raise ControllerError(f"{name} has shape {a.shape}, expected the half plane {self._half}")


def _check_delay(delay_frames) -> int:
    if not isinstance(delay_frames, (int, np.integer)) or not 1 <= delay_frames <= 3:
        raise ControllerError(f"delay_frames must be 1, 2 or 3, got {delay_frames!r}")
    return int(delay_frames)


class LeakyIntegrator(Controller):
    """``c[n] = leak c[n-1] + g e[n]`` per mode, ``C(z) = g / (1 - leak z^-1)``.

    Parameters
    ----------
    n : int
        Grid size ``N``.
    gain : float
        Loop gain ``g`` (stable for ``g < 1`` with a two-frame delay, unit plant gain).
    leak : float
        Leak ``lambda`` in (0, 1].
    delay_frames : int
        Loop delay ``D`` (frames), used by the transfer views.
    controlled : (N, N//2+1) bool, optional
        Modes to act on (default: all but piston); others get zero gain.
    per_mode_gain : (N, N//2+1) float, optional
        Per-mode multiplier of ``gain`` (e.g. to undo a known measurement gain).
    measurement_gain : float or (N, N//2+1), optional
        Plant gain per mode for the transfer views (default 1).
    delay_fraction : float, optional
        Fractional part of the delay for the transfer views, in [0, 1).
    """

    kind = "integrator"

    def __init__(self, n, gain, leak, delay_frames, controlled=None, per_mode_gain=None, measurement_gain=None,
                 delay_fraction: float = 0.0):
        grid = FourierGrid(n)
        self.n = int(n)
        self._half = grid.half_shape
        if not (np.isfinite(gain) and gain >= 0):
            raise ControllerError(f"integrator gain must be finite and >= 0, got {gain!r}")
        if not (np.isfinite(leak) and 0 < leak <= 1):
            raise ControllerError(f"integrator leak must be in (0, 1], got {leak!r}")
        self.gain = float(gain)
        self.leak = float(leak)
        self.delay_frames = _check_delay(delay_frames)
        if not (np.isfinite(delay_fraction) and 0.0 <= delay_fraction < 1.0):
            raise ControllerError(f"delay_fraction must be in [0, 1), got {delay_fraction!r}")
        self.delay_fraction = float(delay_fraction)
        if controlled is None:
            controlled = ~grid.piston_mask
        controlled = np.asarray(controlled, dtype=bool)
        self._check_input(controlled, "controlled")
        self.controlled = controlled
        pmg = np.ones(self._half) if per_mode_gain is None else np.asarray(per_mode_gain, dtype=float)
        self._check_input(pmg, "per_mode_gain")
        if not np.all(np.isfinite(pmg)):
            raise ControllerError("per_mode_gain contains non-finite values")
        mg = np.ones(self._half) if measurement_gain is None else np.broadcast_to(np.asarray(measurement_gain, dtype=float), self._half).copy()
        self.measurement_gain = mg
        self._gains = np.where(controlled, self.gain * pmg, 0.0).astype(complex)
        self._c = np.zeros(self._half, dtype=complex)
        self._tmp = np.zeros(self._half, dtype=complex)
        self._kernel = _kernels.entry("integrator_step") if _kernels.enabled() else None

    def step(self, residual_modes: np.ndarray) -> np.ndarray:
        if residual_modes.shape != self._half:
            self._check_input(residual_modes, "residual_modes")
        c = self._c
        k = self._kernel
        if k is not None and residual_modes.dtype == np.complex128 and residual_modes.flags.c_contiguous:
            k(residual_modes, self._gains, c, self.leak)
            return c
        np.multiply(c, self.leak, out=c)
        np.multiply(self._gains, residual_modes, out=self._tmp)
        np.add(c, self._tmp, out=c)
        return c

    def reset(self) -> None:
        self._c[...] = 0.0

    def start_from(self, command_modes: np.ndarray) -> None:
        """Set the integrator state to ``command_modes`` (uncontrolled modes to 0)."""
        command_modes = np.asarray(command_modes)
        self._check_input(command_modes, "command_modes")
        self._c[...] = np.where(self.controlled, command_modes, 0.0)

    def state(self) -> dict[str, np.ndarray]:
        return {"command": self._c.copy()}

    def polynomials(self):
        return transfer.leaky_integrator_poly(self._gains.real, np.full(self._half, self.leak))


class PredictiveController(Controller):
    """The residual-driven per-mode Kalman predictor (PFC or DC-only LQG).

    Implements docs/METHOD.md §2 with ``m = D - 1`` and ``delta = 0``::

        e[t]   = r[t] - g sum_j K_j u_j[t]
        u_j[t] = sum_{i<m} alpha_j^i e[t-1-i]          (the telescoped u recursion)
        s_j[t] = alpha_j s_j[t-1] + K_j e[t]
        d[t]   = sum_j alpha_j^m s_j[t]

    Precomputed per mode: ``c_i = g sum_j K_j alpha_j^i`` (so the innovation
    costs ``m`` multiply-adds whatever ``L``) and ``b_j = alpha_j^m K_j``; the
    state kept is ``t_j = alpha_j^m s_j`` stacked as ``(L, N, N//2+1)`` and a
    ring buffer of the last ``m`` innovations.

    With a fractional delay ``delta > 0`` (``coefficients.delay_fraction``)
    the ``u`` recursion does not telescope and is run as written::

        u_j[t] = alpha_j u_j[t-1] + e[t-1] - beta_j [(1-delta) e[t-1-m] + delta e[t-2-m]]
        beta_j = (1-delta) alpha_j^m + delta alpha_j^(m+1)

    Parameters
    ----------
    coefficients : CoefficientSet
        A validated set (:meth:`CoefficientSet.validate`); any other raises :class:`CoefficientError`.
    """

    def __init__(self, coefficients: CoefficientSet):
        if not isinstance(coefficients, CoefficientSet):
            raise ControllerError(f"expected a CoefficientSet, got {type(coefficients).__name__}")
        require_validated(coefficients)
        cs = coefficients
        self.coefficients = cs
        self.kind = cs.kind
        self.n = int(cs.n)
        self.delay_frames = int(cs.delay_frames)
        self.version = int(cs.version)
        self._half = FourierGrid(self.n).half_shape
        self.controlled = np.asarray(cs.controlled, dtype=bool).copy()
        self.measurement_gain = np.asarray(cs.measurement_gain, dtype=float).copy()
        self.delay_fraction = float(cs.delay_fraction)
        m = self.delay_frames - 1
        self._m = m
        alphas = np.ascontiguousarray(cs.alphas, dtype=complex)
        gains = np.ascontiguousarray(cs.gains, dtype=complex)
        self._alphas = alphas
        beta = transfer.pfc_betas(alphas, self.delay_frames, self.delay_fraction)
        self._b = np.ascontiguousarray(beta * gains)
        # Fractional-delay path: explicit u_j states and an innovation history e[t-1 .. t-2-m].
        delta = self.delay_fraction
        self._frac = delta > 0
        if self._frac:
            self._gk = np.ascontiguousarray(self.measurement_gain * gains)
            self._beta_a = np.ascontiguousarray((1 - delta) * beta)
            self._beta_b = np.ascontiguousarray(delta * beta)
            self._u = np.zeros_like(alphas)
            self._fhist = [np.zeros(FourierGrid(self.n).half_shape, dtype=complex) for _ in range(m + 2)]
            self._fhead = 0  # index of e[t-1]
        self._c = [np.ascontiguousarray(self.measurement_gain * np.sum(gains * alphas**i, axis=0)) for i in range(m)]
        L = alphas.shape[0]
        self._t = np.zeros((L, *self._half), dtype=complex)
        self._tmp_l = np.zeros_like(self._t)
        self._b_rows = list(zip(self._b, self._tmp_l))
        self._e_hist = [np.zeros(self._half, dtype=complex) for _ in range(max(m, 1))]
        self._head = 0  # index of e[t-1] in the ring buffer
        self._tmp = np.zeros(self._half, dtype=complex)
        self._d = np.zeros(self._half, dtype=complex)
        # Compiled path (integer delay): the whole recursion per mode in one call, same arithmetic.
        self._kernel = None
        if not self._frac and _kernels.enabled():
            self._kernel = _kernels.entry("pfc_step")
            self._c_stack = np.ascontiguousarray(np.array(self._c, dtype=complex).reshape(m, *self._half))
            self._hist_stack = np.zeros((max(m, 1), *self._half), dtype=complex)
            # The ring buffer lives in the stack; the list holds views of it so both paths share state.
            self._e_hist = list(self._hist_stack)
            # The static layer's alpha is real (a leak): the fused loop kernel then scales instead of
            # multiplying complex numbers (same values; pfc_core._kernels._loop_front).
            self._a0_real = bool(np.all(alphas[0].imag == 0))
            self._a0r = np.ascontiguousarray(alphas[0].real)
            # The fused loop kernel specialised for this number of layers (compiled or loaded here,
            # off the loop's frame path; see pfc_core._kernels._loop_front); None beyond its range.
            self._k_front = _kernels.entry("loop_front", layers=L) if 1 <= L <= _kernels.MAX_LAYERS else None
            self._k_front_layers = (0,) * L

    def fused_plan(self) -> "FusedPredictor | None":
        """What the fused fast-loop frame may use of this controller (:mod:`pfc_core.fused`), or None.

        None on the numpy path, with a fractional delay, or for more layers
        than the fused kernel is compiled for.
        """
        if self._kernel is None or self._k_front is None:
            return None
        return FusedPredictor(
            kernel=self._k_front, filters=self._c_stack, history=self._hist_stack, alphas=self._alphas,
            static_alpha=self._a0r, static_alpha_is_real=self._a0_real, gains=self._b, layers=self._t,
            layer_count_token=self._k_front_layers, head=self._history_head, advance=self._advance_history,
        )

    def _history_head(self) -> int:
        return self._head

    def _advance_history(self) -> None:
        if self._m:
            self._head = (self._head - 1) % self._m

    def step(self, residual_modes: np.ndarray) -> np.ndarray:
        if residual_modes.shape != self._half:
            self._check_input(residual_modes, "residual_modes")
        if self._frac:
            return self._step_fractional(residual_modes)
        m = self._m
        k = self._kernel
        if k is not None and residual_modes.dtype == np.complex128 and residual_modes.flags.c_contiguous:
            k(residual_modes, self._c_stack, self._hist_stack, self._head, self._alphas, self._b, self._t, self._d)
            if m:
                self._head = (self._head - 1) % m
            return self._d
        hist = self._e_hist
        if m:
            # e[t] = r[t] - sum_i c_i e[t-1-i]; the slot of e[t-m] is then reused for e[t].
            e = hist[(self._head + m - 1) % m] if m > 1 else hist[0]
            tmp = self._tmp
            np.multiply(self._c[0], hist[self._head], out=tmp)
            for i in range(1, m):
                np.multiply(self._c[i], hist[(self._head + i) % m], out=self._d)
                np.add(tmp, self._d, out=tmp)
            np.subtract(residual_modes, tmp, out=e)
            self._head = (self._head - 1) % m
        else:
            e = residual_modes
        t = self._t
        np.multiply(t, self._alphas, out=t)
        for b_j, tmp_j in self._b_rows:  # per layer: a broadcast (L, ...) x (...) product allocates a buffer
            np.multiply(b_j, e, out=tmp_j)
        np.add(t, self._tmp_l, out=t)
        np.add.reduce(t, axis=0, out=self._d)
        return self._d

    def _step_fractional(self, residual_modes: np.ndarray) -> np.ndarray:
        hist = self._fhist
        nh = len(hist)  # m + 2
        h = self._fhead
        e_1 = hist[h]
        e_a = hist[(h + nh - 2) % nh]  # e[t-1-m]
        e_b = hist[(h + nh - 1) % nh]  # e[t-2-m], the oldest slot: reused for e[t]
        u = self._u
        tmp_l = self._tmp_l
        np.multiply(u, self._alphas, out=u)
        np.add(u, e_1, out=u)
        np.multiply(self._beta_a, e_a, out=tmp_l)
        np.subtract(u, tmp_l, out=u)
        np.multiply(self._beta_b, e_b, out=tmp_l)
        np.subtract(u, tmp_l, out=u)
        np.multiply(self._gk, u, out=tmp_l)
        np.add.reduce(tmp_l, axis=0, out=self._tmp)
        e = e_b
        np.subtract(residual_modes, self._tmp, out=e)
        self._fhead = (h - 1) % nh
        t = self._t
        np.multiply(t, self._alphas, out=t)
        np.multiply(self._b, e, out=tmp_l)
        np.add(t, tmp_l, out=t)
        np.add.reduce(t, axis=0, out=self._d)
        return self._d

    def reset(self) -> None:
        self._t[...] = 0.0
        for h in self._e_hist:
            h[...] = 0.0
        self._head = 0
        if self._frac:
            self._u[...] = 0.0
            for h in self._fhist:
                h[...] = 0.0
            self._fhead = 0

    def start_from(self, command_modes: np.ndarray) -> None:
        """Bumpless start: the static layer holds ``command_modes``, other state is cleared.

        The next output is then ``alpha_0 * command + (new correction)``,
        continuous with the previous controller's command (``alpha_0`` ~ 0.995).
        """
        command_modes = np.asarray(command_modes)
        self._check_input(command_modes, "command_modes")
        self.reset()
        self._t[0] = np.where(self.controlled, command_modes, 0.0)

    def state(self) -> dict[str, np.ndarray]:
        """Copies of the state: ``layer_prediction`` ``(L, ...)`` (``beta_j s_j``), the innovation
        history (newest first) and the current ``command``; with a fractional delay also ``u``."""
        if self._frac:
            nh = len(self._fhist)
            hist = np.stack([self._fhist[(self._fhead + i) % nh] for i in range(nh)])
            extra = {"u": self._u.copy()}
        else:
            m = self._m
            hist = np.stack([self._e_hist[(self._head + i) % m] for i in range(m)]) if m else np.zeros((0, *self._half), complex)
            extra = {}
        return {"layer_prediction": self._t.copy(), "innovation_history": hist.copy(), "command": self._t.sum(axis=0), **extra}

    def polynomials(self):
        return self.coefficients.polynomials()


class TipTiltLqg:
    """The tilt loop's Kalman predictor (static layer plus vibration oscillators), two axes.

    The recursion of :class:`PredictiveController` (integer delay, ``m = D - 1``) on the mean
    slopes ``(tx, ty)`` nm/subap, measurement gain 1::

        e[t]   = r[t] - sum_{i<m} c_i e[t-1-i],   c_i = sum_j K_j alpha_j^i
        t_j[t] = alpha_j t_j[t-1] + alpha_j^m K_j e[t],   d[t] = Re sum_j t_j[t]

    The oscillator layers come in conjugate pairs, so ``d`` is real (the imaginary part is
    rounding). A few dozen flops per frame.

    Parameters
    ----------
    coefficients : TipTiltCoefficients
        A validated set; any other raises :class:`CoefficientError`.
    """

    kind = "tip-tilt-lqg"

    def __init__(self, coefficients: TipTiltCoefficients):
        if not isinstance(coefficients, TipTiltCoefficients):
            raise ControllerError(f"expected TipTiltCoefficients, got {type(coefficients).__name__}")
        require_validated(coefficients)
        self.coefficients = coefficients
        self.delay_frames = int(coefficients.delay_frames)
        a = np.asarray(coefficients.alphas, dtype=complex)
        k = np.asarray(coefficients.gains, dtype=complex)
        m = self.delay_frames - 1
        self._m = m
        self._alphas = a
        self._b = transfer.pfc_betas(a, self.delay_frames) * k
        self._c = [np.sum(k * a**i, axis=0) for i in range(m)]
        self._t = np.zeros_like(a)
        self._hist = np.zeros((max(m, 1), 2), dtype=complex)  # e[t-1], e[t-2], ...
        self._out = np.zeros(2)

    def step(self, tx: float, ty: float) -> np.ndarray:
        """Command ``(tx, ty)`` nm/subap from this frame's removed mean slopes (a reused buffer)."""
        e = np.array([tx, ty], dtype=complex)
        for i in range(self._m):
            e -= self._c[i] * self._hist[i]
        if self._m:
            self._hist[1:] = self._hist[:-1]
            self._hist[0] = e
        self._t *= self._alphas
        self._t += self._b * e
        self._out[:] = self._t.sum(axis=0).real
        return self._out

    def reset(self) -> None:
        self._t[...] = 0.0
        self._hist[...] = 0.0
        self._out[:] = 0.0

    def start_from(self, command) -> None:
        """Bumpless start: the static layer holds ``command`` (2,), the rest is cleared."""
        self.reset()
        self._t[0] = np.asarray(command, dtype=float)

    def polynomials(self):
        """``(num, den)`` of ``C(z)`` per axis, shape ``(P, 2)``."""
        return self.coefficients.polynomials()

    def etf(self, freqs_cycles_per_frame) -> np.ndarray:
        """Model error transfer function ``1 / (1 + D C)`` per axis: ``(F, 2)``."""
        num, den = self.polynomials()
        return transfer.etf(num, den, self.delay_frames, freqs_cycles_per_frame, 1.0)
