"""Fourier Wind Identification (FWI): pseudo-open-loop telemetry -> frozen-flow layers.

The slow loop's numerics (docs/METHOD.md §4, the paper's section 3.1):

1. per-mode two-sided Welch PSDs of the POL Fourier modes (:mod:`pfc_core.psd`);
2. a noise floor per mode (median over ``|f| >= 3/8`` cycles/frame), hence the
   WFS noise variance per mode ``sigma_v^2 = S * floor``;
3. up to ``max_peaks`` fitted lines per mode (:func:`pfc_core.peaks.find_peaks`:
   frequency, ``|alpha|`` and variance of each);
4. the largest peak within ``static_cut`` of 0 is the static layer;
5. the velocity metric: for a candidate velocity ``v`` a mode is *possible*
   when its frozen-flow frequency (:func:`pfc_core.fourier.frozen_flow_frequency`)
   is farther than ``low_frequency_cut`` from 0, and *matched* when one of its
   non-static peaks lies within a tolerance of it; metric = matched / possible
   over the detectable modes, each Hermitian pair counted once;
6. layers: take the best velocity of the metric map, refine it by least squares
   on the matched peak frequencies, accept it if its metric is above
   ``metric_threshold``, remove the peaks it explains, recompute the map on the
   remaining peaks, repeat up to ``max_layers``;
7. vibration lines and the layers' spatial aliases (:mod:`pfc_core.vibrations`),
   on the modes and on the tilt POL when it is given.

The result (:class:`pfc_core.windid_result.WindIdResult`) carries the layers as
:class:`pfc_core.coefficients.WindLayer` with their
:class:`~pfc_core.coefficients.LayerDiagnostics`, and the per-mode diagnostics.
Turning it into a Kalman model and a coefficient set is
:mod:`pfc_core.wind_model`'s job.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pfc_core import vibrations
from pfc_core.coefficients import LayerDiagnostics, WindLayer
from pfc_core.fourier import MAX_ALPHA_MAGNITUDE, FourierGrid, frozen_flow_frequency
from pfc_core.peaks import ALPHA_MIN, Peaks, find_peaks
from pfc_core.psd import PsdError, welch_psd, wrap_frequency
from pfc_core.windid_result import IdentifiedVibration, WindIdError, WindIdResult

__all__ = [
    "WindIdError",
    "IdentifiedVibration",
    "WindIdResult",
    "identify_wind",
    "match_peaks",
]

#: Main-lobe half-width of the Blackman window, PSD bins.
_HALFWIDTH_BINS = 3
#: The noise floor is the median PSD at ``|f|`` at least this (cycles/frame).
_NOISE_BAND = 3.0 / 8.0


# --------------------------------------------------------------------------- input handling
def _as_modes(pol: np.ndarray, aperture: np.ndarray | None, segment_length: int) -> tuple[np.ndarray, int]:
    """Half-plane modes ``(T, N, N//2+1)`` of the input and ``N``, checked (shapes, finiteness, length)."""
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
    if t < segment_length:
        raise WindIdError(
            f"too few frames for the segment length: {t} frames < segment_length = {segment_length}"
        )
    return modes, n


# --------------------------------------------------------------------------- velocity metric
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
    # bin index of the predicted frequency, shifted so that f = -1/2 is bin 0; the frequency is
    # linear in the velocity, so the grid's x and y parts are evaluated apart and summed as indices
    along_x = np.stack([vx, np.zeros_like(vx)], axis=-1)  # (n_vx, 2) velocities (vx, 0)
    along_y = np.stack([np.zeros_like(vy), vy], axis=-1)  # (n_vy, 2) velocities (0, vy)
    bx = frozen_flow_frequency(k, 0, along_x, n) * n_bins  # (n_vx, M)
    by = frozen_flow_frequency(0, l, along_y, n) * n_bins + n_bins / 2  # (n_vy, M)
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


def match_peaks(
    peak_freq: np.ndarray, k: np.ndarray, l: np.ndarray, n: int, v: tuple[float, float], tol, low_cut: float
):
    """Per mode, the peak that matches a layer's frozen-flow frequency.

    Parameters
    ----------
    peak_freq : (M, P) float
        Peak frequencies per mode (cycles/frame, NaN where none).
    k, l : (M,) int
        The modes' numbers.
    n : int
        Grid size ``N``.
    v : (vx, vy)
        Layer velocity, subap/frame.
    tol : float or (M,) float
        Match tolerance, cycles/frame.
    low_cut : float
        A mode is *possible* when its predicted frequency is farther than this from 0.

    Returns
    -------
    predicted, possible, within, nearest, offset : (M,) arrays
        Predicted frequency (wrapped), possible, matched within ``tol``, index of the
        nearest peak and its offset from the prediction (0 where not matched).
    """
    fpred = wrap_frequency(frozen_flow_frequency(k, l, v, n))
    d = wrap_frequency(peak_freq - fpred[:, None])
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
    a = np.stack([k, l], axis=1).astype(float) / n  # minus the gradient of the frequency in v
    wide = tol + (np.abs(k) + np.abs(l)) * step / (2.0 * n)
    for it in range(iterations):
        _, possible, within, _, d = match_peaks(peak_freq, k, l, n, tuple(v), wide if it == 0 else tol, low_cut)
        use = possible & within
        if use.sum() < 3:
            break
        # the frequency is linear in v with gradient -(k, l)/N = -a: a velocity step dv
        # moves the prediction by -a dv, so the offsets d vanish for a dv = -d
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


# --------------------------------------------------------------------------- stages of identify_wind
#: ``|alpha|`` of an identified layer whose matched modes gave no fit (the model's default too).
_UNFITTED_ALPHA_MAGNITUDE = 0.999


def _check_search(max_layers: int, velocity_max: float, velocity_step: float, metric_threshold: float) -> None:
    if not 1 <= int(max_layers) <= 5:
        raise WindIdError(f"max_layers must be in 1..5, got {max_layers}")
    if not velocity_max > 0 or not 0 < velocity_step <= velocity_max:
        raise WindIdError(
            f"need velocity_max > 0 and 0 < velocity_step <= velocity_max, got {velocity_max}, {velocity_step}"
        )
    if not 0 < metric_threshold <= 1:
        raise WindIdError(f"metric_threshold must be in (0, 1], got {metric_threshold}")


def _controlled_modes(controlled: np.ndarray | None, grid: FourierGrid) -> np.ndarray:
    if controlled is None:
        return ~grid.piston_mask
    ctrl = np.asarray(controlled, dtype=bool)
    if ctrl.shape != grid.half_shape:
        raise WindIdError(f"controlled must have shape {grid.half_shape}, got {ctrl.shape}")
    return ctrl


class _Spectra(NamedTuple):
    freqs: np.ndarray  # (S,) cycles/frame, fftfreq order
    psd: np.ndarray  # (S, N, N//2+1) power per bin
    noise_band: np.ndarray  # (S,) bool: the bins that set the noise floor
    floor: np.ndarray  # (M,) noise floor per mode, power per bin
    above_floor: np.ndarray  # (S, M) PSD minus the floor
    signal_variance: np.ndarray  # (M,) sum of the PSD above the floor
    mean_power: np.ndarray  # (N, N//2+1) |mean|^2 removed before the PSD


def _spectra(modes: np.ndarray, segment_length: int, valid: np.ndarray | None = None) -> _Spectra:
    """Welch PSDs of the modes and their noise floors (the median over the high-frequency band)."""
    try:
        freqs, psd = welch_psd(modes, segment_length, remove_mean=True, dtype=np.complex64, valid=valid)
    except PsdError as exc:
        raise WindIdError(str(exc)) from None
    mean = modes.mean(axis=0) if valid is None else modes[valid].mean(axis=0)
    per_mode = psd.reshape(segment_length, -1)
    noise_band = np.abs(freqs) >= _NOISE_BAND
    floor = np.median(per_mode[noise_band], axis=0)
    above = per_mode - floor[None, :]
    return _Spectra(freqs, psd, noise_band, floor, above, np.clip(above, 0.0, None).sum(axis=0),
                    np.abs(mean) ** 2)


class _Static(NamedTuple):
    freq: np.ndarray  # (M,) cycles/frame, NaN where none
    alpha: np.ndarray  # (M,) NaN where none
    power: np.ndarray  # (M,) 0 where none


def _split_static(peaks: Peaks, static_cut: float, min_peak_rms_ratio: float) -> tuple[_Static, Peaks]:
    """Per mode, the static peak (the strongest within ``static_cut`` of 0) and the candidate peaks.

    Candidates are the other peaks, less those whose rms is below ``min_peak_rms_ratio`` times
    the static peak's (sidelobes and leakage of a strong static layer).
    """
    rows = np.arange(peaks.freq.shape[0])
    is_static = peaks.found & (np.abs(peaks.freq) < static_cut)
    static_power = np.where(is_static, peaks.power, -1.0)
    strongest = np.argmax(static_power, axis=1)
    has_static = static_power[rows, strongest] > 0
    static = _Static(np.where(has_static, peaks.freq[rows, strongest], np.nan),
                     np.where(has_static, peaks.alpha[rows, strongest], np.nan),
                     np.where(has_static, peaks.power[rows, strongest], 0.0))
    keep = peaks.found & ~is_static
    keep &= np.sqrt(np.where(keep, peaks.power, 0.0)) > min_peak_rms_ratio * np.sqrt(static.power)[:, None]
    return static, peaks.masked(keep)


class _Matching(NamedTuple):
    """The flattened half plane's mode numbers and the match tolerances (cycles/frame)."""

    k: np.ndarray  # (M,)
    l: np.ndarray  # noqa: E741 - (M,) the convention's name
    n: int
    tolerance: float
    low_cut: float


class _FoundLayer(NamedTuple):
    velocity: np.ndarray  # (vx, vy) subap/frame, refined
    metric: float
    n_matched: int
    n_possible: int


def _best_layer(metric_map: np.ndarray, freq: np.ndarray, matching: _Matching, velocity_grid: np.ndarray,
                velocity_step: float, metric_threshold: float, min_possible: int, min_modes: int,
                n_detected: int) -> tuple[_FoundLayer | None, np.ndarray | None, np.ndarray | None, str]:
    """The metric map's best velocity, refined off the grid, if it is a layer.

    Returns ``(layer, within, nearest, reason)``: the layer and, per mode, whether a peak
    matches it and which; or ``(None, None, None, reason)`` with why there is no layer.
    """
    if n_detected < min_modes or not np.isfinite(metric_map).any():
        return None, None, None, (f"no frozen flow found: only {n_detected} mode(s) have a significant peak "
                                  f"(need at least {min_modes})")
    best = np.unravel_index(np.nanargmax(metric_map), metric_map.shape)
    if metric_map[best] < metric_threshold:
        return None, None, None, (f"no frozen flow found: best metric {metric_map[best]:.2f} at "
                                  f"v = ({velocity_grid[best[1]]:+.3f}, {velocity_grid[best[0]]:+.3f}) subap/frame is "
                                  f"below the threshold {metric_threshold:.2f}")
    k, l, n, tol, low_cut = matching
    start = (velocity_grid[best[1]], velocity_grid[best[0]])
    v = _refine_velocity(freq, k, l, n, start, tol, low_cut, step=float(velocity_step))
    _, possible, within, nearest, _ = match_peaks(freq, k, l, n, tuple(v), tol, low_cut)
    n_possible = int(possible.sum())
    n_matched = int((possible & within).sum())
    metric = n_matched / n_possible if n_possible else 0.0
    if n_possible < min_possible or metric < metric_threshold:
        return None, None, None, (f"no frozen flow found: refined velocity ({v[0]:+.4f}, {v[1]:+.4f}) subap/frame "
                                  f"matches {n_matched}/{n_possible} possible modes, below the threshold")
    return _FoundLayer(v, metric, n_matched, n_possible), within, nearest, ""


def _search_layers(candidates: Peaks, detectable: np.ndarray, matching: _Matching, *, velocity_grid: np.ndarray,
                   velocity_step: float, metric_threshold: float, min_modes: int, min_possible_fraction: float,
                   max_layers: int, mask_aliases: bool) -> tuple[list[_FoundLayer], np.ndarray | None, str]:
    """Layers one at a time, each on the peaks the previous ones left (and, with ``mask_aliases``,
    not at their alias frequencies).

    Returns the layers in search order, the first metric map and, when none was found, why.
    """
    found: list[_FoundLayer] = []
    first_map = None
    why_none = ""
    available = candidates.found & detectable[:, None]  # peaks not yet explained by a layer
    while len(found) < max_layers:
        rows = np.flatnonzero(available.any(axis=1))
        min_possible = max(int(min_modes), int(np.ceil(min_possible_fraction * rows.size)))
        freq = np.where(available[rows], candidates.freq[rows], np.nan)
        sub = matching._replace(k=matching.k[rows], l=matching.l[rows])
        metric_map = _metric_map(freq, sub.k, sub.l, sub.n, velocity_grid, velocity_grid, sub.tolerance,
                                 sub.low_cut, min_possible)
        if first_map is None:
            first_map = metric_map
        layer, within, nearest, reason = _best_layer(metric_map, freq, sub, velocity_grid, velocity_step,
                                                     metric_threshold, min_possible, min_modes, rows.size)
        if layer is None:
            why_none = why_none if found else reason
            break
        found.append(layer)
        available[rows[within], nearest[within]] = False
        if mask_aliases:
            available &= ~vibrations.alias_mask(candidates.freq, matching.k, matching.l, matching.n,
                                                tuple(layer.velocity), matching.tolerance)
    return found, first_map, why_none


class _Assignment(NamedTuple):
    possible: np.ndarray  # (L, M) bool
    matched: np.ndarray  # (L, M) bool
    matched_peak: np.ndarray  # (L, M) int index into the peak axis, -1 where none
    taken: np.ndarray  # (M, P) bool: peaks assigned to a layer
    diagnostics: list[LayerDiagnostics]
    powers: list[float]  # per layer: summed matched peak variance (full-plane weights)
    per_mode_power: np.ndarray  # (L, M) matched peak variance per counted mode


def _assign_peaks(candidates: Peaks, found: list[_FoundLayer], detectable: np.ndarray, controlled: np.ndarray,
                  counted: np.ndarray, matching: _Matching, mode_weight: np.ndarray) -> _Assignment:
    """Each candidate peak to at most one layer, in search order, against all candidate peaks."""
    n_layers, n_modes = len(found), candidates.freq.shape[0]
    possible = np.zeros((n_layers, n_modes), dtype=bool)
    matched = np.zeros((n_layers, n_modes), dtype=bool)
    matched_peak = np.full((n_layers, n_modes), -1, dtype=int)
    taken = np.zeros_like(candidates.found)
    per_mode_power = np.zeros((n_layers, n_modes))
    diagnostics: list[LayerDiagnostics] = []
    powers: list[float] = []
    for j, layer in enumerate(found):
        free = np.where(candidates.found & ~taken, candidates.freq, np.nan)
        _, poss, within, nearest, _ = match_peaks(free, matching.k, matching.l, matching.n, tuple(layer.velocity),
                                                  matching.tolerance, matching.low_cut)
        possible[j] = poss & detectable
        assigned = within & controlled
        matched_peak[j] = np.where(assigned, nearest, -1)
        matched[j] = assigned & possible[j]
        taken[np.flatnonzero(assigned), nearest[assigned]] = True
        modes = np.flatnonzero(assigned & counted)
        power = candidates.power[modes, nearest[modes]]
        per_mode_power[j, modes] = power
        fitted = float(np.median(candidates.alpha[modes, nearest[modes]])) if modes.size else float("nan")
        powers.append(float(np.sum(mode_weight[modes] * power)))
        diagnostics.append(LayerDiagnostics(float(layer.metric), layer.n_matched, layer.n_possible, fitted))
    return _Assignment(possible, matched, matched_peak, taken, diagnostics, powers, per_mode_power)


def _ranked_layers(found: list[_FoundLayer], assignment: _Assignment,
                   counted: np.ndarray) -> tuple[list[WindLayer], np.ndarray]:
    """The layers with their power shares, dominant first, and that order (indices into ``found``)."""
    shares = _power_shares(assignment.powers, assignment.per_mode_power, counted)
    layers = []
    for lay, share, diag in zip(found, shares, assignment.diagnostics):
        fitted = diag.fitted_alpha_magnitude
        mag = float(np.clip(fitted, ALPHA_MIN, MAX_ALPHA_MAGNITUDE)) if np.isfinite(fitted) else _UNFITTED_ALPHA_MAGNITUDE
        layers.append(WindLayer((float(lay.velocity[0]), float(lay.velocity[1])), float(share), mag, diagnostics=diag))
    order = np.argsort([-lay.power_fraction for lay in layers], kind="stable")
    return [layers[i] for i in order], order


def _message(layers: list[WindLayer], why_none: str, n_detectable: int, lines: tuple[IdentifiedVibration, ...],
             combs: list[tuple[float, float]], alias_counts: list[int]) -> str:
    """The identification's one-line summary (``alias_counts`` in search order)."""
    if layers:
        message = f"found {len(layers)} layer(s): " + "; ".join(
            f"v = ({lay.velocity_subap_per_frame[0]:+.4f}, {lay.velocity_subap_per_frame[1]:+.4f}) subap/frame, "
            f"metric {lay.diagnostics.metric:.2f} ({lay.diagnostics.n_matched}/{lay.diagnostics.n_possible}), "
            f"power {lay.power_fraction:.2f}"
            for lay in layers
        )
    else:
        message = why_none or "no frozen flow found"
    if n_detectable == 0:
        message = "no frozen flow found: no mode has a significant peak above the noise floor"
    if lines:
        message += "; vibration line(s): " + ", ".join(
            f"{vb.frequency_cycles_per_frame:.4f} cycles/frame on {vb.target if isinstance(vb.target, str) else list(vb.target)}"
            f" ({vb.rms_nm:.2f} nm)" for vb in lines)
    if combs:
        message += "; plate-reset comb masked on tip/tilt: " + ", ".join(
            f"period {p:.1f} frames ({100 * sh:.0f} % of the tilt power)" for p, sh in combs)
    if any(alias_counts):
        message += "; alias peaks of the layers in " + "/".join(str(c) for c in alias_counts) + " mode(s)"
    return message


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
    valid: np.ndarray | None = None,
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
    valid : (T,) bool array, optional
        Frames really received (default: all). The spectra average only the Welch segments
        without a missing frame (:func:`pfc_core.psd.welch_psd`), so telemetry lost in bursts
        costs segments, not the identification. Missing frames must hold finite values. Not
        with ``tip_tilt_pol``, whose reset-comb search needs an unbroken series.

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
    _check_search(max_layers, velocity_max, velocity_step, metric_threshold)
    modes, n = _as_modes(pol, aperture, segment_length)
    grid = FourierGrid(n)
    controlled_modes = _controlled_modes(controlled, grid)
    s = int(segment_length)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (modes.shape[0],):
            raise WindIdError(f"valid must have one flag per frame, shape ({modes.shape[0]},); got {valid.shape}")
        if valid.all():
            valid = None
        elif tip_tilt_pol is not None:
            raise WindIdError("tip_tilt_pol needs frames without gaps: its reset-comb search runs on the series")
    spectra = _spectra(modes, s, valid)
    peaks = find_peaks(spectra.above_floor.copy(), s, max_peaks, n_sigma, _HALFWIDTH_BINS, spectra.noise_band)
    static, candidates = _split_static(peaks, static_cut_bins / s, min_peak_rms_ratio)
    # modes the metric counts: each Hermitian pair once, no Nyquist (no frozen-flow rotation there)
    counted = (controlled_modes & ~grid.duplicate_mask & ~grid.nyquist_mask & ~grid.piston_mask).ravel()
    matching = _Matching(grid.k.ravel(), grid.l.ravel(), n, tolerance_bins / s, low_frequency_cut_bins / s)
    line_cut = max(matching.low_cut, float(line_min_frequency))
    line_peak = np.zeros_like(candidates.found)
    if detect_vibrations:  # mirrored pairs are vibration lines: kept out of the wind fit
        line_peak = vibrations.mirrored_line_peaks(candidates, counted, matching.tolerance, line_cut,
                                                   max_line_mode_fraction)
        candidates = candidates.masked(~line_peak)
    detectable = counted & candidates.found.any(axis=1)
    velocity_grid = _velocity_grid(float(velocity_max), float(velocity_step))
    found, first_map, why_none = _search_layers(
        candidates, detectable, matching, velocity_grid=velocity_grid, velocity_step=velocity_step,
        metric_threshold=metric_threshold, min_modes=min_modes, min_possible_fraction=min_possible_fraction,
        max_layers=max_layers, mask_aliases=detect_vibrations)
    assignment = _assign_peaks(candidates, found, detectable, controlled_modes.ravel(), counted, matching,
                               grid.mode_weight.ravel())
    mode_lines = vibrations.ModeLines(np.zeros_like(line_peak), [], line_peak, [])
    if detect_vibrations:
        mode_lines = vibrations.mode_lines(
            candidates, assignment.taken, peaks.masked(line_peak), [lay.velocity for lay in found], grid,
            tol=matching.tolerance, line_cut=line_cut, hide_distance=(_HALFWIDTH_BINS + tolerance_bins) / s,
            noise_variance=spectra.floor * s, counted=counted,
            reported=(controlled_modes & ~grid.duplicate_mask).ravel(), min_line_snr=min_line_snr)
    tilt = None
    if tip_tilt_pol is not None:
        # a reset plate repeats every plate_length / |v| frames: each layer's period is a guess to confirm
        speeds = [float(np.hypot(*lay.velocity)) for lay in found]
        use_plate = plate_length_subap is not None and detect_vibrations
        guesses = [float(plate_length_subap) / sp for sp in speeds if sp > 1e-3] if use_plate else []
        tilt = vibrations.tilt_lines(
            tip_tilt_pol, modes.shape[0], s, n_sigma=n_sigma, halfwidth=_HALFWIDTH_BINS, tol=matching.tolerance,
            line_cut=line_cut, max_peaks=max_peaks, nm_per_slope=vibrations.tilt_nm_per_slope(aperture, n),
            comb_guesses=guesses, false_alarm=line_false_alarm)
    tilt_entries = tilt.entries if tilt is not None and detect_vibrations else []
    lines = tuple(vibrations.group_lines(mode_lines.entries + tilt_entries, matching.tolerance))
    layers, order = _ranked_layers(found, assignment, counted)
    combs = tilt.combs if tilt is not None else []
    message = _message(layers, why_none, int(detectable.sum()), lines, combs, mode_lines.alias_counts)

    def half(a, extra=()):
        return a.reshape(grid.half_shape + tuple(extra))

    per_layer = (len(found),) + grid.half_shape
    return WindIdResult(
        n=n, n_frames=modes.shape[0], segment_length=s, frame_rate_hz=frame_rate_hz, layers=tuple(layers),
        message=message, freqs=spectra.freqs, psd=spectra.psd, noise_floor=half(spectra.floor),
        noise_variance=half(spectra.floor * s), mean_power=spectra.mean_power,
        signal_variance=half(spectra.signal_variance), peak_freq=half(candidates.freq, (max_peaks,)),
        peak_alpha=half(candidates.alpha, (max_peaks,)), peak_power=half(candidates.power, (max_peaks,)),
        peak_fit_residual=half(candidates.residual, (max_peaks,)), static_freq=half(static.freq),
        static_alpha=half(static.alpha), static_power=half(static.power), detectable=half(detectable),
        counted=half(counted),
        metric_map=first_map if first_map is not None else np.full((velocity_grid.size,) * 2, np.nan),
        vx_grid=velocity_grid, vy_grid=velocity_grid.copy(),
        possible=assignment.possible[order].reshape(per_layer), matched=assignment.matched[order].reshape(per_layer),
        matched_peak=assignment.matched_peak[order].reshape(per_layer), tolerance_cycles=matching.tolerance,
        low_frequency_cut=matching.low_cut, static_cut=static_cut_bins / s, vibrations=lines,
        vibration_peak=half(mode_lines.line_peak, (max_peaks,)), alias_peak=half(mode_lines.alias_peak, (max_peaks,)),
        alias_counts=tuple(mode_lines.alias_counts[i] for i in order) if mode_lines.alias_counts else (),
        tip_tilt_psd=None if tilt is None else tilt.psd, tip_tilt_variance=None if tilt is None else tilt.variance,
        tip_tilt_noise_variance=None if tilt is None else tilt.noise_variance,
        reset_combs=tuple((float(p), float(sh)) for p, sh in combs),
    )
