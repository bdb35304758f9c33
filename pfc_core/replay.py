"""Replay a controller on recorded pseudo-open-loop telemetry, and judge candidates by it.

The loop is linear: with the plant ``r = pol - g d[n-D]`` (docs/ARCHITECTURE.md) a controller
run offline on recorded POL gives the residual it would have given in closed loop (the project
measured 1e-6 relative for PFC, docs/REPRODUCE.md). The slow loop can therefore compare its
candidate controllers (integrator, PFC, the flow-following predictor) on held-out recent POL
before it swaps, and report each candidate's predicted residual.

What is replayed per frame ``n``: the modal residual ``r[n] = pol[n] - g d[n-D]``; the tilt
residual ``t[n] = tilt_pol[n] - c[n-D]`` with ``c`` the tilt command (the controller's own tilt
prediction when it has one, :class:`pfc_core.lmmse.LmmseController`, else the loop's leaky tilt
integrator); for a predictor that wants measured POL slopes, the recorded ones
(open-loop quantities: they do not depend on the commands). Clipping and the woofer terms of
uncompensated modes are not modelled.

The per-frame residual (nm) is the RMS over the N x N grid of the residual phase: the modes by
Parseval (piston excluded) and the tip/tilt plane in quadrature. It is the grid counterpart of the
WFS-measured RMS, the same for every candidate.
"""

from __future__ import annotations

import numpy as np

from pfc_core.fourier import FourierGrid

__all__ = ["replay", "judge"]


def _plane_rms(n: int) -> float:
    """RMS (per unit slope) of the plane ``x`` (or ``y``) over an N x N grid, mean removed."""
    x = np.arange(n, dtype=float)
    return float(np.sqrt(np.mean((x - x.mean()) ** 2)))


def replay(controller, pol_modes: np.ndarray, *, measurement_gain, tilt_pol: np.ndarray | None = None,
           pol_slopes: np.ndarray | None = None, tip_tilt_gain: float = 0.5, tip_tilt_leak: float = 0.999,
           ) -> np.ndarray:
    """Per-frame residual RMS (T,) nm of ``controller`` run on recorded POL.

    Parameters
    ----------
    controller
        Any controller of the project (``step(residual_modes)``); it is reset first and stepped T times.
    pol_modes : (T, N, N//2+1) complex
        POL modes of consecutive frames.
    measurement_gain : float or (N, N//2+1)
        The loop's ``g``.
    tilt_pol : (T, 2), optional
        Tilt POL (nm/subap); None: no tilt (the tilt term is then 0).
    pol_slopes : (T, 2, N, N), optional
        Measured POL slopes, for a controller that wants them (``wants_pol_slopes``).
    tip_tilt_gain, tip_tilt_leak : float
        The loop's tilt integrator, used when the controller does not predict the tilt.
    """
    pol_modes = np.asarray(pol_modes)
    T, n = pol_modes.shape[0], pol_modes.shape[-2]
    grid = FourierGrid(n)
    d_frames = int(controller.delay_frames)
    g = np.broadcast_to(np.asarray(measurement_gain, float), grid.half_shape)
    weight = np.where(grid.piston_mask, 0.0, grid.mode_weight) / float(n) ** 4
    plane = _plane_rms(n)
    controller.reset()
    tt_ctrl = getattr(controller, "tip_tilt_controller", None)
    if tt_ctrl is not None:
        tt_ctrl.reset()
    sees_tilt = callable(getattr(controller, "observe_tip_tilt", None))
    wants_slopes = bool(getattr(controller, "wants_pol_slopes", False)) and pol_slopes is not None
    ring = np.zeros((d_frames, *grid.half_shape), complex)
    tt_ring = np.zeros((d_frames, 2))
    tt = np.zeros(2)
    out = np.empty(T)
    r = np.empty(grid.half_shape, complex)
    for i in range(T):
        h = i % d_frames
        np.multiply(ring[h], g, out=r)
        np.subtract(pol_modes[i], r, out=r)
        t_res = (np.asarray(tilt_pol[i], float) - tt_ring[h]) if tilt_pol is not None else np.zeros(2)
        if sees_tilt:
            controller.observe_tip_tilt(float(t_res[0]), float(t_res[1]))
        if wants_slopes:
            controller.observe_pol_slopes(pol_slopes[i, 0], pol_slopes[i, 1])
        ring[h] = controller.step(r)
        if tt_ctrl is not None:
            tt = np.array(tt_ctrl.step(float(t_res[0]), float(t_res[1])), float)
        else:
            tt = tip_tilt_leak * tt + tip_tilt_gain * t_res
        tt_ring[h] = tt
        modes = float(np.vdot(weight, r.real**2 + r.imag**2).real)
        out[i] = np.sqrt(modes + plane**2 * float(t_res @ t_res))
    return out


def judge(candidates: dict, pol_modes: np.ndarray, *, measurement_gain, tilt_pol=None, pol_slopes=None,
          current: str | None = None, margin: float = 0.05, skip_frames: int = 64, **tilt_loop) -> dict:
    """Replay each candidate on the same held-out POL; pick the best if it beats ``current`` by ``margin``.

    Parameters
    ----------
    candidates : dict name -> controller
    current : str, optional
        Name of the candidate in force (None: any best candidate is picked).
    margin : float
        Relative residual improvement the best candidate must show over ``current``.
    skip_frames : int
        Frames left out of each candidate's statistic while its filters fill.

    Returns
    -------
    dict
        ``predicted_residual_nm``: name -> quadrature of the replayed per-frame residual;
        ``best``: the lowest; ``pick``: the name to install (``current`` unless the best beats
        it by the margin); ``reason``.
    """
    res = {}
    for name, ctrl in candidates.items():
        t = replay(ctrl, pol_modes, measurement_gain=measurement_gain, tilt_pol=tilt_pol, pol_slopes=pol_slopes,
                   **tilt_loop)[skip_frames:]
        res[name] = float(np.sqrt(np.mean(t**2))) if t.size and np.all(np.isfinite(t)) else float("inf")
    best = min(res, key=res.get)
    if current is None or current not in res:
        pick, reason = best, f"{best} has the lowest predicted residual"
    elif best != current and res[best] < (1.0 - margin) * res[current]:
        pick, reason = best, f"{best} beats {current} by {100 * (1 - res[best] / res[current]):.1f} %"
    else:
        pick, reason = current, f"no candidate beats {current} by {100 * margin:.0f} %"
    return {"predicted_residual_nm": res, "best": best, "pick": pick, "reason": reason}
