"""Frozen-flow phase plates for the simulated bench.

A plate is a von Kármán (or Kolmogorov) random phase screen made by the FFT
method, sampled ``oversampling`` times per subaperture, that translates behind
the pupil at a sub-pixel velocity. Two boundary behaviours, as on the paper's
bench (a plate on a linear stepper):

* ``"reset"``: the plate is bigger than its travel plus the pupil, so the
  window never sees the same turbulence twice; after travelling
  ``plate_length_subap`` along its direction it jumps back to its start (a
  spike in the residual every ``plate_length / |v|`` frames: 640 frames at
  0.25 subap/frame for the paper's 160-subaperture plate).
* ``"wrap"``: the plate is periodic with period ``plate_length_subap`` in both
  axes, and the window wraps around it.

Coordinates: plate samples ``P[r, c]`` at ``(y, x) = (r, c) / oversampling``
subapertures. The pupil window's corner ``(0, 0)`` (the phase-grid point
(0, 0)) sits on plate coordinate ``p(t)``; a screen moving toward +x,
``phi(x - v t)``, needs ``p(t) = p0 - v t`` (see :mod:`pfc_core.fourier`).
Sub-pixel positions are bilinear interpolations of the plate; bilinear
interpolation commutes with the (linear, shift-invariant) Shack–Hartmann
operator, so the open-loop slopes are gathered from precomputed slope fields
(:meth:`bench_sim.wfs.ShackHartmann.slope_field`) with the same weights. That
is what makes a frame cost microseconds instead of a fine-grid convolution.

The motion is deterministic and, for rational velocities, periodic in frames
(a reset plate repeats every ``plate_length / |v|`` frames, a wrapping one when
both components have travelled whole periods). When one period of the summed
open-loop slopes fits in ``table_max_bytes`` the atmosphere tabulates it once
and a frame is a row copy (:attr:`Atmosphere.table_frames`); otherwise it
gathers per frame as above.

Units: phase in nm, positions in subapertures (``*_subap``) or fine samples
(``*_fine``), velocities in subapertures/frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Callable, Sequence

import numpy as np

__all__ = [
    "von_karman_psd",
    "fft_screen",
    "PhasePlate",
    "Atmosphere",
    "AtmosphereError",
    "TABLE_MAX_BYTES",
]

#: largest open-loop slope table an atmosphere builds (bytes); above it, slopes are gathered per frame
TABLE_MAX_BYTES = 256 * 2**20
#: largest repeat period (frames) looked for in a plate's motion
_MAX_REPEAT_FRAMES = 10**6


class AtmosphereError(ValueError):
    """An atmosphere that cannot be built (bad sizes, velocities or scaling)."""


def von_karman_psd(
    f_cycles_per_subap: np.ndarray, outer_scale_subap: float | None, inner_scale_subap: float | None = None
) -> np.ndarray:
    """Shape of the von Kármán phase PSD, ``(f^2 + 1/L0^2)^(-11/6) exp(-(f/f_m)^2)``.

    The Kolmogorov constant ``0.0229 r0^(-5/3)`` is left out on purpose: every
    plate is rescaled to a WFS-measured RMS, so only the shape matters.
    ``outer_scale_subap=None`` gives Kolmogorov (the caller removes f = 0).
    ``inner_scale_subap`` ``l0`` adds the Tatarskii cut-off
    ``f_m = 5.92 / (2 pi l0)`` cycles/subap (None or 0: none): a machined
    phase plate has a finest structure, and it sets how much power lies above
    the subapertures' Nyquist frequency (the bench's fitting and aliasing terms).
    """
    f = np.asarray(f_cycles_per_subap, dtype=float)
    f0sq = 0.0 if outer_scale_subap is None else 1.0 / outer_scale_subap**2
    with np.errstate(divide="ignore"):
        psd = (f**2 + f0sq) ** (-11.0 / 6.0)
    if inner_scale_subap:
        fm = 5.92 / (2.0 * np.pi * inner_scale_subap)
        psd = psd * np.exp(-((f / fm) ** 2))
    return psd


def fft_screen(
    shape: tuple[int, int],
    spacing_subap: float,
    outer_scale_subap: float | None,
    rng: np.random.Generator,
    subharmonic_levels: int = 3,
    inner_scale_subap: float | None = None,
) -> np.ndarray:
    """Random phase screen (arbitrary units) by the FFT method.

    Parameters
    ----------
    shape : (rows, cols)
        Samples of the screen.
    spacing_subap : float
        Sample spacing in subapertures (``1 / oversampling``).
    outer_scale_subap : float or None
        von Kármán outer scale in subapertures; None for Kolmogorov.
    rng : numpy Generator
        Source of randomness (same seed gives the same screen).
    subharmonic_levels : int
        Levels of 3x3 subharmonics added to restore the power below the
        screen's lowest FFT frequency (0 keeps the screen periodic).

    Returns
    -------
    ndarray
        Real screen of the given shape with zero mean; its PSD follows
        :func:`von_karman_psd` in the same arbitrary scale for the FFT part and
        the subharmonics.
    """
    ny, nx = shape
    fy = np.fft.fftfreq(ny, spacing_subap)
    fx = np.fft.fftfreq(nx, spacing_subap)
    dfy, dfx = 1.0 / (ny * spacing_subap), 1.0 / (nx * spacing_subap)
    f = np.hypot(fy[:, None], fx[None, :])
    psd = von_karman_psd(f, outer_scale_subap, inner_scale_subap)
    psd[0, 0] = 0.0
    # Real part of a complex Gaussian sum: each frequency carries variance psd*df^2.
    coeff = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * np.sqrt(psd * dfx * dfy)
    screen = np.fft.fft2(coeff).real
    if subharmonic_levels > 0:
        y = np.arange(ny)[:, None] * spacing_subap
        x = np.arange(nx)[None, :] * spacing_subap
        low = np.zeros(shape)
        for p in range(1, subharmonic_levels + 1):
            sy, sx = dfy / 3**p, dfx / 3**p
            for i in (-1, 0, 1):
                for j in (-1, 0, 1):
                    if i == 0 and j == 0:
                        continue
                    fyy, fxx = i * sy, j * sx
                    w = float(von_karman_psd(np.hypot(fyy, fxx), outer_scale_subap))
                    c = (rng.standard_normal() + 1j * rng.standard_normal()) * np.sqrt(w * sx * sy)
                    # Separable plane wave: two 1-D exponentials instead of a 2-D one.
                    ey = c * np.exp(2j * np.pi * fyy * y)
                    ex = np.exp(2j * np.pi * fxx * x)
                    low += ey.real * ex.real - ey.imag * ex.imag
        screen = screen + low
    return screen - screen.mean()


@dataclass
class _SlopeField:
    sx: np.ndarray
    sy: np.ndarray


class PhasePlate:
    """One frozen-flow layer: a fine-sampled screen and its motion.

    Parameters
    ----------
    n_subap : int
        Pupil window size in subapertures (the phase grid N).
    oversampling : int
        Plate samples per subaperture.
    plate_length_subap : int
        Travel before a reset ("reset") or period of the plate ("wrap").
    velocity_subap_per_frame : (vx, vy)
        Screen velocity toward +x / +y.
    boundary : "reset" | "wrap"
    outer_scale_subap : float or None
        von Kármán outer scale (None: Kolmogorov).
    seed : int or numpy SeedSequence
        Same seed, same plate.
    inner_scale_subap : float or None
        Inner scale of the plate (see :func:`von_karman_psd`); None: none.

    Attributes
    ----------
    phase : ndarray
        The plate (nm once :attr:`scale` is set; raw screen times scale).
    scale : float
        Multiplier applied to the raw screen (set by calibration).
    period_frames : float or None
        Frames between resets (``plate_length / |v|``) or of one wrap period
        along the travel; None for a still plate.
    """

    def __init__(
        self,
        n_subap: int,
        oversampling: int,
        plate_length_subap: int,
        velocity_subap_per_frame: Sequence[float],
        boundary: str = "reset",
        outer_scale_subap: float | None = 60.0,
        seed: int | np.random.SeedSequence = 1,
        inner_scale_subap: float | None = None,
    ) -> None:
        if boundary not in ("reset", "wrap"):
            raise AtmosphereError(f"boundary must be 'reset' or 'wrap', got {boundary!r}")
        if oversampling < 1 or n_subap < 2:
            raise AtmosphereError(f"need n_subap >= 2 and oversampling >= 1, got {n_subap}, {oversampling}")
        if plate_length_subap < 1:
            raise AtmosphereError(f"plate_length_subap must be positive, got {plate_length_subap}")
        v = np.asarray(velocity_subap_per_frame, dtype=float)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise AtmosphereError(f"velocity_subap_per_frame must be two finite numbers, got {velocity_subap_per_frame!r}")
        if boundary == "wrap" and plate_length_subap < n_subap + 2:
            raise AtmosphereError(
                f"a wrapping plate of {plate_length_subap} subapertures is smaller than the pupil window "
                f"({n_subap} + 2)"
            )
        self.n = int(n_subap)
        self.os = int(oversampling)
        self.length = int(plate_length_subap)
        self.velocity = (float(v[0]), float(v[1]))
        self.boundary = boundary
        self.periodic = boundary == "wrap"
        rng = np.random.default_rng(seed)
        speed = float(np.hypot(*v))
        self.speed = speed
        self._u = v / speed if speed > 0 else np.zeros(2)
        if self.periodic:
            side = self.length * self.os
            raw = fft_screen((side, side), 1.0 / self.os, outer_scale_subap, rng, subharmonic_levels=0,
                             inner_scale_subap=inner_scale_subap)
            self._p0 = np.zeros(2)
        else:
            # Travel + window + one sample for the bilinear neighbour + margin.
            side = (self.length + self.n + 2) * self.os
            raw = fft_screen((side, side), 1.0 / self.os, outer_scale_subap, rng, subharmonic_levels=3,
                             inner_scale_subap=inner_scale_subap)
            # The window moves by -u*s on the plate (s = travelled distance): start
            # on the side it moves away from so the whole travel stays inside.
            self._p0 = np.maximum(0.0, self._u * self.length) * self.os + 0.5 * self.os
        self.raw = raw
        self.scale = 1.0
        self.period_frames = self.length / speed if speed > 0 else None
        self._fields: _SlopeField | None = None
        self._window = self.n * self.os + 1
        if self.periodic:
            # Pad by wrapping so every window position is a plain slice.
            pad = self._window + self.os + 2
            self._raw_padded = np.pad(raw, ((0, pad), (0, pad)), mode="wrap")

    # ------------------------------------------------------------------ motion
    def origin_fine(self, frame: int) -> tuple[float, float]:
        """Plate coordinate (fine samples, (row, col)) of the window's corner (0, 0) at ``frame``."""
        if self.speed == 0.0:
            return (float(self._p0[1]), float(self._p0[0]))
        if self.periodic:
            px = self._p0[0] - self.velocity[0] * frame * self.os
            py = self._p0[1] - self.velocity[1] * frame * self.os
            side = self.length * self.os
            return (float(py % side), float(px % side))
        # Travelled distance, restarted every plate_length (the stepper resets).
        s = (self.speed * frame) % self.length
        if self.length - s < 1e-9:  # float noise at an exact multiple
            s = 0.0
        px = self._p0[0] - self._u[0] * s * self.os
        py = self._p0[1] - self._u[1] * s * self.os
        return (float(py), float(px))

    @staticmethod
    def _split(py: float, px: float) -> tuple[int, int, float, float]:
        iy, ix = int(np.floor(py)), int(np.floor(px))
        return iy, ix, py - iy, px - ix

    def _bilinear_slice(self, a: np.ndarray, py: float, px: float, size: int, step: int) -> np.ndarray:
        iy, ix, fy, fx = self._split(py, px)
        stop = (size - 1) * step + 1
        s00 = a[iy : iy + stop : step, ix : ix + stop : step]
        if fy == 0.0 and fx == 0.0:
            return s00.copy()
        s01 = a[iy : iy + stop : step, ix + 1 : ix + 1 + stop : step]
        s10 = a[iy + 1 : iy + 1 + stop : step, ix : ix + stop : step]
        s11 = a[iy + 1 : iy + 1 + stop : step, ix + 1 : ix + 1 + stop : step]
        return (1 - fy) * ((1 - fx) * s00 + fx * s01) + fy * ((1 - fx) * s10 + fx * s11)

    # ------------------------------------------------------------------ outputs
    def window_phase(self, frame: int) -> np.ndarray:
        """Phase (nm) on the pupil's fine grid, ``(N*os + 1, N*os + 1)``, at ``frame``."""
        py, px = self.origin_fine(frame)
        src = self._raw_padded if self.periodic else self.raw
        return self.scale * self._bilinear_slice(src, py, px, self._window, 1)

    def prepare_slopes(self, slope_field: Callable[[np.ndarray, bool], tuple[np.ndarray, np.ndarray]]) -> None:
        """Precompute the plate's slope fields with the WFS operator ``slope_field(plate, periodic)``."""
        sx, sy = slope_field(self.raw, self.periodic)
        if self.periodic:
            pad = self.n * self.os + 2
            sx = np.pad(sx, ((0, pad), (0, pad)), mode="wrap")
            sy = np.pad(sy, ((0, pad), (0, pad)), mode="wrap")
        self._fields = _SlopeField(sx, sy)

    def slopes(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free Shack–Hartmann slopes (nm/subap, ``(N, N)``) of the plate at ``frame``."""
        if self._fields is None:
            raise AtmosphereError("call prepare_slopes() before slopes()")
        py, px = self.origin_fine(frame)
        sx = self._bilinear_slice(self._fields.sx, py, px, self.n, self.os)
        sy = self._bilinear_slice(self._fields.sy, py, px, self.n, self.os)
        return self.scale * sx, self.scale * sy

    def repeat_frames(self) -> int | None:
        """Smallest ``P >= 1`` with the window at frame ``f + P`` where it is at ``f``, for every ``f``.

        1 for a still plate; None when the velocity is not a ratio of small
        integers (no repeat within ``_MAX_REPEAT_FRAMES`` frames).
        """
        if self.speed == 0.0:
            return 1
        if self.periodic:
            rates = [abs(c) / self.length for c in self.velocity if c != 0.0]
        else:
            rates = [self.speed / self.length]
        period = 1
        for rate in rates:
            q = Fraction(rate).limit_denominator(_MAX_REPEAT_FRAMES)
            if abs(float(q) - rate) > 1e-12 * rate:
                return None
            period = math.lcm(period, q.denominator)
            if period > _MAX_REPEAT_FRAMES:
                return None
        return period

    def calibration_frames(self, count: int = 32) -> np.ndarray:
        """Frames spread evenly over one travel (a single frame for a still plate)."""
        if self.period_frames is None:
            return np.zeros(1, dtype=int)
        return np.unique(np.floor(np.arange(count) * self.period_frames / count).astype(int))


class Atmosphere:
    """All layers plus the optional static aberration, scaled to the WFS-measured RMS.

    Parameters
    ----------
    cfg : services.config.AtmosphereConfig
    n_subap, oversampling : int
        Phase grid N and fine samples per subaperture.
    slope_field : callable
        ``slope_field(plate, periodic) -> (sx, sy)``, the WFS operator on a
        whole plate (:meth:`bench_sim.wfs.ShackHartmann.slope_field`).
    measured_rms : callable
        ``measured_rms(sx, sy) -> nm``: what the WFS reports as RMS phase over
        the pupil for noise-free slopes (FTR reconstruction, pupil piston
        removed). Calibration makes the average over the travel of
        ``measured_rms**2`` equal ``total_rms_nm**2``, each layer holding its
        ``power_fraction`` of it.
    table_max_bytes : int
        Tabulate one repeat period of the open-loop slopes when it fits in
        this many bytes (0: never).

    Attributes
    ----------
    table_frames : int or None
        Rows of the open-loop slope table (the repeat period in frames), None
        when slopes are gathered per frame.
    table_nbytes : int
        Memory held by the table (0 without one).
    """

    def __init__(
        self,
        cfg,
        n_subap: int,
        oversampling: int,
        slope_field: Callable[[np.ndarray, bool], tuple[np.ndarray, np.ndarray]],
        measured_rms: Callable[[np.ndarray, np.ndarray], float],
        table_max_bytes: int = TABLE_MAX_BYTES,
    ) -> None:
        self.cfg = cfg
        self.n = n_subap
        self.os = oversampling
        root = np.random.SeedSequence(cfg.seed)
        seeds = root.spawn(len(cfg.layers) + 1)
        L0 = cfg.outer_scale_subap
        self.layers: list[PhasePlate] = []
        # A disabled atmosphere builds no plate at all (noise-only calibration runs).
        enabled = cfg.enabled and cfg.total_rms_nm > 0
        for layer, ss in zip(cfg.layers if enabled else [], seeds[:-1]):
            plate = PhasePlate(n_subap, oversampling, cfg.plate_length_subap, layer.velocity_subap_per_frame,
                               cfg.boundary, L0, ss, cfg.inner_scale_subap or None)
            plate.prepare_slopes(slope_field)
            self.layers.append(plate)
        self.static: PhasePlate | None = None
        if cfg.static_aberration_rms_nm > 0:
            self.static = PhasePlate(n_subap, oversampling, n_subap + 2, (0.0, 0.0), "reset", L0, seeds[-1])
            self.static.prepare_slopes(slope_field)
        self._calibrate(measured_rms)
        self._table: np.ndarray | None = None
        self.table_frames: int | None = None
        self._tabulate(int(table_max_bytes))

    def _calibrate(self, measured_rms: Callable[[np.ndarray, np.ndarray], float]) -> None:
        for layer, lc in zip(self.layers, self.cfg.layers):
            layer.scale = 1.0
            ms = np.mean([measured_rms(*layer.slopes(int(t))) ** 2 for t in layer.calibration_frames()])
            if not ms > 0:
                raise AtmosphereError("a phase plate gives zero WFS-measured RMS; cannot scale it")
            layer.scale = self.cfg.total_rms_nm * np.sqrt(lc.power_fraction / ms)
        if self.static is not None:
            self.static.scale = 1.0
            ms = measured_rms(*self.static.slopes(0)) ** 2
            self.static.scale = self.cfg.static_aberration_rms_nm / np.sqrt(ms)

    def repeat_frames(self) -> int | None:
        """Repeat period (frames) of the summed open-loop slopes: lcm of the moving layers' (None if any has none)."""
        period = 1
        for plate in self._active():
            p = plate.repeat_frames()
            if p is None:
                return None
            period = math.lcm(period, p)
        return period

    def _tabulate(self, max_bytes: int) -> None:
        # After calibration: the table holds the scaled slopes.
        period = self.repeat_frames()
        if period is None or period * 2 * self.n * self.n * 8 > max_bytes:
            return
        table = np.empty((period, 2, self.n, self.n))
        for f in range(period):
            self._gather(f, table[f])
        self._table, self.table_frames = table, period

    @property
    def table_nbytes(self) -> int:
        return 0 if self._table is None else int(self._table.nbytes)

    @property
    def max_period_frames(self) -> float | None:
        """Longest reset/wrap period among the layers (None if all are still)."""
        p = [l.period_frames for l in self.layers if l.period_frames is not None]
        return max(p) if p else None

    def reset_frames(self, n_frames: int) -> np.ndarray:
        """Frames ``f`` in ``[1, n_frames)`` at which a moving "reset" plate jumps back to its start.

        Frame ``f`` is a reset frame when the plate's travelled distance at ``f``
        is smaller than at ``f - 1`` (the same rule as :meth:`PhasePlate.origin_fine`).
        Wrapping plates never jump; an empty array without moving reset plates.
        """
        out: set[int] = set()
        f = np.arange(int(n_frames), dtype=float)
        for plate in self._active():
            if plate.periodic or plate.speed == 0.0:
                continue
            s = (plate.speed * f) % plate.length
            s[plate.length - s < 1e-9] = 0.0
            out.update(int(i) for i in np.flatnonzero(np.diff(s) < 0) + 1)
        return np.array(sorted(out), dtype=np.int64)

    def slopes(self, frame: int, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free open-loop slopes (nm/subap) of all layers and the static aberration.

        Fresh ``(N, N)`` arrays, or views of ``out`` (a ``(2, N, N)`` float64
        array written in place) when it is given.
        """
        if out is None:
            out = np.empty((2, self.n, self.n))
        if self._table is not None:
            np.copyto(out, self._table[int(frame) % self.table_frames])
        else:
            self._gather(int(frame), out)
        return out[0], out[1]

    def add_slopes(self, frame: int, out: np.ndarray) -> None:
        """Add :meth:`slopes` of ``frame`` to ``out`` (a ``(2, N, N)`` float64 array) in place."""
        if self._table is not None:
            np.add(out, self._table[int(frame) % self.table_frames], out=out)
        else:
            self._gather(int(frame), out, add=True)

    def _gather(self, frame: int, out: np.ndarray, add: bool = False) -> None:
        """Sum of the layers' interpolated slopes at ``frame`` into (or, ``add``, onto) ``out`` (2, N, N)."""
        if not add:
            out[...] = 0.0
        for plate in self._active():
            ax, ay = plate.slopes(frame)
            out[0] += ax
            out[1] += ay

    def phase(self, frame: int) -> np.ndarray:
        """Open-loop phase (nm) on the fine pupil grid ``(N*os + 1, N*os + 1)``."""
        m = self.n * self.os + 1
        out = np.zeros((m, m))
        for plate in self._active():
            out += plate.window_phase(frame)
        return out

    def _active(self):
        for plate in self.layers:
            if plate.scale != 0.0:
                yield plate
        if self.static is not None:
            yield self.static
