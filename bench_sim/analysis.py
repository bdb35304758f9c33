"""Measurements made from telemetry: temporal PSDs, measured ETFs, RMS timelines.

These are what the paper measures on its bench (section 4): periodograms of
Fourier-mode telemetry, error transfer functions as the ratio of the closed-loop
PSD to the open-loop PSD of the same mode, and the RMS residual per frame.
Arrays in, arrays out; the conventions (half plane, mode numbering, signs of
frequencies) are those of :mod:`pfc_core.fourier`.

Frequencies are in cycles/frame, sorted ascending from -1/2 to 1/2, two-sided
(a complex mode series carries the wind direction in the sign of its peaks).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pfc_core.aperture import masked_rms
from pfc_core.fourier import FourierGrid, from_modes
from pfc_core.psd import welch_psd

__all__ = [
    "temporal_psd",
    "mode_psd",
    "measured_etf",
    "power_etf",
    "etf_disagreement",
    "rms_timeline",
    "time_rms",
    "residual_statistics",
    "RESET_GUARD_FRAMES",
]


def _segment(t: int, segment_length: int | None) -> int:
    if t < 16:
        raise ValueError(f"need at least 16 frames of telemetry for a PSD, got {t}")
    s = segment_length or min(1024, 1 << int(np.floor(np.log2(t // 4 if t >= 64 else t))))
    if s > t:
        raise ValueError(f"segment_length={s} is longer than the telemetry ({t} frames)")
    return int(s)


def temporal_psd(series: np.ndarray, segment_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided Welch PSD along axis 0 (time), as power per frequency bin.

    The project's estimator (:func:`pfc_core.psd.welch_psd`, the one wind
    identification uses): Blackman window, half-overlapped segments, mean
    removed; the sum over bins estimates the series' variance.

    Parameters
    ----------
    series : array (T, ...)
        Real or complex telemetry, one row per frame.
    segment_length : int, optional
        Frames per segment (resolution ``1/segment_length`` cycles/frame);
        default: a power of two near T/4, at most 1024.

    Returns
    -------
    freqs : (S,) cycles/frame, ascending
    psd : (S, ...) power per bin, same units as ``series`` squared
    """
    x = np.asarray(series)
    return welch_psd(x, _segment(x.shape[0], segment_length), shifted=True)


def mode_psd(modes: np.ndarray, k: int, l: int, segment_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Temporal PSD of Fourier mode ``(k, l)`` from half-plane telemetry ``(T, N, N//2+1)``.

    Negative ``k`` is served by the conjugate partner (so the sign of the
    frozen-flow peak follows the requested mode).
    """
    grid = FourierGrid(modes.shape[-2])
    return temporal_psd(grid.mode(modes, k, l), segment_length)


def measured_etf(closed: np.ndarray, open_: np.ndarray, segment_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Measured power ETF: closed-loop PSD over open-loop PSD (the paper's method).

    Parameters
    ----------
    closed, open_ : arrays (T, ...)
        Residual telemetry of the same mode(s), loop closed and loop open.

    Returns
    -------
    freqs : (S,) cycles/frame
    etf : (S, ...) ``PSD_closed / PSD_open``, comparable to ``|ETF_model|^2``.
    """
    f, pc = temporal_psd(closed, segment_length)
    f2, po = temporal_psd(open_, segment_length)
    if pc.shape != po.shape:
        raise ValueError(f"closed-loop PSD shape {pc.shape} != open-loop PSD shape {po.shape}")
    tiny = np.finfo(float).tiny
    return f, pc / np.maximum(po, tiny)


def power_etf(model_etf: np.ndarray) -> np.ndarray:
    """``|ETF|^2`` of a model (complex) ETF, the quantity a PSD ratio measures."""
    return np.abs(model_etf) ** 2


def etf_disagreement(freqs: np.ndarray, measured: np.ndarray, model: np.ndarray, *,
                     fmax: float = 0.2, exclude: Sequence[tuple[float, float]] = (),
                     floor: float = 0.0) -> float:
    """Worst factor between measured and model power ETFs for ``|f| < fmax``.

    Returns ``max(max(m/M, M/m))`` over the bins kept. Bins inside any
    ``(f_center, half_width)`` window of ``exclude`` are skipped (notches a
    PSD ratio cannot resolve: the depth is set by leakage, noise and the
    removed mean), and values are floored at ``floor``.
    """
    keep = np.abs(freqs) < fmax
    for center, half_width in exclude:
        keep &= np.abs(freqs - center) > half_width
    if not keep.any():
        raise ValueError("no frequency bin left to compare")
    m = np.maximum(measured[keep], floor)
    mod = np.maximum(model[keep], floor)
    tiny = np.finfo(float).tiny
    ratio = np.maximum(m, tiny) / np.maximum(mod, tiny)
    return float(np.max(np.maximum(ratio, 1.0 / ratio)))


def rms_timeline(modes: np.ndarray, aperture: np.ndarray | None = None) -> np.ndarray:
    """RMS (piston removed) of each frame's phase, in the units of the phase.

    Parameters
    ----------
    modes : (T, N, N//2+1) complex
        Half-plane Fourier modes (unnormalised ``rfft2``) of phase maps.
    aperture : (N, N) bool, optional
        Points over which the RMS is taken; ``None`` or all-True uses the whole
        grid through Parseval (no inverse FFT).
    """
    modes = np.asarray(modes)
    n = modes.shape[-2]
    grid = FourierGrid(n)
    if aperture is None or np.all(aperture):
        return grid.rms_from_modes(modes)
    return masked_rms(from_modes(modes, n), np.asarray(aperture, bool))


def time_rms(timeline: np.ndarray, skip: int = 0) -> float:
    """RMS over time of a per-frame RMS timeline, ``sqrt(mean(rms^2))``, after ``skip`` frames."""
    t = np.asarray(timeline, float)[skip:]
    if t.size == 0:
        raise ValueError(f"nothing left after skipping {skip} frames")
    return float(np.sqrt(np.mean(t**2)))


#: Frames on each side of a plate reset that the no-reset statistic leaves out.
RESET_GUARD_FRAMES = 40


def residual_statistics(timeline: np.ndarray, skip: int, reset_frames=(),
                        guard_frames: int = RESET_GUARD_FRAMES) -> dict[str, float | None]:
    """The three summary statistics of a per-frame RMS timeline (nm), after ``skip`` frames.

    Returns
    -------
    dict
        ``quadrature_nm``: ``sqrt(mean(rms^2))`` over every frame (the paper's
        single number and the project's ``rms_residual_wfs_nm``);
        ``mean_per_frame_nm``: ``mean(rms)``, what an RMS timeline reads as its level;
        ``no_reset_nm``: the quadrature with the frames within ``guard_frames`` of
        each plate reset (``reset_frames``) left out. Non-finite frames are
        ignored; None where no frame is left.
    """
    t = np.asarray(timeline, float)
    keep = np.zeros(t.shape, bool)
    keep[int(skip):] = True
    keep &= np.isfinite(t)
    clean = keep.copy()
    for f in np.asarray(reset_frames, dtype=np.int64).ravel():
        clean[max(0, int(f) - guard_frames): int(f) + guard_frames + 1] = False
    q = t[keep]
    c = t[clean]
    return {
        "quadrature_nm": float(np.sqrt(np.mean(q**2))) if q.size else None,
        "mean_per_frame_nm": float(np.mean(q)) if q.size else None,
        "no_reset_nm": float(np.sqrt(np.mean(c**2))) if c.size else None,
    }
