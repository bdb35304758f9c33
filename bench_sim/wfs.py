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
the bench so that the FTR-reconstructed noise has the configured RMS. The
bench's per-frame noise comes from a :class:`NoisePool`: a fixed, seeded pool
of standard normals read at a pseudo-random offset and sign that depend only
on the frame number, so a frame costs two array operations instead of a
generator call.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ShackHartmann", "NoisePool", "WfsError"]

_NOISE_BLOCK = 64  # frames of noise drawn per generator call
_MASK64 = (1 << 64) - 1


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

    def separable_factors(self, profiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis factors of the slopes of separable surfaces ``p_a(y) p_b(x)``.

        ``profiles`` ``(k, N*os + 1)`` are 1-D fine profiles. Returns
        ``(mean, diff)``, each ``(k, N)``: ``mean[a, Y]`` is the trapezoidal
        mean of ``p_a`` over subaperture row ``Y``, ``diff[a, X]`` its
        difference across subaperture column ``X``. The unmasked slopes of the
        surface ``p_a(y) p_b(x)`` are then ``sx = outer(mean[a], diff[b])`` and
        ``sy = outer(diff[a], mean[b])``.
        """
        p = np.asarray(profiles, dtype=float)
        if p.ndim != 2 or p.shape[1] != self.fine_size:
            raise WfsError(f"profiles must have shape (k, {self.fine_size}), got {p.shape}")
        o, n = self.os, self.n
        mean = sum(w * p[:, r : r + n * o : o] for r, w in enumerate(self._weights))
        diff = p[:, o::o] - p[:, : n * o : o]
        return mean, diff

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


def _mix64(x: int) -> int:
    """A 64-bit integer hash (the splitmix64 finaliser): consecutive inputs give unrelated outputs."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


class NoisePool:
    """White slope noise of every frame, read from a fixed pool of standard normals.

    The pool holds ``pool_frames`` frames' worth of independent standard
    normals (float32, normalised to zero mean and unit variance), drawn once
    from ``seed``. Frame ``f``'s noise is the contiguous run of ``2 N^2``
    values starting at a pseudo-random offset, times a pseudo-random sign,
    times the per-axis RMS on the aperture (zero elsewhere); offset and sign
    are a hash of ``(seed, f)``. So the noise is a function of the frame number
    alone (the same for any call order, and after a reset), and within a
    frame the values are independent. Two frames whose runs overlap share
    values at shifted positions; the random sign makes that correlation zero
    on average, so the noise spectrum is white in expectation.

    Parameters
    ----------
    aperture : (N, N) bool
        Illuminated subapertures.
    slope_noise_rms : float
        Per-axis RMS (nm/subap).
    seed : int or sequence of int
        Seeds the pool and the per-frame offsets.
    pool_frames : int
        Size of the pool in frames (memory: ``pool_frames * 2 N^2 * 4`` bytes).
    """

    def __init__(self, aperture: np.ndarray, slope_noise_rms: float, seed, pool_frames: int = 2048) -> None:
        aperture = np.asarray(aperture)
        if aperture.ndim != 2 or aperture.shape[0] != aperture.shape[1] or aperture.dtype != bool:
            raise WfsError(f"aperture must be a square bool array, got {aperture.dtype} {aperture.shape}")
        if not np.isfinite(slope_noise_rms) or slope_noise_rms < 0:
            raise WfsError(f"slope_noise_rms must be finite and >= 0, got {slope_noise_rms}")
        if pool_frames < 2:
            raise WfsError(f"pool_frames must be >= 2, got {pool_frames}")
        n = aperture.shape[0]
        self.n = n
        self.slope_noise_rms = float(slope_noise_rms)
        self.frame_size = 2 * n * n
        ss = np.random.SeedSequence(seed)
        self._key = int(ss.generate_state(1, np.uint64)[0])
        rng = np.random.default_rng(ss)
        pool = rng.standard_normal(pool_frames * self.frame_size, dtype=np.float32)
        pool -= pool.mean(dtype=np.float64)
        pool /= pool.std(dtype=np.float64)
        self.pool = pool
        self._span = pool.size - self.frame_size + 1   # number of distinct offsets
        # Per-value gain: the RMS on the aperture, 0 off it, by sign bit; a plain scalar when the
        # aperture is the whole grid (a cheaper product).
        if aperture.all():
            self._gain = (self.slope_noise_rms, -self.slope_noise_rms)
        else:
            gain = np.broadcast_to(aperture * self.slope_noise_rms, (2, n, n)).reshape(-1)
            self._gain = (gain.copy(), -gain)

    @property
    def nbytes(self) -> int:
        """Memory held by the pool (bytes)."""
        return int(self.pool.nbytes)

    def _draw(self, frame: int) -> tuple[int, int]:
        h = _mix64((int(frame) ^ self._key) & _MASK64)
        return (h >> 1) % self._span, h & 1

    def write(self, frame: int, out: np.ndarray) -> np.ndarray:
        """Write frame ``frame``'s noise (nm/subap) into ``out``, a C-contiguous float64 ``(2, N, N)`` array."""
        if out.shape != (2, self.n, self.n) or not out.flags.c_contiguous:
            raise WfsError(f"out must be a C-contiguous (2, {self.n}, {self.n}) array, got {out.shape}")
        if self.slope_noise_rms == 0.0:
            out[...] = 0.0
            return out
        offset, sign = self._draw(frame)
        np.multiply(self.pool[offset : offset + self.frame_size], self._gain[sign], out=out.reshape(-1))
        return out

    def frame(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``frame``'s noise (nm/subap, two fresh ``(N, N)`` arrays, x then y)."""
        out = self.write(frame, np.empty((2, self.n, self.n)))
        return out[0], out[1]
