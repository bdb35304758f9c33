"""Geometric Shack–Hartmann wavefront sensor on a fine phase grid.

Subaperture ``(y, x)`` spans the fine samples ``[y*os, (y+1)*os] x [x*os, (x+1)*os]``
(its four corners are the phase-grid points (y, x), (y, x+1), (y+1, x),
(y+1, x+1), as in the Fried geometry of ``docs/ARCHITECTURE.md``). Its x
slope is the mean, along the subaperture's height, of the phase difference
between its right and left edges (trapezoidal weights, so the edge samples
count half): nm of phase difference per subaperture. For a phase that is
bilinear between the corners this is exactly the Fried model
``0.5 * ((phi[y, x+1] - phi[y, x]) + (phi[y+1, x+1] - phi[y+1, x]))``; for a
real fine-grid phase it averages the gradient over the subaperture, so fitting
and aliasing errors appear as on a real bench.

Slopes outside the illuminated aperture are zero. Measurement noise is white
Gaussian, independent per subaperture and axis, with a slope RMS chosen by
the bench so that the FTR-reconstructed noise has the configured RMS.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ShackHartmann", "WfsError"]

_NOISE_BLOCK = 64  # frames of noise drawn per generator call


class WfsError(ValueError):
    """Bad input to the wavefront sensor model (shapes, masks, noise level)."""


class ShackHartmann:
    """Shack–Hartmann slopes from fine-grid phase.

    Parameters
    ----------
    n : int
        Subapertures per axis (the phase grid N).
    oversampling : int
        Fine samples per subaperture; the fine pupil grid has ``N*os + 1``
        points per axis so that subaperture edges are sampled.
    aperture : (N, N) bool array or None
        Illuminated subapertures; None means all.
    slope_noise_rms : float
        Per-axis slope noise RMS, nm/subap (0: noise-free).
    """

    def __init__(self, n: int, oversampling: int, aperture: np.ndarray | None = None,
                 slope_noise_rms: float = 0.0) -> None:
        if n < 2 or oversampling < 1:
            raise WfsError(f"need n >= 2 and oversampling >= 1, got n={n}, oversampling={oversampling}")
        self.n = int(n)
        self.os = int(oversampling)
        if aperture is None:
            aperture = np.ones((n, n), dtype=bool)
        aperture = np.asarray(aperture)
        if aperture.shape != (n, n) or aperture.dtype != bool:
            raise WfsError(f"aperture must be a bool ({n}, {n}) array, got {aperture.dtype} {aperture.shape}")
        if not aperture.any():
            raise WfsError("aperture has no illuminated subaperture")
        self.aperture = aperture
        self._weights = np.ones(self.os + 1)
        self._weights[[0, -1]] = 0.5
        self._weights /= self.os
        self.slope_noise_rms = 0.0
        self.set_noise(slope_noise_rms)
        self._block: np.ndarray | None = None
        self._block_rng: np.random.Generator | None = None
        self._block_pos = 0

    @property
    def fine_size(self) -> int:
        """Fine samples per axis of the pupil grid, ``N*os + 1``."""
        return self.n * self.os + 1

    def set_noise(self, slope_noise_rms: float) -> None:
        """Set the per-axis slope noise RMS (nm/subap)."""
        if not np.isfinite(slope_noise_rms) or slope_noise_rms < 0:
            raise WfsError(f"slope_noise_rms must be finite and >= 0, got {slope_noise_rms}")
        self.slope_noise_rms = float(slope_noise_rms)

    # ------------------------------------------------------------------ geometry
    def slope_field(self, plate: np.ndarray, periodic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Slopes of a subaperture whose lower corner sits on every plate sample.

        ``sx[a, b]`` is the x slope of a subaperture whose corner (0, 0) is the
        plate sample ``(a, b)``. For a periodic plate the result has the
        plate's shape (indices wrap); otherwise ``(rows - os, cols - os)``.
        The slopes of the pupil window at an integer fine offset are then a
        strided slice, and a sub-pixel offset is their bilinear combination.
        """
        p = np.asarray(plate, dtype=float)
        if p.ndim != 2:
            raise WfsError(f"plate must be 2-D, got shape {p.shape}")
        o = self.os
        if periodic:
            dx = np.roll(p, -o, axis=1) - p
            dy = np.roll(p, -o, axis=0) - p
            sx = sum(w * np.roll(dx, -r, axis=0) for r, w in enumerate(self._weights))
            sy = sum(w * np.roll(dy, -r, axis=1) for r, w in enumerate(self._weights))
            return sx, sy
        if p.shape[0] <= o or p.shape[1] <= o:
            raise WfsError(f"plate {p.shape} is smaller than one subaperture ({o} samples)")
        rows, cols = p.shape[0] - o, p.shape[1] - o
        dx = p[:, o:] - p[:, :-o]          # (rows + o, cols)
        dy = p[o:, :] - p[:-o, :]          # (rows, cols + o)
        sx = np.zeros((rows, cols))
        sy = np.zeros((rows, cols))
        for r, w in enumerate(self._weights):
            sx += w * dx[r : r + rows, :cols]
            sy += w * dy[:rows, r : r + cols]
        return sx, sy

    def slopes(self, fine_phase: np.ndarray, masked: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free slopes (nm/subap, ``(N, N)``) of a fine pupil phase ``(..., N*os+1, N*os+1)``.

        Works on stacks (leading axes are kept). Slopes outside the aperture are
        zeroed unless ``masked=False``.
        """
        a = np.asarray(fine_phase, dtype=float)
        m = self.fine_size
        if a.shape[-2:] != (m, m):
            raise WfsError(f"fine phase must end with shape ({m}, {m}), got {a.shape}")
        o = self.os
        dx = a[..., :, o:] - a[..., :, :-o]      # (..., m, m - o)
        dy = a[..., o:, :] - a[..., :-o, :]      # (..., m - o, m)
        sx = np.zeros(a.shape[:-2] + (m - o, m - o))
        sy = np.zeros_like(sx)
        for r, w in enumerate(self._weights):
            sx += w * dx[..., r : r + m - o, :]
            sy += w * dy[..., :, r : r + m - o]
        sx = sx[..., ::o, ::o]
        sy = sy[..., ::o, ::o]
        if masked:
            sx = np.where(self.aperture, sx, 0.0)
            sy = np.where(self.aperture, sy, 0.0)
        return sx, sy

    # ------------------------------------------------------------------ noise
    def noise(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One frame of slope noise (nm/subap), zero outside the aperture.

        Drawn in blocks of frames (one generator call per block is much cheaper
        than one per frame); the sequence is fixed by the generator's seed.
        """
        if self.slope_noise_rms == 0.0:
            z = np.zeros((self.n, self.n))
            return z, z.copy()
        block = self._block
        if block is None or self._block_rng is not rng or self._block_pos >= len(block):
            block = rng.standard_normal((_NOISE_BLOCK, 2, self.n, self.n))
            block *= self.aperture
            self._block, self._block_rng, self._block_pos = block, rng, 0
        v = self._block[self._block_pos] * self.slope_noise_rms
        self._block_pos += 1
        return v[0], v[1]
