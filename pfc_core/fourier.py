"""The Fourier conventions of the whole project, in one place.

Everything that turns a phase or slope map into Fourier modes, names a mode,
or converts a wind velocity into a temporal frequency imports this module.

Conventions
-----------
* Grid ``N x N`` (``N`` even), numpy layout ``a[y, x]``: row index = y,
  column index = x.
* Forward transform: numpy's unnormalised ``rfft2`` over the last two axes,
  ``X(k, l) = sum_{x,y} a(x, y) exp(-2 i pi (k x + l y) / N)``. Because ``x`` is
  the last axis, the stored *half plane* has shape ``(N, N//2 + 1)`` and is
  indexed ``modes[l_index, k]`` with ``k = 0 .. N/2`` (x frequency, column)
  and ``l`` in ``fftfreq`` order (y frequency, row: ``0 .. N/2-1, -N/2 .. -1``).
  Modes with ``k < 0`` are the complex conjugates of ``(-k, -l)``.
* ``theta_x = 2 pi k / N`` and ``theta_y = 2 pi l / N`` (radians per
  subaperture).
* Shift theorem: ``FFT{a[n + 1]} = exp(+i theta) FFT{a}``. A frozen-flow screen
  moving toward +x, ``phi(x - v t)``, therefore rotates mode ``(k, l)`` by
  ``exp(-2 i pi (k vx + l vy) / N)`` per frame: its temporal frequency is
  ``-(k vx + l vy) / N`` cycles/frame.
* Units: phase in nm, slopes in nm of phase difference per subaperture,
  velocities in subapertures/frame, temporal frequencies in cycles/frame.
* Hermitian partners inside the half plane: in the columns ``k = 0`` and
  ``k = N/2`` the entries ``l`` and ``-l`` are each other's conjugates.
  Self-conjugate entries are ``(0, 0), (0, -N/2), (N/2, 0), (N/2, -N/2)``.
* Nyquist modes (``k = N/2`` or ``l = -N/2``) cannot carry a frozen-flow
  rotation consistently with Hermitian symmetry; per-mode coefficients there
  must be real (see :func:`nyquist_mask`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

__all__ = [
    "FourierGrid",
    "half_shape",
    "to_modes",
    "from_modes",
    "frozen_flow_frequency",
    "frozen_flow_phase_per_frame",
]


def half_shape(n: int) -> tuple[int, int]:
    """Shape ``(N, N//2 + 1)`` of the stored half plane of an ``N x N`` grid."""
    return (n, n // 2 + 1)


def to_modes(a: np.ndarray) -> np.ndarray:
    """Fourier modes (half plane, unnormalised) of real maps ``a[..., y, x]``."""
    return np.fft.rfft2(a)


def from_modes(modes: np.ndarray, n: int) -> np.ndarray:
    """Real ``(..., N, N)`` maps from half-plane modes; inverse of :func:`to_modes`."""
    return np.fft.irfft2(modes, s=(n, n))


def frozen_flow_frequency(k, l, velocity_subap_per_frame, n: int):
    """Temporal frequency (cycles/frame) of mode ``(k, l)`` under frozen flow.

    Parameters
    ----------
    k, l : int or array
        Mode numbers (x and y spatial frequency, cycles per grid).
    velocity_subap_per_frame : (vx, vy)
        Screen velocity toward +x / +y in subapertures per frame.
    n : int
        Grid size ``N``.

    Returns
    -------
    float or array
        ``-(k vx + l vy) / N``; for the paper's mode (6, 0) at (0.25, 0) on
        N = 36 this is -0.0417 cycles/frame.
    """
    vx, vy = velocity_subap_per_frame
    return -(np.asarray(k) * vx + np.asarray(l) * vy) / n


def frozen_flow_phase_per_frame(k, l, velocity_subap_per_frame, n: int):
    """Per-frame rotation angle (radians) of mode ``(k, l)``: ``2 pi f``."""
    return 2.0 * np.pi * frozen_flow_frequency(k, l, velocity_subap_per_frame, n)


@dataclass(frozen=True)
class FourierGrid:
    """Mode numbers and masks of an ``N x N`` periodic grid (half plane).

    All 2-D attributes have shape ``(N, N//2 + 1)`` and follow the module's
    layout ``[l_index, k]``.
    """

    n: int
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.n, (int, np.integer)) or self.n < 4 or self.n % 2:
            raise ValueError(f"grid size N must be an even integer >= 4, got {self.n!r}")

    @property
    def shape(self) -> tuple[int, int]:
        """Shape of the real maps, ``(N, N)``."""
        return (self.n, self.n)

    @property
    def half_shape(self) -> tuple[int, int]:
        """Shape of the stored half plane, ``(N, N//2 + 1)``."""
        return half_shape(self.n)

    @cached_property
    def k(self) -> np.ndarray:
        """x mode number ``k`` per half-plane entry (0 .. N/2)."""
        kk = np.arange(self.n // 2 + 1)
        return np.broadcast_to(kk[None, :], self.half_shape).copy()

    @cached_property
    def l(self) -> np.ndarray:  # noqa: E743 - l is the field's name for this index
        """y mode number ``l`` per half-plane entry (fftfreq order)."""
        ll = np.fft.fftfreq(self.n, 1.0 / self.n).round().astype(int)
        return np.broadcast_to(ll[:, None], self.half_shape).copy()

    @cached_property
    def theta_x(self) -> np.ndarray:
        """``2 pi k / N`` (radians per subaperture)."""
        return 2.0 * np.pi * self.k / self.n

    @cached_property
    def theta_y(self) -> np.ndarray:
        """``2 pi l / N`` (radians per subaperture)."""
        return 2.0 * np.pi * self.l / self.n

    @cached_property
    def piston_mask(self) -> np.ndarray:
        """True at the piston entry (0, 0)."""
        return (self.k == 0) & (self.l == 0)

    @cached_property
    def nyquist_mask(self) -> np.ndarray:
        """True where ``k = N/2`` or ``l = -N/2``: per-mode coefficients must be real."""
        return (self.k == self.n // 2) | (self.l == -self.n // 2)

    @cached_property
    def waffle_mask(self) -> np.ndarray:
        """True at the waffle entry ``(N/2, -N/2)``."""
        return (self.k == self.n // 2) & (self.l == -self.n // 2)

    @cached_property
    def self_conjugate_mask(self) -> np.ndarray:
        """True where a half-plane entry is its own Hermitian partner."""
        kk = (self.k == 0) | (self.k == self.n // 2)
        ll = (self.l == 0) | (self.l == -self.n // 2)
        return kk & ll

    @cached_property
    def duplicate_mask(self) -> np.ndarray:
        """True for entries whose partner is also stored (k = 0 or N/2 and l < 0).

        Counting modes over ``~duplicate_mask`` counts each real degree of
        freedom pair once; this matters for metrics such as "fraction of
        modes matched".
        """
        edge = (self.k == 0) | (self.k == self.n // 2)
        return edge & (self.l < 0) & (self.l != -self.n // 2)

    @cached_property
    def mode_weight(self) -> np.ndarray:
        """Weight of each half-plane entry in a full-plane sum (Parseval).

        ``sum(w * |X|^2) == sum over the full plane of |X|^2``: entries in the
        columns ``k = 0`` and ``k = N/2`` appear once in the full plane,
        others twice (themselves and their mirror ``k < 0``).
        """
        edge = (self.k == 0) | (self.k == self.n // 2)
        return np.where(edge, 1.0, 2.0)

    def frequency(self, velocity_subap_per_frame) -> np.ndarray:
        """Frozen-flow temporal frequency of every half-plane mode (cycles/frame)."""
        return frozen_flow_frequency(self.k, self.l, velocity_subap_per_frame, self.n)

    def index(self, k: int, l: int) -> tuple[int, int, bool]:
        """Half-plane ``(row, col, conjugate)`` that stores mode ``(k, l)``.

        ``conjugate`` is True when the stored value must be conjugated to get
        mode ``(k, l)`` (that is, when ``k < 0`` and the partner is stored).
        """
        n = self.n
        if not (-n // 2 <= k <= n // 2 and -n // 2 <= l <= n // 2):
            raise ValueError(f"mode ({k}, {l}) is outside the {n}x{n} grid")
        conj = k < 0
        if conj:
            k, l = -k, -l
        return (int(l % n), int(k), conj)

    def mode(self, modes: np.ndarray, k: int, l: int) -> np.ndarray:
        """Value(s) of mode ``(k, l)`` from half-plane array(s) ``modes[..., l, k]``."""
        row, col, conj = self.index(k, l)
        v = modes[..., row, col]
        return np.conj(v) if conj else v

    def rms_from_modes(self, modes: np.ndarray, exclude_piston: bool = True) -> np.ndarray:
        """RMS over the grid (same units as the map) from half-plane modes.

        Parseval with the unnormalised FFT: ``mean(a^2) = sum |X|^2 / N^4``.
        """
        power = self.mode_weight * np.abs(modes) ** 2
        if exclude_piston:
            power = np.where(self.piston_mask, 0.0, power)
        return np.sqrt(power.sum(axis=(-2, -1))) / self.n**2
