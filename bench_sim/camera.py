"""Far-field camera: PSFs from the residual phase, stacked like the paper's camera.

The PSF of a fine pupil phase ``phi`` (nm) at wavelength ``lambda`` is
``|FFT(P exp(2 i pi (phi + ncp) / lambda))|^2`` on a grid zero-padded
about ``padding`` times (the next fast FFT length; ``size / M`` samples per lambda/D), normalised by the
diffraction-limited peak of the same pupil so that a flat wavefront has peak
1. ``ncp`` is the non-common-path aberration, seen by the camera but not by the
WFS. Exposures are accumulated and averaged ("stacked"); the stacked Strehl
is the peak of the mean PSF, and the extended Maréchal Strehl
``exp(-(2 pi sigma / lambda)^2)`` uses the RMS over the pupil of each
exposure's phase (piston removed), averaged in variance.
"""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft

__all__ = ["FarFieldCamera", "CameraError", "marechal_strehl", "radial_profile"]


class CameraError(ValueError):
    """Bad camera input (shape, wavelength, empty pupil)."""


def marechal_strehl(rms_nm, wavelength_nm: float):
    """Extended Maréchal approximation ``exp(-(2 pi rms / lambda)^2)``."""
    return np.exp(-((2.0 * np.pi * np.asarray(rms_nm) / wavelength_nm) ** 2))


def radial_profile(image: np.ndarray, center: tuple[float, float], bin_width: float = 1.0):
    """Azimuthal mean of ``image`` about ``center`` (row, col) in rings of ``bin_width`` pixels.

    Returns ``(radius_px, profile)``, the radius at each ring's mean position.
    """
    ny, nx = image.shape
    yy, xx = np.indices((ny, nx))
    r = np.hypot(yy - center[0], xx - center[1])
    idx = (r / bin_width).astype(int)
    counts = np.bincount(idx.ravel())
    sums = np.bincount(idx.ravel(), weights=image.ravel())
    rs = np.bincount(idx.ravel(), weights=r.ravel())
    ok = counts > 0
    return rs[ok] / counts[ok], sums[ok] / counts[ok]


class FarFieldCamera:
    """PSF camera on the fine pupil grid.

    Parameters
    ----------
    pupil : (M, M) bool or float array
        Pupil transmission on the fine grid (M = N*os + 1).
    wavelength_nm : float
        Imaging wavelength.
    padding : int
        Zero-padding factor (samples per lambda/D).
    non_common_path_nm : (M, M) array or None
        Static aberration seen only by the camera (nm).
    """

    def __init__(self, pupil: np.ndarray, wavelength_nm: float, padding: int = 4,
                 non_common_path_nm: np.ndarray | None = None) -> None:
        p = np.asarray(pupil, dtype=float)
        if p.ndim != 2 or p.shape[0] != p.shape[1]:
            raise CameraError(f"pupil must be a square 2-D array, got shape {p.shape}")
        if not p.any():
            raise CameraError("pupil is empty")
        if not wavelength_nm > 0:
            raise CameraError(f"wavelength_nm must be > 0, got {wavelength_nm}")
        if padding < 1:
            raise CameraError(f"padding must be >= 1, got {padding}")
        self.pupil = p
        self._on = p > 0
        self.m = p.shape[0]
        self.wavelength_nm = float(wavelength_nm)
        # A 5-smooth FFT length near padding * M (M = N*os + 1 is often not).
        self.size = int(sfft.next_fast_len(int(padding * self.m)))
        if non_common_path_nm is None:
            non_common_path_nm = np.zeros_like(p)
        ncp = np.asarray(non_common_path_nm, dtype=float)
        if ncp.shape != p.shape:
            raise CameraError(f"non-common-path map must have shape {p.shape}, got {ncp.shape}")
        self.ncp = ncp
        self._dl_peak = float(p.sum()) ** 2
        self.reset()

    def reset(self) -> None:
        """Empty the stack."""
        self._sum = np.zeros((self.size, self.size))
        self._var_sum = 0.0
        self.exposures = 0

    def pupil_rms(self, phase_nm: np.ndarray) -> float:
        """RMS (nm) over the pupil, piston removed, of ``phase + ncp``."""
        a = (np.asarray(phase_nm, dtype=float) + self.ncp)[self._on]
        w = self.pupil[self._on]
        mean = np.sum(w * a) / w.sum()
        return float(np.sqrt(np.sum(w * (a - mean) ** 2) / w.sum()))

    def psf(self, phase_nm: np.ndarray) -> np.ndarray:
        """Single-exposure PSF normalised to the diffraction-limited peak, centred (fftshift)."""
        ph = np.asarray(phase_nm, dtype=float)
        if ph.shape != self.pupil.shape:
            raise CameraError(f"phase must have shape {self.pupil.shape}, got {ph.shape}")
        field = (self.pupil * np.exp(2j * np.pi * (ph + self.ncp) / self.wavelength_nm)).astype(np.complex64)
        # Zero padding in two passes: only the M pupil rows need the first FFT.
        f = sfft.fft(sfft.fft(field, n=self.size, axis=1), n=self.size, axis=0, overwrite_x=True)
        img = (f.real.astype(float) ** 2 + f.imag.astype(float) ** 2) / self._dl_peak
        return np.fft.fftshift(img)

    def expose(self, phase_nm: np.ndarray) -> None:
        """Add one exposure of the residual phase (nm, fine grid) to the stack."""
        self._sum += self.psf(phase_nm)
        self._var_sum += self.pupil_rms(phase_nm) ** 2
        self.exposures += 1

    @property
    def stacked_psf(self) -> np.ndarray:
        """Mean PSF of the stack (diffraction-limited peak = 1)."""
        if self.exposures == 0:
            raise CameraError("no exposure stacked yet")
        return self._sum / self.exposures

    def strehl_peak(self) -> float:
        """Strehl of the stack from its PSF peak."""
        return float(self.stacked_psf.max())

    def rms_nm(self) -> float:
        """Far-field RMS wavefront error (nm): RMS of the stacked exposures' pupil RMS."""
        if self.exposures == 0:
            raise CameraError("no exposure stacked yet")
        return float(np.sqrt(self._var_sum / self.exposures))

    def strehl_marechal(self) -> float:
        """Extended Maréchal Strehl of the stack's RMS wavefront error."""
        return float(marechal_strehl(self.rms_nm(), self.wavelength_nm))

    def profile(self) -> tuple[np.ndarray, np.ndarray]:
        """Radial profile of the stacked PSF: (radius in lambda/D, normalised intensity)."""
        c = self.size // 2
        r, prof = radial_profile(self.stacked_psf, (c, c))
        return r * self.m / self.size, prof
