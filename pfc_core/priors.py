"""Per-mode variance priors: von Kármán open-loop turbulence and white measurement noise.

Both are expressed as expected ``|X(k, l)|^2`` of the project's unnormalised
half-plane modes (:mod:`pfc_core.fourier`), i.e. in nm^2 for nm maps, the
normalisation the Kalman model (:mod:`pfc_core.kalman`) uses for its driving
and noise variances.
"""

from __future__ import annotations

import numpy as np

from pfc_core.fourier import FourierGrid

__all__ = ["PriorError", "von_karman_mode_variance", "white_noise_mode_variance"]


class PriorError(ValueError):
    """Invalid prior parameters."""


def von_karman_mode_variance(n: int, outer_scale_subap: float, total_rms_nm: float) -> np.ndarray:
    """Expected ``|X(k, l)|^2`` of a von Kármán phase screen on an ``N x N`` periodic grid.

    The spatial PSD is ``(f^2 + 1/L0^2)^(-11/6)`` with ``f`` in cycles per
    subaperture; the result is scaled so that
    ``FourierGrid(n).rms_from_modes(sqrt(var))`` (piston excluded) equals
    ``total_rms_nm``. Piston is 0 (it is not sensed).

    Parameters
    ----------
    n : int
        Grid size ``N`` (even).
    outer_scale_subap : float
        Outer scale ``L0`` in subapertures (> 0; ``inf`` gives Kolmogorov).
    total_rms_nm : float
        RMS phase over the grid, piston excluded, nm (>= 0).

    Returns
    -------
    (N, N//2+1) float
        Mode variance, nm^2 (unnormalised FFT).
    """
    grid = FourierGrid(n)
    if not (outer_scale_subap > 0):
        raise PriorError(f"outer_scale_subap must be > 0, got {outer_scale_subap!r}")
    if not (np.isfinite(total_rms_nm) and total_rms_nm >= 0):
        raise PriorError(f"total_rms_nm must be finite and >= 0, got {total_rms_nm!r}")
    f2 = (grid.k.astype(float) ** 2 + grid.l.astype(float) ** 2) / n**2
    with np.errstate(divide="ignore"):
        psd = (f2 + 1.0 / outer_scale_subap**2) ** (-11.0 / 6.0)
    psd = np.where(grid.piston_mask, 0.0, psd)
    # rms^2 = sum(w |X|^2) / N^4 (Parseval, unnormalised FFT).
    scale = total_rms_nm**2 * n**4 / np.sum(grid.mode_weight * psd)
    return psd * scale


def white_noise_mode_variance(n: int, phase_noise_rms_nm: float) -> np.ndarray:
    """Expected ``|X(k, l)|^2`` of white phase noise of ``phase_noise_rms_nm`` per grid point.

    With the unnormalised FFT every mode has variance ``N^2 sigma^2`` (piston
    included). For slope noise propagated through a reconstructor use
    ``FourierReconstructor.noise_variance_per_mode`` instead.
    """
    FourierGrid(n)
    if not (np.isfinite(phase_noise_rms_nm) and phase_noise_rms_nm >= 0):
        raise PriorError(f"phase_noise_rms_nm must be finite and >= 0, got {phase_noise_rms_nm!r}")
    return np.full((n, n // 2 + 1), float(n) ** 2 * phase_noise_rms_nm**2)
