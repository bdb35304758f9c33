"""The fast loop: slopes -> FTR -> controller -> position -> DM chain -> commands.

One :meth:`FastLoop.step` per frame (timing of docs/ARCHITECTURE.md): the
slopes of frame ``n`` give the residual modes ``r[n]`` (FTR), the controller
gives the position command ``d[n]`` (half plane), its inverse FFT is the
position map (N, N) nm, and the DM chain turns it into woofer and tweeter
commands that the bench applies from frame ``n + D``.

Pseudo-open loop (POL): ``pol[n] = r[n] + g d[n - D]`` with ``g`` the
measurement gain per mode, from a ring buffer of the last ``D`` commands. It is
the phase the wind identification should see. While the DMs clip, the applied
surface differs from ``d`` and the POL is approximate (the clip counters tell).

Open loop: :meth:`FastLoop.open_loop` flattens the DMs (the chain is reset so
the commands are zero) and stops stepping the controller. The commands already
in flight still reach the mirrors during the next ``D`` frames, so the POL
keeps adding them back and equals the residual from the ``D``-th open frame on.
:meth:`FastLoop.close_loop` resets the controller and closes the loop from flat
mirrors.

Calibration: :meth:`FastLoop.start_calibration` hands the mirrors to a poke session
(:mod:`pfc_core.calibration`, ``pfc calibrate``): the loop opens and each frame's outputs carry
the session's commands after it has seen the frame's slopes; when the session ends the loop's
state comes back. The POL *slopes* may use a measured interaction model (``mirror_model``).

Tip/tilt: when the reconstructor manages tip/tilt (``reconstructor.tip_tilt``)
its modes exclude the global tilt, which a periodic FTR and tweeter cannot
represent on a pupil that fills the grid. The loop then closes a separate
leaky integrator on the removed mean slopes (``tip_tilt_gain``,
``tip_tilt_leak``), whatever the main controller, and sends the plane to a
tip/tilt mirror (``tip_tilt_mirror=True``: :attr:`LoopOutput.tip_tilt_command`, which also
takes back the mean slopes the woofer makes, so the tilt loop sees only its own plane)
or else to the woofer (:meth:`pfc_core.dm_chain.DmChain.step`), with tilt commands scaled at
construction so the WFS measures the commanded mean slopes. It runs while the loop is
closed and is flattened with the DMs. The woofer's tilt surface is not a pure
plane (pinned edges); what the FTR sees of it per unit command is precomputed
(Fried slopes of the woofer surface on the corners, through the loop's own FTR)
and added to the POL with the delayed tilt commands, so the POL stays the
measured open-loop phase. A coefficient set that carries a tilt predictor
(``CoefficientSet.tip_tilt``: vibration lines on tip/tilt, docs/VIBRATIONS.md)
replaces the tilt integrator while it is in force; such a loop steps it around the
controller (the fused PFC kernel has the integrator built in).

Paths (compiled kernels, closed loop, C-contiguous float64 slopes): a PFC controller
runs the fused frame (:meth:`FastLoop._step_fused`, its recursion inside the front
kernel); any other controller, or PFC with a tilt LQG, runs the same FTR, POL and DM
chain kernels around its own ``step`` (:meth:`FastLoop._step_front`); everything else
(numpy path, open loop, other inputs) the general path.

Buffers: every array in a :class:`LoopOutput` is a buffer owned by the loop
(or its reconstructor, chain or controller), valid until the next step; the
:class:`LoopOutput` object itself is reused. Copy what you keep. ``step``
allocates nothing of grid size apart from what the FTR allocates. No I/O.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np

from pfc_core import _kernels
from pfc_core.controllers import TipTiltLqg
from pfc_core.dm_chain import DmChain
from pfc_core.fourier import FourierGrid, irfft2_into
from pfc_core.ftr import FourierReconstructor

__all__ = ["LoopError", "LoopOutput", "FastLoop", "TIMING_STAGES", "TT_NONE", "TT_WOOFER", "TT_MIRROR"]

#: Names of the entries of :attr:`LoopOutput.timings_ns`.
TIMING_STAGES = ("ftr", "controller", "position", "dm_chain", "total")

_F64 = np.dtype(np.float64)

#: Where the tip/tilt loop's command goes (``FastLoop._tt_mode``; the fused kernels take the same codes):
#: not managed, to the woofer, to a tip/tilt mirror.
TT_NONE, TT_WOOFER, TT_MIRROR = _kernels.TT_NONE, _kernels.TT_WOOFER, _kernels.TT_MIRROR

# Below this measurement gain a mode is not compensated for the woofer (1/g amplification).
_MIN_COMPENSATED_GAIN = 0.2


class LoopError(ValueError):
    """Invalid fast-loop construction or use."""


class LoopOutput:
    """What one frame produced (a reused object; its arrays are the loop's buffers).

    Attributes
    ----------
    frame : int
        Index of the frame these outputs belong to (0 for the first step).
    loop_closed : bool
        Whether the controller ran this frame.
    woofer_command : (n_act,) float
        Woofer command, nm.
    tweeter_command : (N, N) float
        Tweeter command, nm.
    residual_modes : (N, N//2+1) complex
        ``r[n]``, FTR modes of the measured residual (unnormalised FFT, nm).
    pol_modes : (N, N//2+1) complex
        ``r[n] + g d[n-D]``.
    command_modes : (N, N//2+1) complex
        ``d[n]``, the controller's position command (zeros in open loop).
    position : (N, N) float
        ``irfft2(d[n])``, nm: what the two mirrors together make when nothing clips.
    tip_tilt_residual : (2,) float
        Removed mean slopes ``(tx, ty)`` nm/subap (zeros without tip/tilt management).
    tip_tilt_command : (2,) float
        Command for a tip/tilt mirror: plane slopes ``(tx, ty)`` nm/subap, the
        tilt integrator minus the mean slopes of this frame's woofer command.
        Zeros when the tilt goes to the woofer, so it is always safe to forward.
    tip_tilt_state : (2,) float
        The tip/tilt integrator, nm/subap (wherever it is sent).
    timings_ns : (5,) int64
        Durations of the stages :data:`TIMING_STAGES` in ns.
    """

    __slots__ = (
        "frame",
        "loop_closed",
        "woofer_command",
        "tweeter_command",
        "residual_modes",
        "pol_modes",
        "command_modes",
        "position",
        "tip_tilt_residual",
        "tip_tilt_command",
        "tip_tilt_state",
        "timings_ns",
    )

    @property
    def timings(self) -> dict[str, float]:
        """Stage durations in microseconds (a new dict: for telemetry, not for the hot path)."""
        return {k: float(v) * 1e-3 for k, v in zip(TIMING_STAGES, self.timings_ns)}


class FastLoop:
    """The per-frame pipeline shared by the offline runner and the fast-loop service.

    Parameters
    ----------
    reconstructor : pfc_core.ftr.FourierReconstructor
        Gives ``reconstruct_modes(sx, sy)``.
    controller : pfc_core.controllers.Controller
        ``step(residual_modes) -> command_modes`` on the half plane.
    dm_chain : DmChain
        Woofer/tweeter split and integrators (same grid size).
    delay_frames : int
        ``D`` (1..3): a command computed at frame ``n`` acts from frame ``n + D``.
    measurement_gain : float or (N, N//2+1) array, optional
        ``g`` per mode in the POL (default 1).
    tip_tilt_gain, tip_tilt_leak : float
        Leaky integrator on the managed tip/tilt (used only when
        ``reconstructor.tip_tilt`` is true).
    compensate_woofer : bool
        Install on ``dm_chain`` the tweeter patterns that make the real,
        non-periodic woofer look to this FTR like its periodic model (see
        :meth:`pfc_core.dm_chain.DmChain.set_wfs_compensation`), in every
        mode where the measurement gain is >= 0.2. The plant is then ``g d``
        as the controllers' designs assume (docs/METHOD.md P11).

    tip_tilt_mirror : bool
        Send the tip/tilt loop's command to a separate tip/tilt mirror
        (:attr:`LoopOutput.tip_tilt_command`, a plane of those slopes) instead
        of the woofer.
    mirror_model : pfc_core.lmmse.MirrorSlopeModel, optional
        The interaction model of the POL slopes (:attr:`pol_slopes`), e.g. a measured one
        (:meth:`pfc_core.calibration.InteractionModel.mirror_slope_model`, ``pfc calibrate``);
        default: built from the loop's own mirror models. It must have the loop's grid and
        woofer actuators. The POL modes and the woofer compensation keep the built-in model.

    Attributes
    ----------
    compensated_modes : (N, N//2+1) bool
        Modes where the woofer compensation applies.
    n : int
    frame : int
        Frames stepped so far.
    loop_closed : bool
    counters : dict[str, int]
        ``frames``, ``closed_frames``, ``open_frames``, ``controller_swaps``,
        ``woofer_clips`` / ``tweeter_clips`` (actuator-frames).
    """

    def __init__(
        self,
        reconstructor,
        controller,
        dm_chain: DmChain,
        delay_frames: int,
        measurement_gain=None,
        *,
        tip_tilt_gain: float = 0.25,
        tip_tilt_leak: float = 0.99,
        compensate_woofer: bool = True,
        tip_tilt_mirror: bool = False,
        mirror_model=None,
    ) -> None:
        n = int(getattr(reconstructor, "n", -1))
        try:
            grid = FourierGrid(n)
        except ValueError:
            raise LoopError(f"reconstructor has no valid grid size (n={n!r})") from None
        if not isinstance(dm_chain, DmChain):
            raise LoopError(f"dm_chain must be a DmChain, got {type(dm_chain).__name__}")
        if dm_chain.n != n:
            raise LoopError(f"dm_chain grid {dm_chain.n} does not match the reconstructor grid {n}")
        if not isinstance(delay_frames, (int, np.integer)) or not 1 <= delay_frames <= 3:
            raise LoopError(f"delay_frames must be 1, 2 or 3, got {delay_frames!r}")
        self.grid = grid
        self.n = n
        self.reconstructor = reconstructor
        self.dm_chain = dm_chain
        self.delay_frames = int(delay_frames)
        half = grid.half_shape
        if measurement_gain is None:
            self._gain = None
        else:
            g = np.asarray(measurement_gain, dtype=float)
            try:
                g = np.ascontiguousarray(np.broadcast_to(g, half))
            except ValueError:
                raise LoopError(f"measurement_gain must be a scalar or {half}, got shape {g.shape}") from None
            if not np.all(np.isfinite(g)):
                raise LoopError("measurement_gain contains non-finite values")
            self._gain = None if np.all(g == 1.0) else g
        # complex copy for the per-frame POL product: a float x complex ufunc would cast through a buffer
        self._gain_c = None if self._gain is None else self._gain.astype(complex)
        self._check_controller(controller)
        self.controller = controller
        self.tip_tilt = bool(getattr(reconstructor, "tip_tilt", False))
        if not (np.isfinite(tip_tilt_gain) and tip_tilt_gain >= 0):
            raise LoopError(f"tip_tilt_gain must be finite and >= 0, got {tip_tilt_gain!r}")
        if not (np.isfinite(tip_tilt_leak) and 0 < tip_tilt_leak <= 1):
            raise LoopError(f"tip_tilt_leak must be in (0, 1], got {tip_tilt_leak!r}")
        self.tip_tilt_gain = float(tip_tilt_gain)
        self.tip_tilt_leak = float(tip_tilt_leak)
        # [residual, integrator, mirror command], (x, y) each: one buffer for the fused frame's kernel
        self._tt_buf = np.zeros(6)
        self._tt_res = self._tt_buf[0:2]
        self._tt_cmd = self._tt_buf[2:4]  # the tip/tilt integrator
        self.tip_tilt_mirror = bool(tip_tilt_mirror) and self.tip_tilt
        self._tt_mirror_cmd = self._tt_buf[4:6]  # what a tip/tilt mirror gets (zeros in woofer mode)
        self._tt_mode = TT_NONE if not self.tip_tilt else (TT_MIRROR if self.tip_tilt_mirror else TT_WOOFER)
        self.tip_tilt_controller = self._tip_tilt_lqg_of(controller)

        self._ring = np.zeros((self.delay_frames, *half), dtype=complex)  # d[n-D] .. d[n-1]
        self._head = 0  # slot of d[n-D], overwritten by d[n]
        self._pol = np.zeros(half, dtype=complex)
        self._pol_tmp = np.zeros(half, dtype=complex)
        self._zero_modes = np.zeros(half, dtype=complex)
        self._position = np.zeros((n, n))
        self._inverse = irfft2_into  # half plane -> (N, N) map into the loop's buffer
        self._t = np.zeros(len(TIMING_STAGES), dtype=np.int64)
        # Actuator ring: woofer command (n_act) then tilt command (2) of the last D frames.
        self._act_ring = np.zeros((self.delay_frames, dm_chain.woofer.n_actuators + 2))
        self._residual = np.zeros(half, dtype=complex)
        try:  # reconstructors that can write into our buffer save an allocation per frame
            zero = np.zeros((n, n))
            reconstructor.reconstruct_modes(zero, zero, out=self._residual)
            self._ftr_out = True
        except TypeError:
            self._ftr_out = False
        if self.tip_tilt and not self.tip_tilt_mirror:
            self._calibrate_tilt(reconstructor, dm_chain)
        # With a tip/tilt mirror the woofer (pinned, not periodic) still makes mean slopes, which the
        # tilt loop would see as disturbance of its own making (it raises the tilt residual,
        # docs/BENCHMARKS.md). The mirror takes them back: it is sent the tilt loop's
        # command minus the woofer's mean slopes, so the WFS sees the tilt loop's plane alone.
        self._tt_from_woofer = (
            np.stack(self._woofer_mean_slopes(reconstructor, dm_chain)) if self.tip_tilt_mirror else None
        )  # (2, n_act) nm/subap per nm of woofer command
        self._tt_woofer_mean = np.zeros(2)
        self._setup_woofer_terms(reconstructor, dm_chain, compensate_woofer)
        # POL slopes (measured slopes + the interaction model's slopes of the commands in force) for a
        # controller that predicts in the slope domain (``wants_pol_slopes``) or when asked for
        # (``record_pol_slopes``); not in the fused PFC frame. A ring of the mirrors' slopes per command frame.
        from pfc_core.lmmse import MirrorSlopeModel  # noqa: PLC0415 - the model lives with its one user

        if mirror_model is None:
            mirror_model = self.default_mirror_model(reconstructor, dm_chain)
        elif not isinstance(mirror_model, MirrorSlopeModel):
            raise LoopError(f"mirror_model must be a MirrorSlopeModel, got {type(mirror_model).__name__}")
        elif mirror_model.n != n or mirror_model.n_act != dm_chain.woofer.n_actuators:
            raise LoopError(f"mirror_model is for N = {mirror_model.n} with {mirror_model.n_act} woofer actuators; "
                            f"the loop has N = {n} and {dm_chain.woofer.n_actuators}")
        self._mirror_model = mirror_model
        self._poke = None  # a running poke session (start_calibration)
        self._poke_restore_closed = False
        self._mslopes = np.zeros((self.delay_frames, 2, n, n))
        self._pol_slopes = np.zeros((2, n, n))
        self._mslopes_valid = 0  # consecutive frames whose mirror slopes are in the ring
        self.record_pol_slopes = False
        # Compiled POL (pfc_core._kernels): r + g d[n-D] and the woofer terms in one call.
        self._k_pol = _kernels.entry("loop_pol") if _kernels.enabled() else None
        if self._k_pol is not None:
            self._k_gain = self._gain_c if self._gain_c is not None else np.ones(half, dtype=complex)
            self._k_pol_index = np.ascontiguousarray(self._pol_index, dtype=np.int64)
            self._k_pol_matrix = self._pol_matrix.astype(complex, copy=False)
            if self._k_pol_matrix.shape[0] == 0:
                self._k_pol_matrix = np.zeros((0, self._act_ring.shape[1]), dtype=complex)
        # Fused frame (closed loop, PFC with an integer delay, our FTR and a compiled chain):
        # load + FFT, one kernel to the command, inverse FFT, BLAS products, one kernel to the commands.
        # Each part exports what it lends to it as a plan (pfc_core.fused); the controller's comes
        # with the controller (_update_fused).
        self._ftr_plan = self._chain_plan = self._ctrl_plan = None
        if self._k_pol is not None and self._ftr_out and isinstance(reconstructor, FourierReconstructor):
            self._ftr_plan = reconstructor.fused_plan()
            self._chain_plan = dm_chain.fused_plan()
        if self._ftr_plan is not None and self._chain_plan is not None:
            self._position_flat = self._position.reshape(-1)
            self._ring_slots = list(self._ring)  # views, indexed per frame without making new ones
            self._act_slots = list(self._act_ring)
            self._tt_to_woofer = self._tt_mode == TT_WOOFER
            self._k_gain_r = self._gain if self._gain is not None else np.ones(half)  # real: see loop_front
            self._k_modes = _kernels.entry("loop_front_modes")
        self._fused = self._front = False
        self._update_fused()

        out = LoopOutput()
        out.frame = -1
        out.loop_closed = True
        out.woofer_command = dm_chain.woofer_command
        out.tweeter_command = dm_chain.tweeter_command
        out.residual_modes = self._zero_modes
        out.pol_modes = self._pol
        out.command_modes = self._zero_modes
        out.position = self._position
        out.tip_tilt_residual = self._tt_res
        out.tip_tilt_command = self._tt_mirror_cmd
        out.tip_tilt_state = self._tt_cmd
        out.timings_ns = self._t
        self._out = out

        self.frame = 0
        self.loop_closed = True
        self._counters = {"frames": 0, "closed_frames": 0, "open_frames": 0, "controller_swaps": 0}

    # ------------------------------------------------------------------ helpers
    def _tip_tilt_lqg_of(self, controller) -> TipTiltLqg | None:
        """The tilt loop's LQG carried by a coefficient set (``CoefficientSet.tip_tilt``), if any.

        A controller that predicts the tilt itself (:class:`pfc_core.lmmse.LmmseController`) offers its
        own ``tip_tilt_controller`` and takes the frame's removed mean slopes before its step
        (``observe_tip_tilt``).
        """
        own = getattr(controller, "tip_tilt_controller", None)
        self._ctrl_sees_tilt = self.tip_tilt and callable(getattr(controller, "observe_tip_tilt", None))
        self._ctrl_wants_slopes = bool(getattr(controller, "wants_pol_slopes", False))
        if own is not None and self.tip_tilt:
            return own
        tt = getattr(getattr(controller, "coefficients", None), "tip_tilt", None)
        return None if tt is None else TipTiltLqg(tt)

    def _update_fused(self) -> None:
        """Whether the fused frame applies, and its kernel's arguments that stay the same from frame to frame.

        Call it after anything those arguments hold changes (the controller: :meth:`set_controller` does).
        """
        c = self.controller
        plan_of = getattr(c, "fused_plan", None)
        p = plan_of() if (self._ftr_plan is not None and self._chain_plan is not None and plan_of is not None) else None
        # a tilt LQG (vibration lines on tip/tilt) runs around the controller (_step_front); the fused
        # kernel has the integrator built in
        if self.tip_tilt_controller is not None:
            p = None
        self._ctrl_plan = p
        self._fused = p is not None
        # any other controller: the fused frame's FTR, POL and chain around the controller's own step
        self._front = not self._fused and self._ftr_plan is not None and self._chain_plan is not None
        if self._front:
            f = self._ftr_plan
            own_tilt = self.tip_tilt_controller is not None  # stepped here, after the controller
            self._k_modes_args = (f.filters, f.count, f.mean_slopes, self._residual, self._k_gain_r,
                                  self._gain is not None, self._pol, self._k_pol_index, self._k_pol_matrix,
                                  self._tt_buf, TT_NONE if own_tilt else self._tt_mode,
                                  self._chain_plan.tilt_command)
        if self._fused:
            f = self._ftr_plan
            self._k_front_call = p.kernel
            self._k_front_args = (f.filters, f.count, f.mean_slopes, self._residual, self._k_gain_r,
                                  self._gain is not None, self._pol, self._k_pol_index, self._k_pol_matrix,
                                  p.filters, p.history, p.alphas, p.static_alpha, p.static_alpha_is_real, p.gains,
                                  p.layers, self._tt_buf, self._tt_mode, self._chain_plan.tilt_command,
                                  p.layer_count_token)

    def _check_controller(self, controller) -> None:
        for name in ("step", "reset", "start_from"):
            if not callable(getattr(controller, name, None)):
                raise LoopError(f"controller {type(controller).__name__} has no {name}() method")
        cn = getattr(controller, "n", self.n)
        if cn != self.n:
            raise LoopError(f"controller grid {cn} does not match the loop grid {self.n}")
        cd = getattr(controller, "delay_frames", self.delay_frames)
        if cd != self.delay_frames:
            raise LoopError(f"controller was designed for delay {cd} frames, the loop has {self.delay_frames}")

    @classmethod
    def default_mirror_model(cls, reconstructor, dm_chain):
        """The interaction model a loop without a calibration file uses (:class:`pfc_core.lmmse.MirrorSlopeModel`).

        Built from the loop's own mirror models; also what the telemetry publisher rebuilds the
        POL slopes with (docs/PROTOCOL.md, ``telemetry/pol_slopes``), so both see the same mirrors.
        """
        from pfc_core.lmmse import MirrorSlopeModel  # noqa: PLC0415 - the model lives with its one user

        return MirrorSlopeModel(*cls._woofer_slopes(reconstructor, dm_chain), getattr(reconstructor, "aperture", None))

    @staticmethod
    def _woofer_slopes(reconstructor, dm_chain) -> tuple[np.ndarray, np.ndarray]:
        """Fried slopes (n_act, N, N) of each woofer actuator's real surface on corners 0..N."""
        n = dm_chain.n
        corners = np.arange(n + 1, dtype=float)
        yy, xx = np.meshgrid(corners, corners, indexing="ij")
        ifs = dm_chain.woofer.influence(yy, xx)  # (n_act, N+1, N+1)
        dx = ifs[:, :, 1:] - ifs[:, :, :-1]
        dy = ifs[:, 1:, :] - ifs[:, :-1, :]
        return 0.5 * (dx[:, :-1, :] + dx[:, 1:, :]), 0.5 * (dy[:, :, :-1] + dy[:, :, 1:])

    @classmethod
    def _woofer_mean_slopes(cls, reconstructor, dm_chain) -> tuple[np.ndarray, np.ndarray]:
        """Mean x and y slopes (n_act,) over the aperture the WFS sees per unit woofer actuator command.

        This is what the FTR's tip/tilt management takes out of the woofer's surface.
        """
        sx, sy = cls._woofer_slopes(reconstructor, dm_chain)
        ap = getattr(reconstructor, "aperture", None)
        if ap is None:
            return sx.mean(axis=(1, 2)), sy.mean(axis=(1, 2))
        return sx[:, ap].mean(axis=1), sy[:, ap].mean(axis=1)

    def _calibrate_tilt(self, reconstructor, dm_chain) -> None:
        """Scale the woofer's tilt commands so the WFS measures the commanded mean slopes."""
        mean_x, mean_y = self._woofer_mean_slopes(reconstructor, dm_chain)
        tc = dm_chain.tilt_commands  # (2, n_act)
        resp = np.stack([tc @ mean_x, tc @ mean_y], axis=1)  # resp[i, j]: slope j per unit command i
        if abs(np.linalg.det(resp)) < 1e-6:
            raise LoopError("the woofer cannot make a tilt the WFS sees; tip/tilt management needs a woofer")
        dm_chain.set_tilt_commands(np.linalg.solve(resp, tc))

    def _woofer_terms(self, reconstructor, dm_chain) -> tuple[np.ndarray, np.ndarray]:
        """What the FTR sees of the real woofer beyond its periodic model, per unit command.

        The split and the POL assume the mirrors make ``d`` on the periodic
        grid, seen by the FTR as ``g d``. The woofer is not periodic (its
        surface at corner N differs from corner 0) and the WFS sees it through
        its own slopes: per actuator ``a`` the FTR measures ``M_a`` (Fried slopes
        of the woofer surface on corners 0..N, through this FTR) where the
        model counts ``g FFT(IF_a)``.

        Returns
        -------
        c : (n_act, N, N//2+1) complex
            ``M_a - g FFT(IF_a)`` (zero where the FTR sees nothing).
        e : (2, N, N//2+1) complex
            ``g FFT(IF tilt_command)`` per unit x / y tilt command: the woofer's
            tilt surface that ``g d`` does not count.
        """
        woofer = dm_chain.woofer
        sx, sy = self._woofer_slopes(reconstructor, dm_chain)
        g = 1.0 if self._gain is None else self._gain
        seen = np.asarray(reconstructor.controlled, dtype=bool)
        fif = np.where(seen, np.fft.rfft2(woofer.influence_on_grid), 0.0)
        meas = np.stack([reconstructor.reconstruct_modes(sx[a], sy[a]).copy() for a in range(woofer.n_actuators)])
        c = np.where(seen, meas - g * fif, 0.0)
        e = g * np.tensordot(dm_chain.tilt_commands, fif, axes=1)
        return c, e

    def _setup_woofer_terms(self, reconstructor, dm_chain, compensate: bool) -> None:
        """Install the tweeter compensation on the chain and keep the POL terms it does not cover."""
        half = self.grid.half_shape
        c, e = self._woofer_terms(reconstructor, dm_chain)
        g = np.ones(half) if self._gain is None else self._gain
        seen = np.asarray(reconstructor.controlled, dtype=bool)
        # Compensate where the measurement gain is not small (dividing by g amplifies).
        ok = seen & (np.abs(g) >= _MIN_COMPENSATED_GAIN) if compensate else np.zeros(half, bool)
        if ok.any():
            m_tilt = np.tensordot(dm_chain.tilt_commands, c, axes=1) + e  # M tilt_command
            q = np.concatenate([c, m_tilt]) / np.where(ok, g, 1.0)
            q = np.where(ok, q, 0.0)
            dm_chain.set_wfs_compensation(np.fft.irfft2(q, s=(self.n, self.n)))
        else:
            dm_chain.set_wfs_compensation(None)
        self.compensated_modes = ok
        # POL: where compensated the mirrors look exactly like g d; elsewhere add C w + E t.
        rest = ~ok & seen
        terms = np.concatenate([c, e])[:, rest]  # (n_act + 2, n_rest)
        self._pol_index = np.flatnonzero(rest.ravel())
        self._pol_matrix = np.ascontiguousarray(terms.T)  # complex (n_rest, n_act + 2)

    @property
    def last_command_modes(self) -> np.ndarray:
        """``d[n-1]``, the most recent command (a view of the ring buffer)."""
        return self._ring[(self._head - 1) % self.delay_frames]

    @property
    def counters(self) -> dict[str, int]:
        c = dict(self._counters)
        clips = self.dm_chain.clip_counts
        c["woofer_clips"] = clips["woofer_total"]
        c["tweeter_clips"] = clips["tweeter_total"]
        return c

    # -------------------------------------------------------------------- frame
    def step(self, sx: np.ndarray, sy: np.ndarray) -> LoopOutput:
        """Process one frame of slopes (N, N) nm/subap; returns the reused :class:`LoopOutput`.

        Raises the reconstructor's error (a ValueError) for slopes of the wrong
        shape or with NaN/inf inside the aperture, before any state changes.
        """
        if (
            (self._fused or self._front)
            and self.loop_closed
            and type(sx) is np.ndarray
            and type(sy) is np.ndarray
            and sx.dtype is _F64  # identity, cheaper than ==; another float64 descriptor only
            and sy.dtype is _F64  # sends the frame to the general path
            and sx.flags.c_contiguous
            and sy.flags.c_contiguous
            and sx.shape == self._position.shape
            and sy.shape == self._position.shape
        ):
            return self._step_fused(sx, sy) if self._fused else self._step_front(sx, sy)
        if self._poke is not None and self._poke.done:
            self.stop_calibration()  # the loop's own state is back from this frame on
        clock = time.perf_counter_ns
        t0 = clock()
        if self._ftr_out:
            r = self.reconstructor.reconstruct_modes(sx, sy, out=self._residual)
        else:
            r = self.reconstructor.reconstruct_modes(sx, sy)
        t1 = clock()

        head = self._head
        oldest = self._ring[head]  # d[n-D]
        pol = self._pol
        act = self._act_ring[head]  # woofer command and tilt command of frame n-D
        if self._k_pol is not None and r.dtype == np.complex128 and r.flags.c_contiguous and r.shape == pol.shape:
            self._k_pol(r, oldest, self._k_gain, self._gain is not None, pol, self._k_pol_index,
                        self._k_pol_matrix, act)
        else:
            if self._gain is None:
                np.add(r, oldest, out=pol)
            else:
                np.multiply(oldest, self._gain_c, out=self._pol_tmp)
                np.add(r, self._pol_tmp, out=pol)
            if self._pol_index.size:
                pol.reshape(-1)[self._pol_index] += self._pol_matrix @ act

        out = self._out
        out.residual_modes = r
        chain = self.dm_chain
        want_slopes = self._ctrl_wants_slopes or self.record_pol_slopes
        if want_slopes:
            ms = self._mslopes[head]  # the mirrors' slopes of the commands of frame n-D, in force now
            np.add(sx, ms[0], out=self._pol_slopes[0])
            np.add(sy, ms[1], out=self._pol_slopes[1])
        if self.loop_closed:
            if self._ctrl_wants_slopes and self._mslopes_valid >= self.delay_frames:
                self.controller.observe_pol_slopes(self._pol_slopes[0], self._pol_slopes[1])
            if self._ctrl_sees_tilt:
                self.controller.observe_tip_tilt(*self.reconstructor.last_tip_tilt)
            d = self.controller.step(r)
            np.copyto(oldest, d)  # the slot of d[n-D] now holds d[n]
            t2 = clock()
            self._inverse(oldest, self._position)
            t3 = clock()
            if self.tip_tilt:
                tt = self._update_tip_tilt(*self.reconstructor.last_tip_tilt)
                if self.tip_tilt_mirror:
                    chain.step(self._position)
                    self._decouple_tip_tilt(tt, chain.woofer_command)
                else:
                    chain.step(self._position, tt)
                    act[-2:] = tt
            else:
                chain.step(self._position)
            act[:-2] = chain.woofer_command
            if want_slopes:
                self._mirror_model.slopes_into(chain.woofer_command, chain.tweeter_command,
                                               self._tt_mirror_cmd if self.tip_tilt_mirror else None, ms)
            t4 = clock()
            out.command_modes = oldest
            self._counters["closed_frames"] += 1
        else:
            if self.tip_tilt:
                self._tt_res[:] = self.reconstructor.last_tip_tilt
            oldest.fill(0.0)
            act.fill(0.0)
            if want_slopes:
                ms.fill(0.0)
            if self._poke is not None:
                self._poke_frame(sx, sy, out)
            t2 = t3 = t4 = clock()
            out.command_modes = self._zero_modes
            self._counters["open_frames"] += 1
        self._mslopes_valid = self._mslopes_valid + 1 if want_slopes else 0
        self._head = (head + 1) % self.delay_frames
        return self._end_frame(out, t0, t1, t2, t3, t4)

    @property
    def pol_slopes(self) -> np.ndarray:
        """The last frame's POL slopes (2, N, N) nm/subap: measured plus the mirrors' modelled slopes.

        Computed (except in the fused PFC frame) while the controller wants them or
        ``record_pol_slopes`` is set; exact from the ``D``-th such frame on (a buffer of the loop).
        """
        return self._pol_slopes

    def _step_fused(self, sx: np.ndarray, sy: np.ndarray) -> LoopOutput:
        """:meth:`step` of a closed PFC loop on validated slopes, in 2 kernels, 2 FFTs and 2-4 BLAS calls.

        Same arithmetic per element as the general path (tests/test_kernels.py
        compares them); the tip/tilt integrator runs inside ``loop_front``.
        Timing stages: ``ftr`` is the load and forward FFT, ``controller`` the
        filter combination, POL and PFC update (one pass). Each Python-level
        operation here is a measurable share of the frame (docs/BENCHMARKS.md):
        the buffers are bound once, nothing is looked up twice.
        """
        clock = time.perf_counter_ns
        t0 = clock()
        ftr = self._ftr_plan
        z, pending = ftr.forward(sx, sy)  # raises on non-finite slopes unless pending
        t1 = clock()
        head = self._head
        oldest = self._ring_slots[head]  # d[n-D], overwritten by d[n]
        act = self._act_slots[head]  # woofer and tilt commands of frame n-D, then of frame n
        ctrl = self._ctrl_plan
        if not self._k_front_call(z, pending, oldest, act, ctrl.head(), self.tip_tilt_gain, self.tip_tilt_leak,
                                  *self._k_front_args):
            ftr.check(sx, sy)  # raises, naming the bad map; nothing was changed
            raise LoopError("slopes are not finite")  # pragma: no cover - check raised
        ctrl.advance()
        t2 = clock()
        position = self._position
        self._inverse(oldest, position)
        t3 = clock()
        # the tilt command is in the chain's input (TT_WOOFER) or in the mirror command (TT_MIRROR)
        chain = self.dm_chain
        self._chain_plan.step(position, self._position_flat, self._tt_to_woofer, act)
        if self._tt_mode == TT_MIRROR:
            self._decouple_tip_tilt(self._tt_cmd, chain.woofer_command)
        t4 = clock()
        out = self._out
        out.residual_modes = self._residual
        out.command_modes = oldest
        self._head = (head + 1) % self.delay_frames
        self._counters["closed_frames"] += 1
        return self._end_frame(out, t0, t1, t2, t3, t4)

    def _step_front(self, sx: np.ndarray, sy: np.ndarray) -> LoopOutput:
        """:meth:`step` of a closed loop whose controller has no fused recursion, on validated slopes.

        The fused frame's parts around the controller's own ``step``: the FTR's load and forward
        FFT, then one kernel for the residual modes, the mean slopes, the POL and (unless the
        controller brings its own tilt loop) the tip/tilt integrator; the controller; the inverse
        FFT; the compiled DM chain. Same numbers as the general path to rounding
        (tests/test_kernels.py). Timing stages as the general path's (``ftr`` includes the POL).
        """
        clock = time.perf_counter_ns
        t0 = clock()
        ftr = self._ftr_plan
        z, pending = ftr.forward(sx, sy)
        head = self._head
        oldest = self._ring_slots[head]  # d[n-D], overwritten by d[n]
        act = self._act_slots[head]
        if not self._k_modes(z, pending, oldest, act, self.tip_tilt_gain, self.tip_tilt_leak, *self._k_modes_args):
            ftr.check(sx, sy)  # raises, naming the bad map; nothing was changed
            raise LoopError("slopes are not finite")  # pragma: no cover - check raised
        t1 = clock()
        ctrl = self.controller
        want_slopes = self._ctrl_wants_slopes or self.record_pol_slopes
        if want_slopes:
            ms = self._mslopes[head]  # the mirrors' slopes of the commands of frame n-D, in force now
            np.add(sx, ms[0], out=self._pol_slopes[0])
            np.add(sy, ms[1], out=self._pol_slopes[1])
            if self._ctrl_wants_slopes and self._mslopes_valid >= self.delay_frames:
                ctrl.observe_pol_slopes(self._pol_slopes[0], self._pol_slopes[1])
        tilt = ftr.mean_slopes
        if self._ctrl_sees_tilt:
            ctrl.observe_tip_tilt(float(tilt[0]), float(tilt[1]))
        np.copyto(oldest, ctrl.step(self._residual))  # the slot of d[n-D] now holds d[n]
        t2 = clock()
        position = self._position
        self._inverse(oldest, position)
        t3 = clock()
        chain = self.dm_chain
        plan = self._chain_plan
        to_woofer = self._tt_mode == TT_WOOFER
        if self.tip_tilt_controller is not None and self.tip_tilt:
            tt = self._update_tip_tilt(float(tilt[0]), float(tilt[1]))
            if to_woofer:
                plan.tilt_command[:] = tt
        plan.step(position, self._position_flat, to_woofer, act)
        if self._tt_mode == TT_MIRROR:
            self._decouple_tip_tilt(self._tt_cmd, chain.woofer_command)
        if want_slopes:
            self._mirror_model.slopes_into(chain.woofer_command, chain.tweeter_command,
                                           self._tt_mirror_cmd if self.tip_tilt_mirror else None, ms)
        t4 = clock()
        out = self._out
        out.residual_modes = self._residual
        out.command_modes = oldest
        self._counters["closed_frames"] += 1
        self._mslopes_valid = self._mslopes_valid + 1 if want_slopes else 0
        self._head = (head + 1) % self.delay_frames
        return self._end_frame(out, t0, t1, t2, t3, t4)

    def _update_tip_tilt(self, tx: float, ty: float) -> np.ndarray:
        """One step of the tip/tilt leaky integrator on the removed mean slopes (nm/subap); returns the command."""
        tt = self._tt_cmd
        if self.tip_tilt_controller is not None:
            tt[:] = self.tip_tilt_controller.step(tx, ty)
        else:
            tt[0] = self.tip_tilt_leak * tt[0] + self.tip_tilt_gain * tx
            tt[1] = self.tip_tilt_leak * tt[1] + self.tip_tilt_gain * ty
        self._tt_res[0] = tx
        self._tt_res[1] = ty
        return tt

    def _decouple_tip_tilt(self, tt: np.ndarray, woofer_command: np.ndarray) -> None:
        """The tip/tilt mirror's command: the tilt loop's plane minus the woofer's mean slopes.

        A plane, so the FTR's modes never see it; the woofer's mean slopes are what
        tip/tilt management removes from the modes and the tilt loop would otherwise see.
        """
        np.dot(self._tt_from_woofer, woofer_command, out=self._tt_woofer_mean)
        np.subtract(tt, self._tt_woofer_mean, out=self._tt_mirror_cmd)

    def _end_frame(self, out: LoopOutput, t0: int, t1: int, t2: int, t3: int, t4: int) -> LoopOutput:
        """Frame bookkeeping shared by both step paths: frame number, counters, stage timings (ns)."""
        out.frame = self.frame
        out.loop_closed = self.loop_closed
        self.frame += 1
        self._counters["frames"] += 1
        t = self._t
        t[0] = t1 - t0
        t[1] = t2 - t1
        t[2] = t3 - t2
        t[3] = t4 - t3
        t[4] = t4 - t0
        return out

    # ------------------------------------------------------------ between frames
    @property
    def compiled(self) -> bool:
        """True if this loop runs the compiled kernels (numba; see :mod:`pfc_core._kernels`)."""
        return self._k_pol is not None

    def warm_up(self, layers: Iterable[int] = ()) -> float:
        """Compile (or load from numba's cache) every fast-loop kernel; returns the seconds it took.

        Call it once before the first timed frame (the service does, before it
        subscribes). The loop's state is untouched. Construction already
        requests the kernels its objects use, so this normally returns at
        once. ``layers``: also the layer counts (static layer included) of
        controllers that may be installed later, e.g. by a wind-ID hot swap:
        building the fused kernel of a new count takes seconds the first time
        and milliseconds from numba's cache, holding the interpreter either way,
        so a swap would cost frames. No-op on the numpy path.
        """
        t0 = time.perf_counter()
        if self.compiled:
            _kernels.warm_up(layers)
        return time.perf_counter() - t0

    def set_controller(self, controller, bumpless: bool = True) -> None:
        """Install another controller between two frames.

        With ``bumpless`` (and the loop closed) the new controller starts from
        the current command ``d[n-1]`` (``controller.start_from``), so its first
        output continues that command instead of restarting from zero. Without,
        it is reset. The POL ring buffer is kept: the commands in flight are
        what the mirrors will show.
        """
        self._check_controller(controller)
        if self._fused:
            self._mslopes_valid = 0  # the fused frame keeps no mirror slopes
        if bumpless and self.loop_closed:
            controller.start_from(self.last_command_modes.copy())
        else:
            controller.reset()
        self.controller = controller
        self.tip_tilt_controller = self._tip_tilt_lqg_of(controller)
        if self.tip_tilt_controller is not None and bumpless and self.loop_closed:
            self.tip_tilt_controller.start_from(self._tt_cmd)
        self._update_fused()
        self._counters["controller_swaps"] += 1

    # ------------------------------------------------------------ calibration
    @property
    def calibrating(self) -> bool:
        """True while a poke session (:meth:`start_calibration`) has the mirrors."""
        return self._poke is not None

    def start_calibration(self, session) -> None:
        """Hand the mirrors to a poke session (:class:`pfc_core.calibration.PokeSession`) from the next frame.

        The loop opens (its controller stops, the DM chain is flattened), and each frame's
        outputs carry the session's commands instead of zeros, after the session has seen the
        frame's slopes. When the session is done (its last frames send zeros, so the mirrors
        are flat again) the loop's own command buffers come back and, if the loop was closed,
        it closes again from flat mirrors. The POL during the session counts no mirrors (it is
        not an open-loop phase then). :meth:`stop_calibration` ends it early.
        """
        if self._poke is not None:
            raise LoopError("a calibration is already running")
        for name, shape in (("woofer_command", (self.dm_chain.woofer.n_actuators,)),
                            ("tweeter_command", (self.n, self.n)), ("tip_tilt_command", (2,))):
            if np.shape(getattr(session, name, None)) != shape:
                raise LoopError(f"poke session's {name} is not a {shape} array")
        self._poke_restore_closed = self.loop_closed
        self.open_loop()
        self._poke = session

    def stop_calibration(self) -> None:
        """End a poke session now (the mirrors flatten from the next command; the loop state comes back)."""
        if self._poke is None:
            return
        self._poke = None
        out = self._out
        out.woofer_command = self.dm_chain.woofer_command
        out.tweeter_command = self.dm_chain.tweeter_command
        out.tip_tilt_command = self._tt_mirror_cmd
        if self._poke_restore_closed:
            self.close_loop()

    def _poke_frame(self, sx, sy, out: LoopOutput) -> None:
        """One frame of the poke session: it sees the slopes, the outputs carry its commands."""
        p = self._poke
        p.observe(sx, sy)
        p.command()  # zeros over the session's last D frames: the mirrors are flat when it ends
        out.woofer_command = p.woofer_command
        out.tweeter_command = p.tweeter_command
        out.tip_tilt_command = p.tip_tilt_command

    def open_loop(self) -> None:
        """Flatten the DMs and stop the controller (POL = residual once the in-flight commands have landed)."""
        self.loop_closed = False
        self.dm_chain.reset()
        self._position.fill(0.0)
        self._tt_cmd.fill(0.0)
        self._tt_mirror_cmd.fill(0.0)

    def close_loop(self) -> None:
        """Close the loop from flat mirrors with a reset controller."""
        if not self.loop_closed:
            self.controller.reset()
            if self.tip_tilt_controller is not None:
                self.tip_tilt_controller.reset()
            self.dm_chain.reset()
            self._tt_cmd.fill(0.0)
            self._tt_mirror_cmd.fill(0.0)
            self.loop_closed = True

    def reset(self) -> None:
        """Back to the state after construction (flat mirrors, empty buffers, loop closed, no calibration)."""
        self._poke_restore_closed = False
        self.stop_calibration()
        self.controller.reset()
        if self.tip_tilt_controller is not None:
            self.tip_tilt_controller.reset()
        self.dm_chain.reset()
        self._ring.fill(0.0)
        self._act_ring.fill(0.0)
        self._mslopes.fill(0.0)
        self._mslopes_valid = 0
        self._head = 0
        self._pol.fill(0.0)
        self._position.fill(0.0)
        self._residual.fill(0.0)
        self._tt_cmd.fill(0.0)
        self._tt_mirror_cmd.fill(0.0)
        self._tt_res.fill(0.0)
        self.loop_closed = True
