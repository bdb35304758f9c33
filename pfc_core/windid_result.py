"""What the wind identification returns: its result, its vibration lines, its error.

Kept apart from :mod:`pfc_core.windid` (which computes them) so that the stages
that only read a result, or add to it, import its types without importing the
identification: :mod:`pfc_core.vibrations` (line search) and
:mod:`pfc_core.wind_model` (the Kalman model and coefficient design). The
layers are :class:`pfc_core.coefficients.WindLayer` with their
:class:`pfc_core.coefficients.LayerDiagnostics`, the one layer type of the
project.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pfc_core.coefficients import WindLayer

__all__ = ["WindIdError", "IdentifiedVibration", "WindIdResult"]


class WindIdError(ValueError):
    """Input that wind identification cannot use; the message says what is wrong."""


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
    layers: tuple[WindLayer, ...]  # identified layers, each with its LayerDiagnostics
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
