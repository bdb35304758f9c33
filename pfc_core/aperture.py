"""Pupil masks on the subaperture grid, and statistics over a pupil.

Geometry
--------
The ``N x N`` subaperture grid is indexed ``mask[y, x]`` (row = y, column =
x, as in :mod:`pfc_core.fourier`). Subaperture ``(y, x)`` covers the square
``[x, x+1] x [y, y+1]`` in subaperture units, so its centre sits at
``(x + 1/2, y + 1/2)`` and the grid centre at ``(N/2, N/2)``. A subaperture
is illuminated when its centre lies inside the pupil outline.

For the Fried geometry the phase lives on subaperture *corners*:
phase point ``(y, x)`` is the lower-left corner of subaperture ``(y, x)``
(see :func:`fried_phase_points`).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ApertureError",
    "pupil_mask",
    "validate_aperture",
    "touches_edge",
    "fills_grid",
    "fried_phase_points",
    "masked_rms",
]


class ApertureError(ValueError):
    """An aperture mask or a pupil description is invalid."""


def pupil_mask(
    n: int,
    diameter_subap: float,
    shape: str = "circular",
    obstruction: float = 0.0,
) -> np.ndarray:
    """Illuminated-subaperture mask of a pupil centred on the grid.

    Parameters
    ----------
    n : int
        Grid size ``N`` (subapertures across the grid).
    diameter_subap : float
        Pupil diameter in subapertures (side length for ``"square"``).
        A square of diameter ``N`` fills the whole grid.
    shape : {"circular", "square"}
        Outline of the pupil.
    obstruction : float
        Central obstruction as a fraction of the diameter, in ``[0, 1)``;
        same outline as the pupil (a disc for ``"circular"``, a square for
        ``"square"``).

    Returns
    -------
    numpy.ndarray of bool, shape (N, N)
        True where the subaperture centre is inside the pupil (and outside
        the obstruction).

    Raises
    ------
    ApertureError
        For a non-positive size, a diameter larger than the grid, an unknown
        shape, an obstruction outside ``[0, 1)`` or a pupil that illuminates
        no subaperture.
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ApertureError(f"grid size n must be a positive integer, got {n!r}")
    d = float(diameter_subap)
    if not np.isfinite(d) or d <= 0:
        raise ApertureError(f"diameter_subap must be a positive number, got {diameter_subap!r}")
    if d > n:
        raise ApertureError(f"diameter_subap={d} is larger than the grid (n={n})")
    ob = float(obstruction)
    if not (0.0 <= ob < 1.0):
        raise ApertureError(f"obstruction must be a fraction of the diameter in [0, 1), got {obstruction!r}")
    c = np.arange(n) + 0.5 - n / 2.0  # subaperture centres relative to the grid centre
    x = c[None, :]
    y = c[:, None]
    # A tiny tolerance keeps centres exactly on the outline out: a square of
    # even diameter D on an even grid then gives exactly D subapertures.
    tol = 1e-9
    r_out = d / 2.0 - tol
    r_in = ob * d / 2.0 + tol
    if shape == "circular":
        r2 = x**2 + y**2
        mask = r2 < r_out**2
        if ob > 0:
            mask &= r2 >= r_in**2
    elif shape == "square":
        cheb = np.maximum(np.abs(x), np.abs(y))
        mask = cheb < r_out
        if ob > 0:
            mask &= cheb >= r_in
    else:
        raise ApertureError(f"unknown pupil shape {shape!r}; expected 'circular' or 'square'")
    if not mask.any():
        raise ApertureError(
            f"a {shape} pupil of diameter {d} subap (obstruction {ob}) illuminates no subaperture"
        )
    return mask


def validate_aperture(aperture, n: int) -> np.ndarray:
    """Check an aperture mask and return it as a read-only bool array.

    Raises
    ------
    ApertureError
        If it is not a boolean array, not ``(n, n)``, or empty.
    """
    a = np.asarray(aperture)
    if a.dtype != np.bool_:
        raise ApertureError(f"aperture must be a boolean mask, got dtype {a.dtype}")
    if a.shape != (n, n):
        raise ApertureError(f"aperture must have shape {(n, n)}, got {a.shape}")
    if not a.any():
        raise ApertureError("aperture is empty: no illuminated subaperture")
    a = a.copy()
    a.setflags(write=False)
    return a


def touches_edge(aperture: np.ndarray) -> bool:
    """True if any illuminated subaperture lies in the outer row/column of the grid."""
    a = np.asarray(aperture, dtype=bool)
    return bool(a[0, :].any() or a[-1, :].any() or a[:, 0].any() or a[:, -1].any())


def fills_grid(aperture: np.ndarray) -> bool:
    """True if every subaperture of the grid is illuminated."""
    return bool(np.asarray(aperture, dtype=bool).all())


def fried_phase_points(aperture: np.ndarray) -> np.ndarray:
    """Phase points (subaperture corners) touched by illuminated subapertures.

    In the Fried geometry subaperture ``(y, x)`` measures the phase at the
    corners ``(y, x), (y, x+1), (y+1, x), (y+1, x+1)`` (periodic indices).

    Parameters
    ----------
    aperture : bool (N, N)
        Illuminated subapertures.

    Returns
    -------
    bool (N, N)
        True at every corner of an illuminated subaperture. For a pupil that
        fills the grid this wraps and is all True.
    """
    a = np.asarray(aperture, dtype=bool)
    right = np.roll(a, 1, axis=-1)  # corner (y, x) is the (y, x+1) corner of subap (y, x-1)
    return a | right | np.roll(a, 1, axis=-2) | np.roll(right, 1, axis=-2)


def masked_rms(a: np.ndarray, mask: np.ndarray, remove_piston: bool = True) -> np.ndarray:
    """RMS of maps over the points of a mask.

    Parameters
    ----------
    a : array (..., N, N)
        Real maps (e.g. phase in nm); leading axes are independent maps.
    mask : bool (N, N)
        Points to include (e.g. the pupil).
    remove_piston : bool
        Subtract each map's mean over the mask first (the piston is invisible
        to the wavefront sensor and irrelevant to image quality).

    Returns
    -------
    float or array (...)
        RMS over the mask, in the units of ``a``.
    """
    arr = np.asarray(a, dtype=float)
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise ApertureError(f"mask must be boolean, got dtype {m.dtype}")
    if arr.ndim < 2 or arr.shape[-2:] != m.shape:
        raise ApertureError(f"maps of shape {arr.shape} do not end with the mask shape {m.shape}")
    count = int(m.sum())
    if count == 0:
        raise ApertureError("mask is empty: no point to take the RMS over")
    vals = arr[..., m]  # (..., count)
    if remove_piston:
        vals = vals - vals.mean(axis=-1, keepdims=True)
    rms = np.sqrt(np.mean(vals**2, axis=-1))
    return rms[()] if rms.ndim == 0 else rms
