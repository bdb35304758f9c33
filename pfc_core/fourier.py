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

What this module owns, so that no other module restates it: the frozen-flow
frequency (:func:`frozen_flow_frequency`, also over grids of velocities), the
per-mode AR(1) coefficient ``alpha`` of a frozen-flow layer and its magnitude
clamp (:func:`frozen_flow_alpha`, :data:`MAX_ALPHA_MAGNITUDE`), the Hermitian
partners (:func:`enforce_hermitian`, :meth:`FourierGrid.full_plane`) and the
per-frame FFTs that write into caller-owned buffers (:func:`rfft2_into`,
:func:`irfft2_into`, :func:`fft2_inplace`). ``tests/test_conventions_owner.py``
fails when another module writes the frequency or the rotation out by hand.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

try:  # scipy's pocketfft binding: writes into an output buffer and skips the public wrapper's checks
    from scipy.fft._pocketfft import pypocketfft as pocketfft_binding
except Exception:  # pragma: no cover - depends on the scipy build
    pocketfft_binding = None

__all__ = [
    "FourierGrid",
    "MAX_ALPHA_MAGNITUDE",
    "FAST_FFT",
    "half_shape",
    "to_modes",
    "from_modes",
    "frozen_flow_frequency",
    "frozen_flow_phase_per_frame",
    "frozen_flow_alpha",
    "enforce_hermitian",
    "rfft2_into",
    "irfft2_into",
    "fft2_inplace",
]

#: Largest ``|alpha|`` a frozen-flow layer is modelled with (docs/METHOD.md §2, P7): identified
#: and a-priori magnitudes alike are clamped here, so no mode's model is closer to marginal.
MAX_ALPHA_MAGNITUDE = 0.9998


def half_shape(n: int) -> tuple[int, int]:
    """Shape ``(N, N//2 + 1)`` of the stored half plane of an ``N x N`` grid."""
    return (n, n // 2 + 1)


def to_modes(a: np.ndarray) -> np.ndarray:
    """Fourier modes (half plane, unnormalised) of real maps ``a[..., y, x]``."""
    return np.fft.rfft2(a)


def from_modes(modes: np.ndarray, n: int) -> np.ndarray:
    """Real ``(..., N, N)`` maps from half-plane modes; inverse of :func:`to_modes`."""
    return np.fft.irfft2(modes, s=(n, n))


def frozen_flow_frequency(k, l, velocity_subap_per_frame, n: int) -> np.ndarray:
    """Temporal frequency (cycles/frame) of mode ``(k, l)`` under frozen flow.

    Parameters
    ----------
    k, l : int or array
        Mode numbers (x and y spatial frequency, cycles per grid); broadcast
        against each other.
    velocity_subap_per_frame : array_like, shape (..., 2)
        Screen velocity ``(vx, vy)`` toward +x / +y in subapertures per frame,
        or a grid of them (last axis ``(vx, vy)``; stack component arrays with
        ``np.stack([vx, vy], axis=-1)``, a pair of arrays is not a grid).
    n : int
        Grid size ``N``.

    Returns
    -------
    float or array, shape ``velocity.shape[:-1] + broadcast(k, l).shape``
        ``-(k vx + l vy) / N`` for every velocity and mode; for the paper's mode
        (6, 0) at (0.25, 0) on N = 36 this is -0.0417 cycles/frame.
    """
    v = np.asarray(velocity_subap_per_frame, dtype=float)
    if v.ndim == 0 or v.shape[-1] != 2:
        raise ValueError(f"velocity_subap_per_frame must be (..., 2) = (vx, vy), got shape {v.shape}")
    k = np.asarray(k)
    l = np.asarray(l)  # noqa: E741 - the convention's name for the y mode number
    modes_ndim = max(k.ndim, l.ndim)
    # the velocity axes go in front of the mode axes: a grid of velocities gives a map per mode
    vx = v[..., 0].reshape(v.shape[:-1] + (1,) * modes_ndim)
    vy = v[..., 1].reshape(v.shape[:-1] + (1,) * modes_ndim)
    return -(k * vx + l * vy) / n


def frozen_flow_phase_per_frame(k, l, velocity_subap_per_frame, n: int):
    """Per-frame rotation angle (radians) of mode ``(k, l)``: ``2 pi f``."""
    return 2.0 * np.pi * frozen_flow_frequency(k, l, velocity_subap_per_frame, n)


def frozen_flow_alpha(
    grid: "FourierGrid",
    magnitude,
    *,
    velocity_subap_per_frame=None,
    frequency_cycles_per_frame=None,
) -> np.ndarray:
    """Per-mode AR(1) coefficient of a frozen-flow layer: ``alpha = |alpha| exp(2 i pi f)``.

    The one constructor of a layer's alphas: from a velocity (``f`` is
    :func:`frozen_flow_frequency` of every mode) or from a frequency per mode
    (the identification's fitted peak frequencies). Nyquist modes get the real
    ``|alpha|`` (no rotation can be Hermitian-consistent there) and the partners
    in the ``k = 0`` and ``k = N/2`` columns are made exact conjugates.

    Parameters
    ----------
    grid : FourierGrid
    magnitude : float or (N, N//2+1) array
        ``|alpha|`` per mode, in (0, 1); clamped to :data:`MAX_ALPHA_MAGNITUDE`.
    velocity_subap_per_frame : (vx, vy), optional
        Layer velocity, subapertures/frame.
    frequency_cycles_per_frame : float or (N, N//2+1) array, optional
        Rotation frequency per mode, cycles/frame. Exactly one of the two is given.

    Returns
    -------
    (N, N//2+1) complex array
    """
    if (velocity_subap_per_frame is None) == (frequency_cycles_per_frame is None):
        raise ValueError("give exactly one of velocity_subap_per_frame and frequency_cycles_per_frame")
    if frequency_cycles_per_frame is None:
        frequency_cycles_per_frame = grid.frequency(velocity_subap_per_frame)
    f = np.broadcast_to(np.asarray(frequency_cycles_per_frame, dtype=float), grid.half_shape)
    mag = np.minimum(np.broadcast_to(np.asarray(magnitude, dtype=float), grid.half_shape), MAX_ALPHA_MAGNITUDE)
    rot = np.where(grid.nyquist_mask, 1.0, np.exp(2j * np.pi * f))
    return enforce_hermitian(mag * rot, grid)


def enforce_hermitian(a: np.ndarray, grid: "FourierGrid") -> np.ndarray:
    """Copy of ``a[..., l, k]`` made exactly Hermitian-consistent (partners conjugate, self-partners real)."""
    a = np.array(a, copy=True)
    n = grid.n
    for col in (0, n // 2):
        for row in range(1, n // 2):
            a[..., n - row, col] = np.conj(a[..., row, col])
        for row in (0, n // 2):
            a[..., row, col] = a[..., row, col].real
    return a


# --------------------------------------------------------------------------- per-frame FFTs
def _binding_agrees() -> bool:
    """Whether the private binding gives numpy's transforms (it is private: checked, not trusted)."""
    if pocketfft_binding is None:
        return False
    try:
        rng = np.random.default_rng(0)
        a = rng.standard_normal((2, 8, 8))
        half = np.empty((2, 8, 5), dtype=complex)
        back = np.empty((2, 8, 8))
        z = a[0] + 1j * a[1]
        ok = np.allclose(pocketfft_binding.r2c(a, (1, 2), True, 0, half, 1), np.fft.rfft2(a), rtol=0, atol=1e-12)
        ok &= np.allclose(pocketfft_binding.c2r(half, (1, 2), 8, False, 2, back, 1), a, rtol=0, atol=1e-12)
        ok &= np.allclose(pocketfft_binding.c2c(z.copy(), (0, 1), True, 0, None, 1), np.fft.fft2(z), rtol=0, atol=1e-12)
        return bool(ok)
    except Exception:  # pragma: no cover - depends on the scipy build
        return False


#: True when the per-frame FFTs below run on scipy's pocketfft binding (measured: 5 us instead of
#: 13 us for an inverse at N = 36, the public wrapper's argument handling being most of the cost);
#: False: numpy's public functions, same values.
FAST_FFT = _binding_agrees()
if not FAST_FFT:  # pragma: no cover - depends on the scipy build
    pocketfft_binding = None
_LAST_TWO = (-2, -1)  # the transforms' axes (the binding takes negative axes like numpy)


def rfft2_into(a: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Half-plane modes of real maps ``a[..., N, N]`` written into ``out[..., N, N//2+1]`` (complex128)."""
    if FAST_FFT:
        return pocketfft_binding.r2c(a, _LAST_TWO, True, 0, out, 1)
    out[...] = np.fft.rfft2(a)  # pragma: no cover - fallback
    return out  # pragma: no cover


def irfft2_into(modes: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Real maps ``out[..., N, N]`` (float64) from half-plane modes; numpy's ``irfft2`` normalisation."""
    n = out.shape[-1]
    if FAST_FFT:
        return pocketfft_binding.c2r(modes, _LAST_TWO, n, False, 2, out, 1)
    out[...] = np.fft.irfft2(modes, s=(n, n))  # pragma: no cover - fallback
    return out  # pragma: no cover


def fft2_inplace(z: np.ndarray) -> np.ndarray:
    """Full complex forward FFT (unnormalised) of ``z[..., N, N]`` (complex128), in place."""
    if FAST_FFT:
        return pocketfft_binding.c2c(z, _LAST_TWO, True, 0, z, 1)
    z[...] = np.fft.fft2(z)  # pragma: no cover - fallback
    return z  # pragma: no cover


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

    def full_plane(self, modes: np.ndarray, odd: bool = False) -> np.ndarray:
        """The full ``(..., N, N)`` plane, numpy ``fft2`` layout ``[l_index, k_index]``, from half-plane arrays.

        Entries with ``k < 0`` are the conjugates of their partners ``(-k, -l)``
        (Hermitian symmetry of the transform of a real map), so
        ``full_plane(rfft2(a)) == fft2(a)``. For a real quantity that flips sign
        under conjugation (a frequency: the conjugate mode turns the other way)
        give ``odd=True``: the partner's value is negated instead. Use
        ``np.fft.fftshift(..., axes=(-2, -1))`` for ascending ``(l, k)``.
        """
        a = np.asarray(modes)
        if a.shape[-2:] != self.half_shape:
            raise ValueError(f"half-plane array must end in {self.half_shape}, got {a.shape}")
        n = self.n
        out = np.empty(a.shape[:-2] + (n, n), dtype=a.dtype)
        out[..., : n // 2 + 1] = a
        # column k_index = n - k (k = 1 .. N/2 - 1) holds mode (-k, -l): the partner (k, l) at row -l
        partner = a[..., (-np.arange(n)) % n, :][..., 1 : n // 2][..., ::-1]
        out[..., n // 2 + 1 :] = -partner if odd else np.conj(partner)
        return out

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
