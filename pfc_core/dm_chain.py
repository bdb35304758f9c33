"""Differentiator, woofer/tweeter split and per-DM leaky integrators (docs/METHOD.md §3).

Per frame the controller's position estimate ``d`` (N, N) nm is split into a
woofer share ``w = R d`` (R: :attr:`pfc_core.dm.WooferModel.reconstructor`) and a
tweeter share ``t = d - IF w`` (the part the woofer does not make, on the phase
grid). Each share ``x`` goes through its own leak-matched differentiator and a
gain-1 leaky integrator with that DM's leak ``lambda``::

    delta[n] = x[n] - lambda x[n-1]
    c[n]     = clip(lambda c[n-1] + delta[n], -stroke, +stroke)

Without clipping ``c[n] = x[n]`` exactly, so the controller's designed error
transfer function is preserved for both mirrors whatever their leaks. It is
computed as ``c[n] = x[n] + lambda (c[n-1] - x[n-1])``, algebraically the same,
which makes the equality bit-exact (the bracket is exactly zero while nothing
clips) instead of exact up to rounding.

Clipping and anti-windup: the clip is applied to the integrator state itself,
so a command never exceeds the stroke and the state cannot wind up. The
differentiator's memory is the previous *share* (bounded by the controller
output), never the clipped command, so it cannot run away either; after a clip
episode the mismatch ``c - x`` decays as ``lambda^n`` (and the closed loop
removes it faster through the controller, which sees it in the residual).

``plain_difference=True`` uses ``delta[n] = x[n] - x[n-1]``; then
``c = (1 - z^-1) / (1 - lambda z^-1) x``, which bleeds the DC and low temporal
frequencies when ``lambda < 1`` (docs/METHOD.md P9). It exists to show that
effect in tests; do not use it in a loop.

Tip/tilt: a periodic tweeter (and a periodic FTR on a pupil that fills the
grid) cannot make or see a global tilt, so a tilt command goes to the woofer
only: :meth:`DmChain.step` takes optional plane slopes ``(tx, ty)`` nm/subap and
adds the woofer fit of the plane ``tx (x - (N-1)/2) + ty (y - (N-1)/2)`` (the
FTR's ``tip_tilt_plane`` convention) to the woofer share, outside the split.
"""

from __future__ import annotations

import numpy as np

from pfc_core import _kernels
from pfc_core.dm import WooferModel
from pfc_core.fused import FusedChain

__all__ = ["DmChainError", "DmChain"]


class DmChainError(ValueError):
    """Invalid DM-chain parameters or input."""


def _check_leak(name: str, value) -> float:
    v = float(value)
    if not (np.isfinite(v) and 0.0 < v <= 1.0):
        raise DmChainError(f"{name} must be in (0, 1], got {value!r}")
    return v


def _check_stroke(name: str, value) -> float:
    v = float(value)
    if not (v > 0.0):  # also rejects NaN; +inf means "no stroke limit"
        raise DmChainError(f"{name} must be > 0 nm, got {value!r}")
    return v


class _Integrator:
    """One DM's differentiator memory + gain-1 leaky integrator with clipping (preallocated).

    While nothing has clipped since the last reset, ``c[n-1] == x[n-1]`` holds
    exactly, so ``c[n] = x[n] + lambda (c[n-1] - x[n-1])`` is a copy of the
    share: that case (``exact``) skips the arithmetic; the first clip switches
    to the general recursion until :meth:`reset`.
    """

    def __init__(self, shape: tuple[int, ...], leak: float, stroke_nm: float, plain: bool) -> None:
        self.leak = leak
        self.stroke = stroke_nm
        self.plain = plain
        self.command = np.zeros(shape)  # c[n], nm
        self.prev_share = np.zeros(shape)  # x[n-1], nm (differentiator memory)
        self.clip_total_per_actuator = np.zeros(shape, dtype=np.int64)
        self._tmp = np.zeros(shape)
        self.last_clipped = 0
        self.total_clipped = 0
        self.exact = not plain  # c == previous share (no clip since reset)
        self._kernel = _kernels.entry("integrate") if _kernels.enabled() else None
        if self._kernel is not None:  # flat views for the compiled step (same memory)
            self._c_flat = self.command.reshape(-1)
            self._prev_flat = self.prev_share.reshape(-1)
            self._clips_flat = self.clip_total_per_actuator.reshape(-1)

    def reset(self) -> None:
        self.command.fill(0.0)
        self.prev_share.fill(0.0)
        self.last_clipped = 0
        self.exact = not self.plain

    @property
    def exact(self) -> bool:
        """c == previous share (no clip since reset)."""
        return self._exact

    @exact.setter
    def exact(self, value: bool) -> None:
        self._exact = bool(value)
        #: The compiled kernel's mode: 0 exact copy, 1 plain differencing, 2 leak-matched
        #: (an attribute, not a property: it is read every frame).
        self.mode = 0 if self._exact else (1 if self.plain else 2)

    def clipped(self, k: int) -> None:
        """Book ``k`` actuators clipped by a compiled step this frame."""
        if k:
            self.exact = False
            self.total_clipped += k
        self.last_clipped = k

    def step_flat(self, share_flat: np.ndarray) -> np.ndarray:
        """Compiled :meth:`step` on a flat C-contiguous float64 share (same memory layout as the command)."""
        self.clipped(self._kernel(self._c_flat, share_flat, self._prev_flat, self.leak, self.stroke, self.mode,
                                  self._clips_flat))
        return self.command

    def step(self, share: np.ndarray) -> np.ndarray:
        c = self.command
        if self.exact:
            np.copyto(c, share)
        elif self.plain:
            # c = lambda c + (x - x_prev)
            c *= self.leak
            c += share
            c -= self.prev_share
            np.copyto(self.prev_share, share)
        else:
            # c = x + lambda (c - x_prev)  ==  lambda c + (x - lambda x_prev)
            c -= self.prev_share
            c *= self.leak
            c += share
            np.copyto(self.prev_share, share)
        s = self.stroke
        if c.max() > s or c.min() < -s:
            if self.exact:
                np.copyto(self.prev_share, share)
                self.exact = False
            over = np.abs(c, out=self._tmp) > s
            k = int(np.count_nonzero(over))
            self.clip_total_per_actuator += over
            np.clip(c, -s, s, out=c)
            self.last_clipped = k
            self.total_clipped += k
        else:
            self.last_clipped = 0
        return c


class DmChain:
    """Woofer/tweeter split of a position command and one integrator per DM.

    Parameters
    ----------
    woofer : WooferModel
        Woofer geometry and reconstructor; its grid size sets ``N``.
    woofer_leak, tweeter_leak : float
        Integrator leaks ``lambda`` in (0, 1] (paper: up to 0.99 / 0.995).
    woofer_stroke_nm, tweeter_stroke_nm : float
        Per-actuator command limits, +/- nm (``inf`` for none).
    plain_difference : bool
        Use ``x[n] - x[n-1]`` instead of the leak-matched differentiator
        (for demonstrating docs/METHOD.md P9 only).

    Attributes
    ----------
    woofer_command : (n_act,) float
        Last woofer command, nm (buffer reused every frame).
    tweeter_command : (N, N) float
        Last tweeter command, nm (buffer reused every frame).
    woofer_share, tweeter_share : arrays
        Last shares before integration (buffers reused).
    clip_counts : dict[str, int]
        ``woofer`` / ``tweeter``: actuators clipped in the last frame;
        ``woofer_total`` / ``tweeter_total``: actuator-frames clipped since
        construction (not cleared by :meth:`reset`).

    Notes
    -----
    :meth:`step` allocates nothing large: every intermediate lives in a buffer
    made here. The returned arrays are those buffers; copy them to keep them.
    """

    def __init__(
        self,
        woofer: WooferModel,
        woofer_leak: float,
        tweeter_leak: float,
        woofer_stroke_nm: float,
        tweeter_stroke_nm: float,
        *,
        plain_difference: bool = False,
    ) -> None:
        if not isinstance(woofer, WooferModel):
            raise DmChainError(f"woofer must be a WooferModel, got {type(woofer).__name__}")
        self.woofer = woofer
        self.n = woofer.n
        self.plain_difference = bool(plain_difference)
        n = self.n
        self._woofer = _Integrator(
            (woofer.n_actuators,),
            _check_leak("woofer_leak", woofer_leak),
            _check_stroke("woofer_stroke_nm", woofer_stroke_nm),
            self.plain_difference,
        )
        self._tweeter = _Integrator(
            (n, n),
            _check_leak("tweeter_leak", tweeter_leak),
            _check_stroke("tweeter_stroke_nm", tweeter_stroke_nm),
            self.plain_difference,
        )
        self._rec = np.ascontiguousarray(woofer.reconstructor)
        # [woofer share, tilt command]: the share is a view, so the compiled step's surface
        # product act @ [IF + P; P_tilt] needs no copy
        self._act = np.zeros(woofer.n_actuators + 2)
        self.woofer_share = self._act[: woofer.n_actuators]
        self.tweeter_share = np.zeros((n, n))
        self._woofer_surface = np.zeros((n, n))
        c = np.arange(n) - (n - 1) / 2.0
        planes = (np.broadcast_to(c[None, :], (n, n)), np.broadcast_to(c[:, None], (n, n)))
        #: (2, n_act): woofer commands (nm) that fit a unit x / y plane (1 nm/subap) over the pupil.
        self.tilt_commands = np.stack([woofer.fit(np.ascontiguousarray(p)) for p in planes])
        self._tilt_t = np.ascontiguousarray(self.tilt_commands.T)  # (n_act, 2)
        self._tilt_tmp = np.zeros(woofer.n_actuators)
        self._tw_matrix = None  # (n_act + 2, N*N) when the WFS compensation is installed
        # Compiled path (pfc_core._kernels): split + tilt + both integrators in one call.
        self._k_split = _kernels.entry("chain_split") if _kernels.enabled() else None
        self._k_back = _kernels.entry("chain_back") if self._k_split is not None else None
        if self._k_split is not None:
            na = woofer.n_actuators
            # Without compensation the tweeter subtracts the woofer model IF w (tilt rows zero).
            self._k_tw_plain = np.zeros((na + 2, n * n))
            self._k_tw_plain[:na] = woofer.influence_on_grid.reshape(na, n * n)
            self._set_k_tw(self._k_tw_plain)
            self._k_tt = self._act[na:]  # the tilt command, a view (see _act)
            self._t_share_flat = self.tweeter_share.reshape(-1)
            self._surface_flat = self._woofer_surface.reshape(-1)
            self._act_scratch = np.zeros(na + 2)  # act_out of a step outside a loop
            self._clipped = np.zeros(2, dtype=np.int64)
            self._set_k_back_args()

    # ---------------------------------------------------------------- properties
    @property
    def woofer_leak(self) -> float:
        return self._woofer.leak

    @property
    def tweeter_leak(self) -> float:
        return self._tweeter.leak

    @property
    def woofer_command(self) -> np.ndarray:
        return self._woofer.command

    @property
    def tweeter_command(self) -> np.ndarray:
        return self._tweeter.command

    @property
    def woofer_clips_per_actuator(self) -> np.ndarray:
        """(n_act,) int: frames each woofer actuator was clipped (since construction)."""
        return self._woofer.clip_total_per_actuator

    @property
    def tweeter_clips_per_actuator(self) -> np.ndarray:
        """(N, N) int: frames each tweeter actuator was clipped (since construction)."""
        return self._tweeter.clip_total_per_actuator

    @property
    def clip_counts(self) -> dict[str, int]:
        return {
            "woofer": self._woofer.last_clipped,
            "tweeter": self._tweeter.last_clipped,
            "woofer_total": self._woofer.total_clipped,
            "tweeter_total": self._tweeter.total_clipped,
        }

    # ------------------------------------------------------------- compensation
    def set_tilt_commands(self, commands: np.ndarray) -> None:
        """Replace the woofer commands (2, n_act) nm made per unit x / y tilt command (nm/subap).

        The default is the woofer's fit of the unit planes over the pupil; a
        loop may rescale them so that the wavefront sensor measures exactly the
        commanded mean slopes (:class:`pfc_core.loop.FastLoop` does).
        """
        c = np.asarray(commands, dtype=float)
        if c.shape != (2, self.woofer.n_actuators) or not np.all(np.isfinite(c)):
            raise DmChainError(f"tilt commands must be finite with shape (2, {self.woofer.n_actuators}), got {c.shape}")
        self.tilt_commands = c.copy()
        self._tilt_t = np.ascontiguousarray(self.tilt_commands.T)
        self._set_k_back_args()

    def _set_k_back_args(self) -> None:
        """The chain_back arguments that stay the same from frame to frame (one tuple, no lookups per frame)."""
        if self._k_split is None:
            return
        wi, ti = self._woofer, self._tweeter
        self._k_back_args = (self._surface_flat, self.woofer_share, self._tilt_t, self._k_tt, self._t_share_flat,
                             wi._c_flat, wi._prev_flat, wi.leak, wi.stroke, wi._clips_flat,
                             ti._c_flat, ti._prev_flat, ti.leak, ti.stroke, ti._clips_flat, self._clipped)

    def set_wfs_compensation(self, patterns: np.ndarray | None) -> None:
        """Tweeter patterns that make the woofer look, to the WFS, like its periodic grid model.

        The split assumes the woofer makes ``IF w`` on the periodic phase grid.
        A real woofer is not periodic (its surface at corner N is not the one
        at corner 0), so on a pupil that fills the grid the wavefront sensor
        sees each actuator differently from ``IF_a``; left alone, that changes
        the loop's plant in the high spatial frequencies along the axes
        (docs/METHOD.md P11). With patterns ``P`` (n_act + 2, N, N) — one per
        woofer actuator, then per unit x / y tilt command — the tweeter share
        becomes ``d - IF w_d - P [w_d; t]``, which cancels that difference in
        every mode the patterns cover. :class:`pfc_core.loop.FastLoop` computes
        them from its reconstructor. ``None`` removes the compensation.
        """
        if patterns is None:
            self._tw_matrix = None
            if self._k_split is not None:
                self._set_k_tw(self._k_tw_plain)
            return
        p = np.asarray(patterns, dtype=float)
        n, na = self.n, self.woofer.n_actuators
        if p.shape != (na + 2, n, n) or not np.all(np.isfinite(p)):
            raise DmChainError(f"compensation patterns must be finite with shape {(na + 2, n, n)}, got {p.shape}")
        m = p.reshape(na + 2, n * n).copy()
        m[:na] += self.woofer.influence_on_grid.reshape(na, n * n)
        self._tw_matrix = np.ascontiguousarray(m)  # (n_act + 2, N*N): act @ matrix is the fast layout
        if self._k_split is not None:
            self._set_k_tw(self._tw_matrix)

    def _set_k_tw(self, m: np.ndarray) -> None:
        self._k_tw = m  # (n_act + 2, N*N) surface per [woofer command, tilt command]
        self._k_tw_w = m[: self.woofer.n_actuators]  # without the tilt rows (a view)

    # -------------------------------------------------------------------- frame
    def split(self, position: np.ndarray, tip_tilt=None) -> tuple[np.ndarray, np.ndarray]:
        """Woofer share ``w_d = R d`` (n_act,) and tweeter share (N, N), in the buffers.

        The tweeter share is ``d - IF w_d`` (minus the compensation patterns,
        see :meth:`set_wfs_compensation`). The woofer's tilt share is not
        included (see :meth:`step`).
        """
        d = position
        if d.shape != (self.n, self.n):
            raise DmChainError(f"position must have shape {(self.n, self.n)}, got {d.shape}")
        if d.dtype != np.float64 or not d.flags.c_contiguous:
            d = np.ascontiguousarray(d, dtype=np.float64)
        self.woofer.fit_fast(d, out=self.woofer_share)
        if self._tw_matrix is None:
            self.woofer.surface_on_grid(self.woofer_share, out=self._woofer_surface)
        else:
            act = self._act
            act[:-2] = self.woofer_share
            if tip_tilt is None:
                act[-2:] = 0.0
            else:
                act[-2:] = tip_tilt
            np.dot(act, self._tw_matrix, out=self._woofer_surface.reshape(-1))
        np.subtract(d, self._woofer_surface, out=self.tweeter_share)
        return self.woofer_share, self.tweeter_share

    def step(self, position: np.ndarray, tip_tilt=None) -> tuple[np.ndarray, np.ndarray]:
        """One frame: split ``position`` (N, N) nm and integrate each share.

        Parameters
        ----------
        position : (N, N) float
            The controller's position command, nm.
        tip_tilt : (2,) float, optional
            Plane slopes ``(tx, ty)`` in nm/subap for the woofer only (see the module notes).

        Returns
        -------
        woofer_command : (n_act,) nm
        tweeter_command : (N, N) nm
            The chain's buffers (overwritten next frame).
        """
        if self._k_split is not None:
            d = position
            if d.shape == (self.n, self.n) and d.dtype == np.float64 and d.flags.c_contiguous:
                return self._step_compiled(d, tip_tilt)
        w, t = self.split(position, tip_tilt)
        if tip_tilt is not None:
            np.matmul(self._tilt_t, np.asarray(tip_tilt, dtype=float), out=self._tilt_tmp)
            w += self._tilt_tmp
        return self._woofer.step(w), self._tweeter.step(t)

    def _step_compiled(self, d: np.ndarray, tip_tilt, act_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Compiled :meth:`step` on a validated C-contiguous float64 (N, N) ``d``.

        ``act_out`` (n_act + 2,) float64, optional: receives the woofer command
        (and the tilt command when ``tip_tilt`` is given; else its last two
        entries are left alone), the fast loop's actuator ring slot.
        """
        tt = self._k_tt
        if tip_tilt is None:
            use_tt = False
            tt[0] = 0.0
            tt[1] = 0.0
        else:
            use_tt = True
            tt[0] = tip_tilt[0]
            tt[1] = tip_tilt[1]
        return self._step_fused(d, d.reshape(-1), use_tt, self._act_scratch if act_out is None else act_out)

    def fused_plan(self) -> "FusedChain | None":
        """What the fused fast-loop frame may use of this chain (:mod:`pfc_core.fused`), or None."""
        if self._k_back is None:
            return None
        return FusedChain(step=self._step_fused, tilt_command=self._k_tt)

    def _step_fused(self, d: np.ndarray, d_flat: np.ndarray, use_tt: bool, act_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_step_compiled` with the tilt command already in ``_k_tt`` (read only if ``use_tt``).

        For the fast loop's fused frame: ``d`` its position buffer and
        ``d_flat`` a flat view of it, ``act_out`` its actuator ring slot.
        """
        w = self.woofer_share
        self.woofer.fit_fast(d, out=w)  # BLAS (or the Kronecker factors): reductions stay in BLAS
        if use_tt:
            np.dot(self._act, self._k_tw, out=self._surface_flat)  # [w, tt] @ [IF + P; P_tilt]
        else:  # no tilt command (tip/tilt mirror): skip the tilt rows, 1/9 of the bytes read
            np.dot(w, self._k_tw_w, out=self._surface_flat)
        wi, ti = self._woofer, self._tweeter
        if self._k_back(d_flat, act_out, use_tt, wi.mode, ti.mode, *self._k_back_args):
            k = self._clipped
            wi.clipped(int(k[0]))
            ti.clipped(int(k[1]))
        else:
            wi.last_clipped = 0
            ti.last_clipped = 0
        return wi.command, ti.command

    def reset(self) -> None:
        """Flatten both mirrors and clear the differentiators' memory (clip totals are kept)."""
        self._woofer.reset()
        self._tweeter.reset()
        self.woofer_share.fill(0.0)
        self.tweeter_share.fill(0.0)
