"""The bench's two deformable mirrors as surfaces on the fine pupil grid.

* Woofer: a few actuators across the pupil with pinned edges; its influence
  functions are those of :class:`pfc_core.dm.WooferModel` (one geometry for
  the controller and the bench), evaluated on the fine grid.
* Tweeter: ``N x N`` actuators on the phase-grid points (subaperture corners),
  each a piecewise-constant pixel ``os`` fine samples wide centred on its
  corner, periodic on the grid like the binned SLM of the paper. A fine
  sample exactly on a pixel boundary takes the mean of the pixels it touches
  (the sampled box), which makes the Shack–Hartmann response of the tweeter
  exactly the Fried model of its commands.

Mirror slopes are linear in the commands, so both are precomputed: the
woofer's slope responses per actuator (a dense ``(A, 2 N^2)`` matrix) and the
tweeter's Fried differences (slices of a preallocated wrapped copy). The
bench writes them into buffers it reuses (``slopes_into``).
Commands are in nm of phase (surface as it appears in the wavefront); each
mirror clips at its stroke and counts the clipped actuators.
"""

from __future__ import annotations

import numpy as np

from bench_sim.wfs import ShackHartmann

__all__ = ["Woofer", "Tweeter", "TipTiltMirror", "MirrorError", "fried_slopes", "box_upsampler"]


class MirrorError(ValueError):
    """Bad mirror command (shape, non-finite values) or geometry."""


def fried_slopes(phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Periodic Fried slopes of a corner phase ``(N, N)`` (nm/subap), the ARCHITECTURE formula.

    ``sx[y, x] = 0.5 * ((p[y, x+1] - p[y, x]) + (p[y+1, x+1] - p[y+1, x]))`` with
    periodic indices; written with slices (no np.roll) because it runs every frame.
    """
    p = np.asarray(phase, dtype=float)
    d = np.empty_like(p)                  # x difference on each row
    d[:, :-1] = p[:, 1:] - p[:, :-1]
    d[:, -1] = p[:, 0] - p[:, -1]
    sx = np.empty_like(p)
    sx[:-1] = d[:-1] + d[1:]
    sx[-1] = d[-1] + d[0]
    e = np.empty_like(p)                  # y difference on each column
    e[:-1] = p[1:] - p[:-1]
    e[-1] = p[0] - p[-1]
    sy = np.empty_like(p)
    sy[:, :-1] = e[:, :-1] + e[:, 1:]
    sy[:, -1] = e[:, -1] + e[:, 0]
    sx *= 0.5
    sy *= 0.5
    return sx, sy


def _stroke_limited(mirror, c: np.ndarray, name: str) -> np.ndarray:
    """Finite check, clip count and stroke limit shared by every mirror, in place on ``c`` (the mirror's own copy)."""
    a = np.abs(c)
    peak = a.max()
    # One reduction decides: the peak is NaN or inf exactly when some value is.
    if not peak < np.inf:
        raise MirrorError(f"{name} command contains NaN or inf")
    stroke = mirror.stroke_nm
    if peak <= stroke:
        mirror.clipped_last = 0
        return c
    mirror.clipped_last = int(np.count_nonzero(a > stroke))
    mirror.clipped_total += mirror.clipped_last
    np.minimum(c, stroke, out=c)
    return np.maximum(c, -stroke, out=c)


def box_upsampler(n: int, oversampling: int) -> np.ndarray:
    """``(N*os + 1, N)`` matrix taking corner values to a fine axis (periodic boxes).

    Row ``r`` (fine position ``r / os`` subapertures) weights actuator ``j``
    by 1 inside its pixel ``|r - j*os| < os/2``, by 1/2 on the pixel boundary,
    with actuator indices taken modulo N (the tweeter is periodic).
    """
    o = oversampling
    m = n * o + 1
    u = np.zeros((m, n))
    r = np.arange(m)[:, None].astype(float)
    for j in range(-1, n + 1):
        d = np.abs(r[:, 0] - j * o)
        w = np.where(d < o / 2, 1.0, np.where(d == o / 2, 0.5, 0.0))
        u[:, j % n] += w
    return u


class Tweeter:
    """The ``N x N`` tweeter (binned SLM), periodic, Fried-exact on the WFS.

    Parameters
    ----------
    n, oversampling : int
    stroke_nm : float
        Commands are clipped to ``[-stroke, +stroke]`` nm.
    """

    def __init__(self, n: int, oversampling: int, stroke_nm: float = np.inf) -> None:
        if stroke_nm <= 0:
            raise MirrorError(f"tweeter stroke_nm must be > 0, got {stroke_nm}")
        self.n = n
        self.os = oversampling
        self.stroke_nm = float(stroke_nm)
        self._u = box_upsampler(n, oversampling)
        # Each fine row is one pixel (weight 1) or the mean of two (boundary):
        # gather indices instead of a matrix product.
        u = self._u
        r2 = 2 * np.arange(n * oversampling + 1)
        self._ia = (-((oversampling - r2) // (2 * oversampling))) % n   # ceil((r - os/2) / os)
        self._ib = ((r2 + oversampling) // (2 * oversampling)) % n     # floor((r + os/2) / os)
        if not np.allclose(0.5 * (np.eye(n)[self._ia] + np.eye(n)[self._ib]), u):
            raise MirrorError("tweeter pixel map is not a one- or two-pixel box")  # cannot happen
        # Scratch for slopes_into: half the command with its first row and column repeated after
        # the last (the periodic wrap) and the pair sums along each axis; the views into them are
        # made once (a slice costs as much as the arithmetic at this size).
        w = np.empty((n + 1, n + 1))
        self._wrapped = w
        self._w_core, self._w_last_row, self._w_first_row = w[:n, :n], w[n, :n], w[0, :n]
        self._w_last_col, self._w_first_col = w[:, n], w[:, 0]
        self._w_top, self._w_bottom, self._w_left, self._w_right = w[:-1, :], w[1:, :], w[:, :-1], w[:, 1:]
        v = np.empty((n, n + 1))    # v[y, x] = c[y, x] + c[y + 1, x]
        h = np.empty((n + 1, n))    # h[y, x] = c[y, x] + c[y, x + 1]
        self._v, self._v_left, self._v_right = v, v[:, :-1], v[:, 1:]
        self._h, self._h_top, self._h_bottom = h, h[:-1, :], h[1:, :]
        self.clipped_last = 0
        self.clipped_total = 0

    def clip(self, command: np.ndarray) -> np.ndarray:
        """Validated, stroke-limited copy of a ``(N, N)`` command (nm); counts clips."""
        c = np.array(command, dtype=float)
        if c.shape != (self.n, self.n):
            raise MirrorError(f"tweeter command must have shape ({self.n}, {self.n}), got {c.shape}")
        return _stroke_limited(self, c, "tweeter")

    def slopes(self, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WFS slopes (nm/subap) of the tweeter surface: exact periodic Fried differences."""
        return fried_slopes(command)

    def slopes_into(self, command: np.ndarray, out: np.ndarray) -> None:
        """Write :meth:`slopes` of a ``(N, N)`` command into ``out`` ``(2, N, N)``, allocating nothing."""
        np.multiply(command, 0.5, out=self._w_core)
        np.copyto(self._w_last_row, self._w_first_row)
        np.copyto(self._w_last_col, self._w_first_col)
        np.add(self._w_top, self._w_bottom, out=self._v)
        np.subtract(self._v_right, self._v_left, out=out[0])
        np.add(self._w_left, self._w_right, out=self._h)
        np.subtract(self._h_bottom, self._h_top, out=out[1])

    def surface(self, command: np.ndarray) -> np.ndarray:
        """Surface (nm) on the fine pupil grid ``(N*os+1, N*os+1)``."""
        c = np.asarray(command, dtype=float)
        rows = 0.5 * (c[self._ia] + c[self._ib])
        return 0.5 * (rows[:, self._ia] + rows[:, self._ib])


class Woofer:
    """The woofer: influence functions from :class:`pfc_core.dm.WooferModel` on the fine grid.

    Parameters
    ----------
    model : pfc_core.dm.WooferModel
        Geometry shared with the controller (``influence(y, x)`` in subapertures).
    wfs : ShackHartmann
        Used once to precompute each actuator's slope response.
    stroke_nm : float
        Commands are clipped to ``[-stroke, +stroke]`` nm.
    """

    def __init__(self, model, wfs: ShackHartmann, stroke_nm: float = np.inf) -> None:
        if stroke_nm <= 0:
            raise MirrorError(f"woofer stroke_nm must be > 0, got {stroke_nm}")
        self.model = model
        self.n_actuators = int(model.n_actuators)
        self.stroke_nm = float(stroke_nm)
        m = wfs.fine_size
        pos = np.arange(m) / wfs.os
        yy, xx = np.meshgrid(pos, pos, indexing="ij")
        infl = np.asarray(model.influence(yy, xx), dtype=float)
        if infl.shape != (self.n_actuators, m, m):
            raise MirrorError(f"woofer influence has shape {infl.shape}, expected {(self.n_actuators, m, m)}")
        self.influence_fine = infl                      # (A, m, m)
        sx, sy = wfs.slopes(infl, masked=False)         # (A, N, N) each
        self._resp = np.stack([sx, sy], axis=1).reshape(self.n_actuators, -1)  # (A, 2 N N)
        self._n = n = wfs.n
        # The model's influence functions are products of one profile per axis; when they are,
        # the slopes of a command are two small matrix products (sx = M W D^T, sy = D W M^T with
        # M, D the profiles' subaperture means and differences) instead of a (2 N^2, A) product.
        self._separable = None
        a = int(round(np.sqrt(self.n_actuators)))
        if a * a == self.n_actuators:
            diag = infl[np.arange(a) * (a + 1)]          # actuators (i, i): F_i(y) F_i(x)
            f = np.sqrt(np.maximum(np.einsum("kii->ki", diag), 0.0))  # F_i on the fine axis (>= 0)
            if np.allclose(infl, (f[:, None, :, None] * f[None, :, None, :]).reshape(infl.shape),
                           rtol=1e-12, atol=1e-12 * np.abs(infl).max()):
                mean, diff = wfs.separable_factors(f)  # (a, N) each
                # One more term, a column of ones times a row of the constant, carries constant
                # slopes (a plane) through the same two products.
                ones = np.ones((n, 1))
                left = np.stack([np.hstack([mean.T, ones]), np.hstack([diff.T, ones])])  # (2, N, a + 1)
                right = np.ascontiguousarray(np.stack([diff, mean]))                     # (2, a, N)
                mid = np.empty((2, a + 1, n))                                            # W @ right; constant
                self._separable = (left, right, mid, mid[:, :a, :], mid[:, a, :])
                self._a = a
        self.clipped_last = 0
        self.clipped_total = 0

    def clip(self, command: np.ndarray) -> np.ndarray:
        """Validated, stroke-limited copy of an ``(n_actuators,)`` command (nm); counts clips."""
        c = np.array(command, dtype=float).ravel()
        if c.shape != (self.n_actuators,):
            raise MirrorError(f"woofer command must have {self.n_actuators} values, got shape {np.shape(command)}")
        return _stroke_limited(self, c, "woofer")

    def slopes(self, command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WFS slopes (nm/subap) of the woofer surface: the precomputed linear response."""
        s = (command @ self._resp).reshape(2, self._n, self._n)
        return s[0], s[1]

    def slopes_into(self, command: np.ndarray, out: np.ndarray, constant: np.ndarray | None = None) -> None:
        """Write :meth:`slopes` of ``command`` into ``out``, a C-contiguous float64 ``(2, N, N)`` array.

        ``constant`` ``(2,)``: slopes ``(sx, sy)`` added in every subaperture (a plane,
        e.g. the tip/tilt mirror's), carried by the same products.
        """
        if out.shape != (2, self._n, self._n) or not out.flags.c_contiguous:
            raise MirrorError(f"out must be a C-contiguous (2, {self._n}, {self._n}) array, got {out.shape}")
        if self._separable is None:
            np.matmul(command, self._resp, out=out.reshape(-1))
            if constant is not None:
                np.add(out, np.reshape(constant, (2, 1, 1)), out=out)
            return
        left, right, mid, mid_w, mid_c = self._separable
        np.matmul(command.reshape(self._a, self._a), right, out=mid_w)
        if constant is None:
            mid_c[...] = 0.0
        else:
            mid_c[...] = np.reshape(constant, (2, 1))
        np.matmul(left, mid, out=out)

    def surface(self, command: np.ndarray) -> np.ndarray:
        """Surface (nm) on the fine pupil grid."""
        return np.tensordot(command, self.influence_fine, axes=1)


class TipTiltMirror:
    """A fast tip/tilt mirror: a plane over the pupil.

    A periodic tweeter cannot make a global tilt when the pupil fills the FFT
    grid (the plane would jump at the seam), and a woofer pinned at the pupil
    edge cannot either, so tilt has its own mirror, as on most AO benches.
    Commands are the plane's slopes ``(tx, ty)`` in nm of phase per
    subaperture; its Shack–Hartmann response is exactly that constant slope in
    every subaperture, which the loop's tip/tilt management measures.

    Parameters
    ----------
    n, oversampling : int
        Grid size and fine samples per subaperture (the fine grid is
        ``N*os + 1`` points, corner frame, centred on ``N/2``).
    stroke_nm : float
        Limit on ``|tx|`` and ``|ty|`` (nm/subap).
    """

    def __init__(self, n: int, oversampling: int, stroke_nm: float = np.inf) -> None:
        if stroke_nm <= 0:
            raise MirrorError(f"tip/tilt stroke_nm must be > 0, got {stroke_nm}")
        self.n = int(n)
        self.stroke_nm = float(stroke_nm)
        pos = np.arange(n * oversampling + 1) / oversampling - n / 2.0
        self._x = pos[None, :]
        self._y = pos[:, None]
        self.clipped_last = 0
        self.clipped_total = 0

    def clip(self, command) -> np.ndarray:
        """Validated, stroke-limited copy of a ``(2,)`` command (nm/subap); counts clips."""
        c = np.zeros(2) if command is None else np.array(command, dtype=float).ravel()
        if c.shape != (2,):
            raise MirrorError(f"tip/tilt command must have 2 values (tx, ty), got shape {np.shape(command)}")
        tx, ty = abs(float(c[0])), abs(float(c[1]))
        # Two scalars: Python comparisons beat array reductions (NaN and inf fail them too).
        if tx < np.inf and ty < np.inf and tx <= self.stroke_nm and ty <= self.stroke_nm:
            self.clipped_last = 0
            return c
        return _stroke_limited(self, c, "tip/tilt")

    def slopes(self, command: np.ndarray) -> tuple[float, float]:
        """WFS slopes (nm/subap) of the plane: the command itself, in every subaperture."""
        return float(command[0]), float(command[1])

    def surface(self, command: np.ndarray) -> np.ndarray:
        """Surface (nm) on the fine pupil grid."""
        return command[0] * self._x + command[1] * self._y
