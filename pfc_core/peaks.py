"""Spectral lines in per-mode PSDs: the windowed AR(1) line kernel and the iterative peak fit.

The identification's second stage (docs/METHOD.md §4, step 3), beside the Welch
estimator it is matched to (:mod:`pfc_core.psd`): per mode, up to ``max_peaks``
lines are found by a matched filter with the window's own line kernel, refined
by a parabola, then fitted with the *windowed* AR(1) line shape
(:func:`pfc_core.psd.window_line_kernel`) on a grid of ``|alpha|`` and centre
offsets, giving each line's frequency, ``|alpha|`` and variance in closed form;
the fitted line is subtracted and the search repeats. All modes are processed
at once (vectorised), with no per-mode optimiser. The same search serves the
Fourier modes (complex series, one-sided lines) and the tilt (a real series,
lines in mirrored pairs).

Units: frequencies in cycles/frame, offsets in PSD bins (``1/S`` cycles/frame),
powers in the units of the PSD (power per bin, so a line's variance is the sum
of its bins).
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from pfc_core.fourier import MAX_ALPHA_MAGNITUDE
from pfc_core.psd import blackman_window, wrap_frequency

__all__ = ["ALPHA_MIN", "Peaks", "find_peaks", "alpha_grid"]

#: Smallest fitted ``|alpha|`` (the widest line the kernel grid holds); the largest is
#: :data:`pfc_core.fourier.MAX_ALPHA_MAGNITUDE`.
ALPHA_MIN = 0.95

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


def alpha_grid(n_alpha: int = 16) -> tuple[float, ...]:
    """The ``|alpha|`` values lines are fitted on: geometric in ``1 - |alpha|`` from ALPHA_MIN to the clamp."""
    return tuple(1.0 - np.geomspace(1.0 - ALPHA_MIN, 1.0 - MAX_ALPHA_MAGNITUDE, n_alpha))


def _kernel_nearest(table: np.ndarray, rows, offset_bins: np.ndarray) -> np.ndarray:
    """Kernel rows at the nearest tabulated offset (1/32 bin): one gather, no interpolation."""
    length = table.shape[1]
    idx = np.rint(offset_bins / _TABLE_STEP).astype(np.intp) % length
    return table[:, idx] if rows is None else table[rows, idx]



class Peaks(NamedTuple):
    """Up to ``P`` fitted lines per series, ``(M, P)`` each; NaN (power 0) where none was found."""

    freq: np.ndarray  # (M, P) cycles/frame, wrapped into [-1/2, 1/2)
    alpha: np.ndarray  # (M, P) fitted |alpha| (pole radius), on alpha_grid()
    power: np.ndarray  # (M, P) line variance, PSD units times bins
    residual: np.ndarray  # (M, P) unexplained fraction (rms) of the local power after the fit

    @property
    def found(self) -> np.ndarray:
        """(M, P) bool: entries that hold a line."""
        return np.isfinite(self.freq)

    def masked(self, keep: np.ndarray) -> "Peaks":
        """The table with only the ``keep`` entries (NaN, power 0 elsewhere)."""
        return Peaks(np.where(keep, self.freq, np.nan), np.where(keep, self.alpha, np.nan),
                     np.where(keep, self.power, 0.0), np.where(keep, self.residual, np.nan))


def find_peaks(
    resid: np.ndarray,
    s: int,
    max_peaks: int,
    n_sigma: float,
    halfwidth: int,
    hf_mask: np.ndarray,
) -> Peaks:
    """Iterative matched-filter peak search and windowed-AR(1) fit on ``(S, M)`` PSDs above their floor.

    Parameters
    ----------
    resid : (S, M) float array
        PSD minus its noise floor per series (bins in ``fftfreq`` order); modified in place
        (each fitted line is subtracted).
    s : int
        Segment length ``S`` of the Welch estimate.
    max_peaks : int
        Lines searched per series.
    n_sigma : float
        Significance: matched-filter output above its median over ``hf_mask`` by this many
        robust standard deviations.
    halfwidth : int
        Main-lobe half-width of the window, bins (blocked around each found line).
    hf_mask : (S,) bool array
        Bins that set the significance threshold (the high-frequency floor).
    """
    alphas = alpha_grid()
    table = _kernel_table(s, alphas)
    n_a = len(alphas)
    m = resid.shape[1]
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

    out = Peaks(*(np.full((m, max_peaks), np.nan) for _ in range(4)))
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
        out.freq[act, p] = wrap_frequency(c_best / s)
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
