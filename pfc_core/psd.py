"""Per-mode temporal power spectral densities (Welch) of Fourier-mode telemetry.

Welch's estimate, the way Fourier Wind Identification needs it
(docs/METHOD.md §4):

* segments of ``S`` frames, half overlapped, ``n_seg = floor(T / (S/2)) - 1``
  (the tail that does not fill a segment is ignored);
* Blackman window;
* normalised as *power per bin*: for a stationary series the sum over the
  ``S`` bins is the series' variance (the window's energy is divided out), so
  a white series of variance ``s2`` gives a flat ``s2 / S`` per bin and a
  noise floor ``F`` per bin means a white-noise variance ``S * F``;
* complex series give a two-sided spectrum whose sign carries the direction
  of the rotation: ``x[t] = exp(2 i pi f0 t)`` puts its power at ``+f0``.

Frequencies are in cycles/frame. By default the bins are in ``np.fft.fftfreq``
order (``0, 1/S, ..., -1/S``); ``shifted=True`` returns them ascending
(``np.fft.fftshift`` order, ``-1/2 .. 1/2 - 1/S``).

Modes are transformed in blocks (one FFT call over an ``(n_seg, S, B)`` stack
each, in the working precision: complex64 stays single precision), so the
working memory stays bounded however long the series is.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.lib.stride_tricks import as_strided
from scipy import fft as _fft

__all__ = ["PsdError", "n_segments", "fit_segment_length", "blackman_window", "welch_psd", "welch_dof",
           "segment_validity", "usable_segments",
           "window_line_kernel", "wrap_frequency"]


#: complex samples of series per block of modes in :func:`welch_psd` (bounds its working memory)
_WORK_ELEMENTS = 1 << 20


class PsdError(ValueError):
    """Input that cannot give a PSD (too short, non-finite, wrong shape)."""


def wrap_frequency(f):
    """Frequencies (cycles/frame) wrapped into [-1/2, 1/2), the band of the PSD's bins (NaN stays NaN).

    ``f - floor(f + 1/2)``: the same values as ``(f + 1/2) % 1 - 1/2`` to rounding, and ~10x
    faster on the peak tables, which are mostly NaN (a float remainder of NaN takes numpy's slow path).
    """
    f = np.asarray(f)
    return f - np.floor(f + 0.5)


def n_segments(n_frames: int, segment_length: int) -> int:
    """Number of half-overlapped segments of length ``S`` in ``T`` frames."""
    return int(n_frames // (segment_length // 2)) - 1


@lru_cache(maxsize=16)
def fit_segment_length(requested: int, n_frames: int) -> int:
    """Largest power of two <= ``requested`` (and >= 16) that still gives >= 3 half-overlapped segments.

    Short recordings then get a coarser frequency resolution instead of an error.
    """
    cap = max(16, int(n_frames) // 2)
    s = 1 << (int(max(requested, 16)).bit_length() - 1)
    while s > cap:
        s //= 2
    return s


def _blackman(segment_length: int) -> np.ndarray:
    w = np.blackman(segment_length)
    w.setflags(write=False)
    return w


def blackman_window(segment_length: int) -> np.ndarray:
    """The (read-only) Blackman window used for segments of ``S`` frames."""
    return _blackman(int(segment_length))


def _check_segment_length(segment_length: int) -> int:
    if not isinstance(segment_length, (int, np.integer)) or segment_length < 8 or segment_length % 2:
        raise PsdError(f"segment_length must be an even integer >= 8 frames, got {segment_length!r}")
    return int(segment_length)


def welch_psd(
    series: np.ndarray,
    segment_length: int = 256,
    *,
    remove_mean: bool = True,
    shifted: bool = False,
    dtype=np.complex128,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of every series along axis 0.

    Parameters
    ----------
    series : (T, ...) array, real or complex
        ``T`` frames of any number of modes (trailing axes are kept).
    segment_length : int
        ``S``, frames per segment (even; a power of 2 is fastest). The
        frequency resolution is ``1/S`` cycles/frame.
    remove_mean : bool
        Subtract each series' mean over all ``T`` frames first. This removes
        a truly constant component from the spectrum (docs/METHOD.md P8): callers that
        model a static layer should add ``|mean|^2`` back themselves.
    shifted : bool
        Return ascending frequencies (fftshift order) instead of fftfreq order.
    dtype : numpy complex dtype
        Working precision of the FFT (complex64 halves memory and time).
    valid : (T,) bool array, optional
        Frames that were really measured. Telemetry lost on the way leaves
        holes a PSD must not see: only the segments made entirely of valid
        frames are averaged (:func:`usable_segments` of them), and the mean is
        taken over the valid frames. Invalid frames must still be finite
        (zeros, say); their values are never used.

    Returns
    -------
    freqs : (S,) float array
        Bin frequencies, cycles/frame.
    psd : (S, ...) float array
        Power per bin, same units as ``|series|^2``; ``psd.sum(0)`` estimates
        the variance of each series.

    Raises
    ------
    PsdError
        If ``T < S``, the series contains NaN/inf, or it is not at least 1-D.
    """
    s = _check_segment_length(segment_length)
    x = np.asarray(series)
    if x.ndim < 1:
        raise PsdError("series must have a time axis (shape (T, ...))")
    n_frames = x.shape[0]
    if n_frames < s:
        raise PsdError(
            f"too few frames for the segment length: T = {n_frames} < segment_length = {s}"
        )
    if not np.all(np.isfinite(x)):
        bad = np.flatnonzero(~np.isfinite(x).reshape(n_frames, -1).all(axis=1))
        raise PsdError(f"series contains NaN or inf values (first bad frame {int(bad[0])}, {bad.size} frames)")
    used = None if valid is None else _used_segments(valid, n_frames, s)

    trailing = x.shape[1:]
    x2 = x.reshape(n_frames, -1)
    n_modes = x2.shape[1]
    nseg = n_segments(n_frames, s) if used is None else int(used.size)
    hop = s // 2
    w = blackman_window(s).astype(np.zeros(1, dtype=dtype).real.dtype)
    norm = nseg * s * float(np.sum(w.astype(np.float64) ** 2))
    # Modes are independent: transform them a block at a time so the working set (the
    # half-overlapped segments are twice the series) stays a few tens of MB for any T.
    block = max(1, _WORK_ELEMENTS // max(1, 2 * n_frames))
    power = np.empty((s, n_modes), dtype=np.float64)
    real = w.dtype
    for m0 in range(0, n_modes, block):
        xb = x2[:, m0 : m0 + block].astype(dtype, copy=False)
        if remove_mean:
            xb = xb - (xb.mean(axis=0) if valid is None else xb[valid].mean(axis=0))
        else:
            xb = np.ascontiguousarray(xb)
        nb = xb.shape[1]
        # (n_seg, S, B) stack, a strided view of the (T, B) block (segment i starts at frame
        # i * hop), windowed into a fresh array and transformed in place along its middle
        # axis: no transpose of the series, and the power sum over the segments (the first
        # axis) lands in the (S, B) layout of the result. scipy's FFT keeps complex64 in
        # single precision and runs several series at once along a strided axis.
        st0, st1 = xb.strides
        segs = as_strided(xb, shape=(n_segments(n_frames, s), s, nb), strides=(hop * st0, st0, st1),
                          writeable=False)
        if used is not None:
            segs = segs[used]
        spec = _fft.fft(np.multiply(segs, w[None, :, None]), axis=1, overwrite_x=True, workers=1)
        v = spec.view(real)  # (n_seg, S, 2B): real and imaginary parts interleaved
        pv = np.einsum("isj,isj->sj", v, v)
        power[:, m0 : m0 + nb] = (pv[:, 0::2] + pv[:, 1::2]) / norm
    freqs = np.fft.fftfreq(s)
    if shifted:
        freqs = np.fft.fftshift(freqs)
        power = np.fft.fftshift(power, axes=0)
    return freqs, power.reshape((s,) + trailing).astype(np.float64, copy=False)


def _used_segments(valid: np.ndarray, n_frames: int, s: int) -> np.ndarray:
    v = np.asarray(valid, dtype=bool)
    if v.shape != (n_frames,):
        raise PsdError(f"valid must be a ({n_frames},) bool array, one flag per frame; got shape {v.shape}")
    used = np.flatnonzero(segment_validity(v, s))
    if used.size == 0:
        raise PsdError(f"no {s} consecutive valid frames: no Welch segment can be formed "
                       f"({int(v.sum())} of {n_frames} frames valid)")
    return used


def segment_validity(valid: np.ndarray, segment_length: int) -> np.ndarray:
    """Which half-overlapped segments of :func:`welch_psd` hold only valid frames.

    Parameters
    ----------
    valid : (T,) bool array
        Frames that were really measured.
    segment_length : int
        ``S`` (frames).

    Returns
    -------
    (K,) bool array
        One flag per segment (segment ``i`` starts at frame ``i * S/2``), ``K`` =
        :func:`n_segments` ``(T, S)``.
    """
    s = _check_segment_length(segment_length)
    v = np.asarray(valid, dtype=bool)
    k = n_segments(v.size, s)
    if k < 1:
        return np.zeros(0, dtype=bool)
    # invalid frames counted over each window by a cumulative sum: O(T), no (K, S) stack
    bad = np.concatenate(([0], np.cumsum(~v)))
    starts = np.arange(k) * (s // 2)
    return bad[starts + s] - bad[starts] == 0


def usable_segments(valid: np.ndarray, segment_length: int) -> int:
    """Number of segments :func:`welch_psd` averages for this validity mask."""
    return int(segment_validity(valid, segment_length).sum())


@lru_cache(maxsize=32)
def welch_dof(n_frames: int, segment_length: int = 256) -> float:
    """Equivalent degrees of freedom ``nu`` of one bin of :func:`welch_psd`.

    For Gaussian noise each segment's periodogram bin (away from 0 and 1/2 cycles/frame
    for a real series) is ``chi^2_2 / 2`` times the true PSD; averaging ``K`` half-overlapped
    segments gives, to a good approximation, ``chi^2_nu / nu`` times the PSD with
    ``nu = 2 K / (1 + 2 sum_j (1 - j/K) rho_j^2)``, ``rho_j`` the window's overlap
    correlation at a shift of ``j`` hops (Welch 1967; only ``j = 1`` overlaps at half
    overlap: ``rho_1 = 0.088`` for the Blackman window, so ``nu = 1.98 K``). It sets how far
    above its continuum a bin may rise by chance (:func:`pfc_core.windid.identify_wind`'s
    line threshold).

    Parameters
    ----------
    n_frames, segment_length : int
        ``T`` and ``S`` as given to :func:`welch_psd`.

    Returns
    -------
    float
        ``nu`` (``2 K`` at most).
    """
    s = _check_segment_length(segment_length)
    k = n_segments(int(n_frames), s)
    if k < 1:
        raise PsdError(f"too few frames for the segment length: T = {n_frames} < segment_length = {s}")
    w = blackman_window(s)
    hop = s // 2
    e = float(np.sum(w * w))
    corr = 0.0
    for j in range(1, k):
        if j * hop >= s:
            break
        rho = float(np.sum(w[: s - j * hop] * w[j * hop :])) / e
        corr += (1.0 - j / k) * rho**2
    return 2.0 * k / (1.0 + 2.0 * corr)


@lru_cache(maxsize=8)
def _window_autocorrelation(segment_length: int) -> np.ndarray:
    w = blackman_window(segment_length)
    c = np.correlate(w, w, mode="full")[segment_length - 1 :]  # lags 0 .. S-1
    c = c / (segment_length * np.sum(w**2))
    c.setflags(write=False)
    return c


def window_line_kernel(
    alpha_magnitude: np.ndarray, offset_bins: np.ndarray, segment_length: int
) -> np.ndarray:
    """Expected Welch PSD (power per bin) of a unit-variance AR(1) line.

    A complex AR(1) process ``a[t+1] = alpha a[t] + w[t]`` with
    ``alpha = |alpha| exp(2 i pi f0)`` and variance 1 has autocovariance
    ``|alpha|^|tau| exp(2 i pi f0 tau)``; the expectation of :func:`welch_psd`
    at a bin ``f`` is then the sum over lags of the window autocorrelation
    times that autocovariance, a real function of ``|alpha|`` and of the
    offset ``f - f0``. It sums to 1 over the ``S`` bins, so a fitted
    amplitude is directly the line's variance. This includes the Blackman
    leakage exactly, which removes the ~10 % low bias of fitting the bare
    Lorentzian ``p / (1 - 2|alpha| cos + |alpha|^2)`` (docs/METHOD.md P8).

    Parameters
    ----------
    alpha_magnitude : array
        ``|alpha|`` in (0, 1].
    offset_bins : array
        ``(f - f0) * S``, broadcast against ``alpha_magnitude``.
    segment_length : int
        ``S``.

    Returns
    -------
    array
        Kernel value, broadcast shape of the inputs.
    """
    s = _check_segment_length(segment_length)
    c = _window_autocorrelation(s)
    a = np.asarray(alpha_magnitude, dtype=float)[..., None]
    d = np.asarray(offset_bins, dtype=float)[..., None]
    tau = np.arange(s, dtype=float)
    terms = c * a**tau * np.cos(2.0 * np.pi * d * tau / s)
    # lag 0 once, +-tau twice (the sum is real because c is symmetric)
    return 2.0 * terms.sum(axis=-1) - terms[..., 0]
