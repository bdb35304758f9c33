"""The simulated bench: atmosphere, Shack–Hartmann WFS, woofer + tweeter, delay, camera.

Timing (docs/ARCHITECTURE.md): at frame ``n`` the WFS reads
``r[n] = phi[n] - S[n] + noise``; a command given to :meth:`Bench.apply`
during frame ``n`` (computed from ``r[n]``) shapes the mirrors from frame
``n + D`` on, ``D = system.delay_frames``. So ``S[n] = command[n - D]``; the
mirrors are flat before the first command lands.

Calibration, fixed before any controller runs (the paper's section 2.2):

* the atmosphere is scaled so that the WFS-measured total — the FTR
  reconstruction of noise-free slopes with the plate still, RMS over the pupil
  with pupil piston removed, averaged over the plate's travel — is
  ``bench.atmosphere.total_rms_nm``;
* the slope noise is chosen so that the FTR-reconstructed noise alone (no
  atmosphere) has RMS ``bench.wfs.noise_rms_nm`` over the pupil.

"WFS-measured" always means: FTR of the configured geometry with tip/tilt
management (mean slopes -> plane), on the illuminated aperture (slope
management when it does not fill the grid), RMS over the pupil's
subaperture-grid points with pupil piston removed.

The per-frame cost is a handful of whole-array operations on ``(2, N, N)``
buffers: the atmosphere's open-loop slopes are a row of a table made once
over the plate's repeat period (or, when that table would be too big,
gathered from precomputed slope fields, bilinear in the sub-pixel position;
:mod:`bench_sim.atmosphere`); the noise is read from a seeded pool
(:class:`bench_sim.wfs.NoisePool`, a function of the frame number); the
mirrors' slopes are linear maps applied once per command into a reused
buffer, already masked to the aperture. The fine-grid residual phase (what the
WFS cannot see: fitting and aliasing errors) is computed only on request
(:meth:`true_residual_phase`, camera exposures).

Memory: the slope table holds ``period * 2 N^2`` float64 (640 frames, 13 MB
for ``configs/paper.toml``; at most ``open_loop_table_max_bytes``), the noise
pool ``2048 * 2 N^2`` float32 (21 MB at N = 36).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from bench_sim.atmosphere import TABLE_MAX_BYTES, Atmosphere, fft_screen
from bench_sim.camera import FarFieldCamera
from bench_sim.mirrors import TipTiltMirror, Tweeter, Woofer
from bench_sim.vibrations import VibrationLines
from bench_sim.wfs import NoisePool, ShackHartmann
from pfc_core.aperture import masked_rms
from pfc_core.dm import WooferModel
from pfc_core.ftr import FourierReconstructor

__all__ = ["Bench", "BenchError", "fine_pupil_mask"]


class BenchError(ValueError):
    """Bad use of the bench (wrong command shapes, impossible scenario)."""


def fine_pupil_mask(n: int, oversampling: int, diameter_subap: float, shape: str,
                    obstruction: float = 0.0) -> np.ndarray:
    """Pupil on the fine grid ``(N*os + 1)^2``: points inside the outline centred on ``(N/2, N/2)``.

    Fine point ``(r, c)`` sits at ``(r, c) / os`` subapertures (corner frame of
    :mod:`pfc_core.aperture`); points on the outline are inside, so a square
    pupil of diameter N keeps the whole grid.
    """
    pos = np.arange(n * oversampling + 1) / oversampling - n / 2.0
    y, x = pos[:, None], pos[None, :]
    r = diameter_subap / 2.0 + 1e-9
    if shape == "square":
        d = np.maximum(np.abs(x), np.abs(y))
    elif shape == "circular":
        d = np.hypot(x, y)
    else:
        raise BenchError(f"unknown pupil shape {shape!r}")
    mask = d <= r
    if obstruction > 0:
        mask &= d >= obstruction * diameter_subap / 2.0
    return mask


class Bench:
    """Software twin of the paper's lab bench.

    Parameters
    ----------
    config : services.config.PfcConfig
        Uses ``system`` (grid, pupil, delay) and ``bench`` (atmosphere, WFS,
        mirrors, camera). Read only; bench_sim never imports the configuration.
    aperture : (N, N) bool
        Illuminated subapertures of the pupil.
    reconstructor : pfc_core.ftr.FourierReconstructor
        The FTR of the WFS-measured calibration, with tip/tilt managed: a real
        WFS sees the global tilt, which a periodic FTR on a pupil filling the grid
        cannot represent (it would drop from the calibrated totals; with
        L0 = 60 subap it is most of the power).
    woofer_model : pfc_core.dm.WooferModel
        Influence functions of the woofer.
    camera : bool
        Expose the far-field camera automatically every
        ``bench.camera.stack_every_frames`` frames (in :meth:`advance`, on the
        frame being left). The runner may reset the stack after a warm-up
        with ``bench.camera.reset()``.
    open_loop_table_max_bytes : int
        Largest open-loop slope table to build (0: gather every frame).

    Attributes
    ----------
    frame : int
        Current frame number (0 after construction or :meth:`reset`).
    aperture : (N, N) bool
        Illuminated subapertures; slopes are zero outside.
    fine_pupil : (N*os+1, N*os+1) bool
        Pupil on the fine grid (camera, true residual RMS).
    slope_noise_rms : float
        Calibrated per-axis slope noise (nm/subap).
    reconstructor : pfc_core.ftr.FourierReconstructor
        The FTR used for calibration.
    """

    def __init__(self, config, *, aperture: np.ndarray, reconstructor: FourierReconstructor,
                 woofer_model: WooferModel, camera: bool = True,
                 open_loop_table_max_bytes: int = TABLE_MAX_BYTES) -> None:
        self.config = config
        sysc, bc = config.system, config.bench
        self.n = n = sysc.grid_size
        self.os = os_ = bc.wfs.oversampling
        self.delay_frames = sysc.delay_frames
        aperture = np.asarray(aperture, dtype=bool)
        if aperture.shape != (n, n):
            raise BenchError(f"aperture has shape {aperture.shape}, the grid is {(n, n)}")
        if reconstructor.n != n or woofer_model.n != n:
            raise BenchError(f"reconstructor (N = {reconstructor.n}) and woofer model (N = {woofer_model.n}) "
                             f"must be built for the bench's grid N = {n}")
        self.aperture = aperture
        self.fine_pupil = fine_pupil_mask(n, os_, sysc.pupil_diameter_subap, sysc.pupil_shape,
                                          sysc.central_obstruction)
        self.reconstructor = reconstructor
        self.wfs = ShackHartmann(n, os_, self.aperture)

        self.atmosphere = Atmosphere(bc.atmosphere, n, os_, self.wfs.slope_field, self.wfs_measured_rms,
                                     table_max_bytes=open_loop_table_max_bytes)
        self.wfs.set_noise(self._calibrate_noise(bc.wfs.noise_rms_nm, bc.wfs.seed))
        self.vibrations = VibrationLines(bc.vibrations, n, os_, self.wfs.slopes, self.wfs_measured_rms)
        self.slope_noise_rms = self.wfs.slope_noise_rms
        self.noise = NoisePool(self.aperture, self.slope_noise_rms, [bc.wfs.seed, 0x5EED])
        self._aperture2 = np.broadcast_to(self.aperture, (2, n, n)).astype(float)
        self._aperture_full = bool(self.aperture.all())  # nothing to mask (a square pupil filling the grid)

        wc, tc = bc.dm.woofer, bc.dm.tweeter
        self.woofer_model = woofer_model
        self.woofer = Woofer(self.woofer_model, self.wfs, wc.stroke_nm)
        self.tweeter = Tweeter(n, os_, tc.stroke_nm)
        self.tip_tilt = TipTiltMirror(n, os_, bc.dm.tip_tilt.stroke_nm)
        self._woofer_slopes = np.empty((2, n, n))

        cc = bc.camera
        ncp = np.zeros(self.fine_pupil.shape)
        if cc.non_common_path_rms_nm > 0:
            rng = np.random.default_rng(cc.seed)
            m = self.fine_pupil.shape[0]
            # Low-order-dominated static error: a Kolmogorov-like screen on the pupil scale.
            ncp = fft_screen((2 * m, 2 * m), 1.0 / os_, float(n), rng, subharmonic_levels=0)[:m, :m]
            ncp *= cc.non_common_path_rms_nm / masked_rms(ncp, self.fine_pupil)
        self.camera = FarFieldCamera(self.fine_pupil, cc.wavelength_nm, cc.padding, ncp)
        self.camera_enabled = bool(camera)
        self.stack_every_frames = cc.stack_every_frames
        self.reset()

    # ------------------------------------------------------------------ calibration
    def wfs_measured_rms(self, sx: np.ndarray, sy: np.ndarray) -> float:
        """RMS (nm) over the pupil, piston removed, of the FTR reconstruction of slopes."""
        sx = np.where(self.aperture, sx, 0.0)
        sy = np.where(self.aperture, sy, 0.0)
        return float(masked_rms(self.reconstructor.reconstruct(sx, sy), self.aperture))

    def _calibrate_noise(self, noise_rms_nm: float, seed: int) -> float:
        """Slope noise (nm/subap) whose FTR reconstruction has RMS ``noise_rms_nm`` over the pupil.

        Measured through the same reconstruction as the totals (tip/tilt
        included, slope management for a finite aperture) on fixed draws, so it
        is deterministic; the FTR's analytic model (no tilt, periodic) is the
        starting point and agrees within the tilt's share.
        """
        if noise_rms_nm == 0:
            return 0.0
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCA1]))
        unit = ShackHartmann(self.n, self.os, self.aperture, 1.0)
        var = np.mean([self.wfs_measured_rms(*unit.noise(rng)) ** 2 for _ in range(256)])
        return float(noise_rms_nm / np.sqrt(var))

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to frame 0: flat mirrors, no pending command, noise and camera restarted."""
        self.frame = 0
        self._pending: deque = deque()
        self._woofer_cmd = np.zeros(self.woofer.n_actuators)
        self._tweeter_cmd = np.zeros((self.n, self.n))
        self._tip_tilt_cmd = np.zeros(2)
        # Mirror slopes (2, N, N), masked to the aperture, of the commands in force; the pending
        # commands' slope buffers come from (and go back to) a free list instead of being allocated.
        self._dm = np.zeros((2, self.n, self.n))
        self._free_slopes: list[np.ndarray] = []
        self._cache_frame = -1
        self._cache: np.ndarray | None = None
        self.woofer.clipped_total = self.tweeter.clipped_total = self.tip_tilt.clipped_total = 0
        self.camera.reset()

    @property
    def woofer_command(self) -> np.ndarray:
        """Woofer command (nm, (n_act,)) shaping the mirror at the current frame."""
        return self._woofer_cmd

    @property
    def tweeter_command(self) -> np.ndarray:
        """Tweeter command (nm, (N, N)) shaping the mirror at the current frame."""
        return self._tweeter_cmd

    @property
    def clip_counts(self) -> dict[str, int]:
        """Actuators clipped at the mirrors' stroke since the last reset."""
        return {
            "woofer": self.woofer.clipped_total,
            "tweeter": self.tweeter.clipped_total,
            "tip_tilt": self.tip_tilt.clipped_total,
        }

    # ------------------------------------------------------------------ per frame
    def open_loop_slopes(self, frame: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free atmosphere slopes (nm/subap) at ``frame`` (default: current), no mirrors."""
        f = self.frame if frame is None else int(frame)
        sx, sy = self._disturbance_slopes(f)
        return sx * self.aperture, sy * self.aperture

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """WFS slopes (nm/subap, (N, N)) of the current frame: atmosphere - mirrors + noise.

        Repeated calls within a frame return the same measurement (fresh arrays).
        It is ``open_loop_measurement(frame) - mirror_slopes()``.
        """
        if self._cache_frame != self.frame:
            m = np.empty((2, self.n, self.n))
            self.open_loop_measurement(self.frame, out=m)
            m -= self._dm
            self._cache = m
            self._cache_frame = self.frame
        return self._cache[0].copy(), self._cache[1].copy()

    def apply(self, woofer_command, tweeter_command, tip_tilt_command=None, *, frame: int | None = None) -> None:
        """Commands computed from the current frame; they shape the mirrors from ``frame + D``.

        ``woofer_command`` (n_act,) and ``tweeter_command`` (N, N) are in nm,
        ``tip_tilt_command`` ``(tx, ty)`` in nm/subap (None: flat). Validated
        and clipped at the stroke now; a second call for the same frame
        replaces the first.

        ``frame`` (keyword): the WFS frame the commands were computed from, for
        a free-running bench that takes them after it has moved on (default:
        the current frame). They shape the mirrors from ``frame + D``, or from
        the next frame if that is already past.
        """
        w = self.woofer.clip(woofer_command)
        t = self.tweeter.clip(tweeter_command)
        p = self.tip_tilt.clip(tip_tilt_command)
        s = self._free_slopes.pop() if self._free_slopes else np.empty((2, self.n, self.n))
        self.tweeter.slopes_into(t, s)
        self.woofer.slopes_into(w, self._woofer_slopes, constant=p)  # the tip/tilt plane: constant slopes
        np.add(s, self._woofer_slopes, out=s)
        if not self._aperture_full:
            np.multiply(s, self._aperture2, out=s)
        source = self.frame if frame is None else int(frame)
        active = max(source + self.delay_frames, self.frame + 1)
        while self._pending and self._pending[-1][0] >= active:
            self._free_slopes.append(self._pending.pop()[4])  # a newer command replaces anything not yet in force
        self._pending.append((active, w, t, p, s))

    # ------------------------------------------------------------------ free-running precompute
    def open_loop_measurement(self, frame: int, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The part of WFS frame ``frame`` that does not depend on the mirrors (nm/subap, (N, N)).

        Atmosphere slopes on the aperture plus that frame's noise, so that at
        frame ``n`` :meth:`measure` equals ``open_loop_measurement(n) -
        mirror_slopes()``. A free-running bench prepares it while it waits for
        commands: the DMs' effect is linear, so only a subtraction is left for
        the frame itself. Every mirror-independent term of a frame is added
        here, and only here.

        The noise is a function of ``frame`` alone (:class:`bench_sim.wfs.NoisePool`),
        so calls may come in any order and repeat. Returns fresh arrays, or
        views of ``out`` (a C-contiguous float64 ``(2, N, N)`` array, written
        in place) when it is given.
        """
        f = int(frame)
        m = np.empty((2, self.n, self.n)) if out is None else out
        self.noise.write(f, m)                  # zero off the aperture already
        self.atmosphere.add_slopes(f, m)
        if self.vibrations.active:
            vx, vy = self.vibrations.slopes(f)
            m[0] += vx
            m[1] += vy
        if not self._aperture_full:
            np.multiply(m, self._aperture2, out=m)
        return m[0], m[1]

    def _disturbance_slopes(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Atmosphere plus vibration lines (bench_sim.vibrations), noise-free slopes at ``frame``."""
        ax, ay = self.atmosphere.slopes(frame)
        if self.vibrations.active:
            vx, vy = self.vibrations.slopes(frame)
            ax, ay = ax + vx, ay + vy
        return ax, ay

    def mirror_slopes(self, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """WFS slopes (nm/subap, (N, N)) of the mirrors shaping the current frame, zero off the aperture.

        Fresh arrays, or views of ``out`` (``(2, N, N)``, overwritten) when it is given.
        """
        if out is None:
            out = self._dm.copy()
        else:
            np.copyto(out, self._dm)
        return out[0], out[1]

    def advance(self) -> None:
        """Move to the next frame (camera exposure of the frame being left, if due)."""
        if self.camera_enabled and self.frame % self.stack_every_frames == 0:
            self.camera.expose(self.true_residual_phase())
        self.frame += 1
        while self._pending and self._pending[0][0] <= self.frame:
            self._free_slopes.append(self._dm)
            _, self._woofer_cmd, self._tweeter_cmd, self._tip_tilt_cmd, self._dm = self._pending.popleft()

    # ------------------------------------------------------------------ truth
    def atmosphere_phase(self) -> np.ndarray:
        """Open-loop phase (nm) on the fine pupil grid at the current frame (vibration lines included)."""
        phase = self.atmosphere.phase(self.frame)
        return phase + self.vibrations.phase(self.frame) if self.vibrations.active else phase

    def dm_surface(self) -> np.ndarray:
        """Woofer + tweeter + tip/tilt surface (nm) on the fine pupil grid at the current frame."""
        return (
            self.woofer.surface(self._woofer_cmd)
            + self.tweeter.surface(self._tweeter_cmd)
            + self.tip_tilt.surface(self._tip_tilt_cmd)
        )

    def true_residual_phase(self) -> np.ndarray:
        """Residual phase (nm) on the fine grid, atmosphere - both mirrors, no noise.

        It contains what the WFS cannot see (fitting, aliasing). Zero outside
        :attr:`fine_pupil`; piston not removed.
        """
        return (self.atmosphere_phase() - self.dm_surface()) * self.fine_pupil

    def true_residual_rms(self) -> float:
        """RMS (nm) of :meth:`true_residual_phase` over the fine pupil, piston removed."""
        return float(masked_rms(self.true_residual_phase(), self.fine_pupil))
