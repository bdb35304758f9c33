"""Vibration lines and spatial aliases in the identification's peaks (docs/VIBRATIONS.md).

The stage of the wind identification that tells the peaks frozen flow cannot
explain from those it can:

* a vibration multiplies a fixed real pattern by a real time series, so it puts
  a *mirrored pair* of peaks ``+-f0`` in a mode (:func:`mirrored_peaks`), where
  frozen flow puts one; such pairs are masked from the wind fit
  (:func:`mirrored_line_peaks`) and, once the layers are known, reported as
  lines unless a layer or one of its spatial aliases explains them
  (:func:`mode_lines`);
* the WFS samples the phase once per subaperture, so each layer also shows at
  its aliases' frequencies (:func:`alias_frequencies`);
* the tilt POL (a real series) is searched for lines with a detection floor set
  by a false-alarm probability (:func:`line_threshold`), after the plate-reset
  comb of a bench has been confirmed and removed (:func:`reset_comb_period`,
  :func:`periodic_component`).

Frequencies in cycles/frame, wrapped into [-1/2, 1/2) (:func:`pfc_core.psd.wrap_frequency`).
Peak tables are :class:`pfc_core.peaks.Peaks`, ``(M, P)`` over the flattened half plane.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
from scipy.special import chdtri, fdtri

from pfc_core.fourier import MAX_ALPHA_MAGNITUDE, FourierGrid, frozen_flow_frequency
from pfc_core.peaks import ALPHA_MIN, Peaks, find_peaks
from pfc_core.psd import blackman_window, welch_dof, welch_psd, wrap_frequency
from pfc_core.windid_result import IdentifiedVibration, WindIdError

__all__ = [
    "mirrored_peaks",
    "mirrored_line_peaks",
    "alias_frequencies",
    "alias_mask",
    "mode_lines",
    "ModeLines",
    "tilt_lines",
    "TiltLines",
    "group_lines",
    "tilt_nm_per_slope",
    "periodic_component",
    "reset_comb_period",
    "line_threshold",
    "LINE_CONTINUUM_BINS",
]

#: Spatial aliases checked: mode (k, l) also sees the layer's (k + a N, l + b N), a, b in -1..1.
_ALIAS_SHIFTS = tuple((a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0))


def mirrored_peaks(peak_freq: np.ndarray, tol: float, low_cut: float) -> np.ndarray:
    """(M, P) bool: peaks with a partner at ``-f`` (within ``tol``) in the same mode.

    Frozen flow rotates a mode one way (a single peak at its frozen-flow frequency); a vibration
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
    return np.stack([wrap_frequency(frozen_flow_frequency(k + a * n, l + b * n, velocity_subap_per_frame, n))
                     for a, b in _ALIAS_SHIFTS])


def alias_mask(peak_freq, k, l, n, velocity, tol) -> np.ndarray:
    """(M, P) bool: peaks within ``tol`` of one of the layer's alias frequencies in their mode."""
    fa = alias_frequencies(k, l, velocity, n)  # (8, M)
    d = np.abs(wrap_frequency(peak_freq[None, :, :] - fa[:, :, None]))
    return (np.where(np.isfinite(d), d, np.inf) <= tol).any(axis=0)


def tilt_nm_per_slope(aperture: np.ndarray | None, n: int) -> float:
    """RMS (nm) over the aperture, piston removed, of a plane of unit slope (nm/subap) in x."""
    ap = np.ones((n, n), dtype=bool) if aperture is None else np.asarray(aperture, dtype=bool)
    x = np.broadcast_to(np.arange(n)[None, :], (n, n))[ap]
    return float(np.std(x))


def group_lines(entries: list[tuple], tol: float) -> list[IdentifiedVibration]:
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


def _tilt_axis_lines(tt: np.ndarray, s: int, n_sigma: float, halfwidth: int, tol: float, low_cut: float,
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
    pk = find_peaks(resid.copy(), s, max_peaks, n_sigma, halfwidth, hf)
    pair = mirrored_peaks(pk.freq, tol, low_cut)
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
            lobe = (np.abs(wrap_frequency(freqs - f)) <= 3.0 / s) | (np.abs(wrap_frequency(freqs + f)) <= 3.0 / s)
            var = float(np.clip(resid[lobe, ax], 0.0, None).sum())
            alpha = float(np.clip(np.nanmedian([pk.alpha[ax, i], pk.alpha[ax, j]]), ALPHA_MIN, MAX_ALPHA_MAGNITUDE))
            f = _refine_line_frequency(clean[:, ax], float(f), 3.0 / s)
            entries.append((name, float(f), var, alpha, np.sqrt(var) * nm_per_slope))
    # the tilt loop's model keeps the whole variance: the comb is tilt it must follow
    variance = np.var(a - a.mean(axis=0), axis=0)
    return entries, psd, variance, floor * s, combs


# --------------------------------------------------------------------------- the stage's entry points
def mirrored_line_peaks(candidates: Peaks, counted: np.ndarray, tol: float, line_cut: float,
                        max_line_mode_fraction: float) -> np.ndarray:
    """(M, P) bool: the candidate peaks taken as vibration lines before the wind fit (all False if none).

    A pair counts when its two images have about the same power (a chance pair from the
    continuum rarely does); the pairs are taken only when they are in few modes (at most
    ``max_line_mode_fraction`` of those with a peak, or two): two opposite winds make
    mirrored pairs in most modes, and they are wind.
    """
    freq, power = candidates.freq, candidates.power
    paired = mirrored_peaks(freq, tol, line_cut) & counted[:, None]
    pair_freq = np.where(paired, freq, np.nan)
    pair_power = np.where(paired, power, 0.0)
    distance = np.abs(pair_freq[:, :, None] + pair_freq[:, None, :])
    with np.errstate(over="ignore"):  # a huge power over the 1e-300 floor is inf: outside both bounds below
        ratio = pair_power[:, :, None] / np.maximum(pair_power[:, None, :], 1e-300)
    paired &= ((np.where(np.isfinite(distance), distance, np.inf) <= tol) & (ratio < 4.0) & (ratio > 0.25)).any(axis=2)
    n_pair_modes = int((paired.any(axis=1) & counted).sum())
    n_with_peak = int((counted & candidates.found.any(axis=1)).sum())
    if 0 < n_pair_modes <= max(2, max_line_mode_fraction * n_with_peak):
        return paired
    return np.zeros_like(paired)


class ModeLines(NamedTuple):
    """What :func:`mode_lines` found."""

    alias_peak: np.ndarray  # (M, P) bool: peaks at a layer's alias frequencies
    alias_counts: list[int]  # per layer (search order): counted modes with an alias peak of it
    line_peak: np.ndarray  # (M, P) bool: peaks reported as vibration lines
    entries: list[tuple]  # ((k, l), |f|, variance, |alpha|, rms_nm) per line and mode


def mode_lines(
    candidates: Peaks,
    taken: np.ndarray,
    lines: Peaks,
    velocities: Sequence[tuple[float, float]],
    grid: FourierGrid,
    *,
    tol: float,
    line_cut: float,
    hide_distance: float,
    noise_variance: np.ndarray,
    counted: np.ndarray,
    reported: np.ndarray,
    min_line_snr: float,
) -> ModeLines:
    """Vibration lines on the Fourier modes once the layers are known, and the layers' alias peaks.

    Parameters
    ----------
    candidates : Peaks
        The non-static peaks the wind fit saw (``(M, P)``, flattened half plane).
    taken : (M, P) bool
        Peaks assigned to a layer.
    lines : Peaks
        The mirrored pairs masked from the wind fit (:func:`mirrored_line_peaks`).
    velocities : sequence of (vx, vy)
        The layers found, subap/frame.
    grid : FourierGrid
    tol, line_cut, hide_distance : float
        Match tolerance; lowest line frequency; how close (cycles/frame) to a layer's peak
        a line's mirror may hide. All in cycles/frame.
    noise_variance : (M,) float
        Per-mode noise variance (``S x floor``).
    counted, reported : (M,) bool
        Modes the metric counts; modes whose lines are reported (controlled, each pair once).
    min_line_snr : float
        A line is reported when its variance is at least this many noise variances.
    """
    k, l, n = grid.k.ravel(), grid.l.ravel(), grid.n
    line_peak = lines.found.copy()
    line_freq, line_power, line_alpha = lines.freq, lines.power, lines.alpha
    free = candidates.found & ~taken
    alias = np.zeros_like(free)
    alias_counts: list[int] = []
    for v in velocities:
        am = alias_mask(np.where(free, candidates.freq, np.nan), k, l, n, tuple(v), tol) & free
        alias |= am
        alias_counts.append(int((am.any(axis=1) & counted).sum()))
        # a mirrored pair one of whose images a layer or its alias explains is not a line
        fv = np.where(line_peak, line_freq, np.nan)
        explained = alias_mask(fv, k, l, n, tuple(v), tol)
        predicted = wrap_frequency(frozen_flow_frequency(k, l, tuple(v), n))
        explained |= np.abs(wrap_frequency(fv - predicted[:, None])) <= tol
        line_peak &= ~explained.any(axis=1)[:, None]
    # a line within a few bins of a layer's peak: its mirror survived, its own image was hidden
    freq, power = candidates.freq, candidates.power
    rest = free & ~alias & (np.abs(np.nan_to_num(freq)) > line_cut)
    layer_freq = np.where(taken, freq, np.nan)
    mirror_distance = np.abs(wrap_frequency(freq[:, :, None] + layer_freq[:, None, :]))
    under = np.where(np.isfinite(mirror_distance), mirror_distance, np.inf) <= hide_distance  # peak i's mirror near layer peak j
    # ... and as strong as a quarter of that layer peak (its mirror image then shows in the fit)
    strong = power[:, :, None] >= 0.25 * np.where(taken, power, np.inf)[:, None, :]
    hidden = rest & (under & strong).any(axis=2) & counted[:, None]
    line_peak = line_peak | hidden
    line_freq = np.where(hidden, freq, line_freq)
    line_power = np.where(hidden, 2.0 * power, line_power)  # the hidden mirror carries as much
    line_alpha = np.where(hidden, candidates.alpha, line_alpha)
    entries = []
    weight = grid.mode_weight.ravel()
    for m in np.flatnonzero(line_peak.any(axis=1) & reported):
        sel = np.flatnonzero(line_peak[m])
        done = np.zeros(sel.size, dtype=bool)
        for a, i in enumerate(sel):  # one entry per line: an image and its mirror (if seen)
            if done[a]:
                continue
            near = np.abs(np.abs(line_freq[m, sel]) - abs(line_freq[m, i])) <= tol
            near &= ~done
            done |= near
            idx = sel[near]
            var = float(line_power[m, idx].sum())
            if var < min_line_snr * noise_variance[m]:
                line_peak[m, idx] = False
                continue
            k0, l0 = int(k[m]), int(l[m])
            if k0 == 0 and l0 < 0:
                l0 = -l0
            rms = float(np.sqrt(weight[m] * var)) / n**2
            alpha = float(np.clip(np.nanmedian(line_alpha[m, idx]), ALPHA_MIN, MAX_ALPHA_MAGNITUDE))
            entries.append(((k0, l0), float(np.abs(line_freq[m, idx]).mean()), var, alpha, rms))
    return ModeLines(alias, alias_counts, line_peak, entries)


class TiltLines(NamedTuple):
    """What :func:`tilt_lines` found in the tilt POL."""

    entries: list[tuple]  # ("tip" | "tilt", |f|, variance, |alpha|, rms_nm) per line
    psd: np.ndarray  # (S, 2) Welch PSD of the tilt POL
    variance: np.ndarray  # (2,) open-loop variance of the mean slopes, (nm/subap)^2
    noise_variance: np.ndarray  # (2,) S x floor
    combs: list[tuple[float, float]]  # (period frames, power share) of the reset combs removed


def tilt_lines(tip_tilt_pol: np.ndarray, n_frames: int, segment_length: int, *, n_sigma: float, halfwidth: int,
               tol: float, line_cut: float, max_peaks: int, nm_per_slope: float,
               comb_guesses: Sequence[float] = (), false_alarm: float = 1e-3) -> TiltLines:
    """Lines in the tilt POL ``(T, 2)`` (nm/subap) of the same ``n_frames`` frames as the modes.

    See :func:`_tilt_axis_lines` for the search and its detection floor.
    """
    tt = np.asarray(tip_tilt_pol)
    if tt.shape[0] != n_frames:
        raise WindIdError(f"tip_tilt_pol has {tt.shape[0]} frames, pol has {n_frames}")
    return TiltLines(*_tilt_axis_lines(tt, segment_length, n_sigma, halfwidth, tol, line_cut, max_peaks,
                                       nm_per_slope, comb_guesses, false_alarm=false_alarm))
