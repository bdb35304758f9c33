"""Fourier transform reconstructor (FTR): slopes -> phase, and the forward models.

Slopes are modelled per Fourier mode as ``Sx = Gx Phi`` and ``Sy = Gy Phi``;
the least-squares inverse is

    Phi_hat = (conj(Gx) Sx + conj(Gy) Sy) / (|Gx|^2 + |Gy|^2),

with ``Phi_hat = 0`` wherever ``|G|^2 = |Gx|^2 + |Gy|^2`` vanishes (piston,
and waffle for the Fried and mod-hud filters). Conventions (grid layout,
half plane, unnormalised ``rfft2``, ``theta_x``/``theta_y``) are those of
:mod:`pfc_core.fourier`. Units: slopes in nm of phase difference per
subaperture, phase in nm.

Geometries (``a = theta_x``, x/column axis; ``b = theta_y``, y/row axis):

``"hudgin"``
    Phase and slopes on one lattice, forward differences:
    ``sx[y, x] = phi[y, x+1] - phi[y, x]``; ``Gx = e^{ia} - 1``.
``"fried"``
    Phase on subaperture corners, each slope the mean of the two parallel
    edge differences:
    ``sx[y, x] = ((phi[y, x+1] - phi[y, x]) + (phi[y+1, x+1] - phi[y+1, x])) / 2``;
    ``Gx = (e^{ia} - 1)(1 + e^{ib}) / 2``.
``"mod-hud"``
    Poyneer's modified Hudgin filter for Fried sensors:
    ``Gx = e^{ib/2}(e^{ia} - 1)`` with ``Gx = 0`` on the row ``b = pi``,
    ``Gy = e^{ia/2}(e^{ib} - 1)`` with ``Gy = 0`` on the column ``a = pi``
    (the half-sample shift has no Hermitian-consistent value there). Its
    forward model is the filter itself. On true Fried slopes its transfer is
    real, in [0, 1], 1 near DC and 0 at waffle.

Finite apertures use Poyneer's slope management ("edge correction"): slopes
outside the aperture are zeroed and, in every row (x slopes) and column
(y slopes) that crosses the aperture, the slope just before the first and
just after the last illuminated subaperture are set to minus half the
line's slope sum, so every periodic line integral closes.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft as _sfft

from pfc_core import _kernels
from pfc_core.aperture import ApertureError, fills_grid, touches_edge, validate_aperture
from pfc_core.fourier import FAST_FFT, FourierGrid, fft2_inplace, rfft2_into
from pfc_core.fused import FusedReconstruction

__all__ = [
    "GEOMETRIES",
    "FTRInputError",
    "FourierReconstructor",
    "slope_filters",
    "forward_slopes",
]

GEOMETRIES = ("hudgin", "fried", "mod-hud")

# |G|^2 is O(1) (at most 8); entries below this are "unseen" (exact zeros in
# floating point: piston and waffle).
_UNSEEN_TOL = 1e-12


class FTRInputError(ValueError):
    """Invalid input to the Fourier reconstructor (shape, values, options)."""


def _check_geometry(geometry: str) -> str:
    if geometry not in GEOMETRIES:
        raise FTRInputError(f"unknown WFS geometry {geometry!r}; expected one of {GEOMETRIES}")
    return geometry


def slope_filters(grid: FourierGrid, geometry: str) -> tuple[np.ndarray, np.ndarray]:
    """Slope filters ``(Gx, Gy)`` of a geometry on the half plane.

    Parameters
    ----------
    grid : FourierGrid
        The ``N x N`` grid.
    geometry : {"hudgin", "fried", "mod-hud"}
        Sensor / reconstructor geometry.

    Returns
    -------
    Gx, Gy : complex arrays (N, N//2+1)
        ``FFT(sx) = Gx FFT(phi)``, ``FFT(sy) = Gy FFT(phi)``
        (dimensionless; slopes per subaperture).
    """
    _check_geometry(geometry)
    a = grid.theta_x
    b = grid.theta_y
    ea = np.exp(1j * a)
    eb = np.exp(1j * b)
    if geometry == "hudgin":
        gx = ea - 1.0
        gy = eb - 1.0
    elif geometry == "fried":
        gx = 0.5 * (ea - 1.0) * (1.0 + eb)
        gy = 0.5 * (eb - 1.0) * (1.0 + ea)
    else:  # mod-hud
        gx = np.exp(0.5j * b) * (ea - 1.0)
        gy = np.exp(0.5j * a) * (eb - 1.0)
        n = grid.n
        gx = np.where(grid.l == -n // 2, 0.0, gx)
        gy = np.where(grid.k == n // 2, 0.0, gy)
    return gx.astype(np.complex128), gy.astype(np.complex128)


def forward_slopes(phase: np.ndarray, geometry: str) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free slopes of a periodic phase map for a geometry.

    Hudgin and Fried are computed in the spatial domain (periodic
    differences with ``np.roll``), independently of the Fourier filters;
    mod-hud, which has no finite-difference form, is its own Fourier filter.

    Parameters
    ----------
    phase : real array (..., N, N)
        Phase in nm on the phase points (corners for Fried), periodic.
    geometry : {"hudgin", "fried", "mod-hud"}

    Returns
    -------
    sx, sy : real arrays (..., N, N)
        Slopes in nm per subaperture; ``sx[..., y, x]`` belongs to
        subaperture ``(y, x)``.
    """
    _check_geometry(geometry)
    p = np.asarray(phase, dtype=float)
    if p.ndim < 2 or p.shape[-1] != p.shape[-2]:
        raise FTRInputError(f"phase must have shape (..., N, N), got {p.shape}")
    if geometry == "hudgin":
        sx = np.roll(p, -1, axis=-1) - p
        sy = np.roll(p, -1, axis=-2) - p
    elif geometry == "fried":
        px = np.roll(p, -1, axis=-1)  # phi[y, x+1]
        py = np.roll(p, -1, axis=-2)  # phi[y+1, x]
        pxy = np.roll(px, -1, axis=-2)  # phi[y+1, x+1]
        sx = 0.5 * ((px - p) + (pxy - py))
        sy = 0.5 * ((py - p) + (pxy - px))
    else:
        n = p.shape[-1]
        grid = FourierGrid(n)
        gx, gy = slope_filters(grid, "mod-hud")
        ph = _sfft.rfft2(p)
        sx = _sfft.irfft2(gx * ph, s=(n, n))
        sy = _sfft.irfft2(gy * ph, s=(n, n))
    return sx, sy


class FourierReconstructor:
    """Fourier transform reconstructor for one grid, geometry and aperture.

    Parameters
    ----------
    n : int
        Grid size ``N`` (even): slopes and phase are ``(N, N)`` maps.
    geometry : {"mod-hud", "hudgin", "fried"}
        Reconstruction filter. "mod-hud" is the default for Fried
        (Shack-Hartmann) sensors; "fried" is the exact Fried inverse (noisy
        near waffle); "hudgin" assumes Hudgin slopes.
    aperture : bool array (N, N) or None
        Illuminated subapertures. ``None`` means the whole grid (periodic).
        Slopes outside the aperture are ignored (they may be NaN).
    slope_management : bool or None
        Poyneer's edge correction. ``None`` (default): on when an aperture
        that does not fill the grid is given. It needs an empty subaperture
        on every side of the aperture.
    tip_tilt : bool
        Tip/tilt management: subtract the mean slopes over the aperture
        before the FTR and add the corresponding plane back to the
        reconstructed phase (:meth:`reconstruct`). :meth:`reconstruct_modes`
        then returns the modes of the tip/tilt-removed phase and the removed
        mean slopes are in :attr:`last_tip_tilt`.

    Attributes
    ----------
    grid : FourierGrid
    geometry : str
    aperture : bool (N, N) or None
    slope_management, tip_tilt : bool
    gx, gy : complex (N, N//2+1)
        Slope filters of ``geometry``.
    g2 : float (N, N//2+1)
        ``|Gx|^2 + |Gy|^2``.
    controlled : bool (N, N//2+1)
        False where the mode is unseen (piston; waffle for Fried/mod-hud);
        the reconstruction is exactly zero there.

    Raises
    ------
    FTRInputError
        Bad grid size, geometry, aperture, or slope management requested for
        an aperture that touches the grid edge.
    """

    def __init__(
        self,
        n: int,
        geometry: str = "mod-hud",
        aperture: np.ndarray | None = None,
        slope_management: bool | None = None,
        tip_tilt: bool = False,
    ) -> None:
        try:
            self.grid = FourierGrid(n)
        except ValueError as exc:
            raise FTRInputError(str(exc)) from None
        self.n = int(n)
        self.geometry = _check_geometry(geometry)
        if aperture is not None:
            try:
                aperture = validate_aperture(aperture, self.n)
            except ApertureError as exc:
                raise FTRInputError(str(exc)) from None
            if fills_grid(aperture):
                aperture = None if slope_management is not True else aperture
        self.aperture = aperture
        if slope_management is None:
            slope_management = aperture is not None
        self.slope_management = bool(slope_management)
        if self.slope_management:
            if aperture is None:
                raise FTRInputError("slope_management=True needs an aperture that does not fill the grid")
            if touches_edge(aperture):
                raise FTRInputError(
                    "slope management needs at least one empty subaperture on every side of the "
                    "aperture, but the aperture touches the grid edge; use a larger grid, a "
                    "smaller pupil, or slope_management=False"
                )
        self.tip_tilt = bool(tip_tilt)

        gx, gy = slope_filters(self.grid, self.geometry)
        g2 = np.abs(gx) ** 2 + np.abs(gy) ** 2
        controlled = g2 > _UNSEEN_TOL
        safe = np.where(controlled, g2, 1.0)
        hx = np.where(controlled, np.conj(gx) / safe, 0.0)
        hy = np.where(controlled, np.conj(gy) / safe, 0.0)
        self.gx, self.gy, self.g2 = gx, gy, g2
        self.controlled = controlled
        # The combined filters, stacked to match the (2, N, N) slope buffer.
        self._h = np.ascontiguousarray(np.stack([hx, hy]))
        # The same filters for the complex FFT z of sx + i sy (the fused fast loop's forward transform):
        # hx X + hy Y = ab[0] z[k] + ab[1] conj(z[-k]), X = (z[k] + conj z[-k]) / 2, Y = (z[k] - conj z[-k]) / 2i.
        self._ab = np.ascontiguousarray(np.stack([(hx - 1j * hy) / 2, (hx + 1j * hy) / 2]))
        for arr in (self.gx, self.gy, self.g2, self.controlled, self._h, self._ab):
            arr.setflags(write=False)

        self._setup_buffers()

    # ------------------------------------------------------------------ setup
    def _setup_buffers(self) -> None:
        n = self.n
        self._s = np.zeros((2, n, n))  # working slopes (x, y), reused every frame
        self._x = np.zeros((2, n, n // 2 + 1), dtype=complex)  # their FFT, for reconstruct_modes(out=...)
        self._tt = np.zeros(2)  # last removed mean slopes (x, y), nm/subap
        self._load_sums = np.zeros(2)  # slope sums of the compiled load (finiteness check without tip/tilt)
        # Compiled fast path (pfc_core._kernels), chosen at construction: the load of a full-grid
        # frame (copy + sums) and the filter combination after the FFT, one call each.
        self._k_load = self._k_combine = self._k_load_z = None
        if _kernels.enabled() and FAST_FFT:
            if self.aperture is None:
                self._k_load = _kernels.entry("ftr_load")
                self._k_load_z = _kernels.entry("ftr_load_z")
            self._k_combine = _kernels.entry("ftr_combine")
            self._z = np.zeros((n, n), dtype=complex)  # FFT of sx + i sy, for _forward_fused
        ap = self.aperture
        self._count = n * n if ap is None else int(ap.sum())
        if not self.slope_management:
            self._rows = self._cols = None
            return
        rows = np.flatnonzero(ap.any(axis=1))
        first_x = np.argmax(ap[rows], axis=1)
        last_x = n - 1 - np.argmax(ap[rows, ::-1], axis=1)
        cols = np.flatnonzero(ap.any(axis=0))
        first_y = np.argmax(ap[:, cols], axis=0)
        last_y = n - 1 - np.argmax(ap[::-1, cols], axis=0)
        self._rows, self._cols = rows, cols
        # Flat indices into one (N, N) slope map for the corrected entries.
        self._x_left = rows * n + (first_x - 1)
        self._x_right = rows * n + (last_x + 1)
        self._y_low = (first_y - 1) * n + cols
        self._y_high = (last_y + 1) * n + cols
        # Fast path: -1/2 line sums by two mat-vec products into one (2N,)
        # buffer, then one gather and one scatter into the flat (2, N, N) buffer.
        self._mhalf = np.full(n, -0.5)
        self._sums = np.empty((2, n))
        self._src = np.concatenate([rows, rows, n + cols, n + cols])
        self._dst = np.concatenate([self._x_left, self._x_right, n * n + self._y_low, n * n + self._y_high])
        self._vals = np.empty(self._src.size)

    # ------------------------------------------------------------ validation
    def _check_map(self, a, name: str, allow_stack: bool) -> np.ndarray:
        arr = np.asarray(a)
        if arr.dtype.kind not in "fiu":
            raise FTRInputError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
        n = self.n
        if arr.ndim < 2 or arr.shape[-2:] != (n, n) or (arr.ndim > 2 and not allow_stack):
            want = f"(..., {n}, {n})" if allow_stack else f"({n}, {n})"
            raise FTRInputError(f"{name} must have shape {want}, got {arr.shape}")
        return arr

    def _check_finite(self, s: np.ndarray) -> None:
        """Raise if the (illuminated part of the) working slopes is not finite."""
        if np.isfinite(s.sum()):
            return
        for i, name in enumerate(("sx", "sy")):
            bad = ~np.isfinite(s[..., i, :, :])
            if bad.any():
                where = "inside the aperture" if self.aperture is not None else ""
                raise FTRInputError(
                    f"{name} contains {int(bad.sum())} NaN/inf value(s) {where}".rstrip()
                )
        raise FTRInputError("slopes are too large: their sum overflows")

    # ------------------------------------------------------------- fast path
    def reconstruct_modes(
        self, sx: np.ndarray, sy: np.ndarray, check: bool = True, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Reconstructed phase modes of one frame (the per-frame fast path).

        Parameters
        ----------
        sx, sy : real arrays (N, N)
            Slopes in nm per subaperture. Values outside the aperture are
            ignored.
        check : bool
            Validate shapes, dtype and finiteness. The fast loop may pass
            False for input it has already validated.
        out : complex array (N, N//2+1), optional
            Write the result here instead (the fast loop's buffer): then
            nothing is allocated and the FFT runs into an internal buffer.

        Returns
        -------
        complex array (N, N//2+1)
            ``Phi_hat`` in the unnormalised ``rfft2`` convention of
            :mod:`pfc_core.fourier` (nm), zero at uncontrolled modes. A new
            array each call (a view of the FFT's own output; nothing else is
            allocated per frame), or ``out``.
        """
        if check:
            sx = self._check_map(sx, "sx", allow_stack=False)
            sy = self._check_map(sy, "sy", allow_stack=False)
        s = self._s
        k_load = self._k_load
        if (
            k_load is not None
            and self._kernel_out_ok(out)
            and sx.dtype == np.float64
            and sy.dtype == np.float64
            and sx.flags.c_contiguous
            and sy.flags.c_contiguous
            and sx.shape == s.shape[1:]
            and sy.shape == s.shape[1:]
        ):
            # Full grid: a constant only moves the zeroed (0, 0) bin, and that bin of the
            # forward FFT is each map's sum: the mean slopes and the finiteness check for free.
            k_load(sx, sy, s)
            x = rfft2_into(s, self._x)
            sums = self._tt if self.tip_tilt else self._load_sums
            if not self._k_combine(x, self._h, out, sums, float(self._count)):
                if check:
                    self._check_finite(s)  # raises, naming the bad map
                # unchecked non-finite input: what the numpy path gives (NaNs propagate)
                if self.tip_tilt:
                    np.sum(s, axis=(1, 2), out=self._tt)
                    self._tt /= self._count
                np.multiply(x, self._h, out=x)
                np.add(x[0], x[1], out=out)
            return out
        self._load_general(sx, sy, check)
        if out is not None and FAST_FFT:
            x = rfft2_into(s, self._x)
            if self._k_combine is not None and self._kernel_out_ok(out):
                # (the sums it also returns are not wanted here: tip/tilt was handled above)
                if self._k_combine(x, self._h, out, self._load_sums, 1.0):
                    return out
            np.multiply(x, self._h, out=x)
            return np.add(x[0], x[1], out=out)
        x = _sfft.rfft2(s)
        np.multiply(x, self._h, out=x)
        if out is not None:
            return np.add(x[0], x[1], out=out)
        np.add(x[0], x[1], out=x[0])
        return x[0]

    def _load_general(self, sx: np.ndarray, sy: np.ndarray, check: bool) -> None:
        """Slopes into the working buffer: aperture mask, tip/tilt removal, finiteness, management."""
        s = self._s
        ap = self.aperture
        if ap is None:
            np.copyto(s[0], sx)
            np.copyto(s[1], sy)
        else:
            # Zero everything first: management writes outside the aperture.
            s.fill(0.0)
            np.copyto(s[0], sx, where=ap)
            np.copyto(s[1], sy, where=ap)
        if self.tip_tilt:
            # One reduction gives the mean slopes and the finiteness check.
            tt = self._tt
            np.sum(s, axis=(1, 2), out=tt)
            if check and not (math.isfinite(tt[0]) and math.isfinite(tt[1])):
                self._check_finite(s)
            tt /= self._count
            if ap is not None:
                np.subtract(s[0], tt[0], out=s[0], where=ap)
                np.subtract(s[1], tt[1], out=s[1], where=ap)
            # On the full grid a constant only moves the (0, 0) bin, which the filters zero.
        elif check:
            self._check_finite(s)
        if self.slope_management:
            self._manage_frame(s)

    def _forward_fused(self, sx: np.ndarray, sy: np.ndarray) -> tuple[np.ndarray, bool]:
        """First half of :meth:`reconstruct_modes` for a fused caller (the compiled fast loop).

        ``sx``, ``sy`` must already be C-contiguous float64 (N, N) (the caller
        checks; nothing else is validated here). Loads the frame as
        ``sx + i sy`` and runs one complex forward FFT into the internal (N, N)
        buffer (one transform instead of two real ones), which is returned with ``pending``: True on the full
        grid, where the mean slopes (into :attr:`last_tip_tilt` if tip/tilt is
        managed) and the finiteness check are left to the caller's combination
        from the (0, 0) bin (``_kernels._loop_front``, with the filters
        ``_ab``; on failure call :meth:`_check_finite` on ``_s``, which
        raises); False when they were done here (raising on non-finite slopes).
        """
        z = self._z
        if self._k_load_z is not None:
            self._k_load_z(sx, sy, z)
            return fft2_inplace(z), True
        self._load_general(sx, sy, True)
        np.copyto(z.real, self._s[0])
        np.copyto(z.imag, self._s[1])
        return fft2_inplace(z), False

    def _check_fused(self, sx: np.ndarray, sy: np.ndarray) -> None:
        """After a failed :meth:`_forward_fused` (non-finite (0, 0) bin): raise, naming the bad map."""
        self._k_load(sx, sy, self._s)
        self._check_finite(self._s)

    @property
    def fused_ok(self) -> bool:
        """Whether :meth:`_forward_fused` can be used (compiled kernels and the fast FFTs, :data:`pfc_core.fourier.FAST_FFT`)."""
        return self._k_combine is not None

    def fused_plan(self) -> "FusedReconstruction | None":
        """What the fused fast-loop frame may use of this reconstructor (:mod:`pfc_core.fused`), or None."""
        if not self.fused_ok:
            return None
        return FusedReconstruction(
            forward=self._forward_fused, check=self._check_fused, filters=self._ab, count=float(self._count),
            mean_slopes=self._tt if self.tip_tilt else self._load_sums,
        )

    def _kernel_out_ok(self, out) -> bool:
        """Whether ``out`` can be handed to the compiled combination (it does no bounds checks)."""
        return (
            out is not None
            and isinstance(out, np.ndarray)
            and out.dtype == np.complex128
            and out.shape == self._x.shape[1:]
            and out.flags.c_contiguous
            and out.flags.writeable
        )

    def _remove_tip_tilt(self, s: np.ndarray) -> None:
        ap = self.aperture
        for i in range(2):
            m = s[i].sum() / self._count
            self._tt[i] = m
            if ap is None:
                s[i] -= m
            else:
                np.subtract(s[i], m, out=s[i], where=ap)

    def _manage_frame(self, s: np.ndarray) -> None:
        np.matmul(s[0], self._mhalf, out=self._sums[0])  # -1/2 row sums of sx
        np.matmul(self._mhalf, s[1], out=self._sums[1])  # -1/2 column sums of sy
        np.take(self._sums.reshape(-1), self._src, out=self._vals)
        s.reshape(-1)[self._dst] = self._vals

    @property
    def last_tip_tilt(self) -> tuple[float, float]:
        """Mean (x, y) slopes in nm/subap removed in the last single-frame call (tip_tilt only)."""
        return float(self._tt[0]), float(self._tt[1])

    # ----------------------------------------------------------- general path
    def prepare_slopes(self, sx: np.ndarray, sy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Slopes exactly as the FTR transforms them (masking, tip/tilt, management).

        Parameters
        ----------
        sx, sy : real arrays (..., N, N)
            Slopes in nm per subaperture.

        Returns
        -------
        sx_p, sy_p : arrays (..., N, N)
            Zero outside the aperture, tip/tilt removed if enabled, edge
            corrected if slope management is on.
        tilt : array (..., 2)
            Removed mean slopes (x, y), nm/subap (zeros without tip/tilt).
        """
        sx = self._check_map(sx, "sx", allow_stack=True)
        sy = self._check_map(sy, "sy", allow_stack=True)
        if sx.shape != sy.shape:
            raise FTRInputError(f"sx and sy shapes differ: {sx.shape} vs {sy.shape}")
        s = np.stack([sx, sy], axis=-3).astype(float, copy=True)
        ap = self.aperture
        if ap is not None:
            s = np.where(ap, s, 0.0)
        self._check_finite(s)
        tilt = np.zeros(s.shape[:-2])
        if self.tip_tilt:
            tilt = s.sum(axis=(-2, -1)) / self._count
            s = s - tilt[..., None, None] * (1.0 if ap is None else ap)
        if self.slope_management:
            n = self.n
            lead = s.shape[:-3]
            flat = s.reshape(lead + (2, n * n))
            rs = -0.5 * s[..., 0, :, :].sum(axis=-1)[..., self._rows]
            flat[..., 0, self._x_left] = rs
            flat[..., 0, self._x_right] = rs
            cs = -0.5 * s[..., 1, :, :].sum(axis=-2)[..., self._cols]
            flat[..., 1, self._y_low] = cs
            flat[..., 1, self._y_high] = cs
            s = flat.reshape(s.shape)
        return s[..., 0, :, :], s[..., 1, :, :], tilt

    def tip_tilt_plane(self, tilt_x: float | np.ndarray, tilt_y: float | np.ndarray) -> np.ndarray:
        """Phase plane (nm) with the given mean slopes, zero mean over the grid.

        ``plane[y, x] = tilt_x (x - (N-1)/2) + tilt_y (y - (N-1)/2)`` on the
        phase points; leading axes of ``tilt_x``/``tilt_y`` broadcast.
        """
        c = np.arange(self.n) - (self.n - 1) / 2.0
        tx = np.asarray(tilt_x, dtype=float)[..., None, None]
        ty = np.asarray(tilt_y, dtype=float)[..., None, None]
        return tx * c[None, :] + ty * c[:, None]

    def reconstruct(self, sx: np.ndarray, sy: np.ndarray, check: bool = True) -> np.ndarray:
        """Reconstructed phase (nm) from slopes (nm/subap).

        Parameters
        ----------
        sx, sy : real arrays (N, N) or stacks (..., N, N)
            Slopes; values outside the aperture are ignored.
        check : bool
            Validate single-frame input (stacks are always validated).

        Returns
        -------
        real array (..., N, N)
            Phase on the phase points (subaperture corners for Fried,
            Hudgin lattice otherwise), zero mean over the grid (plus the
            tip/tilt plane when managed). Remove the aperture piston if needed
            (:func:`pfc_core.aperture.masked_rms` does).
        """
        n = self.n
        if np.ndim(sx) == 2 and np.ndim(sy) == 2:
            modes = self.reconstruct_modes(sx, sy, check=check)
            phase = _sfft.irfft2(modes, s=(n, n))
            if self.tip_tilt:
                phase += self.tip_tilt_plane(*self._tt)
            return phase
        px, py, tilt = self.prepare_slopes(sx, sy)
        modes = self._h[0] * _sfft.rfft2(px) + self._h[1] * _sfft.rfft2(py)
        phase = _sfft.irfft2(modes, s=(n, n))
        if self.tip_tilt:
            phase += self.tip_tilt_plane(tilt[..., 0], tilt[..., 1])
        return phase

    # ---------------------------------------------------------- forward model
    def slopes(self, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward model of this reconstructor's geometry (periodic, full grid).

        See :func:`forward_slopes`. The aperture is not applied: the
        reconstructor ignores slopes outside it anyway.
        """
        p = np.asarray(phase)
        if p.ndim < 2 or p.shape[-2:] != (self.n, self.n):
            raise FTRInputError(f"phase must have shape (..., {self.n}, {self.n}), got {p.shape}")
        if p.dtype.kind not in "fiu":
            raise FTRInputError(f"phase must be a real numeric array, got dtype {p.dtype}")
        return forward_slopes(p, self.geometry)

    # ------------------------------------------------------ transfer and noise
    def transfer(self, true_geometry: str = "fried") -> np.ndarray:
        """Per-mode response to the true phase when slopes come from ``true_geometry``.

        ``T = (conj(Gx) Gx_true + conj(Gy) Gy_true) / |G|^2`` on the half
        plane, 0 at uncontrolled modes: ``Phi_hat = T Phi`` for periodic,
        noise-free slopes (no aperture). Real, in [0, 1], for mod-hud on
        Fried slopes; exactly 1 (controlled modes) for the own geometry.

        Returns
        -------
        complex array (N, N//2+1)
        """
        tgx, tgy = slope_filters(self.grid, _check_geometry(true_geometry))
        return self._h[0] * tgx + self._h[1] * tgy

    def _check_sigma(self, value, name: str) -> float:
        v = float(value)
        if not np.isfinite(v) or v < 0:
            raise FTRInputError(f"{name} must be a finite number >= 0, got {value!r}")
        return v

    def noise_variance_per_mode(self, slope_noise_rms: float) -> np.ndarray:
        """Variance of ``Phi_hat`` per mode for white slope noise, ``N^2 s^2 / |G|^2``.

        Parameters
        ----------
        slope_noise_rms : float
            RMS slope noise per axis per subaperture (nm/subap).

        Returns
        -------
        float array (N, N//2+1)
            ``E|Phi_hat|^2`` in the unnormalised ``rfft2`` convention (nm^2),
            0 at uncontrolled modes. Periodic full-grid model (no aperture).
        """
        s = self._check_sigma(slope_noise_rms, "slope_noise_rms")
        safe = np.where(self.controlled, self.g2, 1.0)
        return np.where(self.controlled, self.n**2 * s**2 / safe, 0.0)

    def phase_noise_rms(self, slope_noise_rms: float) -> float:
        """Per-point RMS phase noise (nm) over the grid for white slope noise (nm/subap).

        About ``s * sqrt(ln N / 2 pi + 0.05)`` for Hudgin and mod-hud.
        """
        var = self.noise_variance_per_mode(slope_noise_rms)
        return float(np.sqrt(np.sum(self.grid.mode_weight * var)) / self.n**2)

    def slope_noise_for_phase_rms(self, phase_rms_nm: float) -> float:
        """Slope noise RMS (nm/subap) that gives a per-point phase noise RMS (nm).

        Inverse of :meth:`phase_noise_rms`.
        """
        p = self._check_sigma(phase_rms_nm, "phase_rms_nm")
        return p / self.phase_noise_rms(1.0)

    def __repr__(self) -> str:
        ap = "full grid" if self.aperture is None else f"{self._count} subaps"
        return (
            f"FourierReconstructor(n={self.n}, geometry={self.geometry!r}, aperture={ap}, "
            f"slope_management={self.slope_management}, tip_tilt={self.tip_tilt})"
        )
