"""Fourier Wind Identification (FWI): pseudo-open-loop telemetry -> frozen-flow layers.

The slow loop's numerics (docs/METHOD.md §4, the paper's section 3.1):

1. per-mode two-sided Welch PSDs of the POL Fourier modes (:mod:`pfc_core.psd`);
2. a noise floor per mode (median over ``|f| >= 3/8`` cycles/frame), hence the
   WFS noise variance per mode ``sigma_v^2 = S * floor``;
3. up to ``max_peaks`` peaks per mode: matched filter with the window's line
   kernel, parabolic refinement, then a fit of the *windowed* AR(1) line shape
   (:func:`pfc_core.psd.window_line_kernel`) giving the peak frequency, ``|alpha|``
   and the line's variance in closed form on an ``|alpha|`` grid; the fitted line
   is subtracted and the search repeats. All modes are processed at once
   (vectorised), no per-mode optimiser;
4. the largest peak within ``static_cut`` of 0 is the static layer;
5. the velocity metric: for a candidate velocity ``v`` a mode is *possible*
   when its predicted frequency ``-(k vx + l vy)/N`` (cycles/frame, sign fixed by
   :mod:`pfc_core.fourier`) is farther than ``low_frequency_cut`` from 0, and
   *matched* when one of its non-static peaks lies within a tolerance of it;
   metric = matched / possible over the detectable modes, each Hermitian pair
   counted once;
6. layers: take the best velocity of the metric map, refine it by least squares
   on the matched peak frequencies, accept it if its metric is above
   ``metric_threshold``, remove the peaks it explains, recompute the map on the
   remaining peaks, repeat up to ``max_layers``.

:func:`model_from_identification` turns the result (or a-priori layers) into the
per-mode Kalman model, and :func:`coefficients_from_identification` designs and
validates the PFC coefficient set, or returns ``None`` with a reason.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np

from pfc_core.fourier import FourierGrid, frozen_flow_frequency
from pfc_core.psd import PsdError, blackman_window, welch_psd

if TYPE_CHECKING:  # pragma: no cover - typing only
    from pfc_core.coefficients import CoefficientSet
    from pfc_core.kalman import ModalModel, WindLayer

__all__ = [
    "WindIdError",
    "IdentifiedLayer",
    "IdentifiedVibration",
    "WindIdResult",
    "mirrored_peaks",
    "alias_frequencies",
    "tilt_nm_per_slope",
    "periodic_component",
    "reset_comb_period",
    "identify_wind",
    "model_from_identification",
    "coefficients_from_identification",
    "DesignOutcome",
    "design_tilt_lqg",
    "line_threshold",
]

ALPHA_MIN = 0.95
ALPHA_MAX = 0.9998  # identified |alpha| are clamped here (docs/METHOD.md P7)


class WindIdError(ValueError):
    """Input that wind identification cannot use; the message says what is wrong."""


@dataclass(frozen=True)
class IdentifiedLayer:
    """One frozen-flow layer found in the telemetry.

    Attributes
    ----------
    velocity_subap_per_frame : (vx, vy)
        Screen velocity toward +x / +y, subapertures/frame.
    metric : float
        Fraction in [0, 1] of the possible (detectable, not too close to 0 Hz)
        modes whose peaks match the layer's frequency plane.
    alpha_magnitude : float
        Median fitted ``|alpha|`` over the matched modes (clamped to
        ``[0.95, 0.9998]``).
    power_fraction : float
        Share of this layer in the summed matched peak variance of all
        identified layers (the layers' shares sum to 1).
    n_matched, n_possible : int
        Counts behind ``metric`` (each Hermitian pair once).
    """

    velocity_subap_per_frame: tuple[float, float]
    metric: float
    alpha_magnitude: float
    power_fraction: float
    n_matched: int
    n_possible: int


@dataclass(frozen=True)
class IdentifiedVibration:
    """A vibration line found in the telemetry, on one target.

    Attributes
    ----------
    frequency_cycles_per_frame : float
        Line frequency ``|f0|`` in (0, 1/2).
    target : "tip", "tilt" or (k, l)
        The tilt axis or the Fourier mode (``k >= 0`` representative) that carries it.
    rms_nm : float
        RMS of the line (nm): over the grid for a Fourier mode, over the pupil for tip/tilt.
    variance : float
        The line's variance in the analysed series' units (``|mode|^2`` or (nm/subap)^2).
    alpha_magnitude : float
        Fitted pole radius of the line (median of its peaks).
    line : int
        Entries with the same ``line`` share one frequency (one line seen on several targets).
    """

    frequency_cycles_per_frame: float
    target: object
    rms_nm: float
    variance: float
    alpha_magnitude: float
    line: int

    def to_dict(self) -> dict:
        t = self.target if isinstance(self.target, str) else [int(self.target[0]), int(self.target[1])]
        return {"frequency_cycles_per_frame": float(self.frequency_cycles_per_frame), "target": t,
                "rms_nm": float(self.rms_nm), "alpha_magnitude": float(self.alpha_magnitude),
                "line": int(self.line)}


@dataclass(frozen=True)
class WindIdResult:
    """Layers found and the per-mode diagnostics behind them.

    Half-plane arrays have shape ``(N, N//2+1)`` (``[l_index, k]``, see
    :mod:`pfc_core.fourier`); peak tables add a trailing axis of length
    ``max_peaks`` with NaN (frequencies, ``|alpha|``) or 0 (power) where no peak
    was found. Powers and variances are in the units of ``|mode|^2`` (the
    unnormalised FFT of the input phase: nm^2 * N^4 for (T, N, N) input).
    """

    n: int
    n_frames: int
    segment_length: int
    frame_rate_hz: float | None
    layers: tuple[IdentifiedLayer, ...]
    message: str
    freqs: np.ndarray  # (S,) cycles/frame, fftfreq order
    psd: np.ndarray  # (S, N, N//2+1) power per bin
    noise_floor: np.ndarray  # (N, N//2+1) power per bin
    noise_variance: np.ndarray  # (N, N//2+1) = S * floor
    mean_power: np.ndarray  # (N, N//2+1) |mean|^2 removed before the PSD (docs/METHOD.md P8)
    signal_variance: np.ndarray  # (N, N//2+1) sum of PSD above the floor
    peak_freq: np.ndarray  # (N, N//2+1, P) cycles/frame (non-static peaks)
    peak_alpha: np.ndarray  # (N, N//2+1, P)
    peak_power: np.ndarray  # (N, N//2+1, P) line variance
    peak_fit_residual: np.ndarray  # (N, N//2+1, P) unexplained fraction of the local power
    static_freq: np.ndarray  # (N, N//2+1), NaN where none
    static_alpha: np.ndarray
    static_power: np.ndarray  # 0 where none
    detectable: np.ndarray  # (N, N//2+1) bool: at least one non-static peak, counted mode
    counted: np.ndarray  # (N, N//2+1) bool: modes used by the metric (controlled, no duplicate/Nyquist)
    metric_map: np.ndarray  # (n_vy, n_vx) metric of the first search (all peaks)
    vx_grid: np.ndarray  # (n_vx,) subap/frame
    vy_grid: np.ndarray  # (n_vy,) subap/frame
    possible: np.ndarray  # (L, N, N//2+1) bool per identified layer
    matched: np.ndarray  # (L, N, N//2+1) bool per identified layer
    matched_peak: np.ndarray  # (L, N, N//2+1) int index into the peak axis, -1 where none
    tolerance_cycles: float
    low_frequency_cut: float
    static_cut: float
    vibrations: tuple[IdentifiedVibration, ...] = ()
    vibration_peak: np.ndarray | None = None  # (N, N//2+1, P) bool: peaks taken as vibration lines
    alias_peak: np.ndarray | None = None  # (N, N//2+1, P) bool: peaks recognised as aliases of a layer
    alias_counts: tuple[int, ...] = ()  # per layer: modes with an alias peak of it
    tip_tilt_psd: np.ndarray | None = None  # (S, 2) PSD of the tilt POL (tip, tilt), when given
    tip_tilt_variance: np.ndarray | None = None  # (2,) open-loop variance of the mean slopes
    tip_tilt_noise_variance: np.ndarray | None = None  # (2,) S x floor
    reset_combs: tuple[tuple[float, float], ...] = ()  # (period frames, tilt power share) masked on tip/tilt

    @property
    def found(self) -> bool:
        """True when at least one layer was identified."""
        return len(self.layers) > 0

    @property
    def freqs_hz(self) -> np.ndarray | None:
        """Bin frequencies in Hz, when the frame rate is known."""
        return None if self.frame_rate_hz is None else self.freqs * self.frame_rate_hz

    @property
    def best_matched(self) -> np.ndarray:
        """Matched mask of the best layer (all False when nothing was found)."""
        if not self.layers:
            return np.zeros(self.noise_floor.shape, dtype=bool)
        return self.matched[0]

    @property
    def best_possible(self) -> np.ndarray:
        """Possible-mode mask of the best layer (all False when nothing was found)."""
        if not self.layers:
            return np.zeros(self.noise_floor.shape, dtype=bool)
        return self.possible[0]

    def dominant_peak_frequency(self) -> np.ndarray:
        """Frequency of each mode's strongest non-static peak (NaN where none): the paper's left panel."""
        p = np.where(np.isfinite(self.peak_freq), self.peak_power, -1.0)
        i = np.argmax(p, axis=-1)
        f = np.take_along_axis(self.peak_freq, i[..., None], axis=-1)[..., 0]
        return np.where(self.detectable | (np.max(p, axis=-1) > 0), f, np.nan)


# --------------------------------------------------------------------------- input handling
def _as_modes(pol: np.ndarray, aperture: np.ndarray | None) -> tuple[np.ndarray, int]:
    a = np.asarray(pol)
    if a.ndim != 3:
        raise WindIdError(
            f"pol must be (T, N, N) real phase or (T, N, N//2+1) complex modes, got shape {a.shape}"
        )
    t, ny, nx = a.shape
    if t < 2:
        raise WindIdError(f"pol has {t} frame(s); wind identification needs a time series")
    if np.iscomplexobj(a):
        n = ny
        if nx != n // 2 + 1:
            raise WindIdError(
                f"complex pol must be half-plane modes (T, N, N//2+1); got {a.shape}, expected (T, {n}, {n // 2 + 1})"
            )
        modes = a
    else:
        if nx != ny:
            raise WindIdError(f"real pol must be square phase frames (T, N, N); got {a.shape}")
        n = ny
        modes = None
    if n < 4 or n % 2:
        raise WindIdError(f"grid size N must be even and >= 4, got {n}")
    if aperture is not None:
        ap = np.asarray(aperture)
        if ap.shape != (n, n):
            raise WindIdError(f"aperture must be ({n}, {n}) to match pol, got {ap.shape}")
        ap = ap.astype(bool)
        if not ap.any():
            raise WindIdError("aperture is empty (no illuminated subaperture)")
    else:
        ap = None
    bad = ~np.isfinite(a).reshape(t, -1).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise WindIdError(f"pol contains NaN or inf in {idx.size} frame(s), first at frame {int(idx[0])}")
    if modes is None:
        phase = a.astype(np.float64, copy=False)
        if ap is not None:
            # outside the pupil there is no measurement; remove the pupil piston per frame
            piston = phase[:, ap].mean(axis=1)
            phase = np.where(ap, phase - piston[:, None, None], 0.0)
        modes = np.fft.rfft2(phase)
    return modes, n


# --------------------------------------------------------------------------- line-kernel table
_TABLE_STEP = 1.0 / 32.0  # bins


@lru_cache(maxsize=8)
def _kernel_table(segment_length: int, alphas: tuple[float, ...]) -> np.ndarray:
    """Windowed AR(1) line kernels on a fine offset grid, shape (A, S/step) periodic in S bins.

    Row ``a`` at index ``j`` is the expected PSD of a unit-variance line at an
    offset of ``j * step`` bins (modulo S); built with one zero-padded FFT of
    the window autocorrelation times ``|alpha|^|tau|``.
    """
    s = segment_length
    w = blackman_window(s)
    c = np.correlate(w, w, mode="full")[s - 1 :] / (s * np.sum(w**2))
    up = int(round(1.0 / _TABLE_STEP))
    length = s * up
    tau = np.arange(s)
    a = np.asarray(alphas)[:, None]
    h = np.zeros((len(alphas), length))
    h[:, :s] = c * a**tau
    h[:, length - s + 1 :] = (c * a**tau)[:, 1:][:, ::-1]
    table = np.fft.fft(h, axis=1).real
    table.setflags(write=False)
    return table


def _kernel_lookup(table: np.ndarray, rows, offset_bins: np.ndarray) -> np.ndarray:
    """Linear interpolation of kernel rows at (periodic) offsets in bins."""
    length = table.shape[1]
    pos = np.mod(offset_bins / _TABLE_STEP, length)
    i0 = np.floor(pos).astype(np.intp)
    frac = pos - i0
    i0 %= length
    i1 = (i0 + 1) % length
    if rows is None:
        t0 = table[:, i0]
        t1 = table[:, i1]
    else:
        t0 = table[rows, i0]
        t1 = table[rows, i1]
    return t0 + frac * (t1 - t0)


def _alpha_grid(n_alpha: int = 16) -> tuple[float, ...]:
    return tuple(1.0 - np.geomspace(1.0 - ALPHA_MIN, 1.0 - ALPHA_MAX, n_alpha))


def _kernel_nearest(table: np.ndarray, rows, offset_bins: np.ndarray) -> np.ndarray:
    """Kernel rows at the nearest tabulated offset (1/32 bin): one gather, no interpolation."""
    length = table.shape[1]
    idx = np.rint(offset_bins / _TABLE_STEP).astype(np.intp) % length
    return table[:, idx] if rows is None else table[rows, idx]


def _wrap(f):
    """Frequencies wrapped into [-1/2, 1/2) cycles/frame (NaN stays NaN).

    ``f - floor(f + 1/2)``: the same values as ``(f + 1/2) % 1 - 1/2`` to rounding, and ~10x
    faster on the peak tables, which are mostly NaN (a float remainder of NaN takes numpy's slow path).
    """
    f = np.asarray(f)
    return f - np.floor(f + 0.5)


# --------------------------------------------------------------------------- peaks
class _Peaks(NamedTuple):
    freq: np.ndarray  # (M, P)
    alpha: np.ndarray
    power: np.ndarray
    residual: np.ndarray


def _find_peaks(
    resid: np.ndarray,
    s: int,
    max_peaks: int,
    n_sigma: float,
    halfwidth: int,
    hf_mask: np.ndarray,
) -> _Peaks:
    """Iterative matched-filter peak search and windowed-AR(1) fit on (S, M) residual PSDs."""
    alphas = _alpha_grid()
    table = _kernel_table(s, alphas)
    n_a = len(alphas)
    m = resid.shape[1]
    cols = np.arange(m)
    j = np.arange(-halfwidth, halfwidth + 1)
    ref = _kernel_lookup(table[n_a - 1 : n_a], None, j.astype(float))[0]  # narrow line: the window's own kernel
    d_grid = np.linspace(-0.375, 0.375, 7)

    def correlate(r: np.ndarray) -> np.ndarray:
        # out[i] = sum_jj ref[jj] r[(i + jj) % S]: slices of a copy wrapped by halfwidth rows
        # at both ends (the terms in the order of the former np.roll sum, so the same values)
        rp = np.concatenate([r[-halfwidth:], r, r[:halfwidth]], axis=0)
        out = np.zeros_like(r)
        tmp = np.empty_like(r)
        for jj, kk in zip(j, ref):
            np.multiply(rp[halfwidth + jj : halfwidth + jj + s], kk, out=tmp)
            out += tmp
        return out

    # The candidate centres lie on the table's 1/32-bin lattice (see dpar below): centre
    # offset q / 32 bins, |q| <= 16 + 32 * 0.375. So the kernel values at the J local bins,
    # g[a, q, j] = table[a, 32 j - q], and their energies are tabulated once, and the data's
    # projections on all of them are one (Ma, J) x (J, A Q) product per round.
    up = int(round(1.0 / _TABLE_STEP))
    q_max = up // 2 + int(round(float(np.max(np.abs(d_grid))) * up))
    q_all = np.arange(-q_max, q_max + 1)
    n_q = q_all.size
    g_lat = table[:, (up * j[None, :] - q_all[:, None]) % table.shape[1]]  # (A, Q, J)
    gg_lat = np.einsum("aqj,aqj->aq", g_lat, g_lat)
    g_mat = np.ascontiguousarray(g_lat.reshape(-1, j.size).T)  # (J, A Q)
    d_steps = np.rint(d_grid * up).astype(np.intp)
    a_base = (np.arange(n_a) * n_q)[:, None, None]

    corr = correlate(resid)
    chf = corr[hf_mask]
    med = np.median(chf, axis=0)
    mad = 1.4826 * np.median(np.abs(chf - med), axis=0)
    threshold = med + n_sigma * np.maximum(mad, 1e-300)

    out = _Peaks(*(np.full((m, max_peaks), np.nan) for _ in range(4)))
    out.power[:] = 0.0
    blocked = np.zeros_like(resid, dtype=bool)
    act = np.arange(m)  # modes still searched; all work below is on these columns only
    bins = np.arange(s)
    n_d = len(d_grid)
    step = d_grid[1] - d_grid[0]
    alphas_a = np.asarray(alphas)
    for p in range(max_peaks):
        if act.size == 0:
            break
        na = act.size
        ca = np.arange(na)
        cm = np.where(blocked[:, act], -np.inf, corr[:, act])
        i0 = np.argmax(cm, axis=0)
        keep_on = cm[i0, ca] > threshold[act]
        act, i0, cm = act[keep_on], i0[keep_on], cm[:, keep_on]
        if act.size == 0:
            break
        na = act.size
        ca = np.arange(na)
        c_0 = cm[i0, ca]
        cm1 = corr[(i0 - 1) % s, act]
        cp1 = corr[(i0 + 1) % s, act]
        den = cm1 - 2.0 * c_0 + cp1
        with np.errstate(divide="ignore", invalid="ignore"):
            dpar = np.where(den < 0, 0.5 * (cm1 - cp1) / den, 0.0)
        # centres on the table's 1/32-bin lattice, so the kernel is a plain gather; the
        # parabola through the sse below refines the centre off the lattice
        dpar = np.rint(np.clip(dpar, -0.5, 0.5) / _TABLE_STEP) * _TABLE_STEP
        # local data and candidate line centres (bins), fitted on the |alpha| x offset grid
        y = resid[(i0[:, None] + j[None, :]) % s, act[:, None]]  # (Ma, J)
        centre = i0[:, None] + dpar[:, None] + d_grid[None, :]  # (Ma, D)
        # lattice index of each candidate centre dpar + d (exact: both are multiples of 1/32)
        qi = np.rint(dpar * up).astype(np.intp)[:, None] + d_steps[None, :] + q_max  # (Ma, D)
        proj = y @ g_mat  # (Ma, A Q): the data against every tabulated kernel
        gy = proj[ca[None, :, None], a_base + qi[None, :, :]]  # (A, Ma, D)
        gg = gg_lat[:, qi]  # (A, Ma, D)
        yy = np.einsum("mj,mj->m", y, y)
        var = gy / gg
        sse = np.where(var > 0, yy[None, :, None] - gy * var, yy[None, :, None])
        best = np.argmin(sse.transpose(1, 0, 2).reshape(na, -1), axis=1)
        ia, idd = np.divmod(best, n_d)
        # sub-grid refinement of the centre: parabola through the sse of the neighbouring offsets
        sa = sse[ia, ca, :]  # (Ma, D)
        s_m = sa[ca, np.clip(idd - 1, 0, n_d - 1)]
        s_0 = sa[ca, idd]
        s_p = sa[ca, np.clip(idd + 1, 0, n_d - 1)]
        den2 = s_m - 2 * s_0 + s_p
        interior = (idd > 0) & (idd < n_d - 1) & (den2 > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(interior, 0.5 * (s_m - s_p) / den2, 0.0)
        c_best = centre[ca, idd] + np.clip(shift, -0.5, 0.5) * step
        v_best = var[ia, ca, idd]
        ok = v_best > 0
        rel = np.sqrt(np.clip(s_0, 0, None) / np.maximum(yy, 1e-300))

        # a mode whose best candidate failed the fit has no further peaks either
        act, ia, c_best, v_best, rel = act[ok], ia[ok], c_best[ok], v_best[ok], rel[ok]
        if act.size == 0:
            break
        out.freq[act, p] = _wrap(c_best / s)
        out.alpha[act, p] = alphas_a[ia]
        out.power[act, p] = v_best
        out.residual[act, p] = rel

        # subtract the fitted line everywhere and block its main lobe from further searches
        model = _kernel_nearest(table, ia[None, :], bins[:, None] - c_best[None, :])
        resid[:, act] -= v_best[None, :] * model
        corr[:, act] = correlate(resid[:, act])
        dist = np.abs(((bins[:, None] - np.round(c_best[None, :])) + s / 2) % s - s / 2)
        blocked[:, act] |= dist <= halfwidth
    return out


# --------------------------------------------------------------------------- metric
def _velocity_grid(vmax: float, step: float) -> np.ndarray:
    nv = int(np.floor(vmax / step + 1e-9))
    return step * np.arange(-nv, nv + 1)


def _metric_map(
    peak_freq: np.ndarray,
    k: np.ndarray,
    l: np.ndarray,
    n: int,
    vx: np.ndarray,
    vy: np.ndarray,
    tol: float,
    low_cut: float,
    min_possible: int,
) -> np.ndarray:
    """Coarse metric over a velocity grid, (n_vy, n_vx); NaN where too few modes are possible.

    The tolerance of each mode is widened by the largest frequency error of
    the nearest grid point (``(|k| + |l|) step / (2N)``), so the true velocity's
    matches are all counted at its nearest grid node.
    """
    if peak_freq.shape[0] == 0:
        return np.full((vy.size, vx.size), np.nan)
    step = float(vx[1] - vx[0]) if vx.size > 1 else 0.0
    n_bins = 2048  # power of two: the wrap below is a bit mask
    width = 1.0 / n_bins
    tol_m = tol + (np.abs(k) + np.abs(l)) * step / (2.0 * n)  # (M,)
    centres = (np.arange(n_bins) + 0.5) * width - 0.5
    possible_bin = np.abs(centres) > low_cut
    # per mode and frequency bin: code = 1024 * matched + possible, so one gather and one sum
    # give both counts (matched needs a peak within tol_m of the bin centre)
    # occupancy: bin b of mode m is True if a peak lies within tol_m of the bin centre.
    # Each peak covers a run of bins [lo, hi] (it may wrap around +-1/2); the runs are drawn
    # with a difference array on one period, a wrapped run as its two pieces.
    m_idx, p_idx = np.nonzero(np.isfinite(peak_freq))
    f = peak_freq[m_idx, p_idx]
    half_w = tol_m[m_idx] + 0.5 * width
    lo = np.ceil((f - half_w + 0.5) / width - 0.5).astype(np.int64) + n_bins
    hi = np.floor((f + half_w + 0.5) / width - 0.5).astype(np.int64) + n_bins
    drawn = hi >= lo
    m_idx, lo, hi = m_idx[drawn], lo[drawn], hi[drawn]
    full = hi - lo + 1 >= n_bins  # covers every bin
    start = np.where(full, 0, lo % n_bins)
    stop = np.where(full, n_bins, start + (hi - lo) + 1)  # exclusive, may pass the end of the period
    wraps = stop > n_bins
    diff = np.zeros((k.size, n_bins + 1), dtype=np.int16)
    np.add.at(diff, (m_idx, start), 1)
    np.add.at(diff, (m_idx, np.minimum(stop, n_bins)), -1)
    np.add.at(diff, (m_idx[wraps], 0), 1)
    np.add.at(diff, (m_idx[wraps], stop[wraps] - n_bins), -1)
    occ = np.cumsum(diff[:, :n_bins], axis=1, dtype=np.int16) > 0
    code = (possible_bin[None, :] * (1 + 1024 * occ)).astype(np.int32)
    code_flat = code.ravel()
    base = (np.arange(k.size) * n_bins).astype(np.int32)
    # bin index of the predicted frequency, -(k vx + l vy)/N, shifted so that f = -1/2 is bin 0
    bx = (-k[None, :] * vx[:, None] / n) * n_bins  # (n_vx, M)
    by = (-l[None, :] * vy[:, None] / n) * n_bins + n_bins / 2  # (n_vy, M)
    mask = n_bins - 1
    # a positive multiple of n_bins makes truncation equal to floor
    bx = (bx + n_bins * (2 + int(np.ceil(np.abs(bx).max() / n_bins)))).astype(np.float32)
    by = (by + n_bins * (2 + int(np.ceil(np.abs(by).max() / n_bins)))).astype(np.float32)
    # every (vy, vx) node at once, in blocks of rows (bounded memory: ~1.5 MB per row at M = 700)
    tot = np.empty((vy.size, vx.size), dtype=np.int64)
    rows = max(1, (1 << 21) // max(1, vx.size * k.size))
    idx = np.empty((min(rows, vy.size), vx.size, k.size), dtype=np.int32)
    for iy0 in range(0, vy.size, rows):
        b = by[iy0 : iy0 + rows]
        ib = idx[: b.shape[0]]
        np.add(bx[None, :, :], b[:, None, :], out=ib, casting="unsafe")
        np.bitwise_and(ib, mask, out=ib)
        ib += base
        tot[iy0 : iy0 + b.shape[0]] = code_flat[ib].sum(axis=2)
    npos = tot % 1024
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(npos >= min_possible, (tot // 1024) / npos, np.nan)


def _match(
    peak_freq: np.ndarray, k: np.ndarray, l: np.ndarray, n: int, v: tuple[float, float], tol: float, low_cut: float
):
    """Per mode: predicted frequency, possible, matched, index of the nearest peak and its offset."""
    fpred = _wrap(-(k * v[0] + l * v[1]) / n)
    d = _wrap(peak_freq - fpred[:, None])
    ad = np.where(np.isfinite(d), np.abs(d), np.inf)
    ip = np.argmin(ad, axis=1) if peak_freq.shape[1] else np.zeros(k.size, dtype=int)
    dmin = ad[np.arange(k.size), ip] if peak_freq.shape[1] else np.full(k.size, np.inf)
    possible = np.abs(fpred) > low_cut
    within = dmin <= tol  # tol: scalar or per mode
    return fpred, possible, within, ip, np.where(within, d[np.arange(k.size), ip], 0.0)


def _refine_velocity(peak_freq, k, l, n, v0, tol, low_cut, step: float = 0.0, iterations: int = 6):
    """Least-squares velocity from the matched peak frequencies, iterated with re-matching.

    The first match uses the grid-widened tolerance of :func:`_metric_map` (the
    start is a grid node up to ``step/2`` off), the following ones the strict one.
    """
    v = np.array(v0, dtype=float)
    a = np.stack([k, l], axis=1).astype(float) / n
    wide = tol + (np.abs(k) + np.abs(l)) * step / (2.0 * n)
    for it in range(iterations):
        _, possible, within, _, d = _match(peak_freq, k, l, n, tuple(v), wide if it == 0 else tol, low_cut)
        use = possible & within
        if use.sum() < 3:
            break
        # f_peak = -(k vx + l vy)/N  =>  d + (k dvx + l dvy)/N = 0
        dv, *_ = np.linalg.lstsq(a[use], -d[use], rcond=None)
        r = d[use] + a[use] @ dv
        mad = np.median(np.abs(r)) * 1.4826 + 1e-12
        keep = np.abs(r) <= 3.0 * mad
        if keep.sum() >= 3 and not keep.all():
            dv, *_ = np.linalg.lstsq(a[use][keep], -d[use][keep], rcond=None)
        v = v + dv
        if np.max(np.abs(dv)) < 1e-7:
            break
    return v


def _power_shares(powers: list[float], per_mode_power: np.ndarray, counted: np.ndarray) -> np.ndarray:
    """Layer power shares from the geometric mean over modes (where every layer has a matched
    peak) of each layer's peak power.

    The summed power is dominated by a few low-order modes of one realisation and the
    mean of per-mode ratios is biased toward equal shares; per-mode powers of a random
    screen are roughly exponential with a common shape, so the mean of their logarithms
    differs between layers by the log of the ratio of their expectations. Falls back to
    the ratio of the summed powers when fewer than 10 such modes exist."""
    n_l = len(powers)
    if n_l == 0:
        return np.zeros(0)
    joint = counted & np.all(per_mode_power > 0, axis=0)
    if n_l > 1 and joint.sum() >= 10:
        lg = np.log(per_mode_power[:, joint]).mean(axis=1)
        w = np.exp(lg - lg.max())
        return w / w.sum()
    total = float(sum(powers))
    return np.asarray(powers) / total if total > 0 else np.full(n_l, 1.0 / n_l)



# --------------------------------------------------------------------------- vibrations and aliases
#: Spatial aliases checked: mode (k, l) also sees the layer's (k + a N, l + b N), a, b in -1..1.
_ALIAS_SHIFTS = tuple((a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0))


def mirrored_peaks(peak_freq: np.ndarray, tol: float, low_cut: float) -> np.ndarray:
    """(M, P) bool: peaks with a partner at ``-f`` (within ``tol``) in the same mode.

    Frozen flow rotates a mode one way (a single peak at ``-(k vx + l vy)/N``); a vibration
    multiplies a fixed real pattern by a real time series, whose spectrum is even: a pair of
    peaks at ``+-f0`` in the same mode. Peaks closer than ``low_cut`` to 0 are not lines.
    """
    f = peak_freq
    d = np.abs(f[:, :, None] + f[:, None, :])
    d = np.where(np.isfinite(d), d, np.inf)
    p = f.shape[1]
    d[:, np.arange(p), np.arange(p)] = np.inf
    return (d <= tol).any(axis=2) & (np.abs(np.nan_to_num(f)) > low_cut)


def alias_frequencies(k, l, velocity_subap_per_frame, n: int) -> np.ndarray:
    """Frequencies (cycles/frame, wrapped) at which mode ``(k, l)`` sees a layer's spatial aliases.

    A Shack-Hartmann WFS samples the phase once per subaperture, so phase at the spatial
    frequency ``(k + a N, l + b N)`` (beyond its Nyquist limit) lands in mode ``(k, l)``,
    rotating at that frequency's frozen-flow rate. Shape ``(8, *k.shape)``, one row per
    ``(a, b)`` of :data:`_ALIAS_SHIFTS`.
    """
    k = np.asarray(k)
    l = np.asarray(l)
    return np.stack([_wrap(frozen_flow_frequency(k + a * n, l + b * n, velocity_subap_per_frame, n))
                     for a, b in _ALIAS_SHIFTS])


def _alias_mask(peak_freq, k, l, n, velocity, tol) -> np.ndarray:
    """(M, P) bool: peaks within ``tol`` of one of the layer's alias frequencies in their mode."""
    fa = alias_frequencies(k, l, velocity, n)  # (8, M)
    d = np.abs(_wrap(peak_freq[None, :, :] - fa[:, :, None]))
    return (np.where(np.isfinite(d), d, np.inf) <= tol).any(axis=0)


def tilt_nm_per_slope(aperture: np.ndarray | None, n: int) -> float:
    """RMS (nm) over the aperture, piston removed, of a plane of unit slope (nm/subap) in x."""
    ap = np.ones((n, n), dtype=bool) if aperture is None else np.asarray(aperture, dtype=bool)
    x = np.broadcast_to(np.arange(n)[None, :], (n, n))[ap]
    return float(np.std(x))


def _group_lines(entries: list[tuple], tol: float) -> list[IdentifiedVibration]:
    """Entries ``(target, |f|, variance, alpha, rms_nm)`` grouped into lines by frequency."""
    entries = sorted(entries, key=lambda e: e[1])
    out: list[IdentifiedVibration] = []
    line = -1
    last = -np.inf
    for target, f, var, alpha, rms in entries:
        if f - last > tol:
            line += 1
        last = f
        out.append(IdentifiedVibration(float(f), target, float(rms), float(var), float(alpha), line))
    return out


def _refine_line_frequency(x: np.ndarray, f0: float, half_width: float) -> float:
    """Power centroid of the whole series' periodogram within ``half_width`` of ``f0`` (cycles/frame).

    The Welch fit locates a line to a tenth of a segment bin; the oscillator's notch is about
    a bin wide, so the model wants better. One (Hann-windowed, 4x zero-padded) FFT of the
    whole series resolves ``1/T``.
    """
    t = x.size
    w = np.hanning(t)
    m = 1 << int(np.ceil(np.log2(4 * t)))
    spec = np.abs(np.fft.rfft((x - x.mean()) * w, m)) ** 2
    f = np.fft.rfftfreq(m)
    sel = np.abs(f - f0) <= half_width
    if not sel.any() or spec[sel].sum() <= 0:
        return f0
    return float(np.sum(f[sel] * spec[sel]) / spec[sel].sum())


def periodic_component(x: np.ndarray, period_frames: float) -> tuple[np.ndarray, float]:
    """The part of ``x`` (T, ...) that repeats every ``period_frames`` frames, and its share of the power.

    Estimated on the longest stretch of whole periods, ``T' = round(K P)`` frames with
    ``K = floor(T / P)``: the DFT of that stretch has the harmonics ``h / P`` on its bins
    ``h K``, and keeping only those bins is the average over the K periods (a synchronous
    average that also works for a fractional period). The estimate is continued with period
    ``T'`` over the whole series. A line that is not on a harmonic loses about ``1/K`` of its
    power at most; a line within ``1/T'`` of one is indistinguishable from the comb.

    Parameters
    ----------
    x : (T, ...) float array
        Series along axis 0 (its mean is removed first).
    period_frames : float
        Period ``P`` (frames), ``2 <= P <= T / 2``.

    Returns
    -------
    component : (T, ...) float array
        The periodic part (zero mean); zero when fewer than two periods fit.
    fraction : float
        Its share of the mean-removed power over the ``T'`` frames it was estimated on.
    """
    a = np.asarray(x, dtype=float)
    t = a.shape[0]
    k = int(np.floor(t / period_frames + 1e-9))
    if k < 2 or period_frames < 2:
        return np.zeros_like(a), 0.0
    tp = min(int(round(k * period_frames)), t)
    xm = a - a.mean(axis=0)
    spec = np.fft.rfft(xm[:tp], axis=0)
    keep = np.zeros(spec.shape[0], dtype=bool)
    keep[k::k] = True
    comb = np.fft.irfft(np.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), spec, 0.0), tp, axis=0)
    total = float(np.sum(xm[:tp] ** 2))
    fraction = float(np.sum(comb**2) / total) if total > 0 else 0.0
    reps = -(-t // tp)
    return np.concatenate([comb] * reps, axis=0)[:t], fraction


def _periodic_fraction(xm: np.ndarray, k: int, tp: int) -> float:
    """The ``fraction`` of :func:`periodic_component` for ``K = k`` periods in ``T' = tp`` frames.

    ``xm`` is the mean-removed series. By Parseval the power of the kept harmonic bins
    ``h K`` of the stretch's real DFT is the power of the periodic part, so neither the
    inverse transform nor the continued series is needed (what the period search evaluates
    a few dozen times). As :func:`numpy.fft.irfft`, the Nyquist bin counts once, by its real part.
    """
    spec = np.fft.rfft(xm[:tp], axis=0)
    kept = spec[k::k]
    power = 2.0 * np.sum(kept.real**2 + kept.imag**2)
    if tp % 2 == 0 and (tp // 2) % k == 0:  # the Nyquist bin is a harmonic: once, real part only
        nyq = spec[tp // 2]
        power -= np.sum(2.0 * (nyq.real**2 + nyq.imag**2) - nyq.real**2)
    total = float(np.sum(xm[:tp] ** 2))
    return float(power / tp / total) if total > 0 else 0.0


def reset_comb_period(x: np.ndarray, period_guess_frames: float, relative_range: float = 0.03,
                      min_fraction: float = 0.5) -> tuple[float | None, float]:
    """Period of a periodic component of ``x`` near a guess: the plate-reset comb of a bench.

    A phase plate that jumps back after travelling ``L`` subapertures at speed ``|v|`` makes
    the open-loop telemetry repeat every ``L / |v|`` frames: its spectrum is a comb of lines at
    the harmonics of ``|v| / L``, strongest at low frequency. The guess comes from the
    identified wind; the period is refined on the data (the one whose periodic component holds
    the most power, searched over ``+-relative_range`` down to steps of ``1/K`` frame), and accepted
    only when that component holds at least ``min_fraction`` of the power. The share is
    corrected for chance: ``K`` periods' average also takes about ``1/K`` of the non-periodic
    power, so the share reported is ``(K f - 1) / (K - 1)`` for a raw fraction ``f`` (about 0
    for telemetry without such a plate).

    Parameters
    ----------
    x : (T, ...) float array
        Series (e.g. the tilt POL, (T, 2)).
    period_guess_frames : float
        ``plate_length / |v|``.
    relative_range, min_fraction : float
        Search range around the guess; acceptance threshold.

    Returns
    -------
    period_frames : float or None
        The refined period, or None when fewer than three periods fit or the comb is not there.
    fraction : float
        The periodic component's share of the power at the best period, corrected for chance.
    """
    t = np.shape(x)[0]
    p0 = float(period_guess_frames)
    if not np.isfinite(p0) or p0 < 2 or t / p0 < 3:
        return None, 0.0
    lo, hi = p0 * (1 - relative_range), p0 * (1 + relative_range)
    cache: dict[tuple[int, int], float] = {}
    xm = np.asarray(x, dtype=float)
    xm = xm - xm.mean(axis=0)

    def key(p: float) -> tuple[int, int]:
        # what periodic_component uses for this period: K whole periods in T' frames
        k = int(np.floor(t / p + 1e-9))
        return k, min(int(round(k * p)), t)

    def share(p: float) -> float:
        # the periodic part of K periods also takes ~1/K of whatever is not periodic (noise, a
        # line); corrected for it the share compares fairly across K (a shorter candidate may
        # fit one more period) and is ~0 for a series with no comb
        kk = key(p)
        if kk not in cache:
            f = _periodic_fraction(xm, *kk) if kk[0] >= 2 else -np.inf
            cache[kk] = (f * kk[0] - 1.0) / (kk[0] - 1.0) if kk[0] >= 2 else -np.inf
        return cache[kk]

    # the share falls off smoothly over ~1 % of the period: a coarse pass, then steps of 1/K frame
    # around its best (a few dozen FFTs); each candidate keeps its own K (a shorter period may fit
    # one more whole period in T than the guess does)
    coarse = np.linspace(lo, hi, 25)
    c = coarse[int(np.argmax([share(p) for p in coarse]))]
    step = coarse[1] - coarse[0]
    fine_step = 1.0 / max(1, int(np.floor(t / hi)))
    fine = np.arange(max(lo, c - step), min(hi, c + step) + 0.5 * fine_step, fine_step)
    best = max(fine, key=share) if fine.size else c
    if share(c) > share(best):
        best = c
    k, tp = key(best)
    best_p, best_f = tp / k, share(best)
    if best_f < min_fraction:
        return None, max(best_f, 0.0)
    return best_p, best_f


#: Bins either side of a tip/tilt line (beyond the main lobes) whose PSD gives its local continuum.
LINE_CONTINUUM_BINS = 12


def line_threshold(n_frames: int, segment_length: int, n_tests: int, false_alarm: float,
                   continuum_bins: float = 2 * (LINE_CONTINUUM_BINS - 6)) -> float:
    """How many times its local continuum a Welch PSD bin must exceed to be a line.

    A bin of :func:`pfc_core.psd.welch_psd` with no line in it is its continuum times
    ``chi^2_nu / nu`` (``nu`` = :func:`pfc_core.psd.welch_dof`), and the continuum is itself
    estimated from ``continuum_bins`` bins (:func:`_local_continuum`), so the ratio is close
    to an F variable with ``(nu, nu_c)`` degrees of freedom, ``nu_c = nu * continuum_bins /
    (B * pi / 2)``: ``B`` is the window's equivalent noise bandwidth in bins (1.73 for the
    Blackman window; bins closer than that are not independent) and ``pi / 2`` the variance
    of a median against a mean. Over ``n_tests`` bins searched, a ratio above the returned
    factor happens by chance with probability at most ``false_alarm`` (per-bin tail
    ``false_alarm / n_tests``, a union bound: neighbouring bins are correlated, so the true
    rate is lower).
    """
    from scipy.special import fdtri

    from pfc_core.psd import blackman_window, welch_dof

    if not 0.0 < false_alarm < 1.0:
        raise WindIdError(f"line_false_alarm must be in (0, 1), got {false_alarm}")
    nu = welch_dof(int(n_frames), int(segment_length))
    w = blackman_window(int(segment_length))
    enbw = segment_length * float(np.sum(w * w)) / float(np.sum(w)) ** 2
    nu_c = nu * max(float(continuum_bins), 1.0) / (enbw * np.pi / 2.0)
    return float(fdtri(nu, nu_c, 1.0 - false_alarm / max(1, int(n_tests))))


def _local_continuum(psd: np.ndarray, centre_bin: int, exclude: np.ndarray, nu: float,
                     width: int = LINE_CONTINUUM_BINS) -> tuple[float, int]:
    """The continuum under a line at positive bin ``centre_bin`` of a real series' (even) PSD.

    On the bins ``1 .. S/2`` (the spectrum is even, 0 is the removed mean), within ``width``
    bins below and above the line, the ``exclude`` ones left out (its main lobe): the median of each side divided by the median of
    ``chi^2_nu / nu``, then the geometric mean of the two sides, exact for a continuum that
    is locally a power law or an exponential (the tilt's steep spectrum at low frequency is
    neither over- nor under-estimated) and insensitive to a neighbouring line. Both sides are
    needed: a line with no bin left below its main lobe (within ~4 bins of 0) is not
    accepted, since the continuum above it alone would underestimate a steep one.

    Returns the continuum (``inf``: nothing to compare with, no line accepted) and the
    number of bins it was estimated from.
    """
    from scipy.special import chdtri

    half = psd.shape[0] // 2
    med = []
    used = 0
    for lo, hi in ((centre_bin - width, centre_bin - 1), (centre_bin + 1, centre_bin + width)):
        idx = np.arange(max(lo, 1), min(hi, half) + 1)
        vals = psd[idx[~exclude[idx]]]
        if vals.size == 0:
            return float("inf"), 0
        used += vals.size
        med.append(max(float(np.median(vals)), 0.0))
    unbias = float(chdtri(nu, 0.5)) / nu  # the median of chi^2_nu / nu, slightly below 1
    return float(np.exp(np.mean(np.log(np.maximum(med, 1e-300))))) / unbias, used


def _tip_tilt_lines(tt: np.ndarray, s: int, n_sigma: float, halfwidth: int, tol: float, low_cut: float,
                    max_peaks: int, nm_per_slope: float, comb_guesses: Sequence[float] = (),
                    false_alarm: float = 1e-3):
    """Lines in the tilt POL (T, 2) nm/subap: mirrored peak pairs of its (even) spectrum.

    The same peak search as the modes' (the series is real, so a line is a pair at ``+-f``);
    its variance is the power above the floor in the two main lobes (a fitted kernel narrower
    than the line would miss its wings), its frequency the centroid on the whole series.
    Peaks below ``line_cut`` (the tilt's steep low-frequency continuum) are not lines.

    ``comb_guesses``: plate-reset periods (frames) expected from the identified winds; each
    one the data confirm (:func:`reset_comb_period`) has its periodic component removed
    before the search, so the comb's harmonics are not taken for lines and no longer bury a
    real line between them. Returns the confirmed ``(period, share)`` pairs too.

    Detection floor: the matched filter's test is against the high-frequency floor, which the
    tilt's steep continuum exceeds by orders of magnitude at low frequency, and the spectrum
    of a real series is even, so every chance peak comes with its mirror. A pair is
    therefore a line only if the PSD at its peak (its bin or one beside it) exceeds the local
    continuum (:func:`_local_continuum`) by :func:`line_threshold`: the factor that a bin
    without a line passes with probability ``false_alarm`` over all the bins searched on both
    axes (white noise alone or a smooth continuum then give a chance line in at most one
    identification out of ``1 / false_alarm``).
    """
    a = np.asarray(tt, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or not np.all(np.isfinite(a)):
        raise WindIdError(f"tip_tilt_pol must be finite (T, 2) mean slopes, got shape {a.shape}")
    freqs, psd = welch_psd(a, s, remove_mean=True)
    clean = a - a.mean(axis=0)
    combs = []
    for guess in comb_guesses:
        period, share = reset_comb_period(clean, guess)
        if period is not None and all(abs(period - p) > 0.01 * p for p, _ in combs):
            clean = clean - periodic_component(clean, period)[0]
            combs.append((period, share))
    spsd = welch_psd(clean, s, remove_mean=True)[1] if combs else psd
    hf = np.abs(freqs) >= 3.0 / 8.0
    floor = np.median(spsd[hf], axis=0)
    resid = spsd - floor[None, :]
    pk = _find_peaks(resid.copy(), s, max_peaks, n_sigma, halfwidth, hf)
    pair = mirrored_peaks(pk.freq, tol, low_cut)
    from pfc_core.psd import welch_dof

    nu = welch_dof(a.shape[0], s)
    n_tests = 2 * int(np.sum((freqs > 0) & (freqs >= low_cut)))  # positive bins searched, both axes
    bins = np.arange(s)
    entries = []
    for ax, name in enumerate(("tip", "tilt")):
        sel = pair[ax] & (pk.freq[ax] > 0)
        for i in np.flatnonzero(sel):
            f = pk.freq[ax, i]
            centre = int(np.rint(f * s)) % s
            lobes = np.abs(bins - f * s) <= halfwidth + 0.5  # the line's own main lobe (positive side)
            peak = float(spsd[(centre + np.arange(-1, 2)) % s, ax].max())
            continuum, used = _local_continuum(spsd[:, ax], centre, lobes, nu)
            if peak < line_threshold(a.shape[0], s, n_tests, false_alarm, used) * continuum:
                continue  # no higher above its continuum than chance allows
            j = np.nanargmin(np.where(pair[ax], np.abs(pk.freq[ax] + f), np.inf))
            # the line's power summed over the main lobes at +-f (a fitted kernel narrower than the
            # line would miss its wings)
            lobe = (np.abs(_wrap(freqs - f)) <= 3.0 / s) | (np.abs(_wrap(freqs + f)) <= 3.0 / s)
            var = float(np.clip(resid[lobe, ax], 0.0, None).sum())
            alpha = float(np.clip(np.nanmedian([pk.alpha[ax, i], pk.alpha[ax, j]]), ALPHA_MIN, ALPHA_MAX))
            f = _refine_line_frequency(clean[:, ax], float(f), 3.0 / s)
            entries.append((name, float(f), var, alpha, np.sqrt(var) * nm_per_slope))
    # the tilt loop's model keeps the whole variance: the comb is tilt it must follow
    variance = np.var(a - a.mean(axis=0), axis=0)
    return entries, psd, variance, floor * s, combs

# --------------------------------------------------------------------------- main entry
def identify_wind(
    pol: np.ndarray,
    *,
    aperture: np.ndarray | None = None,
    segment_length: int = 256,
    max_layers: int = 5,
    frame_rate_hz: float | None = None,
    velocity_max: float = 1.0,
    velocity_step: float = 0.04,
    metric_threshold: float = 0.7,
    max_peaks: int = 6,
    tolerance_bins: float = 1.0,
    static_cut_bins: float = 1.0,
    low_frequency_cut_bins: float = 2.0,
    n_sigma: float = 5.0,
    min_peak_rms_ratio: float = 0.2,
    min_possible_fraction: float = 0.4,
    min_modes: int = 16,
    controlled: np.ndarray | None = None,
    tip_tilt_pol: np.ndarray | None = None,
    detect_vibrations: bool = True,
    max_line_mode_fraction: float = 0.1,
    line_min_frequency: float = 0.015,
    min_line_snr: float = 4.0,
    plate_length_subap: float | None = None,
    line_false_alarm: float = 1e-3,
) -> WindIdResult:
    """Identify frozen-flow layers in pseudo-open-loop telemetry.

    Parameters
    ----------
    pol : (T, N, N) real or (T, N, N//2+1) complex array
        Pseudo-open-loop phase (nm) per frame, or its half-plane Fourier modes
        (unnormalised ``rfft2``, :mod:`pfc_core.fourier`).
    aperture : (N, N) bool array, optional
        Illuminated subapertures. For phase input the phase outside is zeroed
        and the pupil piston removed per frame; for mode input it is only
        checked (the reconstructor already applied it).
    segment_length : int
        Welch segment ``S`` (frames); resolution ``1/S`` cycles/frame.
    max_layers : int
        At most this many layers are reported (1..5).
    frame_rate_hz : float, optional
        Only used to report frequencies in Hz.
    velocity_max, velocity_step : float
        Search square ``|vx|, |vy| <= velocity_max`` (subap/frame) on a grid of
        this step; the found velocities are refined off the grid.
    metric_threshold : float
        Minimum metric of a reported layer.
    max_peaks : int
        Peaks searched per mode.
    tolerance_bins : float
        Peak-to-plane match tolerance, in PSD bins (``1/S`` cycles/frame).
    static_cut_bins : float
        Peaks closer than this to 0 are static.
    low_frequency_cut_bins : float
        Modes whose predicted frequency is closer than this to 0 are not
        "possible" for that velocity.
    n_sigma : float
        Peak significance: matched-filter output above the high-frequency
        median by this many robust standard deviations.
    min_peak_rms_ratio : float
        Non-static peaks with rms below this times the static rms are dropped.
    min_possible_fraction, min_modes : float, int
        The metric is evaluated only where at least this fraction of the
        detectable modes (and at least ``min_modes``) are possible.
    controlled : (N, N//2+1) bool array, optional
        Modes to consider (default: all but piston).
    tip_tilt_pol : (T, 2) float array, optional
        Pseudo-open-loop mean slopes (tip = x, tilt = y, nm/subap) of the same frames, which
        the Fourier modes do not contain under tip/tilt management: searched for vibration
        lines too.
    detect_vibrations : bool
        Run the vibration and aliasing analysis (docs/VIBRATIONS.md): mirrored peak pairs
        ``+-f0`` in a mode are vibration lines, masked from the wind fit; after each layer,
        peaks at its spatial aliases' frequencies are attributed to it; an unexplained peak
        whose mirror is hidden under a layer's peak is a line too.
    max_line_mode_fraction : float
        Mirrored pairs in more than this fraction of the detectable modes are not taken as
        lines (that many modes cannot carry one vibration; two opposite winds do it).
    line_min_frequency : float
        Lines are searched above this frequency (cycles/frame): below it the atmosphere's
        low orders (static layer, slow plate modulation) make chance pairs.
    min_line_snr : float
        A line on a Fourier mode is reported when its variance is at least this many times
        the mode's noise variance.
    plate_length_subap : float, optional
        Travel (subapertures) after which the bench's phase plate jumps back to its start
        (``bench.atmosphere.plate_length_subap`` of a ``"reset"`` plate). The open-loop
        telemetry then repeats every ``plate_length / |v|`` frames: a comb of real tilt lines
        at the harmonics of ``|v| / plate_length``. With it, the period expected from each
        identified layer is refined on the tilt POL and, where the data confirm it (the
        periodic part holds at least half the tilt's power, :func:`reset_comb_period`),
        that periodic part is removed before the tip/tilt line search: the comb is masked,
        not reported, and a line between its harmonics stands out
        (``WindIdResult.reset_combs``). Without a periodic plate nothing is removed.
    line_false_alarm : float
        Detection floor of the tip/tilt lines: the probability that a tilt series without a
        line (white noise, a smooth continuum) gives a chance line in one identification. A
        line's PSD peak must exceed its local continuum by the factor this sets from the Welch
        estimate's degrees of freedom (:func:`line_threshold`).

    Returns
    -------
    WindIdResult
        ``layers`` sorted by power share (dominant first) and the diagnostics; when no
        layer is found ``layers`` is empty and ``message`` says why.

    Raises
    ------
    WindIdError
        Wrong shapes, NaN/inf frames, too few frames for the segment length,
        empty aperture, or bad parameters.
    """
    if not 1 <= int(max_layers) <= 5:
        raise WindIdError(f"max_layers must be in 1..5, got {max_layers}")
    if not velocity_max > 0 or not 0 < velocity_step <= velocity_max:
        raise WindIdError(
            f"need velocity_max > 0 and 0 < velocity_step <= velocity_max, got {velocity_max}, {velocity_step}"
        )
    if not 0 < metric_threshold <= 1:
        raise WindIdError(f"metric_threshold must be in (0, 1], got {metric_threshold}")
    modes, n = _as_modes(pol, aperture)
    t = modes.shape[0]
    if t < segment_length:
        raise WindIdError(
            f"too few frames for the segment length: {t} frames < segment_length = {segment_length}"
        )
    grid = FourierGrid(n)
    if controlled is None:
        ctrl = ~grid.piston_mask
    else:
        ctrl = np.asarray(controlled, dtype=bool)
        if ctrl.shape != grid.half_shape:
            raise WindIdError(f"controlled must have shape {grid.half_shape}, got {ctrl.shape}")

    s = int(segment_length)
    try:
        freqs, psd = welch_psd(modes, s, remove_mean=True, dtype=np.complex64)
    except PsdError as exc:
        raise WindIdError(str(exc)) from None
    mean_power = np.abs(modes.mean(axis=0)) ** 2
    hshape = grid.half_shape
    m_all = hshape[0] * hshape[1]
    p2 = psd.reshape(s, m_all)

    # noise floor from the highest-frequency quarter
    hf = np.abs(freqs) >= 3.0 / 8.0
    floor = np.median(p2[hf], axis=0)
    resid = p2 - floor[None, :]
    signal_variance = np.clip(resid, 0.0, None).sum(axis=0)

    halfwidth = 3  # Blackman main lobe half-width, bins
    peaks = _find_peaks(resid.copy(), s, max_peaks, n_sigma, halfwidth, hf)

    # static peak: the strongest within static_cut of 0; the others are the candidates
    static_cut = static_cut_bins / s
    is_static = np.isfinite(peaks.freq) & (np.abs(peaks.freq) < static_cut)
    sp = np.where(is_static, peaks.power, -1.0)
    i_st = np.argmax(sp, axis=1)
    has_static = sp[np.arange(m_all), i_st] > 0
    static_freq = np.where(has_static, peaks.freq[np.arange(m_all), i_st], np.nan)
    static_alpha = np.where(has_static, peaks.alpha[np.arange(m_all), i_st], np.nan)
    static_power = np.where(has_static, peaks.power[np.arange(m_all), i_st], 0.0)
    keep = np.isfinite(peaks.freq) & ~is_static
    keep &= np.sqrt(np.where(keep, peaks.power, 0.0)) > min_peak_rms_ratio * np.sqrt(static_power)[:, None]
    pf = np.where(keep, peaks.freq, np.nan)
    pa = np.where(keep, peaks.alpha, np.nan)
    pp = np.where(keep, peaks.power, 0.0)
    pr = np.where(keep, peaks.residual, np.nan)

    counted = (ctrl & ~grid.duplicate_mask & ~grid.nyquist_mask & ~grid.piston_mask).ravel()
    kk = grid.k.ravel()
    ll = grid.l.ravel()

    tol = tolerance_bins / s
    low_cut = low_frequency_cut_bins / s
    vib_peak = np.zeros_like(keep)
    line_cut = max(low_cut, float(line_min_frequency))
    if detect_vibrations:
        paired = mirrored_peaks(pf, tol, line_cut) & counted[:, None]
        # a vibration's two images have the same power; a chance pair from the continuum rarely does
        fmir = np.where(paired, pf, np.nan)
        pmir = np.where(paired, pp, 0.0)
        dd = np.abs(fmir[:, :, None] + fmir[:, None, :])
        ratio = pmir[:, :, None] / np.maximum(pmir[:, None, :], 1e-300)
        paired &= ((np.where(np.isfinite(dd), dd, np.inf) <= tol) & (ratio < 4.0) & (ratio > 0.25)).any(axis=2)
        n_pair = int((paired.any(axis=1) & counted).sum())
        if 0 < n_pair <= max(2, max_line_mode_fraction * int((counted & keep.any(axis=1)).sum())):
            vib_peak = paired
            keep = keep & ~paired
            pf = np.where(keep, pf, np.nan)
            pa = np.where(keep, pa, np.nan)
            pr = np.where(keep, pr, np.nan)
    vib_freq = np.where(vib_peak, peaks.freq, np.nan)
    vib_power = np.where(vib_peak, peaks.power, 0.0)
    vib_alpha = np.where(vib_peak, peaks.alpha, np.nan)
    pp = np.where(keep, pp, 0.0)
    detect = counted & keep.any(axis=1)
    vgrid = _velocity_grid(float(velocity_max), float(velocity_step))

    n_detect0 = int(detect.sum())
    layers_raw: list[tuple[np.ndarray, float, int, int]] = []
    first_map = None
    available = keep & detect[:, None]  # peaks not yet explained by a layer
    message = ""
    while len(layers_raw) < max_layers:
        rows = np.flatnonzero(available.any(axis=1))
        n_det = rows.size
        min_possible = max(int(min_modes), int(np.ceil(min_possible_fraction * n_det)))
        fsub = np.where(available[rows], pf[rows], np.nan)
        mp = _metric_map(fsub, kk[rows], ll[rows], n, vgrid, vgrid, tol, low_cut, min_possible)
        if first_map is None:
            first_map = mp
        if n_det < min_modes or not np.isfinite(mp).any():
            if not layers_raw:
                message = (
                    f"no frozen flow found: only {n_det} mode(s) have a significant peak "
                    f"(need at least {min_modes})"
                )
            break
        best = np.unravel_index(np.nanargmax(mp), mp.shape)
        if mp[best] < metric_threshold:
            if not layers_raw:
                message = (
                    f"no frozen flow found: best metric {mp[best]:.2f} at "
                    f"v = ({vgrid[best[1]]:+.3f}, {vgrid[best[0]]:+.3f}) subap/frame is below "
                    f"the threshold {metric_threshold:.2f}"
                )
            break
        v0 = (vgrid[best[1]], vgrid[best[0]])
        v = _refine_velocity(fsub, kk[rows], ll[rows], n, v0, tol, low_cut, step=float(velocity_step))
        _, poss, within, ip, _ = _match(fsub, kk[rows], ll[rows], n, tuple(v), tol, low_cut)
        n_poss = int(poss.sum())
        n_match = int((poss & within).sum())
        metric = n_match / n_poss if n_poss else 0.0
        if n_poss < min_possible or metric < metric_threshold:
            if not layers_raw:
                message = (
                    f"no frozen flow found: refined velocity ({v[0]:+.4f}, {v[1]:+.4f}) subap/frame "
                    f"matches {n_match}/{n_poss} possible modes, below the threshold"
                )
            break
        layers_raw.append((v, metric, n_match, n_poss))
        # the peaks this layer explains are no longer available to the next search
        expl = within
        available[rows[expl], ip[expl]] = False
        if detect_vibrations:
            available &= ~_alias_mask(pf, kk, ll, n, tuple(v), tol)

    # final per-layer masks against all kept peaks (each peak explains one layer, best layer first)
    n_l = len(layers_raw)
    possible = np.zeros((n_l, m_all), dtype=bool)
    matched = np.zeros((n_l, m_all), dtype=bool)
    matched_peak = np.full((n_l, m_all), -1, dtype=int)
    taken = np.zeros_like(keep)
    layers: list[IdentifiedLayer] = []
    powers = []
    per_mode_power = np.zeros((n_l, m_all))
    for j, (v, metric, n_match, n_poss) in enumerate(layers_raw):
        fj = np.where(keep & ~taken, pf, np.nan)
        _, poss, within, ip, _ = _match(fj, kk, ll, n, tuple(v), tol, low_cut)
        possible[j] = poss & detect
        mt = within & ctrl.ravel()
        matched_peak[j] = np.where(mt, ip, -1)
        matched[j] = mt & possible[j]
        taken[np.flatnonzero(mt), ip[mt]] = True
        sel = mt & counted
        per_mode_power[j, sel] = pp[np.flatnonzero(sel), ip[sel]]
        alpha_med = float(np.median(pa[np.flatnonzero(sel), ip[sel]])) if sel.any() else float("nan")
        powers.append(float(np.sum(grid.mode_weight.ravel()[sel] * pp[np.flatnonzero(sel), ip[sel]])))
        layers.append(
            IdentifiedLayer(
                velocity_subap_per_frame=(float(v[0]), float(v[1])),
                metric=float(metric),
                alpha_magnitude=alpha_med,
                power_fraction=0.0,
                n_matched=n_match,
                n_possible=n_poss,
            )
        )
    alias = np.zeros_like(keep)
    alias_counts: list[int] = []
    entries: list[tuple] = []
    if detect_vibrations:
        free = keep & ~taken
        for v, *_ in layers_raw:
            am = _alias_mask(np.where(free, pf, np.nan), kk, ll, n, tuple(v), tol) & free
            alias |= am
            alias_counts.append(int((am.any(axis=1) & counted).sum()))
            # a mirrored pair one of whose images a layer or its alias explains is not a line
            fv = np.where(vib_peak, vib_freq, np.nan)
            explained = _alias_mask(fv, kk, ll, n, tuple(v), tol)
            fpred = _wrap(frozen_flow_frequency(kk, ll, tuple(v), n))
            explained |= np.abs(_wrap(fv - fpred[:, None])) <= tol
            vib_peak &= ~explained.any(axis=1)[:, None]
        # a line within a few bins of a layer's peak: its mirror survived, its own image was hidden
        rest = free & ~alias & (np.abs(np.nan_to_num(pf)) > line_cut)
        hide = (3 + tolerance_bins) / s
        lay_f = np.where(taken, pf, np.nan)
        dmir = np.abs(_wrap(pf[:, :, None] + lay_f[:, None, :]))
        under = np.where(np.isfinite(dmir), dmir, np.inf) <= hide  # (M, P, P): peak i's mirror near layer peak j
        # ... and as strong as a quarter of that layer peak (its mirror image then shows in the fit)
        strong = pp[:, :, None] >= 0.25 * np.where(taken, pp, np.inf)[:, None, :]
        hidden = rest & (under & strong).any(axis=2) & counted[:, None]
        vib_peak = vib_peak | hidden
        vib_freq = np.where(hidden, pf, vib_freq)
        vib_power = np.where(hidden, 2.0 * pp, vib_power)  # the hidden mirror carries as much
        vib_alpha = np.where(hidden, pa, vib_alpha)
        noise_m = floor * s
        for m in np.flatnonzero(vib_peak.any(axis=1) & ctrl.ravel() & ~grid.duplicate_mask.ravel()):
            sel = np.flatnonzero(vib_peak[m])
            done = np.zeros(sel.size, dtype=bool)
            for a, i in enumerate(sel):  # one entry per line: an image and its mirror (if seen)
                if done[a]:
                    continue
                near = np.abs(np.abs(vib_freq[m, sel]) - abs(vib_freq[m, i])) <= tol
                near &= ~done
                done |= near
                idx = sel[near]
                var = float(vib_power[m, idx].sum())
                if var < min_line_snr * noise_m[m]:
                    vib_peak[m, idx] = False
                    continue
                k0, l0 = int(kk[m]), int(ll[m])
                if k0 == 0 and l0 < 0:
                    l0 = -l0
                rms = float(np.sqrt(grid.mode_weight.ravel()[m] * var)) / n**2
                alpha = float(np.clip(np.nanmedian(vib_alpha[m, idx]), ALPHA_MIN, ALPHA_MAX))
                entries.append(((k0, l0), float(np.abs(vib_freq[m, idx]).mean()), var, alpha, rms))
    tt_psd = tt_var = tt_noise = None
    combs: list[tuple[float, float]] = []
    if tip_tilt_pol is not None:
        tt = np.asarray(tip_tilt_pol)
        if tt.shape[0] != t:
            raise WindIdError(f"tip_tilt_pol has {tt.shape[0]} frames, pol has {t}")
        guesses = []
        if plate_length_subap is not None and detect_vibrations:
            speeds = [float(np.hypot(*v)) for v, *_ in layers_raw]
            guesses = [float(plate_length_subap) / sp for sp in speeds if sp > 1e-3]
        tt_entries, tt_psd, tt_var, tt_noise, combs = _tip_tilt_lines(
            tt, s, n_sigma, 3, tol, line_cut, max_peaks, tilt_nm_per_slope(aperture, n), guesses,
            false_alarm=line_false_alarm)
        if detect_vibrations:
            entries += tt_entries
    vibrations = tuple(_group_lines(entries, tol))
    shares = _power_shares(powers, per_mode_power, counted)
    layers = [dataclasses.replace(L, power_fraction=float(c)) for L, c in zip(layers, shares)]
    order = np.argsort([-L.power_fraction for L in layers], kind="stable")
    layers = [layers[i] for i in order]
    possible, matched, matched_peak = possible[order], matched[order], matched_peak[order]
    if layers:
        message = f"found {len(layers)} layer(s): " + "; ".join(
            f"v = ({L.velocity_subap_per_frame[0]:+.4f}, {L.velocity_subap_per_frame[1]:+.4f}) subap/frame, "
            f"metric {L.metric:.2f} ({L.n_matched}/{L.n_possible}), power {L.power_fraction:.2f}"
            for L in layers
        )
    elif not message:
        message = "no frozen flow found"
    if n_detect0 == 0:
        message = "no frozen flow found: no mode has a significant peak above the noise floor"
    if vibrations:
        message += "; vibration line(s): " + ", ".join(
            f"{vb.frequency_cycles_per_frame:.4f} cycles/frame on {vb.target if isinstance(vb.target, str) else list(vb.target)}"
            f" ({vb.rms_nm:.2f} nm)" for vb in vibrations)
    if combs:
        message += "; plate-reset comb masked on tip/tilt: " + ", ".join(
            f"period {p:.1f} frames ({100 * sh:.0f} % of the tilt power)" for p, sh in combs)
    if any(alias_counts):
        message += "; alias peaks of the layers in " + "/".join(str(c) for c in alias_counts) + " mode(s)"

    def half(a, extra=()):
        return a.reshape(hshape + tuple(extra))

    mpk = max_peaks
    return WindIdResult(
        n=n,
        n_frames=t,
        segment_length=s,
        frame_rate_hz=frame_rate_hz,
        layers=tuple(layers),
        message=message,
        freqs=freqs,
        psd=psd,
        noise_floor=half(floor),
        noise_variance=half(floor * s),
        mean_power=mean_power,
        signal_variance=half(signal_variance),
        peak_freq=half(pf, (mpk,)),
        peak_alpha=half(pa, (mpk,)),
        peak_power=half(pp, (mpk,)),
        peak_fit_residual=half(pr, (mpk,)),
        static_freq=half(static_freq),
        static_alpha=half(static_alpha),
        static_power=half(static_power),
        detectable=half(detect),
        counted=half(counted),
        metric_map=first_map if first_map is not None else np.full((vgrid.size, vgrid.size), np.nan),
        vx_grid=vgrid,
        vy_grid=vgrid.copy(),
        possible=possible.reshape((n_l,) + hshape),
        matched=matched.reshape((n_l,) + hshape),
        matched_peak=matched_peak.reshape((n_l,) + hshape),
        tolerance_cycles=tol,
        low_frequency_cut=low_cut,
        static_cut=static_cut,
        vibrations=vibrations,
        vibration_peak=half(vib_peak, (mpk,)),
        alias_peak=half(alias, (mpk,)),
        alias_counts=tuple(alias_counts[i] for i in order) if alias_counts else (),
        tip_tilt_psd=tt_psd,
        tip_tilt_variance=tt_var,
        tip_tilt_noise_variance=tt_noise,
        reset_combs=tuple((float(p), float(sh)) for p, sh in combs),
    )


# --------------------------------------------------------------------------- model and coefficients
class DesignOutcome(NamedTuple):
    """Result of :func:`coefficients_from_identification`.

    ``coefficients`` is a validated set, or ``None`` with ``reason`` saying why
    (nothing identified, design or stability check failed).
    """

    coefficients: "CoefficientSet | None"
    reason: str
    model: "ModalModel | None"


def _wind_layers_of(result: WindIdResult, layers, default_alpha_magnitude: float):
    from pfc_core.coefficients import WindLayer

    if layers is not None:
        out = []
        for lay in layers:
            if isinstance(lay, WindLayer):
                out.append(lay)
            elif isinstance(lay, IdentifiedLayer):
                out.append(_to_wind_layer(lay, default_alpha_magnitude))
            else:
                raise WindIdError(f"layers must be WindLayer or IdentifiedLayer, got {type(lay).__name__}")
        return tuple(out)
    return tuple(_to_wind_layer(lay, default_alpha_magnitude) for lay in result.layers)


def _to_wind_layer(lay: IdentifiedLayer, default_alpha_magnitude: float):
    from pfc_core.coefficients import WindLayer

    mag = lay.alpha_magnitude if np.isfinite(lay.alpha_magnitude) else default_alpha_magnitude
    return WindLayer(
        velocity_subap_per_frame=lay.velocity_subap_per_frame,
        power_fraction=float(lay.power_fraction),
        alpha_magnitude=float(np.clip(mag, ALPHA_MIN, ALPHA_MAX)),
    )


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
    layers: Sequence["WindLayer | IdentifiedLayer"] | None = None,
    controlled: np.ndarray | None = None,
    measurement_gain: np.ndarray | float | None = None,
    static_alpha: float = 0.995,
    default_alpha_magnitude: float = 0.999,
    max_fit_residual: float = 0.5,
    min_static_snr: float = 1.0,
    vibrations: bool = True,
) -> "ModalModel":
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
        From :func:`identify_wind`.
    layers : sequence of WindLayer or IdentifiedLayer, optional
        A-priori winds to model instead of ``result.layers``; the per-mode
        fits are still used where peaks match them.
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
    from pfc_core.kalman import ModalModel

    wind = _wind_layers_of(result, layers, default_alpha_magnitude)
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
        fpred, _, within, ip, _ = _match(fj, kk, ll, n, v, result.tolerance_cycles, 0.0)
        rows = np.arange(m_all)
        good = within & trusted_mode & (pr[rows, ip] <= max_fit_residual)
        taken[rows[good], ip[good]] = True
        mag = np.where(good, np.clip(pa[rows, ip], ALPHA_MIN, ALPHA_MAX), lay.alpha_magnitude)
        mag = np.nan_to_num(mag, nan=lay.alpha_magnitude)
        f_use = np.where(good, pf[rows, ip], fpred)
        rot = np.where(grid.nyquist_mask.ravel(), 1.0, np.exp(2j * np.pi * np.nan_to_num(f_use)))
        var = np.where(good, pp[rows, ip], 0.0) / g2.ravel()
        line_total += var
        alphas.append(mag * rot)
        drive.append((1.0 - mag**2) * var)

    from pfc_core.kalman import VibrationLine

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
    from pfc_core.coefficients import enforce_hermitian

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
        from pfc_core.kalman import add_vibration_layers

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
                    static_alphas: float | Sequence[float] = TIP_TILT_STATIC_ALPHAS):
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
    pfc_core.coefficients.TipTiltCoefficients
    """
    from pfc_core import transfer
    from pfc_core.kalman import VibrationLine, design_tip_tilt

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
    layers: Sequence["WindLayer | IdentifiedLayer"] | None = None,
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
        From :func:`identify_wind`.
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
    from pfc_core.coefficients import CoefficientError
    from pfc_core.kalman import DareError, ModelError, design_pfc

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
