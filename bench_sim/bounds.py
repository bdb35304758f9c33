"""Performance bounds on the bench's own run conditions: the clairvoyant and the causal oracle.

Both are evaluated on exactly what a closed-loop run of the same scenario sees (same
atmosphere seed, same WFS noise frames, same delay, same plate resets) and in the same
units as the runner's WFS-measured residual (docs/REPRODUCE.md, "Definitions"), so each
controller's three statistics can be read against them.

The plant (docs/REPRODUCE.md, "What limits PFC here"): the WFS of frame ``n`` measures
``s[n] + v[n] - m[n]`` (atmosphere slopes, slope noise, the mirrors' slopes in force); the
loop reconstructs it with its FTR, and per controlled Fourier mode the mirrors answer a
command with the loop's measurement gain ``g``, which every controller of the project
divides out. A bound is therefore a *command in WFS space*: a slope field ``c[n]`` whose
reconstruction the mirrors reproduce on the modes in ``commandable`` (and the tip/tilt
mirror its mean), and its WFS residual is

    ``e[n] = R(s[n] + v[n]) - P R(c[n])``  (modes; tilt: mean slopes, fully commandable)

with ``R`` the FTR and ``P`` the commandable modes.

* **Clairvoyant**: ``c[n] = s[n]``, the noise-free atmosphere of frame ``n`` itself, known in
  advance. Its residual is ``R v[n] + (1 - P) R s[n]``: the WFS noise as the reconstructor
  propagates it, plus what the mirrors cannot make (zero when every mode the WFS sees is
  commandable, the default). No controller whose command depends on past frames can beat it:
  ``v[n]`` is independent of everything before frame ``n``.
* **Causal oracle**: ``c[n]`` is the best linear prediction of ``s[n]`` from the *noise-free*
  slopes of frames ``<= n - D`` (the last frame whose measurement can shape frame ``n`` at
  delay ``D``). The predictor is the project's flow-following slope predictor
  (:mod:`pfc_core.lmmse`: 3 x 3 windows on both slope axes over the last ``p`` frames, steered
  by the true wind, one weight set per subaperture class) fitted by least squares *on the
  test run itself* (in sample: no generalisation gap) from noise-free data (no noise in its
  inputs). After a plate reset it knows the jump once it is ``D`` frames old and predicts from
  the frames after it alone (the lag-0 weights) until its whole history is of the new screen;
  the jump itself cannot be predicted. It is a bound for the causal controllers the project
  runs (none of them sees noise-free data, none is fitted on the screen it is tested on), not
  for every conceivable nonlinear predictor.

Arrays in, arrays out; slopes in nm/subap ``(T, 2, N, N)`` (x then y), timelines in nm.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pfc_core.aperture import masked_rms
from pfc_core.fourier import from_modes
from pfc_core.ftr import FourierReconstructor
from pfc_core.lmmse import LmmseCoefficients, WINDOW, train_lmmse, window_index

__all__ = ["wfs_truth", "wfs_residual_timeline", "clairvoyant_timeline", "causal_oracle_timeline",
           "predict_slopes", "ORACLE_HISTORY_FRAMES"]

#: Frames of history of the causal oracle's predictor (the learned predictor's p).
ORACLE_HISTORY_FRAMES = 16
#: Frames reconstructed per block (memory: a block of the oracle's regressors is ~25 MB at N = 36).
_BLOCK = 16


def wfs_truth(bench, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The noise-free atmosphere slopes and the WFS noise of frames ``0 .. frames-1`` of ``bench``.

    These are the two mirror-independent terms of every WFS frame the bench measures
    (:meth:`bench_sim.bench.Bench.open_loop_measurement` is their sum), so a bound built from
    them sees the same screen, resets and noise as any closed-loop run of the same scenario.

    Returns
    -------
    slopes, noise : (T, 2, N, N) float64, nm/subap, zero outside the aperture
    """
    n = bench.n
    s = np.empty((int(frames), 2, n, n))
    v = np.empty_like(s)
    for f in range(int(frames)):
        sx, sy = bench.open_loop_slopes(f)
        s[f, 0], s[f, 1] = sx, sy
        bench.noise.write(f, v[f])
    return s, v


def _modes_and_tilt(reconstructor: FourierReconstructor, slopes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FTR modes ``(T, N, N//2+1)`` and removed mean slopes ``(T, 2)`` of a slope stack, frame by frame."""
    t = slopes.shape[0]
    n = reconstructor.n
    modes = np.empty((t, n, n // 2 + 1), np.complex128)
    tilt = np.zeros((t, 2))
    for i in range(t):
        sx = np.ascontiguousarray(slopes[i, 0], dtype=np.float64)
        sy = np.ascontiguousarray(slopes[i, 1], dtype=np.float64)
        modes[i] = reconstructor.reconstruct_modes(sx, sy)
        if reconstructor.tip_tilt:
            tilt[i] = reconstructor.last_tip_tilt
    return modes, tilt


def wfs_residual_timeline(reconstructor: FourierReconstructor, aperture: np.ndarray, measured: np.ndarray,
                          command: np.ndarray | None, commandable: np.ndarray | None = None) -> np.ndarray:
    """Per-frame WFS-measured RMS (nm) of ``R(measured) - P R(command)``, the runner's definition.

    Parameters
    ----------
    reconstructor : FourierReconstructor
        The loop's FTR (tip/tilt management included).
    aperture : (N, N) bool
        Pupil over which the RMS is taken (piston removed).
    measured : (T, 2, N, N)
        What the WFS measures with flat mirrors: atmosphere plus noise slopes.
    command : (T, 2, N, N) or None
        The slope field the mirrors reproduce at each frame (None: flat mirrors).
    commandable : (N, N//2+1) bool, optional
        Modes the mirrors reproduce (default: every mode the FTR reconstructs).

    Returns
    -------
    (T,) float
    """
    out = np.empty(measured.shape[0])
    ap = np.asarray(aperture, bool)
    n = reconstructor.n
    for s in range(0, measured.shape[0], _BLOCK):
        m, tm = _modes_and_tilt(reconstructor, measured[s:s + _BLOCK])
        if command is not None:
            c, tc = _modes_and_tilt(reconstructor, command[s:s + _BLOCK])
            m -= c if commandable is None else c * np.asarray(commandable, bool)
            tm -= tc  # the tip/tilt mirror makes any mean slope
        maps = from_modes(m, n)
        if reconstructor.tip_tilt:
            maps = maps + reconstructor.tip_tilt_plane(tm[:, 0], tm[:, 1])
        out[s:s + _BLOCK] = masked_rms(maps, ap)
    return out


def clairvoyant_timeline(reconstructor: FourierReconstructor, aperture: np.ndarray, slopes: np.ndarray,
                         noise: np.ndarray, commandable: np.ndarray | None = None) -> np.ndarray:
    """WFS residual (nm per frame) of a command that is the frame's own noise-free atmosphere.

    The floor of every controller that measures through this WFS: the reconstructed noise of the
    frame (plus, with ``commandable``, the modes the mirrors cannot make). See the module docstring.
    """
    return wfs_residual_timeline(reconstructor, aperture, slopes + noise, slopes, commandable)


def predict_slopes(cs: LmmseCoefficients, slopes: np.ndarray, reset_frames: Sequence[int] = ()) -> np.ndarray:
    """Apply a trained slope predictor offline: frame ``n``'s slopes from frames ``<= n - D``.

    Parameters
    ----------
    cs : LmmseCoefficients
        Weights (:func:`pfc_core.lmmse.train_lmmse`), horizon ``D = cs.delay_frames``.
    slopes : (T, 2, N, N)
        The slope history the predictor reads.
    reset_frames : sequence of int
        Frames at which the screen jumps (between ``f - 1`` and ``f``). A prediction whose history
        holds a jump uses the lag-0 weights on the newest frame alone, as the controller does after
        a reset (:data:`pfc_core.lmmse.JUMP_FACTOR`).

    Returns
    -------
    (T, 2, N, N) float64
        Predicted slopes; zero for the first ``D`` frames (no command has landed yet).
    """
    S = np.asarray(slopes, np.float32)
    T, n = S.shape[0], S.shape[-1]
    h, p = int(cs.delay_frames), int(cs.history_frames)
    Sf = S.reshape(T, 2 * n * n)
    idx = window_index(n, cs.shifts)
    R = idx.shape[1]
    r1 = 2 * WINDOW * WINDOW
    lag_of = np.repeat(np.arange(p), R // p)
    sp_idx = idx - lag_of[None, :] * (2 * n * n)  # spatial part of the gather, (N*N, R)
    cls = np.asarray(cs.class_map).ravel()
    W = np.asarray(cs.weights, np.float32)[cls]  # (N*N, 2, R)
    W1 = np.asarray(cs.weights_single, np.float32)[cls]  # (N*N, 2, r1), lag 0
    jumps = np.zeros(T + 1, np.int64)
    for f in np.asarray(reset_frames, np.int64).ravel():
        if 0 < f < T:
            jumps[f] = 1
    cum = np.cumsum(jumps)  # cum[f] = jumps at frames <= f
    out = np.zeros((T, 2, n * n))
    ts = np.arange(0, T - h)
    # a history t-p+1 .. t holds a jump when one lies in (t-p+1, t]; before frame p-1 it is short
    lo = np.maximum(ts - p + 1, 0)
    short = (ts < p - 1) | (cum[ts] - cum[lo] > 0)
    for start in range(0, ts.size, _BLOCK):
        tb = ts[start:start + _BLOCK]
        sb = short[start:start + _BLOCK]
        full = tb[~sb]
        if full.size:
            X = Sf[full[:, None, None] - lag_of[None, None, :], sp_idx[None]]  # (B, N*N, R)
            out[full + h] = np.einsum("bsr,scr->bcs", X, W, optimize=True)
        one = tb[sb]
        if one.size:
            X1 = Sf[one[:, None, None], sp_idx[None, :, :r1]]  # lag 0 only
            out[one + h] = np.einsum("bsr,scr->bcs", X1, W1, optimize=True)
    return out.reshape(T, 2, n, n)


def causal_oracle_timeline(reconstructor: FourierReconstructor, aperture: np.ndarray, slopes: np.ndarray,
                           noise: np.ndarray, *, velocity_subap_per_frame, delay_frames: int,
                           measurement_gain: np.ndarray, reset_frames: Sequence[int] = (),
                           history_frames: int = ORACLE_HISTORY_FRAMES, geometry: str = "mod-hud",
                           commandable: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """WFS residual (nm per frame) of the causal oracle: the in-sample, noise-free slope predictor.

    Parameters
    ----------
    slopes, noise : (T, 2, N, N)
        :func:`wfs_truth` of the run.
    velocity_subap_per_frame : (vx, vy)
        The true wind (steers the predictor's windows).
    delay_frames : int
        The loop's delay ``D`` (the prediction horizon).
    measurement_gain : (N, N//2+1)
        The loop's ``g`` (kept with the fitted set; the bound divides it out as the loop does).
    reset_frames : sequence of int
        The plate's resets in the run (left out of the fit; the predictor restarts after them).

    Returns
    -------
    timeline : (T,) float
    info : dict
        The fit's ``training`` record (samples, held-out relative residual, seconds).
    """
    T, n = slopes.shape[0], slopes.shape[-1]
    exclude = np.zeros(T, bool)
    for f in np.asarray(reset_frames, np.int64).ravel():
        if 0 <= f < T:
            exclude[f] = True
    # the fit reads the slopes only; the modes argument gives its shape
    shape_only = np.broadcast_to(np.zeros((1, n, n // 2 + 1), np.complex64), (T, n, n // 2 + 1))
    cs = train_lmmse(shape_only, None, velocity_subap_per_frame=velocity_subap_per_frame,
                     delay_frames=int(delay_frames), measurement_gain=measurement_gain,
                     history_frames=int(history_frames), geometry=geometry, aperture=np.asarray(aperture, bool),
                     exclude=exclude, slopes=np.asarray(slopes, np.float32), source="causal oracle (in sample)")
    command = predict_slopes(cs, slopes, reset_frames)
    return wfs_residual_timeline(reconstructor, aperture, slopes + noise, command, commandable), dict(cs.training)
