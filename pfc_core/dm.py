"""Deformable-mirror geometry: the woofer (few actuators, pinned edges) and the tweeter.

Coordinates
-----------
Positions are in subapertures, ``(y, x)``, on the frame of
:mod:`pfc_core.aperture`: phase-grid point ``(y, x)`` is the subaperture corner
``(y, x)``, and the pupil is centred on the grid centre ``(N/2, N/2)``.
All surfaces and commands are in nm of wavefront (the units of the phase), so a
command of 1 nm on an isolated actuator raises the wavefront by 1 nm at the
actuator (times the pinned-edge envelope, see below).

Woofer model (a documented choice, not a measured mirror)
---------------------------------------------------------
``A x A`` actuators across the pupil (the paper's Alpao is 4 across), pitch
``p = D / A`` with ``D`` the pupil diameter, centred on the pupil; actuator
``(i, j)`` (row ``i`` along y, column ``j`` along x, index ``a = i A + j``) sits at
``(c + (i - (A-1)/2) p, c + (j - (A-1)/2) p)`` with ``c = N/2``.

Influence function of actuator ``a`` at ``(y, x)``::

    IF_a(y, x) = g(y - y_a) g(x - x_a) e(y - c) e(x - c)
    g(u) = exp(-u^2 / (2 s^2)),  s = p / sqrt(2 ln(1 / coupling))
    e(u) = max(0, 1 - (|u| / H)^4),  H = D/2 + p

``g`` is a Gaussian with inter-actuator ``coupling`` (15 % by default: the
response at a neighbour's position); ``e`` is the pinned-edge envelope, exactly
zero on and outside a square frame one pitch outside the pupil, nearly flat in
the pupil centre and falling off towards the edge, so the outer actuators have
reduced stroke — as on the paper's pinned woofer. The product is separable,
which the fast :meth:`WooferModel.surface_on_grid` exploits.

Reconstructor: least squares over the phase points of the pupil (the corners of
the illuminated subapertures), through an SVD of the influence matrix that
keeps only the well-conditioned, low-order woofer modes: either the
``modes_kept`` largest singular values, or (default) those at least
``min_relative_singular_value`` (30 %) of the largest. On the default bench
(4 across, 36-subaperture square pupil) the spectrum runs from 1 down to 0.22
and the 30 % cut keeps 13 of 16 modes, dropping the three highest-order ones
(the woofer's checkerboard and the two modes next to it); those
patterns are left to the tweeter. A 10 % cut would keep everything with this
smooth model, which is why the default is higher (the paper's SVD "zeroes out
potentially problematic high-frequency woofer modes").

Tweeter model
-------------
``N x N`` actuators, actuator ``(y, x)`` on phase-grid point ``(y, x)``
(periodic), each a piecewise-constant pixel centred on its corner (covering
``[y - 1/2, y + 1/2) x [x - 1/2, x + 1/2)``). A Shack-Hartmann subaperture then
sees exactly the Fried slope of the actuator values.
"""

from __future__ import annotations

import numpy as np

from pfc_core.aperture import fried_phase_points, pupil_mask

__all__ = ["DmGeometryError", "WooferModel", "TweeterModel"]

# Up to this many reconstructor entries one dense mat-vec is cheaper than the separable route's
# three small BLAS calls (docs/BENCHMARKS.md, "Measurements behind the code's choices").
_DENSE_FIT_MAX = 16_000


class DmGeometryError(ValueError):
    """A mirror description or a command that cannot be used."""


class WooferModel:
    """Woofer with ``A x A`` actuators over the pupil, pinned edges, SVD reconstructor.

    Parameters
    ----------
    n : int
        Phase grid size ``N`` (even).
    actuators_across : int
        ``A``, actuators across the pupil (>= 2).
    pupil_diameter_subap : float, optional
        Pupil diameter ``D`` in subapertures; default ``N``.
    modes_kept : int, optional
        Number of SVD modes kept in the reconstructor (1 .. A^2). Default: all
        modes with a singular value >= ``min_relative_singular_value`` x the largest.
    pupil_shape : {"square", "circular"}
        Outline of the illuminated pupil (as :func:`pfc_core.aperture.pupil_mask`).
    obstruction : float
        Central obstruction, fraction of the diameter.
    coupling : float
        Influence of an actuator at its neighbour's position, in (0, 1).
    min_relative_singular_value : float
        Default SVD cut (used when ``modes_kept`` is None), in (0, 1].

    Attributes
    ----------
    n_actuators : int
        ``A^2``.
    actuator_y, actuator_x : (n_act,) float
        Actuator positions (subapertures).
    pitch_subap : float
        ``D / A``.
    pinned_half_width_subap : float
        ``H``: the surface is zero where ``|y - N/2| >= H`` or ``|x - N/2| >= H``.
    fit_mask : (N, N) bool
        Phase points the reconstructor fits (corners of illuminated subapertures).
    singular_values : (n_act,) float
        Singular values of the influence matrix over ``fit_mask``, descending.
    modes_kept : int
        Modes the reconstructor keeps.
    """

    def __init__(
        self,
        n: int,
        actuators_across: int = 4,
        pupil_diameter_subap: float | None = None,
        modes_kept: int | None = None,
        *,
        pupil_shape: str = "square",
        obstruction: float = 0.0,
        coupling: float = 0.15,
        min_relative_singular_value: float = 0.3,
    ) -> None:
        if not isinstance(n, (int, np.integer)) or n < 4 or n % 2:
            raise DmGeometryError(f"grid size n must be an even integer >= 4, got {n!r}")
        if not isinstance(actuators_across, (int, np.integer)) or actuators_across < 2:
            raise DmGeometryError(f"actuators_across must be an integer >= 2, got {actuators_across!r}")
        d = float(n if pupil_diameter_subap is None else pupil_diameter_subap)
        if not np.isfinite(d) or d <= 0 or d > n:
            raise DmGeometryError(f"pupil_diameter_subap must be in (0, n={n}], got {pupil_diameter_subap!r}")
        if not (0.0 < coupling < 1.0):
            raise DmGeometryError(f"coupling must be in (0, 1), got {coupling!r}")
        if not (0.0 < min_relative_singular_value <= 1.0):
            raise DmGeometryError(
                f"min_relative_singular_value must be in (0, 1], got {min_relative_singular_value!r}"
            )
        a = int(actuators_across)
        self.n = int(n)
        self.actuators_across = a
        self.n_actuators = a * a
        self.pupil_diameter_subap = d
        self.pupil_shape = pupil_shape
        self.coupling = float(coupling)
        self.pitch_subap = d / a
        self.centre_subap = n / 2.0
        self.pinned_half_width_subap = d / 2.0 + self.pitch_subap
        self._sigma = self.pitch_subap / np.sqrt(2.0 * np.log(1.0 / coupling))
        line = self.centre_subap + (np.arange(a) - (a - 1) / 2.0) * self.pitch_subap
        self._line = line  # actuator coordinate along one axis
        self.actuator_y = np.repeat(line, a)
        self.actuator_x = np.tile(line, a)

        # Separable factor on the grid: F[i, y] = g(y - line_i) e(y - c).
        self._factor = self._axis_factor(np.arange(n, dtype=float))  # (A, N)
        self._factor_t = np.ascontiguousarray(self._factor.T)  # (N, A)
        ifs = np.einsum("iy,jx->ijyx", self._factor, self._factor).reshape(self.n_actuators, n, n)
        ifs.setflags(write=False)
        self.influence_on_grid = ifs

        try:
            subaps = pupil_mask(n, d, pupil_shape, obstruction)
        except ValueError as exc:
            raise DmGeometryError(f"woofer pupil: {exc}") from None
        fit = fried_phase_points(subaps)
        fit.setflags(write=False)
        self.fit_mask = fit

        m = ifs[:, fit].T  # (n_fit, n_act)
        u, s, vt = np.linalg.svd(m, full_matrices=False)
        self.singular_values = s
        if modes_kept is None:
            kept = int(np.count_nonzero(s >= min_relative_singular_value * s[0]))
        else:
            if not isinstance(modes_kept, (int, np.integer)) or not (1 <= modes_kept <= self.n_actuators):
                raise DmGeometryError(
                    f"modes_kept must be an integer in [1, {self.n_actuators}], got {modes_kept!r}"
                )
            kept = int(modes_kept)
        if s[kept - 1] <= 1e-12 * s[0]:
            raise DmGeometryError(
                f"woofer mode {kept} is not seen over the pupil (singular value {s[kept - 1]:.3g}); keep fewer modes"
            )
        self.modes_kept = kept
        # Columns of V: actuator patterns of the SVD modes (descending singular value).
        self.mode_commands = vt.T.copy()
        pinv_fit = (vt[:kept].T / s[:kept]) @ u[:, :kept].T  # (n_act, n_fit)
        rec = np.zeros((self.n_actuators, n * n))
        rec[:, fit.ravel()] = pinv_fit
        rec.setflags(write=False)
        self.reconstructor = rec
        self._separable = self._separable_reconstructor(fit, kept, s)
        self._setup_fast_fit()

    # ------------------------------------------------------------- fast fit
    def _separable_reconstructor(self, fit: np.ndarray, kept: int, s: np.ndarray):
        """Factors of ``reconstructor`` when the fit region is a rectangle, else None.

        The influence matrix is then a Kronecker product ``Fy (x) Fx`` whose SVD
        is the product of the per-axis SVDs (singular values ``sy_i sx_j``), so
        ``R d = Vy [(Uy^T D Ux) * S] Vx^T`` with ``S = 1 / (sy_i sx_j)`` on the
        kept pairs: ``O(A N^2)`` work and ``O(A N)`` memory instead of
        ``A^2 N^2``. Used only if it reproduces the dense matrix (a cut that
        splits equal singular values has no unique answer).
        """
        rows = np.flatnonzero(fit.any(axis=1))
        cols = np.flatnonzero(fit.any(axis=0))
        y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        if rows.size != y1 - y0 or cols.size != x1 - x0 or not fit[y0:y1, x0:x1].all() or fit.sum() != rows.size * cols.size:
            return None
        uy, sy, vyt = np.linalg.svd(self._factor[:, y0:y1].T, full_matrices=False)  # (ny, A), (A,), (A, A)
        ux, sx, vxt = np.linalg.svd(self._factor[:, x0:x1].T, full_matrices=False)
        prod = np.outer(sy, sx)
        cut = np.sort(prod.ravel())[::-1][kept - 1]
        keep = prod >= cut * (1 - 1e-12)
        if keep.sum() != kept:
            return None
        scale = np.where(keep, 1.0 / prod, 0.0)
        parts = (np.ascontiguousarray(uy.T), np.ascontiguousarray(ux), scale, np.ascontiguousarray(vyt.T), np.ascontiguousarray(vxt))
        probe = np.random.default_rng(0).normal(size=(3, self.n, self.n))
        for d in probe:
            if not np.allclose(self._apply_separable(parts, (y0, y1, x0, x1), d), self.reconstructor @ d.ravel(),
                               rtol=1e-9, atol=1e-9 * np.abs(d).max()):
                return None
        return parts, (y0, y1, x0, x1)

    @staticmethod
    def _apply_separable(parts, box, d: np.ndarray) -> np.ndarray:
        uyt, ux, scale, vy, vxt = parts
        y0, y1, x0, x1 = box
        g = (uyt @ d[y0:y1, x0:x1]) @ ux  # (A, A)
        g *= scale
        return (vy @ g @ vxt).reshape(-1)

    def _setup_fast_fit(self) -> None:
        """Buffers of :meth:`fit_fast`'s separable route: three BLAS calls, nothing allocated per frame.

        ``w = vec(Vy [(Uy^T D Ux) * S] Vx^T) = T vec(Uy^T D Ux)`` with the
        (n_act, A^2) matrix ``T[(i, j), (k, l)] = Vy[i, k] S[k, l] Vx^T[l, j]``
        (row-major ``vec``): the operator of :meth:`_apply_separable`, grouped
        so that the small products are one mat-vec.
        """
        self._fit_dense = self._separable is None or self.reconstructor.size <= _DENSE_FIT_MAX
        if self._separable is None:
            return
        (uyt, ux, scale, vy, vxt), (y0, y1, x0, x1) = self._separable
        a = self.actuators_across
        self._fit_full_box = (y0, y1, x0, x1) == (0, self.n, 0, self.n)
        self._fit_box = (slice(y0, y1), slice(x0, x1))
        self._fit_uyt, self._fit_ux = uyt, ux
        self._fit_t = np.ascontiguousarray(np.kron(vy, vxt.T) * scale.reshape(1, -1))
        self._fit_tmp = np.zeros((a, x1 - x0))  # Uy^T D
        self._fit_g = np.zeros((a, a))  # Uy^T D Ux
        self._fit_g_flat = self._fit_g.reshape(-1)

    def fit_fast(self, phase: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``reconstructor @ phase.ravel()`` by the cheapest exact route (no checks; (N, N) float64).

        Uses the separable factors on a rectangular fit region (square pupils)
        when the dense matrix is large (at N = 64 with 16 actuators three small
        BLAS calls read ~40 kB instead of the 0.5 MB matrix), the dense matrix
        otherwise. Results agree to rounding. With ``out`` ((n_act,) float64,
        C-contiguous) nothing is allocated.
        """
        if self._fit_dense:
            if out is None:
                return self.reconstructor @ phase.reshape(-1)
            return np.matmul(self.reconstructor, phase.reshape(-1), out=out)
        box = phase if self._fit_full_box else phase[self._fit_box]
        np.matmul(self._fit_uyt, box, out=self._fit_tmp)  # (A, nx)
        np.matmul(self._fit_tmp, self._fit_ux, out=self._fit_g)  # (A, A)
        if out is None:
            return self._fit_t @ self._fit_g_flat
        return np.matmul(self._fit_t, self._fit_g_flat, out=out)

    # ------------------------------------------------------------------ geometry
    def _axis_factor(self, u: np.ndarray) -> np.ndarray:
        """``g(u - line_i) e(u - c)`` for every actuator line ``i``: shape (A, *u.shape)."""
        u = np.asarray(u, dtype=float)
        rel = np.abs(u - self.centre_subap) / self.pinned_half_width_subap
        env = np.clip(1.0 - rel**4, 0.0, None)
        g = np.exp(-((u[None, ...] - self._line.reshape((-1,) + (1,) * u.ndim)) ** 2) / (2.0 * self._sigma**2))
        return g * env[None, ...]

    def influence(self, y, x) -> np.ndarray:
        """Influence functions at arbitrary positions.

        Parameters
        ----------
        y, x : array_like
            Positions in subapertures (same shape, or broadcastable), on the
            corner frame (phase point ``(y, x)`` at integer ``(y, x)``).

        Returns
        -------
        numpy.ndarray, shape (n_act, *broadcast(y, x).shape)
            Surface (nm) per nm of command on each actuator; zero outside the
            pinned frame.
        """
        y, x = np.broadcast_arrays(np.asarray(y, dtype=float), np.asarray(x, dtype=float))
        fy = self._axis_factor(y)  # (A, *shape)
        fx = self._axis_factor(x)
        a = self.actuators_across
        out = fy[:, None, ...] * fx[None, :, ...]
        return out.reshape((a * a,) + y.shape)

    def surface(self, command: np.ndarray, y, x) -> np.ndarray:
        """Woofer surface (nm) at positions ``(y, x)`` for a command (n_act,) in nm."""
        c = self._check_command(command)
        y, x = np.broadcast_arrays(np.asarray(y, dtype=float), np.asarray(x, dtype=float))
        fy = self._axis_factor(y).reshape(self.actuators_across, -1)
        fx = self._axis_factor(x).reshape(self.actuators_across, -1)
        w = c.reshape(self.actuators_across, self.actuators_across)
        return np.einsum("ij,ip,jp->p", w, fy, fx).reshape(y.shape)

    def surface_on_grid(self, command: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Woofer surface (nm) on the phase grid, ``sum_a command[a] influence_on_grid[a]``.

        Uses the separable form ``F^T W F`` (two small matrix products), so it
        costs ``O(A N^2)`` and allocates nothing when ``out`` is given.

        Parameters
        ----------
        command : (n_act,) float
            Actuator commands, nm.
        out : (N, N) float64, optional
            Destination (C-contiguous).
        """
        a = self.actuators_across
        w = np.asarray(command, dtype=float).reshape(a, a)
        tmp = self._factor_t @ w  # (N, A): tiny
        if out is None:
            return tmp @ self._factor
        return np.matmul(tmp, self._factor, out=out)

    def fit(self, phase: np.ndarray) -> np.ndarray:
        """Woofer command (n_act,) nm that best fits ``phase`` (N, N) nm over the pupil (kept modes)."""
        p = np.asarray(phase, dtype=float)
        if p.shape != (self.n, self.n):
            raise DmGeometryError(f"phase must have shape {(self.n, self.n)}, got {p.shape}")
        return self.reconstructor @ p.ravel()

    def _check_command(self, command) -> np.ndarray:
        c = np.asarray(command, dtype=float)
        if c.shape != (self.n_actuators,):
            raise DmGeometryError(f"woofer command must have shape ({self.n_actuators},), got {c.shape}")
        return c


class TweeterModel:
    """Tweeter: ``N x N`` piecewise-constant pixels centred on the phase-grid points (periodic).

    Parameters
    ----------
    n : int
        Grid size ``N``; actuator ``(y, x)`` sits on phase point ``(y, x)``.
    """

    def __init__(self, n: int) -> None:
        if not isinstance(n, (int, np.integer)) or n < 4 or n % 2:
            raise DmGeometryError(f"grid size n must be an even integer >= 4, got {n!r}")
        self.n = int(n)
        self.n_actuators = self.n * self.n

    def actuator_index(self, y, x) -> tuple[np.ndarray, np.ndarray]:
        """(row, column) of the pixel that covers each position (subapertures, periodic)."""
        y = np.asarray(y, dtype=float)
        x = np.asarray(x, dtype=float)
        row = np.floor(y + 0.5).astype(np.intp) % self.n
        col = np.floor(x + 0.5).astype(np.intp) % self.n
        return row, col

    def surface(self, command: np.ndarray, y, x) -> np.ndarray:
        """Tweeter surface (nm) at positions ``(y, x)`` for a command (N, N) nm."""
        c = np.asarray(command, dtype=float)
        if c.shape != (self.n, self.n):
            raise DmGeometryError(f"tweeter command must have shape {(self.n, self.n)}, got {c.shape}")
        row, col = self.actuator_index(*np.broadcast_arrays(y, x))
        return c[row, col]
