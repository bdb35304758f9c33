"""Vibration lines of the simulated bench: narrow temporal lines on tip, tilt or one Fourier mode.

Each ``[[bench.vibrations]]`` entry (:class:`services.config.VibrationConfig`)
adds to the open-loop phase a fixed spatial pattern times a scalar time series::

    phi_vib(x, t) = a(t) p(x),   a(t) = sqrt(2) rms cos(theta(t)),
    theta(t+1) = theta(t) + 2 pi f + w(t),   w ~ N(0, 2 pi linewidth)

``p`` is the plane ``x`` (``"tip"``), ``y`` (``"tilt"``) or the real cosine
``cos(2 pi (k x + l y) / N)`` of mode ``[k, l]`` on the fine grid, scaled so
that its WFS-measured RMS (the bench's calibration: FTR of its noise-free
slopes, RMS over the pupil, piston removed) is 1 nm; ``rms`` is then the
WFS-measured RMS of the line averaged over time. The phase random walk makes
the line's power spectrum a Lorentzian of full width at half maximum
``linewidth`` cycles/frame (autocorrelation ``cos(2 pi f tau) exp(-pi
linewidth |tau|)``); ``linewidth = 0`` is a pure line with a random phase.

Cheap per frame: the spatial patterns' slopes are computed once and the
amplitudes are tabulated in blocks of frames, so a frame costs one
``(V,) x (V, 2, N, N)`` contraction. The same seed gives the same lines.
See docs/VIBRATIONS.md.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

__all__ = ["VibrationLines", "oscillator_pole_radius"]

#: Frames tabulated per extension of the amplitude table.
_BLOCK_FRAMES = 8192


def oscillator_pole_radius(linewidth_cycles_per_frame: float) -> float:
    """Pole radius ``r = exp(-pi linewidth)`` of the damped oscillator with that Lorentzian FWHM."""
    return float(np.exp(-np.pi * float(linewidth_cycles_per_frame)))


class VibrationLines:
    """Per-frame slopes and fine-grid phase of the bench's vibration lines.

    Parameters
    ----------
    vibrations : sequence of services.config.VibrationConfig
        The lines (may be empty: then :attr:`active` is False).
    n, oversampling : int
        Grid size ``N`` and fine samples per subaperture.
    fine_slopes : callable
        ``fine_slopes(fine_phase) -> (sx, sy)`` masked noise-free WFS slopes
        (:meth:`bench_sim.wfs.ShackHartmann.slopes`).
    wfs_measured_rms : callable
        ``wfs_measured_rms(sx, sy) -> nm`` (the bench's calibration measure).
    """

    def __init__(
        self,
        vibrations: Sequence,
        n: int,
        oversampling: int,
        fine_slopes: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
        wfs_measured_rms: Callable[[np.ndarray, np.ndarray], float],
    ) -> None:
        self.configs = tuple(vibrations)
        self.n = int(n)
        m = self.n * int(oversampling) + 1
        pos = np.arange(m) / oversampling  # corner frame, subapertures
        x, y = pos[None, :], pos[:, None]
        patterns, slopes = [], []
        for i, v in enumerate(self.configs):
            if v.target == "tip":
                p = np.broadcast_to(x - n / 2.0, (m, m))
            elif v.target == "tilt":
                p = np.broadcast_to(y - n / 2.0, (m, m))
            else:
                k, l = v.target
                p = np.cos(2.0 * np.pi * (k * x + l * y) / n)
            sx, sy = fine_slopes(np.ascontiguousarray(p))
            unit = float(wfs_measured_rms(sx, sy))
            if not unit > 0:
                raise ValueError(f"bench.vibrations.{i}.target {v.target!r}: the WFS does not see this pattern")
            patterns.append(np.asarray(p) / unit)
            slopes.append(np.stack([sx, sy]) / unit)
        v = len(self.configs)
        self._patterns = np.array(patterns).reshape(v, m, m) if v else np.zeros((0, m, m))
        self._slopes = np.array(slopes).reshape(v, 2, self.n, self.n) if v else np.zeros((0, 2, self.n, self.n))
        self._flat = self._slopes.reshape(v, 2 * self.n * self.n)
        self._rngs = [np.random.default_rng(np.random.SeedSequence([int(v.seed), i, 0x71B])) for i, v in
                      enumerate(self.configs)]
        # the random start phase, then the table of theta(t) grown on demand
        self._theta_end = np.array([r.uniform(0.0, 2.0 * np.pi) for r in self._rngs])
        self._amp = np.zeros((len(self.configs), 0))

    @property
    def active(self) -> bool:
        """True when there is at least one line."""
        return len(self.configs) > 0

    def _extend(self, frames: int) -> None:
        while self.active and self._amp.shape[1] < frames:
            rows = []
            for i, v in enumerate(self.configs):
                step = np.full(_BLOCK_FRAMES, 2.0 * np.pi * v.frequency_cycles_per_frame)
                if v.linewidth_cycles_per_frame > 0:
                    step += np.sqrt(2.0 * np.pi * v.linewidth_cycles_per_frame) * self._rngs[i].standard_normal(
                        _BLOCK_FRAMES)
                theta = self._theta_end[i] + np.concatenate([[0.0], np.cumsum(step[:-1])])
                self._theta_end[i] = theta[-1] + step[-1]
                rows.append(np.sqrt(2.0) * v.rms_nm * np.cos(theta))
            self._amp = np.concatenate([self._amp, np.array(rows).reshape(len(rows), _BLOCK_FRAMES)], axis=1)

    def amplitudes(self, frame: int) -> np.ndarray:
        """``a_v(frame)`` of every line (nm of WFS-measured RMS units), shape ``(V,)``."""
        f = int(frame)
        if f < 0:
            raise ValueError(f"frame must be >= 0, got {frame}")
        if not self.active:
            return np.zeros(0)
        if f >= self._amp.shape[1]:
            self._extend(f + 1)
        return self._amp[:, f]

    def amplitude_series(self, frames: int) -> np.ndarray:
        """``a_v(t)`` for ``t = 0 .. frames-1``, shape ``(V, frames)``."""
        self._extend(int(frames))
        if not self.active:
            return np.zeros((0, int(frames)))
        return self._amp[:, : int(frames)].copy()

    def slopes(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """The lines' noise-free WFS slopes (nm/subap, (N, N), zero off the aperture) at ``frame``."""
        s = (self.amplitudes(frame) @ self._flat).reshape(2, self.n, self.n)
        return s[0], s[1]

    def phase(self, frame: int) -> np.ndarray:
        """The lines' phase (nm) on the fine grid at ``frame``."""
        return np.tensordot(self.amplitudes(frame), self._patterns, axes=1)
