"""A learned, flow-following slope predictor (controller kind ``"lmmse"``).

Beyond the paper. PFC predicts each Fourier mode by a rotation, which cannot
predict the turbulence that enters a grid-filling pupil at its upwind edge
(docs/METHOD.md P10). This predictor works locally, in the slope domain:

* the pseudo-open-loop (POL) slopes of frame ``n`` are made from the POL
  modes through the reconstructor's own forward model, ``S_c = G_c pol``
  (``c`` = x, y; :func:`pfc_core.ftr.slope_filters`), plus the tilt POL
  (the mean slopes the FTR's tip/tilt management removes, plus the tilt
  command in force) as a constant;
* each subaperture's slopes ``h = D`` frames ahead are a ridge least-squares
  combination of a 3 x 3 neighbourhood of both slope axes in each of the last
  ``p`` frames; at lag ``j`` the neighbourhood is centred on the upwind point
  ``round(v (h + j))`` subapertures back along the wind ``v`` (from the wind
  ID), so the same patch of turbulence is followed through the history;
* one weight set per *class* of subapertures: the class counts how many of
  the ``p`` upwind centres fall inside the pupil (the leading edge has fewer)
  and whether the lag-0 window touches the pupil's side; the interior is one
  class, shared by every subaperture in it;
* the command is the FTR of the predicted slopes divided by the measurement
  gain (modes with a gain below :data:`MIN_MEASUREMENT_GAIN` are left alone);
  the tip/tilt command is the mean of the predicted slopes;
* after a jump of the innovation (a plate reset, detected when the squared
  innovation exceeds :data:`JUMP_FACTOR` times its running mean), a one-frame
  predictor (lag 0 only, fitted on the same samples) stands in for ``p - 1``
  frames, while the history is of another screen. It also stands in after
  :meth:`LmmseController.reset` and at a hot swap.

Training (:func:`train_lmmse`) takes POL telemetry: frames across a
discontinuity (reset) or outliers are left out of the fit. Units: slopes in
nm/subap, modes in the unnormalised ``rfft2`` convention of
:mod:`pfc_core.fourier`, velocities in subap/frame, times in frames.

The plant the loop sees is ``r = g (phi - z^-D d) + v``. The controller keeps
its own last ``D`` commands, so its POL is ``r + g d[n-D]`` exactly as the
fast loop's (:mod:`pfc_core.loop`); with a correct ``g`` the closed loop is the
FIR predictor acting on open-loop data, stable whatever the weights. The
stability check (:meth:`LmmseCoefficients.validate`) therefore also tests the
interior class's per-mode response against plants with a gain error of
:data:`GAIN_GUARD` (a spatially invariant approximation: the edge classes
are not in it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from pfc_core import _kernels, transfer
from pfc_core.coefficients import CoefficientError, WindLayer, require_validated
from pfc_core.fourier import FourierGrid, irfft2_into, rfft2_into
from pfc_core.ftr import slope_filters

__all__ = [
    "KIND", "LmmseCoefficients", "LmmseController", "train_lmmse", "lag_shifts", "window_index",
    "subaperture_classes", "edge_runs", "pol_slopes", "MirrorSlopeModel", "find_discontinuities",
    "MIN_MEASUREMENT_GAIN", "JUMP_FACTOR", "MIN_RUN",
]

KIND = "lmmse"
#: Neighbourhood side (subapertures) at each lag.
WINDOW = 3
#: Modes whose measurement gain is below this are not commanded (1/g would amplify noise).
MIN_MEASUREMENT_GAIN = 0.2
#: A frame's squared innovation above this multiple of its running mean is a jump (plate reset).
JUMP_FACTOR = 16.0
#: Weight of a new frame in the innovation's running mean.
_EMA = 0.02
#: Relative plant-gain errors the stability check also accepts.
GAIN_GUARD = (0.8, 1.2)
_GEOMETRIES = ("hudgin", "fried", "mod-hud")
_C128 = np.dtype(np.complex128)


# --------------------------------------------------------------------------- geometry of the windows
def lag_shifts(velocity_subap_per_frame, delay_frames: int, history_frames: int) -> np.ndarray:
    """Upwind offsets ``(dy, dx)`` (p, 2) int: ``round(v (h + j))`` for lags ``j = 0 .. p-1``, ``h = D``.

    The turbulence at a subaperture ``h`` frames ahead was ``v (h + j)`` back
    along the wind at lag ``j``; the window of that lag is centred there.
    """
    v = np.asarray(velocity_subap_per_frame, dtype=float)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"velocity must be two finite numbers (vx, vy), got {velocity_subap_per_frame!r}")
    lags = np.arange(int(history_frames)) + int(delay_frames)
    d = lags[:, None] * v[None, ::-1]  # (dy, dx)
    return np.rint(d).astype(np.int64)


def window_index(n: int, shifts: np.ndarray) -> np.ndarray:
    """Flat gather index ``(N*N, R)``, ``R = p * 2 * 9``, into a ``(p, 2, N, N)`` history (lag 0 newest).

    Regressor order ``(lag, axis, row offset, column offset)``; points outside
    the grid are clamped to its edge (the class of the subaperture says so).
    """
    shifts = np.asarray(shifts, dtype=np.int64)
    p = shifts.shape[0]
    y, x = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    off = np.arange(WINDOW) - WINDOW // 2
    j = np.arange(p)[:, None, None, None]
    c = np.arange(2)[None, :, None, None]
    a = off[None, None, :, None]
    b = off[None, None, None, :]
    yy = y.reshape(-1, 1, 1, 1, 1) - shifts[:, 0].reshape(1, p, 1, 1, 1) + a[None]
    xx = x.reshape(-1, 1, 1, 1, 1) - shifts[:, 1].reshape(1, p, 1, 1, 1) + b[None]
    yy = np.clip(yy, 0, n - 1)
    xx = np.clip(xx, 0, n - 1)
    flat = ((j[None] * 2 + c[None]) * n + yy) * n + xx
    return np.ascontiguousarray(flat.reshape(n * n, -1))


def subaperture_classes(n: int, shifts: np.ndarray, aperture: np.ndarray | None = None) -> np.ndarray:
    """Class of each subaperture (N, N) int: the weight set it uses, ids ``0 .. C-1`` in order of first use.

    The raw key is ``(number of lags whose upwind centre is inside the pupil,
    whether the lag-0 window reaches past the pupil)``.
    """
    shifts = np.asarray(shifts, dtype=np.int64)
    ap = np.ones((n, n), bool) if aperture is None else np.asarray(aperture, bool)
    y, x = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    count = np.zeros((n, n), np.int64)
    for dy, dx in shifts:
        yy, xx = y - dy, x - dx
        inside = (yy >= 0) & (yy < n) & (xx >= 0) & (xx < n)
        ok = np.zeros((n, n), bool)
        ok[inside] = ap[yy[inside], xx[inside]]
        count += ok
    side = np.zeros((n, n), bool)
    h = WINDOW // 2
    for a in range(-h, h + 1):
        for b in range(-h, h + 1):
            yy, xx = y - shifts[0, 0] + a, x - shifts[0, 1] + b
            inside = (yy >= 0) & (yy < n) & (xx >= 0) & (xx < n)
            ok = np.zeros((n, n), bool)
            ok[inside] = ap[yy[inside], xx[inside]]
            side |= ~ok
    key = count * 2 + side
    _, ids = np.unique(key.ravel(), return_inverse=True)
    return ids.reshape(n, n).astype(np.int64)


#: Runs of one edge class shorter than this are predicted subaperture by subaperture (a gather
#: and a dot product), longer ones as a run (a vectorised pass per lag and axis over the run).
MIN_RUN = 3


def edge_runs(class_map: np.ndarray, interior: int, min_run: int = MIN_RUN) -> tuple[np.ndarray, np.ndarray]:
    """The subapertures outside class ``interior`` as runs of one class along rows or columns, and lone ones.

    Each such subaperture goes with the direction (row or column) in which its class extends
    further from it; the runs are then the maximal stretches of one class in that direction.

    Returns
    -------
    runs : (S, 5) int64
        ``(along_column, y0, x0, length, class)``; a column run covers ``(y0 .. y0 + length - 1, x0)``.
    singles : (E, 3) int64
        ``(y, x, class)`` of the subapertures in runs shorter than ``min_run``.
    """
    cm = np.asarray(class_map, np.int64)
    n0, n1 = cm.shape
    edge = cm != int(interior)

    def row_runs(c: np.ndarray, e: np.ndarray):
        """``(i, j, k)`` for each maximal stretch ``c[i, j:k]`` of one class, all of it marked in ``e``."""
        for i in range(c.shape[0]):
            j = 0
            while j < c.shape[1]:
                if not e[i, j]:
                    j += 1
                    continue
                k = j
                while k < c.shape[1] and e[i, k] and c[i, k] == c[i, j]:
                    k += 1
                yield i, j, k
                j = k

    def run_lengths(c: np.ndarray, e: np.ndarray) -> np.ndarray:
        """Length of the run (same class, all edge) along axis 1 holding each element (0 off the edges)."""
        out = np.zeros(c.shape, np.int64)
        for i, j, k in row_runs(c, e):
            out[i, j:k] = k - j
        return out

    along_col = run_lengths(cm.T, edge.T).T > run_lengths(cm, edge)
    runs: list[tuple[int, int, int, int, int]] = []
    singles: list[tuple[int, int, int]] = []
    for col, c, e in ((0, cm, edge & ~along_col), (1, cm.T, (edge & along_col).T)):
        for i, j, k in row_runs(c, e):
            y, x = (j, i) if col else (i, j)
            if k - j >= min_run:
                runs.append((col, y, x, k - j, int(c[i, j])))
            else:
                singles.extend(((y + t, x) if col else (y, x + t)) + (int(c[i, j]),) for t in range(k - j))
    return np.array(runs, np.int64).reshape(-1, 5), np.array(singles, np.int64).reshape(-1, 3)


def pol_slopes(pol_modes: np.ndarray, tilt_pol: np.ndarray | None, geometry: str = "mod-hud") -> np.ndarray:
    """POL slopes ``(T, 2, N, N)`` float32 nm/subap from POL modes ``(T, N, N//2+1)`` and tilt ``(T, 2)``.

    ``S_c = irfft2(G_c pol) + tilt_c``: the reconstructor's forward model of
    the modes it reconstructed, plus the tip/tilt its management removed.
    """
    pol_modes = np.asarray(pol_modes)
    n = pol_modes.shape[-2]
    gx, gy = slope_filters(FourierGrid(n), geometry)
    out = np.empty((pol_modes.shape[0], 2, n, n), np.float32)
    for s in range(0, pol_modes.shape[0], 256):
        blk = pol_modes[s : s + 256]
        out[s : s + 256, 0] = np.fft.irfft2(blk * gx, s=(n, n))
        out[s : s + 256, 1] = np.fft.irfft2(blk * gy, s=(n, n))
    if tilt_pol is not None:
        out += np.asarray(tilt_pol, np.float32)[:, :, None, None]
    return out


def find_discontinuities(slopes: np.ndarray, factor: float = 3.0) -> np.ndarray:
    """Frames (T,) bool where the POL jumps from the previous frame (a plate reset, a glitch).

    Frame ``t`` is flagged when the RMS change from ``t - 1`` exceeds ``factor``
    times its median over the run, or is not finite.
    """
    s = np.asarray(slopes, dtype=np.float32)
    d = np.sqrt(np.mean((s[1:] - s[:-1]).reshape(s.shape[0] - 1, -1).astype(np.float64) ** 2, axis=1))
    flag = np.zeros(s.shape[0], bool)
    med = np.median(d[np.isfinite(d)]) if np.any(np.isfinite(d)) else 0.0
    flag[1:] = ~np.isfinite(d) | (d > factor * med)
    return flag


class MirrorSlopeModel:
    """The slopes (2, N, N) nm/subap the WFS sees of the mirrors' commands: an interaction model.

    Tweeter: Fried slopes of the pixel commands on the subaperture corners, periodic (pixel
    ``(y, x)`` on corner ``(y, x)``); woofer: each actuator's slopes (``woofer_sx``, ``woofer_sy``
    (n_act, N, N), e.g. Fried slopes of its influence function on corners 0..N); tip/tilt mirror:
    a plane of its command's slopes. POL slopes are the measured slopes plus these for the
    commands in force. Built from the loop's own mirror models, or measured (``pfc calibrate``,
    :class:`pfc_core.calibration.InteractionModel`): then the tweeter is a measured kernel
    around each pixel and the tip/tilt mirror two measured slope maps.

    Parameters
    ----------
    woofer_sx, woofer_sy : (n_act, N, N)
        Slopes per nm of each woofer actuator.
    aperture : (N, N) bool, optional
        The slopes are zero outside.
    tweeter_kernel : (2, K, K), optional
        Measured slopes around a pixel poked with 1 nm (``kernel[a, r + dy, r + dx]`` at
        subaperture ``pixel + (dy, dx)``, periodic); None: the Fried model.
    tip_tilt_slopes : (2, 2, N, N), optional
        Measured slopes ``[i, a]`` per nm/subap of tip/tilt command ``i``; None: a plane.

    The measured path (either given) runs in numpy: the tweeter's kernel is applied as its
    transfer function (two real FFTs and an inverse pair per call), the tip/tilt maps as two
    more columns of the woofer's matrix. Without them the model is the built-in one, unchanged.
    """

    def __init__(self, woofer_sx: np.ndarray, woofer_sy: np.ndarray, aperture: np.ndarray | None = None, *,
                 tweeter_kernel: np.ndarray | None = None, tip_tilt_slopes: np.ndarray | None = None) -> None:
        wx = np.asarray(woofer_sx, float)
        wy = np.asarray(woofer_sy, float)
        if wx.ndim != 3 or wx.shape != wy.shape or wx.shape[1] != wx.shape[2]:
            raise ValueError(f"woofer slopes must be two (n_act, N, N) arrays, got {wx.shape} and {wy.shape}")
        self.n = n = wx.shape[1]
        self.n_act = wx.shape[0]
        self._w = np.ascontiguousarray(np.stack([wx, wy], axis=1).reshape(wx.shape[0], 2 * n * n).T)  # (2N^2, n_act)
        self._ap = None if aperture is None or np.all(aperture) else np.asarray(aperture, bool)
        self._c = np.zeros((n + 1, n + 1))
        self.measured = tweeter_kernel is not None or tip_tilt_slopes is not None
        if self.measured:
            self._setup_measured(tweeter_kernel, tip_tilt_slopes)
            self._kernel = None
            return
        # compiled: the woofer's slopes from BLAS, the rest in one pass (pfc_core._kernels)
        self._kernel = _kernels.entry("mirror_slopes") if _kernels.enabled() else None
        if self._kernel is not None:
            self._wbuf = np.zeros((2, n, n))
            self._wbuf_flat = self._wbuf.reshape(-1)
            self._k_ap = np.ones((n, n)) if self._ap is None else self._ap.astype(float)
            self._k_tt = np.zeros(2)

    def _setup_measured(self, tweeter_kernel, tip_tilt_slopes) -> None:
        """The measured path's matrices: the tweeter kernel's transfer function, tip/tilt as two more columns."""
        n = self.n
        if tweeter_kernel is None:
            from pfc_core.calibration import fried_kernel  # noqa: PLC0415 - calibration imports lmmse lazily too

            tweeter_kernel = fried_kernel(1)
        k = np.asarray(tweeter_kernel, float)
        if k.ndim != 3 or k.shape[0] != 2 or k.shape[1] != k.shape[2] or k.shape[1] % 2 != 1 or k.shape[1] > n:
            raise ValueError(f"tweeter kernel must be (2, K, K) with K odd and <= {n}, got {k.shape}")
        r = k.shape[1] // 2
        full = np.zeros((2, n, n))
        d = np.arange(-r, r + 1) % n
        full[:, d[:, None], d[None, :]] = k  # periodic: the offset (dy, dx) at (dy mod N, dx mod N)
        self._tw_h = np.fft.rfft2(full)  # (2, N, N//2+1): slopes = irfft2(rfft2(c) H), a periodic convolution
        if tip_tilt_slopes is None:
            tt = np.zeros((2, 2, n, n))
            tt[0, 0] = tt[1, 1] = 1.0  # a plane of the command's slopes
        else:
            tt = np.asarray(tip_tilt_slopes, float)
            if tt.shape != (2, 2, n, n):
                raise ValueError(f"tip/tilt slopes must be (2, 2, {n}, {n}), got {tt.shape}")
        self._w = np.ascontiguousarray(np.concatenate([self._w, tt.reshape(2, 2 * n * n).T], axis=1))
        self._cmd = np.zeros(self._w.shape[1])  # woofer command then tip/tilt command

    def _measured_slopes_into(self, woofer_command, tweeter_command, tip_tilt_command, out: np.ndarray) -> np.ndarray:
        n = self.n
        t = np.asarray(tweeter_command, float)
        if t.shape != (n, n):
            raise ValueError(f"tweeter command has shape {t.shape}, expected {(n, n)}")
        cmd = self._cmd
        cmd[: self.n_act] = woofer_command
        if tip_tilt_command is None:
            cmd[self.n_act:] = 0.0
        else:
            cmd[self.n_act:] = tip_tilt_command[:2]
        out.reshape(-1)[:] = self._w @ cmd
        out += np.fft.irfft2(np.fft.rfft2(t)[None] * self._tw_h, s=(n, n))
        if self._ap is not None:
            out *= self._ap
        return out

    def slopes_into(self, woofer_command, tweeter_command, tip_tilt_command, out: np.ndarray) -> np.ndarray:
        """Write the slopes of these commands into ``out`` (2, N, N); ``tip_tilt_command`` may be None."""
        if self.measured:
            return self._measured_slopes_into(woofer_command, tweeter_command, tip_tilt_command, out)
        n = self.n
        if (self._kernel is not None and isinstance(out, np.ndarray) and out.dtype == np.float64
                and out.shape == (2, n, n) and out.flags.c_contiguous and out.flags.writeable):
            t = np.ascontiguousarray(tweeter_command, dtype=float)
            if t.shape != (n, n):
                raise ValueError(f"tweeter command has shape {t.shape}, expected {(n, n)}")
            np.dot(self._w, np.asarray(woofer_command, float), out=self._wbuf_flat)
            use_tt = tip_tilt_command is not None
            if use_tt:
                self._k_tt[0] = tip_tilt_command[0]
                self._k_tt[1] = tip_tilt_command[1]
            self._kernel(t, self._wbuf, self._k_tt, use_tt, self._k_ap, self._ap is not None, out)
            return out
        c = self._c
        c[:n, :n] = tweeter_command
        c[n, :n] = c[0, :n]
        c[:, n] = c[:, 0]
        out[0] = 0.5 * ((c[:n, 1:] - c[:n, :n]) + (c[1:, 1:] - c[1:, :n]))
        out[1] = 0.5 * ((c[1:, :n] - c[:n, :n]) + (c[1:, 1:] - c[:n, 1:]))
        out.reshape(-1)[:] += self._w @ np.asarray(woofer_command, float)
        if tip_tilt_command is not None:
            out[0] += tip_tilt_command[0]
            out[1] += tip_tilt_command[1]
        if self._ap is not None:
            out *= self._ap
        return out

    def slopes_batch(self, woofer_commands: np.ndarray, tweeter_commands: np.ndarray,
                     tip_tilt_commands: np.ndarray | None) -> np.ndarray:
        """The slopes (K, 2, N, N) nm/subap of K frames' commands at once (what :meth:`slopes_into` gives each).

        For a consumer off the frame path (the telemetry publisher makes the POL slopes of a
        block with it): one matrix product and a few whole-array operations instead of K calls.

        Parameters
        ----------
        woofer_commands : (K, n_act)
        tweeter_commands : (K, N, N)
        tip_tilt_commands : (K, 2), or None for no tip/tilt mirror
        """
        n = self.n
        w = np.asarray(woofer_commands, float).reshape(-1, self.n_act)
        t = np.asarray(tweeter_commands, float)
        k = w.shape[0]
        if t.shape != (k, n, n):
            raise ValueError(f"tweeter commands have shape {t.shape}, expected {(k, n, n)}")
        tt = None if tip_tilt_commands is None else np.asarray(tip_tilt_commands, float).reshape(k, 2)
        if self.measured:
            cmd = np.zeros((k, self._w.shape[1]))
            cmd[:, : self.n_act] = w
            if tt is not None:
                cmd[:, self.n_act:] = tt
            out = (cmd @ self._w.T).reshape(k, 2, n, n)
            out += np.fft.irfft2(np.fft.rfft2(t)[:, None] * self._tw_h[None], s=(n, n))
        else:
            # the periodic Fried slopes of slopes_into, every frame at once: corners padded as c[n] = c[0]
            c = np.empty((k, n + 1, n + 1))
            c[:, :n, :n] = t
            c[:, n, :n] = t[:, 0]
            c[:, :, n] = c[:, :, 0]
            c00, c01, c10, c11 = c[:, :n, :n], c[:, :n, 1:], c[:, 1:, :n], c[:, 1:, 1:]
            out = np.empty((k, 2, n, n))
            np.subtract(c01, c00, out=out[:, 0])
            out[:, 0] += c11
            out[:, 0] -= c10
            out[:, 0] *= 0.5
            np.subtract(c10, c00, out=out[:, 1])
            out[:, 1] += c11
            out[:, 1] -= c01
            out[:, 1] *= 0.5
            if getattr(self, "_w_rows", None) is None:
                # (n_act, 2N^2) contiguous: the batch's product reads it row by row (the transposed view is ~20x slower)
                self._w_rows = np.ascontiguousarray(self._w.T)
            out.reshape(k, -1)[:] += w @ self._w_rows
            if tt is not None:
                out += tt[:, :, None, None]
        if self._ap is not None:
            out *= self._ap
        return out


# --------------------------------------------------------------------------- the coefficient set
@dataclass(frozen=True, eq=False)
class LmmseCoefficients:
    """Trained weights of the flow-following slope predictor: a plain, serialisable, validated value.

    Attributes
    ----------
    version : int
        Monotonic version number, assigned by the publisher.
    kind : str
        ``"lmmse"``.
    n : int
        Grid size ``N``.
    delay_frames : int
        Loop delay ``D`` = prediction horizon (frames).
    geometry : str
        The reconstructor's geometry (its forward model makes the slopes).
    velocity_subap_per_frame : (vx, vy)
        Wind the windows were steered by (metadata; ``shifts`` holds what is used).
    shifts : (p, 2) int
        Upwind window centres ``(dy, dx)`` per lag (:func:`lag_shifts`).
    class_map : (N, N) int
        Weight set of each subaperture (:func:`subaperture_classes`).
    weights : (C, 2, R) float32
        Per class: the x and y predictions' weights over ``R = p * 18`` regressors
        (:func:`window_index` order).
    weights_single : (C, 2, 18) float32
        The one-frame predictor (lag 0 only) used after a jump.
    measurement_gain : (N, N//2+1) float
        Plant gain per mode ``g`` (the POL is ``r + g d[n-D]``).
    aperture : (N, N) bool
        Subapertures the tip/tilt mean is taken over.
    ridge : float
        Ridge parameter it was trained with (relative to the mean regressor power).
    slope_source : {"modal", "measured"}
        What it was trained on, and so what it must be run on: ``"modal"``, the slopes the POL
        modes make through the reconstructor's forward model plus the tilt POL (:func:`pol_slopes`);
        ``"measured"``, the measured slopes plus the mirrors' modelled slopes of the commands in
        force (:class:`MirrorSlopeModel`, given by the fast loop, :meth:`LmmseController.observe_pol_slopes`).
    training : dict
        Metadata: frames, samples, held-out fit, seconds.
    source, created_unix
        Free text and creation time.
    """

    version: int
    kind: str
    n: int
    delay_frames: int
    geometry: str
    velocity_subap_per_frame: tuple[float, float]
    shifts: np.ndarray
    class_map: np.ndarray
    weights: np.ndarray
    weights_single: np.ndarray
    measurement_gain: np.ndarray
    aperture: np.ndarray
    ridge: float = 0.0
    training: dict = field(default_factory=dict)
    source: str = ""
    created_unix: float = field(default_factory=time.time)
    delay_fraction: float = 0.0
    slope_source: str = "modal"
    tip_tilt = None  # the tilt comes from the predicted slopes (no separate tilt LQG)

    @property
    def predicts_tilt(self) -> bool:
        """True if it was trained on slopes holding the tilt; else the loop keeps its own tilt loop."""
        return bool(self.training.get("tilt", True))

    @property
    def history_frames(self) -> int:
        return int(np.shape(self.shifts)[0])

    @property
    def n_classes(self) -> int:
        return int(np.shape(self.weights)[0])

    @property
    def wind_layers(self) -> tuple[WindLayer, ...]:
        """The steering wind as one layer (metadata, for status displays)."""
        return (WindLayer(tuple(self.velocity_subap_per_frame), 1.0),)

    @property
    def n_layers(self) -> int:
        return 1

    def with_version(self, version: int) -> "LmmseCoefficients":
        return replace(self, version=int(version))

    @property
    def controlled(self) -> np.ndarray:
        """Modes the controller commands: seen by the FTR and a measurement gain >= :data:`MIN_MEASUREMENT_GAIN`."""
        grid = FourierGrid(int(self.n))
        gx, gy = slope_filters(grid, self.geometry)
        seen = (np.abs(gx) ** 2 + np.abs(gy) ** 2) > 1e-12
        return seen & (np.asarray(self.measurement_gain, float) >= MIN_MEASUREMENT_GAIN)

    # ------------------------------------------------------------------ transfer views
    def interior_class(self) -> int:
        """The class holding the most subapertures (the interior)."""
        return int(np.argmax(np.bincount(np.asarray(self.class_map).ravel(), minlength=self.n_classes)))

    def modal_response(self, klass: int | None = None) -> np.ndarray:
        """``P_j`` (p, N, N//2+1) complex: the predicted POL mode per unit POL mode at lag ``j``.

        A spatially invariant view of class ``klass`` (default the interior):
        ``pol_hat[n+D] = sum_j P_j pol[n-j]`` for modes away from the edges.
        """
        grid = FourierGrid(int(self.n))
        n = grid.n
        gx, gy = slope_filters(grid, self.geometry)
        g2 = np.abs(gx) ** 2 + np.abs(gy) ** 2
        seen = g2 > 1e-12
        hx = np.where(seen, np.conj(gx) / np.where(seen, g2, 1.0), 0.0)
        hy = np.where(seen, np.conj(gy) / np.where(seen, g2, 1.0), 0.0)
        c = self.interior_class() if klass is None else int(klass)
        p = self.history_frames
        w = np.asarray(self.weights[c], float).reshape(2, p, 2, WINDOW, WINDOW)  # (out, lag, in, a, b)
        off = np.arange(WINDOW) - WINDOW // 2
        k = grid.k.astype(float)
        l = grid.l.astype(float)
        g = (gx, gy)
        out = np.zeros((p, *grid.half_shape), complex)
        for j in range(p):
            dy, dx = (int(s) for s in self.shifts[j])
            ph_a = np.exp(2j * np.pi * l[None] * (off[:, None, None] - dy) / n)  # (3, ...)
            ph_b = np.exp(2j * np.pi * k[None] * (off[:, None, None] - dx) / n)
            shift = ph_a[:, None] * ph_b[None, :]  # (3, 3, ...)
            for o, h in ((0, hx), (1, hy)):
                for i in range(2):
                    a_oij = np.tensordot(w[o, j, i], shift, axes=([0, 1], [0, 1]))
                    out[j] += h * a_oij * g[i]
        return out

    def polynomials(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of the controller ``d = C(z) r`` per mode (interior view), in ``x = z^-1``.

        With its own POL, ``d = P(z) (r + g z^-D d) / g``: ``C = (P / g) / (1 - z^-D P)``.
        """
        P = self.modal_response()
        ctl = self.controlled
        g = np.asarray(self.measurement_gain, float)
        p, d = self.history_frames, int(self.delay_frames)
        num = np.where(ctl, P / np.where(ctl, g, 1.0), 0.0)
        den = np.zeros((p + d, *P.shape[1:]), complex)
        den[0] = 1.0
        den[d:] = -np.where(ctl, P, 0.0)
        return num, den

    # ------------------------------------------------------------------ validation
    def validate(self, n: int | None = None, delay_frames: int | None = None, *, plant_gain=None) -> None:
        """Raise :class:`pfc_core.coefficients.CoefficientError` with a reason if the set must not be used.

        Checks the kind, sizes and the running loop's ``n`` / ``delay_frames``,
        array shapes and finiteness, the class map, and the closed-loop
        stability of the interior class's per-mode response for the plant
        ``plant_gain`` (default the set's measurement gain) and for that plant
        with the gain errors of :data:`GAIN_GUARD`.
        """
        if self.kind != KIND:
            raise CoefficientError(f"kind must be {KIND!r}, got {self.kind!r}")
        if not isinstance(self.version, (int, np.integer)) or self.version < 0:
            raise CoefficientError(f"version must be a non-negative integer, got {self.version!r}")
        if not isinstance(self.n, (int, np.integer)) or self.n < 4 or self.n % 2:
            raise CoefficientError(f"grid size n must be an even integer >= 4, got {self.n!r}")
        if n is not None and n != self.n:
            raise CoefficientError(f"coefficient set is for a {self.n}x{self.n} grid, the loop runs {n}x{n}")
        if not isinstance(self.delay_frames, (int, np.integer)) or not 1 <= self.delay_frames <= 3:
            raise CoefficientError(f"delay_frames must be 1, 2 or 3, got {self.delay_frames!r}")
        if delay_frames is not None and delay_frames != self.delay_frames:
            raise CoefficientError(
                f"coefficient set was designed for a {self.delay_frames}-frame delay, the loop runs {delay_frames}")
        if self.slope_source not in ("modal", "measured"):
            raise CoefficientError(f"slope_source must be 'modal' or 'measured', got {self.slope_source!r}")
        if self.geometry not in _GEOMETRIES:
            raise CoefficientError(f"geometry must be one of {_GEOMETRIES}, got {self.geometry!r}")
        if plant_gain is None and self.__dict__.get("_accepted", False):
            return
        nn = int(self.n)
        half = FourierGrid(nn).half_shape
        shifts = np.asarray(self.shifts)
        if shifts.ndim != 2 or shifts.shape[1] != 2 or not 1 <= shifts.shape[0] <= 64:
            raise CoefficientError(f"shifts has shape {shifts.shape}, expected (p, 2) with 1 <= p <= 64")
        if not np.issubdtype(shifts.dtype, np.integer) or np.any(np.abs(shifts) > nn):
            raise CoefficientError(f"shifts must be integers within +-{nn}")
        p = shifts.shape[0]
        cm = np.asarray(self.class_map)
        w = np.asarray(self.weights)
        w1 = np.asarray(self.weights_single)
        r = p * 2 * WINDOW * WINDOW
        if cm.shape != (nn, nn) or not np.issubdtype(cm.dtype, np.integer):
            raise CoefficientError(f"class_map must be an ({nn}, {nn}) integer array, got {cm.shape} {cm.dtype}")
        if w.ndim != 3 or w.shape[1:] != (2, r) or w.shape[0] < 1:
            raise CoefficientError(f"weights has shape {w.shape}, expected (C, 2, {r})")
        if w1.shape != (w.shape[0], 2, 2 * WINDOW * WINDOW):
            raise CoefficientError(f"weights_single has shape {w1.shape}, expected ({w.shape[0]}, 2, 18)")
        if cm.min() < 0 or cm.max() >= w.shape[0]:
            raise CoefficientError(f"class_map refers to classes outside 0..{w.shape[0] - 1}")
        g = np.asarray(self.measurement_gain)
        if g.shape != half or not np.issubdtype(g.dtype, np.floating):
            raise CoefficientError(f"measurement_gain must be a real {half} array")
        ap = np.asarray(self.aperture)
        if ap.shape != (nn, nn) or ap.dtype != bool or not ap.any():
            raise CoefficientError(f"aperture must be a non-empty ({nn}, {nn}) bool array")
        for name, arr in (("weights", w), ("weights_single", w1), ("measurement_gain", g)):
            if not np.all(np.isfinite(arr)):
                raise CoefficientError(f"{name} has {int(np.count_nonzero(~np.isfinite(arr)))} non-finite value(s)")
        if np.any(g < 0):
            raise CoefficientError("measurement_gain must be >= 0")
        v = np.asarray(self.velocity_subap_per_frame, float)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise CoefficientError("velocity_subap_per_frame must be two finite numbers")
        base = g if plant_gain is None else np.broadcast_to(np.asarray(plant_gain, float), half)
        num, den = self.polynomials()
        ctl = self.controlled
        for factor in (1.0, *GAIN_GUARD):
            poles = transfer.closed_loop_poles(num[:, ctl], den[:, ctl], int(self.delay_frames), factor * base[ctl])
            radius = np.abs(poles).max(axis=-1) if poles.shape[-1] else np.zeros(poles.shape[:-1])
            if np.any(radius >= 1.0 - 1e-9):
                grid = FourierGrid(nn)
                worst = int(np.argmax(radius))
                raise CoefficientError(
                    f"closed loop unstable with a plant gain x{factor:g} in {int((radius >= 1 - 1e-9).sum())} "
                    f"mode(s); worst k={grid.k[ctl][worst]}, l={grid.l[ctl][worst]}, |z| = {radius[worst]:.6g}")
        if plant_gain is None:
            for name in ("shifts", "class_map", "weights", "weights_single", "measurement_gain", "aperture"):
                arr = getattr(self, name)
                if isinstance(arr, np.ndarray):
                    arr.setflags(write=False)
            object.__setattr__(self, "_accepted", True)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if state.get("_accepted"):
            for name in ("shifts", "class_map", "weights", "weights_single", "measurement_gain", "aperture"):
                arr = self.__dict__.get(name)
                if isinstance(arr, np.ndarray):
                    arr.setflags(write=False)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """Plain Python scalars and numpy arrays (``services.wire`` encodes it)."""
        return {
            "version": int(self.version),
            "kind": str(self.kind),
            "n": int(self.n),
            "delay_frames": int(self.delay_frames),
            "geometry": str(self.geometry),
            "velocity_subap_per_frame": [float(c) for c in self.velocity_subap_per_frame],
            "shifts": np.ascontiguousarray(self.shifts, dtype=np.int64),
            "class_map": np.ascontiguousarray(self.class_map, dtype=np.int64),
            "weights": np.ascontiguousarray(self.weights, dtype=np.float32),
            "weights_single": np.ascontiguousarray(self.weights_single, dtype=np.float32),
            "measurement_gain": np.ascontiguousarray(self.measurement_gain, dtype=np.float64),
            "aperture": np.ascontiguousarray(self.aperture, dtype=bool),
            "ridge": float(self.ridge),
            "slope_source": str(self.slope_source),
            "training": {str(k): v for k, v in self.training.items()},
            "source": str(self.source),
            "created_unix": float(self.created_unix),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "LmmseCoefficients":
        """Inverse of :meth:`to_dict`; raises :class:`CoefficientError` on missing or malformed fields."""
        required = ("version", "kind", "n", "delay_frames", "geometry", "velocity_subap_per_frame", "shifts",
                    "class_map", "weights", "weights_single", "measurement_gain", "aperture")
        missing = [k for k in required if k not in d]
        if missing:
            raise CoefficientError(f"lmmse coefficient set is missing field(s): {', '.join(missing)}")
        try:
            v = tuple(float(c) for c in d["velocity_subap_per_frame"])
            training = d.get("training", {})
            return cls(
                version=int(d["version"]), kind=str(d["kind"]), n=int(d["n"]), delay_frames=int(d["delay_frames"]),
                geometry=str(d["geometry"]), velocity_subap_per_frame=v,
                shifts=np.asarray(d["shifts"], dtype=np.int64), class_map=np.asarray(d["class_map"], dtype=np.int64),
                weights=np.asarray(d["weights"], dtype=np.float32),
                weights_single=np.asarray(d["weights_single"], dtype=np.float32),
                measurement_gain=np.asarray(d["measurement_gain"], dtype=np.float64),
                aperture=np.asarray(d["aperture"], dtype=bool), ridge=float(d.get("ridge", 0.0)),
                slope_source=str(d.get("slope_source", "modal")),
                training=dict(training) if isinstance(training, dict) else {},
                source=str(d.get("source", "")), created_unix=float(d.get("created_unix", time.time())),
            )
        except (TypeError, ValueError) as exc:
            raise CoefficientError(f"invalid lmmse coefficient set: {exc}") from None


# --------------------------------------------------------------------------- training
def train_lmmse(
    pol_modes: np.ndarray,
    tilt_pol: np.ndarray | None,
    *,
    velocity_subap_per_frame,
    delay_frames: int,
    measurement_gain: np.ndarray,
    history_frames: int = 16,
    geometry: str = "mod-hud",
    aperture: np.ndarray | None = None,
    ridge: float = 1e-3,
    max_samples_per_class: int = 40000,
    exclude: np.ndarray | None = None,
    seed: int = 0,
    version: int = 0,
    source: str = "",
    slopes: np.ndarray | None = None,
) -> LmmseCoefficients:
    """Fit the predictor on POL telemetry by ridge least squares.

    Parameters
    ----------
    pol_modes : (T, N, N//2+1) complex
        POL modes of consecutive frames (the loop's ``pol_modes``).
    tilt_pol : (T, 2) float or None
        The tilt POL (mean slopes removed by the FTR plus the tilt command in
        force), nm/subap; None: no tilt.
    velocity_subap_per_frame : (vx, vy)
        Wind the windows follow (from the wind ID).
    delay_frames : int
        ``D``: the prediction horizon.
    measurement_gain : (N, N//2+1)
        The loop's ``g`` (kept with the set).
    history_frames : int
        ``p``, frames of history per prediction.
    ridge : float
        Tikhonov weight relative to the mean regressor power (``lambda = ridge trace(G) / R``).
    max_samples_per_class : int
        Random subset of (frame, subaperture) samples per class (cost control).
    exclude : (T,) bool, optional
        Frames to leave out (with the samples whose window spans them);
        default :func:`find_discontinuities` (resets, glitches). Samples spanning
        a flagged frame's jump are always left out.
    slopes : (T, 2, N, N), optional
        POL slopes measured with an interaction model (the fast loop's
        :attr:`pfc_core.loop.FastLoop.pol_slopes`): the set is then of ``slope_source``
        "measured"; else they are made from the modes (:func:`pol_slopes`, "modal").

    Returns
    -------
    LmmseCoefficients
        Not yet validated; ``training`` holds the sample counts, the fit's
        relative residual on held-out samples and the seconds it took.
    """
    # one BLAS thread: on a shared machine a multi-threaded BLAS spends its time waiting for cores
    # (docs/BENCHMARKS.md)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return _train(pol_modes, tilt_pol, velocity_subap_per_frame, delay_frames, measurement_gain, history_frames,
                      geometry, aperture, ridge, max_samples_per_class, exclude, seed, version, source, slopes)


def _train(pol_modes, tilt_pol, velocity_subap_per_frame, delay_frames, measurement_gain, history_frames, geometry,
           aperture, ridge, max_samples_per_class, exclude, seed, version, source, slopes) -> LmmseCoefficients:
    t0 = time.perf_counter()
    pol_modes = np.asarray(pol_modes)
    T, n = pol_modes.shape[0], pol_modes.shape[-2]
    p, h = int(history_frames), int(delay_frames)
    if not 1 <= p <= 64:
        raise ValueError(f"history_frames must be in 1..64, got {history_frames}")
    S = pol_slopes(pol_modes, tilt_pol, geometry) if slopes is None else np.asarray(slopes, np.float32)
    if T < p + h + 8:
        raise ValueError(f"need at least {p + h + 8} frames of POL to train, got {T}")
    shifts = lag_shifts(velocity_subap_per_frame, h, p)
    ap = np.ones((n, n), bool) if aperture is None else np.asarray(aperture, bool)
    classes = subaperture_classes(n, shifts, None if aperture is None else ap)
    idx = window_index(n, shifts)  # (N*N, R)
    R = idx.shape[1]
    r1 = 2 * WINDOW * WINDOW
    jumps = find_discontinuities(S)
    bad = jumps.copy() if exclude is None else (jumps | np.asarray(exclude, bool))
    # sample at time t uses frames t-p+1 .. t+h; a flagged frame f spoils it when t-p+1 <= f <= t+h
    # (a jump at f is between f-1 and f, an excluded frame is itself bad: both spoil the window holding f)
    cum = np.concatenate([[0], np.cumsum(bad)])
    ts = np.arange(p - 1, T - h)
    spoiled = (cum[ts + h + 1] - cum[ts - p + 1]) > 0
    ts = ts[~spoiled]
    if ts.size < 4:
        raise ValueError("no training samples left after excluding discontinuities")
    Sf = S.reshape(T, 2 * n * n)
    lag_of = np.repeat(np.arange(p), R // p)  # (R,)
    sp_idx = idx - lag_of[None, :] * (2 * n * n)  # spatial part, (N*N, R)
    rng = np.random.default_rng(seed)
    n_cls = int(classes.max()) + 1
    W = np.zeros((n_cls, 2, R), np.float32)
    W1 = np.zeros((n_cls, 2, r1), np.float32)
    flat_cls = classes.ravel()
    held_num = held_den = 0.0
    counts = []
    per_class: list[float | None] = []
    for c in range(n_cls):
        subs = np.flatnonzero(flat_cls == c)
        total = ts.size * subs.size
        m = int(min(total, max_samples_per_class))
        pick = rng.choice(total, size=m, replace=False) if m < total else np.arange(total)
        tm = ts[pick // subs.size]
        sm = subs[pick % subs.size]
        X = Sf[tm[:, None] - lag_of[None, :], sp_idx[sm]]  # (m, R) float32
        Y = np.stack([Sf[tm + h, sm], Sf[tm + h, n * n + sm]], axis=1)  # (m, 2)
        # 1/8 of the samples held out to report the fit (never used in it)
        hold = np.zeros(m, bool)
        hold[::8] = True
        if m < 64:
            hold[:] = False
        Xf, Yf = X[~hold], Y[~hold]
        G = (Xf.T @ Xf).astype(np.float64)
        B = (Xf.T @ Yf).astype(np.float64)
        lam = float(ridge) * max(np.trace(G), 1e-30) / R
        W[c] = _ridge_solve(G, B, lam).T
        G1 = G[:r1, :r1]
        lam1 = float(ridge) * max(np.trace(G1), 1e-30) / r1
        W1[c] = _ridge_solve(G1, B[:r1], lam1).T
        if hold.any():
            e = Y[hold] - X[hold] @ W[c].T
            num = float(np.sum(e.astype(np.float64) ** 2))
            den = float(np.sum(Y[hold].astype(np.float64) ** 2))
            held_num += num
            held_den += den
            per_class.append(num / den if den else None)
        else:
            per_class.append(None)
        counts.append(int(m))
    training = {
        "frames": int(T), "samples_used_frames": int(ts.size), "discontinuities": int(jumps.sum()),
        # whether the slopes it learned from held the tilt: only then may it drive the tip/tilt mirror
        "tilt": bool(slopes is not None or tilt_pol is not None),
        "samples_per_class": counts, "heldout_relative_residual": (held_num / held_den) if held_den else None,
        "heldout_relative_residual_per_class": per_class,
        "seconds": time.perf_counter() - t0,
    }
    v = tuple(float(x) for x in velocity_subap_per_frame)
    return LmmseCoefficients(
        version=int(version), kind=KIND, n=int(n), delay_frames=h, geometry=geometry, velocity_subap_per_frame=v,
        shifts=shifts, class_map=classes, weights=W, weights_single=W1,
        measurement_gain=np.ascontiguousarray(np.asarray(measurement_gain, float)), aperture=ap,
        ridge=float(ridge), training=training, source=source,
        slope_source="modal" if slopes is None else "measured",
    )


def _ridge_solve(G: np.ndarray, B: np.ndarray, lam: float) -> np.ndarray:
    """``(G + lam I)^-1 B`` (Cholesky; least squares when ``lam`` is 0 and ``G`` is singular)."""
    import scipy.linalg as sla

    A = G + lam * np.eye(G.shape[0])
    try:
        return sla.cho_solve(sla.cho_factor(A, lower=True, check_finite=False), B, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return np.linalg.lstsq(A, B, rcond=None)[0]


# --------------------------------------------------------------------------- the controller
class _TiltFromSlopes:
    """The tilt loop's stand-in: returns the mean of the predicted slopes the main step made.

    :class:`pfc_core.loop.FastLoop` calls it after the main controller's step
    (``tip_tilt_controller``), as it does a tilt LQG.
    """

    kind = "lmmse-tilt"

    def __init__(self, owner: "LmmseController") -> None:
        self._owner = owner

    def step(self, tx: float, ty: float) -> np.ndarray:
        return self._owner._tilt_out

    def reset(self) -> None:
        self._owner._tilt_ring[...] = 0.0

    def start_from(self, command) -> None:
        self._owner._tilt_ring[...] = np.asarray(command, float)[None, :]
        self._owner._tilt_out[:] = np.asarray(command, float)


class LmmseController:
    """The flow-following slope predictor as a controller (``step(residual_modes) -> command_modes``).

    Same contract as :class:`pfc_core.controllers.LeakyIntegrator` and
    :class:`pfc_core.controllers.PredictiveController`: half-plane residual in,
    position command out (an internal buffer, valid until the next step). Unlike
    theirs, the numpy path's step allocates a few grid-size temporaries (its gather, the FFTs);
    the compiled path (:mod:`pfc_core._kernels`) allocates nothing. The tilt: the loop
    passes the frame's removed mean slopes with :meth:`observe_tip_tilt` before
    :meth:`step`, and takes the predicted tilt from :attr:`tip_tilt_controller`
    after it (without them the tilt POL is taken as zero).

    Parameters
    ----------
    coefficients : LmmseCoefficients
        A validated set; any other raises :class:`CoefficientError`.
    """

    kind = KIND

    @property
    def wants_pol_slopes(self) -> bool:
        """True for a set trained on measured POL slopes: the loop should give them (observe_pol_slopes)."""
        return self.coefficients.slope_source == "measured"

    def __init__(self, coefficients: LmmseCoefficients) -> None:
        if not isinstance(coefficients, LmmseCoefficients):
            raise CoefficientError(f"expected LmmseCoefficients, got {type(coefficients).__name__}")
        require_validated(coefficients)
        cs = coefficients
        self.coefficients = cs
        self.n = n = int(cs.n)
        self.delay_frames = D = int(cs.delay_frames)
        self.delay_fraction = 0.0
        self.version = int(cs.version)
        grid = FourierGrid(n)
        self._half = grid.half_shape
        self.measurement_gain = np.asarray(cs.measurement_gain, float).copy()
        self.controlled = cs.controlled
        self._p = p = cs.history_frames
        gx, gy = slope_filters(grid, cs.geometry)
        g2 = np.abs(gx) ** 2 + np.abs(gy) ** 2
        seen = g2 > 1e-12
        inv_g = np.where(self.controlled, 1.0 / np.where(self.controlled, self.measurement_gain, 1.0), 0.0)
        self._g_fwd = np.ascontiguousarray(np.stack([gx, gy]))  # modes -> slopes
        # slopes -> command: the FTR's combination divided by g (zero where not commanded)
        self._h_cmd = np.ascontiguousarray(np.stack([np.where(seen, np.conj(gx) / np.where(seen, g2, 1.0), 0.0),
                                                     np.where(seen, np.conj(gy) / np.where(seen, g2, 1.0), 0.0)])
                                           * inv_g)
        self._gain_c = self.measurement_gain.astype(complex)
        cls = np.asarray(cs.class_map).ravel()
        compiled = _kernels.enabled()
        if not compiled:  # the numpy path's gather tables and per-subaperture weights
            idx = window_index(n, cs.shifts)
            self._idx = idx  # (N*N, R) into the (p, 2, N, N) history
            self._idx1 = np.ascontiguousarray(idx[:, : 2 * WINDOW * WINDOW])
            self._w = np.ascontiguousarray(np.asarray(cs.weights, np.float32)[cls])  # (N*N, 2, R)
            self._w1 = np.ascontiguousarray(np.asarray(cs.weights_single, np.float32)[cls])
        ap = np.asarray(cs.aperture, bool)
        self._ap = ap.ravel()
        self._ap_count = float(ap.sum())
        self._ap_mean = np.ascontiguousarray(ap.ravel().astype(np.float32) / self._ap_count)  # tilt = pred @ this
        self._innov = np.zeros((2, n * n), np.float32)
        self._hist = np.zeros((p, 2, n, n), np.float32)
        self._hist_flat = self._hist.reshape(-1)
        self._slopes = np.zeros((2, n, n))
        self._pred = np.zeros((2, n * n), np.float32)
        self._pred_ring = np.zeros((D, 2, n * n), np.float32)  # predictions of frames n .. n+D-1
        self._ring = np.zeros((D, *self._half), complex)  # d[n-D] .. d[n-1]
        self._tilt_ring = np.zeros((D, 2))
        self._head = 0
        self._pol = np.zeros(self._half, complex)
        self._spec = np.zeros((2, *self._half), complex)
        self._spec32 = np.zeros((2, *self._half), np.complex64)
        self._tilt_in = np.zeros(2)
        self._tilt_out = np.zeros(2)
        self._d = np.zeros(self._half, complex)
        # Compiled path (pfc_core._kernels), float32 from the POL spectrum on: a history padded by
        # replicated edges (windows read without clamping) in lag slots, the interior class's weights
        # applied to the whole plane, the other classes' subapertures recomputed as runs (see
        # _kernels._lmmse_predict); its two FFTs run in single precision into the controller's buffers.
        self._k_pred = None
        if compiled:
            self._setup_compiled(cs, cls.reshape(n, n))
        # a set trained without the tilt cannot predict it: the loop's tilt integrator stays in charge
        self.tip_tilt_controller = _TiltFromSlopes(self) if cs.predicts_tilt else None
        self._no_tilt = np.zeros(2)
        self.jumps = 0  # innovation jumps detected (plate resets)
        self._countdown = p - 1
        self._ema = 0.0
        self._frames = 0

    def _setup_compiled(self, cs: LmmseCoefficients, class_map: np.ndarray) -> None:
        """Buffers and tables of the compiled step (:meth:`_step_compiled`)."""
        n, p, D = self.n, self._p, self.delay_frames
        self._k_front = _kernels.entry("lmmse_front")
        self._k_push = _kernels.entry("lmmse_push")
        self._k_pred = _kernels.entry("lmmse_predict")
        self._k_cmd = _kernels.entry("lmmse_command")
        sh = np.ascontiguousarray(cs.shifts, np.int64)
        self._k_shifts = sh
        # margins: the windows reach max(shift) + 1 back and 1 - min(shift) forward
        self._k_top = top = max(0, int(sh[:, 0].max()) + 1)
        self._k_left = left = max(0, int(sh[:, 1].max()) + 1)
        self._k_rows = rows = n + top + max(0, 1 - int(sh[:, 0].min()))
        self._k_size = size = n + left + max(0, 1 - int(sh[:, 1].min()))
        ci = cs.interior_class()
        runs, singles = edge_runs(class_map, ci)
        self._k_runs = np.ascontiguousarray(runs)
        self._k_singles = np.ascontiguousarray(np.stack([singles[:, 0] * size + singles[:, 1], singles[:, 2]], axis=1))
        self._k_hist = np.zeros((p, 2, rows, size), np.float32)
        # a transposed copy for the column runs (there a column is contiguous), kept up to date only
        # in the columns their windows read
        cols = runs[runs[:, 0] == 1, 2]
        reach = np.arange(left - int(sh[:, 1].max()) - 1, left - int(sh[:, 1].min()) + 2)
        self._k_t_cols = np.unique((cols[:, None] + reach[None, :]).ravel()).astype(np.int64)
        self._k_hist_t = np.zeros((p if cols.size else 0, 2, size, rows), np.float32)
        self._k_hist_flat = self._k_hist.reshape(-1)
        self._k_hist_t_flat = self._k_hist_t.reshape(-1)
        self._k_head = 0
        self._k_w = np.ascontiguousarray(cs.weights, np.float32)
        self._k_w1 = np.ascontiguousarray(cs.weights_single, np.float32)
        self._k_w_int = np.ascontiguousarray(self._k_w[ci])
        self._k_w1_int = np.ascontiguousarray(self._k_w1[ci])
        self._k_scratch = np.zeros((2, n * size + max(n, p * 2 * WINDOW * WINDOW)), np.float32)
        self._k_ap = np.ascontiguousarray(self._ap_mean, np.float64)
        self._k_gain = np.ascontiguousarray(self.measurement_gain, np.float64)
        self._k_spec = np.zeros((2, *self._half), np.complex64)
        self._k_slopes = np.zeros((2, n, n), np.float32)
        self._k_tilt = np.zeros(2)
        self._k_pred_slots = list(self._pred_ring.reshape(D, 2, n, n))
        self._k_ring_slots = list(self._ring)
        self._k_tilt_slots = list(self._tilt_ring)

    # ------------------------------------------------------------------ per frame
    def observe_tip_tilt(self, tx: float, ty: float) -> None:
        """The mean slopes (nm/subap) the FTR removed from this frame; call before :meth:`step`."""
        self._tilt_in[0] = tx
        self._tilt_in[1] = ty

    def observe_pol_slopes(self, sx: np.ndarray, sy: np.ndarray) -> None:
        """POL slopes (N, N) nm/subap of this frame, tilt included, measured with an interaction model.

        Call before :meth:`step`; that step then predicts from them instead of from the slopes the
        POL modes make through the reconstructor's forward model (once: the next step goes back).
        """
        if self._k_pred is not None:  # straight into the compiled step's float32 buffer
            np.copyto(self._k_slopes[0], sx, casting="same_kind")
            np.copyto(self._k_slopes[1], sy, casting="same_kind")
            self._ext = self._k_slopes
        else:
            self._ext = np.stack([np.asarray(sx, float), np.asarray(sy, float)])

    _ext = None

    def step(self, residual_modes: np.ndarray) -> np.ndarray:
        if residual_modes.shape != self._half:
            raise CoefficientError(f"residual_modes has shape {residual_modes.shape}, expected {self._half}")
        if self._k_pred is not None:
            if residual_modes.dtype is not _C128 or not residual_modes.flags.c_contiguous:
                residual_modes = np.ascontiguousarray(residual_modes, dtype=_C128)  # the kernel's layout
            return self._step_compiled(residual_modes)
        n, D = self.n, self.delay_frames
        head = self._head
        # POL: r + g d[n-D]; tilt POL: removed mean + tilt command in force
        np.multiply(self._ring[head], self._gain_c, out=self._pol)
        self._pol += residual_modes
        tilt = self._tilt_in + self._tilt_ring[head] if self.tip_tilt_controller is not None else self._no_tilt
        if self._ext is not None:
            s = self._ext
            self._ext = None
            tilt = np.zeros(2)
        else:
            np.multiply(self._g_fwd, self._pol, out=self._spec)
            s = irfft2_into(self._spec, self._slopes)  # (2, N, N), into our buffer
        hist = self._hist
        hist[1:] = hist[:-1]
        hist[0] = s
        hist[0, 0] += tilt[0]
        hist[0, 1] += tilt[1]
        newest = hist[0].reshape(2, -1)
        # innovation against the prediction made D frames ago
        dif = self._innov
        np.subtract(newest, self._pred_ring[head], out=dif, casting="same_kind")
        dif_flat = dif.reshape(-1)
        if self._single_frame(float(np.dot(dif_flat, dif_flat)) / dif_flat.size):
            X = self._hist_flat[self._idx1]
            pred = np.einsum("sr,sor->os", X, self._w1, optimize=False)
        else:
            X = self._hist_flat[self._idx]
            pred = np.einsum("sr,sor->os", X, self._w, optimize=False)
        self._pred_ring[head] = pred
        ps = pred.reshape(2, n, n)
        self._tilt_out[:] = pred @ self._ap_mean
        spec = rfft2_into(ps, self._spec32)
        np.multiply(spec[0], self._h_cmd[0], out=self._d)
        self._d += spec[1] * self._h_cmd[1]
        self._ring[head] = self._d
        self._tilt_ring[head] = self._tilt_out
        self._head = (head + 1) % D
        return self._d

    def _single_frame(self, innovation: float) -> bool:
        """Book this frame's mean squared innovation; True if the one-frame predictor must run (after a jump)."""
        self._frames += 1
        if self._frames > 2 * self.delay_frames + 4 and self._ema > 0 and innovation > JUMP_FACTOR * self._ema:
            self._countdown = self._p - 1
            self.jumps += 1
        else:
            self._ema = innovation if self._ema == 0 else (1 - _EMA) * self._ema + _EMA * innovation
        if self._countdown > 0:
            self._countdown -= 1
            return True
        return False

    def _step_compiled(self, residual_modes: np.ndarray) -> np.ndarray:
        """:meth:`step` in four kernels and two single-precision FFTs (``residual_modes`` complex128, C order)."""
        n, p = self.n, self._p
        head = self._head
        ring = self._k_ring_slots[head]
        tilt = self._k_tilt
        if self._ext is not None:  # the POL slopes are in the buffer already (observe_pol_slopes)
            self._ext = None
            tilt[:] = 0.0
        else:
            self._k_front(residual_modes, ring, self._k_gain, self._g_fwd, self._k_spec)
            irfft2_into(self._k_spec, self._k_slopes)
            if self.tip_tilt_controller is not None:
                np.add(self._tilt_in, self._k_tilt_slots[head], out=tilt)
            else:
                tilt[:] = 0.0
        self._k_head = kh = (self._k_head - 1) % p  # the newest frame's slot
        pred = self._k_pred_slots[head]  # the prediction of this frame, made D frames ago; then of frame n + D
        e = self._k_push(self._k_slopes, tilt, self._k_hist, self._k_hist_t, self._k_t_cols, kh, self._k_top,
                         self._k_left, pred)
        single = self._single_frame(e / (2 * n * n))
        self._k_pred(self._k_hist_flat, self._k_hist_t_flat, self._k_rows, self._k_size, p, kh, 1 if single else p,
                     self._k_shifts, self._k_top, self._k_left, self._k_w1_int if single else self._k_w_int,
                     self._k_w1 if single else self._k_w, self._k_runs, self._k_singles, self._k_scratch, self._k_ap,
                     pred, self._tilt_out)
        rfft2_into(pred, self._k_spec)
        self._k_cmd(self._k_spec, self._h_cmd, self._d, ring)
        self._k_tilt_slots[head][:] = self._tilt_out
        self._head = (head + 1) % self.delay_frames
        return self._d

    def _history(self) -> np.ndarray:
        """The POL slope history (p, 2, N, N) float32, newest first, whichever path keeps it."""
        if self._k_pred is None:
            return self._hist.copy()
        n, p, t, l = self.n, self._p, self._k_top, self._k_left
        return np.stack([self._k_hist[(self._k_head + j) % p, :, t : t + n, l : l + n] for j in range(p)])

    # ------------------------------------------------------------------ between frames
    def reset(self) -> None:
        """Empty history and commands; the one-frame predictor stands in until the history is full again."""
        self._hist[...] = 0.0
        if self._k_pred is not None:
            self._k_hist[...] = 0.0
            self._k_hist_t[...] = 0.0
        self._ring[...] = 0.0
        self._tilt_ring[...] = 0.0
        self._pred_ring[...] = 0.0
        self._tilt_out[:] = 0.0
        self._tilt_in[:] = 0.0
        self._d[...] = 0.0
        self._head = 0
        self._countdown = self._p - 1
        self._ema = 0.0
        self._frames = 0

    def start_from(self, command_modes: np.ndarray) -> None:
        """Bumpless start: the commands in flight are taken as ``command_modes`` (the last one sent).

        The POL of the next ``D`` frames then uses that command instead of the
        exact ones; the history is empty, so the one-frame predictor runs first.
        """
        command_modes = np.asarray(command_modes)
        if command_modes.shape != self._half:
            raise CoefficientError(f"command_modes has shape {command_modes.shape}, expected {self._half}")
        tilt = self._tilt_ring[0].copy()
        self.reset()
        self._ring[...] = np.where(self.controlled, command_modes, 0.0)[None]
        self._tilt_ring[...] = tilt[None]

    def state(self) -> dict[str, np.ndarray]:
        return {"command": self._d.copy(), "history": self._history(), "tilt_command": self._tilt_out.copy()}

    # ------------------------------------------------------------------ transfer views (interior class)
    def polynomials(self):
        return self.coefficients.polynomials()

    def etf(self, freqs_cycles_per_frame) -> np.ndarray:
        num, den = self.polynomials()
        return transfer.etf(num, den, self.delay_frames, freqs_cycles_per_frame, self.measurement_gain)

    def is_stable(self) -> bool:
        try:
            self.coefficients.validate(plant_gain=self.measurement_gain)
        except CoefficientError:
            return False
        return True
