"""The controller coefficient set: a plain, serialisable, validated value.

A :class:`CoefficientSet` is what the slow loop (wind identification) sends
to the fast loop: per-mode layer alphas and Kalman gains on the half plane
``(N, N//2+1)`` plus metadata. The fast loop installs it only after
:meth:`CoefficientSet.validate` has accepted it, which checks shapes, finite
numbers, ``|alpha| < 1``, Hermitian consistency of the self-paired columns,
real Nyquist coefficients and the closed-loop stability of every controlled
mode against the plant ``r = g (phi - z^-D d) + v`` for the set's own delay.

Trust boundary: a set is validated where it is made (the designers) and where it
arrives from outside the process (``services.wire.decode_coefficients``, which
also reads coefficient files), and nowhere else. An accepted set is frozen and
marked, so a controller or an install only checks the mark
(:func:`require_validated`, a few attribute reads) and refuses a set that never
passed :meth:`CoefficientSet.validate`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from pfc_core import transfer
from pfc_core.fourier import FourierGrid, enforce_hermitian  # noqa: F401 - re-exported: callers import it from here
from pfc_core.kinds import DESIGNED_KINDS

__all__ = ["WindLayer", "LayerDiagnostics", "CoefficientSet", "TipTiltCoefficients", "CoefficientError",
           "hermitian_mismatch", "enforce_hermitian", "is_validated", "require_validated"]

KINDS = DESIGNED_KINDS


class CoefficientError(ValueError):
    """A coefficient set that must not be installed; the message says why."""


def is_validated(cs) -> bool:
    """Whether ``cs`` (any coefficient set: Fourier modes, tip/tilt, lmmse) passed its ``validate()``.

    Only a successful ``validate()`` without ``plant_gain`` sets the mark (on a frozen value whose
    arrays it made read-only); unpickling keeps it, every other way of making a set starts without it.
    """
    return bool(getattr(cs, "__dict__", {}).get("_accepted", False))


def require_validated(cs, *, n: int | None = None, delay_frames: int | None = None) -> None:
    """Raise :class:`CoefficientError` unless ``cs`` passed ``validate()`` and fits the loop.

    The cheap check made wherever a set is used (controller constructors, the assembly's
    install), instead of validating it again.

    Parameters
    ----------
    cs : CoefficientSet, TipTiltCoefficients or LmmseCoefficients
        The set to be used.
    n, delay_frames : int, optional
        The running loop's grid size and delay; a mismatch is an error.
    """
    if not is_validated(cs):
        version = getattr(cs, "version", None)
        what = f"{type(cs).__name__}" + ("" if version is None else f" version {version}")
        raise CoefficientError(
            f"{what} was never validated: a controller runs only a set accepted by its validate() "
            "(the designers and services.wire.decode_coefficients do that)")
    if n is not None and int(cs.n) != int(n):
        raise CoefficientError(f"coefficient set is for a {cs.n}x{cs.n} grid, the loop runs {n}x{n}")
    if delay_frames is not None and int(cs.delay_frames) != int(delay_frames):
        raise CoefficientError(
            f"coefficient set was designed for a {cs.delay_frames}-frame delay, the loop runs {delay_frames}")


@dataclass(frozen=True)
class LayerDiagnostics:
    """How the wind identification found a layer (:func:`pfc_core.windid.identify_wind`).

    Attributes
    ----------
    metric : float
        Fraction in [0, 1] of the possible (detectable, not too close to 0 Hz)
        modes whose peaks match the layer's frequency plane.
    n_matched, n_possible : int
        Counts behind ``metric`` (each Hermitian pair once).
    fitted_alpha_magnitude : float
        Median fitted ``|alpha|`` over the matched modes; NaN when no matched
        mode was counted (the layer's ``alpha_magnitude`` is then a default).
    """

    metric: float
    n_matched: int
    n_possible: int
    fitted_alpha_magnitude: float


@dataclass(frozen=True)
class WindLayer:
    """One frozen-flow layer: of the per-mode model, of an a-priori wind, or identified.

    Attributes
    ----------
    velocity_subap_per_frame : (vx, vy)
        Screen velocity toward +x / +y, subapertures/frame.
    power_fraction : float
        Relative share of the non-static open-loop variance (normalised over
        the layers by :func:`pfc_core.kalman.frozen_flow_model`).
    alpha_magnitude : float
        ``|alpha|`` of the layer's AR(1) model, ``0 < |alpha| < 1``.
    diagnostics : LayerDiagnostics, optional
        Set on identified layers; not part of the model (not compared, not serialised).
    """

    velocity_subap_per_frame: tuple[float, float]
    power_fraction: float
    alpha_magnitude: float = 0.999
    diagnostics: LayerDiagnostics | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        v = tuple(float(c) for c in self.velocity_subap_per_frame)
        if len(v) != 2 or not all(np.isfinite(v)):
            raise ValueError(f"velocity_subap_per_frame must be two finite numbers, got {self.velocity_subap_per_frame!r}")
        object.__setattr__(self, "velocity_subap_per_frame", v)
        if not (np.isfinite(self.power_fraction) and self.power_fraction >= 0):
            raise ValueError(f"power_fraction must be finite and >= 0, got {self.power_fraction!r}")
        if not 0.0 < self.alpha_magnitude < 1.0:
            raise ValueError(f"alpha_magnitude must be in (0, 1), got {self.alpha_magnitude!r}")

    def to_dict(self) -> dict:
        return {
            "velocity_subap_per_frame": [float(c) for c in self.velocity_subap_per_frame],
            "power_fraction": float(self.power_fraction),
            "alpha_magnitude": float(self.alpha_magnitude),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "WindLayer":
        return cls(tuple(d["velocity_subap_per_frame"]), float(d["power_fraction"]), float(d.get("alpha_magnitude", 0.999)))


def hermitian_mismatch(a: np.ndarray, grid: FourierGrid) -> float:
    """Largest ``|a(l) - conj(a(-l))|`` in the columns ``k = 0`` and ``k = N/2`` (``a[..., l, k]``)."""
    n = grid.n
    rows = np.arange(n)
    partner = (-rows) % n
    worst = 0.0
    for col in (0, n // 2):
        c = a[..., :, col]
        worst = max(worst, float(np.max(np.abs(c - np.conj(c[..., partner])), initial=0.0)))
    return worst


def _as_bool_half(x, shape, name) -> np.ndarray:
    arr = np.asarray(x)
    if arr.shape != shape:
        raise CoefficientError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr.astype(bool)


@dataclass(frozen=True, eq=False)
class TipTiltCoefficients:
    """Kalman predictor of the two tilt axes (tip = x, tilt = y): static layer plus oscillator layers.

    The same residual-driven predictor as the Fourier modes' (:func:`pfc_core.transfer.pfc_poly`),
    on the mean slopes (nm/subap) the reconstructor removes; the measurement gain is 1 (the WFS
    measures the tip/tilt mirror's plane exactly).

    Attributes
    ----------
    delay_frames : int
        Loop delay ``D`` (1..3).
    alphas, gains : (L, 2) complex
        Layer alphas and Kalman gains per axis; layer 0 real (static). Oscillator layers come in
        conjugate pairs, so the command of a real input is real.
    lines : tuple
        Metadata: the modelled vibration lines (``pfc_core.kalman.VibrationLine``).
    """

    delay_frames: int
    alphas: np.ndarray
    gains: np.ndarray
    lines: tuple = ()

    def polynomials(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of ``C(z)`` per axis, shape ``(P, 2)``."""
        return transfer.pfc_poly(self.alphas, self.gains, self.delay_frames, 1.0)

    def validate(self, delay_frames: int | None = None) -> None:
        """Shapes, ``|alpha| < 1``, real responses (conjugate pairs) and closed-loop stability per axis."""
        a = np.asarray(self.alphas)
        k = np.asarray(self.gains)
        if a.ndim != 2 or a.shape[1] != 2 or a.shape != k.shape:
            raise CoefficientError(f"tip/tilt alphas {a.shape} and gains {k.shape} must both be (L, 2)")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(k))):
            raise CoefficientError("tip/tilt alphas and gains must be finite")
        if np.any(np.abs(a) >= 1.0):
            raise CoefficientError(f"tip/tilt |alpha| must be < 1, max {np.abs(a).max():.6g}")
        if delay_frames is not None and int(delay_frames) != int(self.delay_frames):
            raise CoefficientError(f"tip/tilt set designed for delay {self.delay_frames}, loop has {delay_frames}")
        num, den = self.polynomials()
        scale = np.abs(num).max() + np.abs(den).max()
        if np.abs(num.imag).max() > 1e-9 * scale or np.abs(den.imag).max() > 1e-9 * scale:
            raise CoefficientError("tip/tilt controller is not real: oscillator layers must be conjugate pairs")
        poles = transfer.closed_loop_poles(num, den, int(self.delay_frames), 1.0)
        radius = np.abs(poles).max(axis=-1)
        if np.any(radius >= 1.0 - 1e-9):
            axis = ("tip", "tilt")[int(np.argmax(radius))]
            raise CoefficientError(f"tip/tilt closed loop unstable on {axis}: pole at |z| = {radius.max():.6g}")
        self._freeze()

    def __setstate__(self, state: dict) -> None:
        # an accepted set sent to another process (pickled) arrives accepted and frozen again
        self.__dict__.update(state)
        if state.get("_accepted"):
            self._freeze()

    def _freeze(self) -> None:
        """Make the accepted set immutable and mark it (:func:`is_validated`)."""
        for name in ("alphas", "gains"):
            arr = getattr(self, name)
            if isinstance(arr, np.ndarray):
                arr.setflags(write=False)
        object.__setattr__(self, "_accepted", True)

    def to_dict(self) -> dict:
        return {
            "delay_frames": int(self.delay_frames),
            "alphas": np.ascontiguousarray(self.alphas, dtype=np.complex128),
            "gains": np.ascontiguousarray(self.gains, dtype=np.complex128),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "TipTiltCoefficients":
        try:
            return cls(int(d["delay_frames"]), np.asarray(d["alphas"], dtype=np.complex128),
                       np.asarray(d["gains"], dtype=np.complex128))
        except (KeyError, TypeError, ValueError) as exc:
            raise CoefficientError(f"invalid tip_tilt entry: {exc}") from None


@dataclass(frozen=True, eq=False)
class CoefficientSet:
    """Per-mode coefficients of a Kalman-predictor controller (PFC or DC-only LQG).

    Attributes
    ----------
    version : int
        Monotonic version number, assigned by the publisher.
    kind : str
        ``"pfc"`` (static + frozen-flow layers) or ``"dc-lqg"`` (static only).
    n : int
        Grid size ``N``.
    delay_frames : int
        Loop delay ``D`` (frames) the coefficients were designed for (1..3).
    delay_fraction : float
        Fractional part ``delta`` of the delay in [0, 1) (the command is
        active ``D + delta`` frames after its measurement; default 0).
    alphas : (L, N, N//2+1) complex
        Layer alphas, layer 0 static (real).
    gains : (L, N, N//2+1) complex
        Kalman gains ``K_j = g p_{j,phi} / Q`` (column of the phi state).
    controlled : (N, N//2+1) bool
        Modes the controller acts on (piston and unseen modes are False).
    measurement_gain : (N, N//2+1) float
        Loop gain ``g`` per mode the gains were designed for.
    wind_layers : tuple of WindLayer
        The layers the model assumed (metadata).
    source : str
        Free text: who built it and from what.
    created_unix : float
        Creation time, seconds since the epoch.
    tip_tilt : TipTiltCoefficients, optional
        Kalman predictor of the tilt loop (vibration lines on tip/tilt); None: the loop keeps its
        leaky integrator on tip/tilt.
    """

    version: int
    kind: str
    n: int
    delay_frames: int
    alphas: np.ndarray
    gains: np.ndarray
    controlled: np.ndarray
    measurement_gain: np.ndarray
    wind_layers: tuple[WindLayer, ...] = ()
    source: str = ""
    created_unix: float = field(default_factory=time.time)
    delay_fraction: float = 0.0
    tip_tilt: TipTiltCoefficients | None = None

    # ------------------------------------------------------------------ helpers
    @property
    def n_layers(self) -> int:
        """Number of layers ``L`` including the static one."""
        return int(np.shape(self.alphas)[0])

    def with_version(self, version: int) -> "CoefficientSet":
        """Same coefficients under another version number."""
        return replace(self, version=int(version))

    def polynomials(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of ``C(z)`` per mode (see :func:`pfc_core.transfer.pfc_poly`)."""
        return transfer.pfc_poly(self.alphas, self.gains, self.delay_frames, self.measurement_gain,
                                 self.delay_fraction)

    def closed_loop_poles(self, plant_gain=None) -> np.ndarray:
        """Closed-loop poles ``(N, N//2+1, order)`` for the set's delay.

        ``plant_gain`` (scalar or half plane) is the real loop's measurement
        gain; default: the gain the set was designed for.
        """
        num, den = self.polynomials()
        g = self.measurement_gain if plant_gain is None else plant_gain
        return transfer.closed_loop_poles(num, den, self.delay_frames, g, self.delay_fraction)

    # ------------------------------------------------------------------ validation
    def validate(self, n: int | None = None, delay_frames: int | None = None, *, plant_gain=None) -> None:
        """Raise :class:`CoefficientError` with a reason if the set must not be used.

        Parameters
        ----------
        n, delay_frames : int, optional
            The running loop's grid size and delay; a mismatch is an error.
        plant_gain : float or (N, N//2+1), optional
            The real loop's measurement gain per mode, if it differs from the
            ``measurement_gain`` the set was designed for: stability is then
            checked against that plant (docs/METHOD.md P11: low-noise gains designed for
            g = 1 can be unstable on a plant with g < 1).
        """
        if self.kind not in KINDS:
            raise CoefficientError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if not isinstance(self.version, (int, np.integer)) or self.version < 0:
            raise CoefficientError(f"version must be a non-negative integer, got {self.version!r}")
        if not isinstance(self.n, (int, np.integer)) or self.n < 4 or self.n % 2:
            raise CoefficientError(f"grid size n must be an even integer >= 4, got {self.n!r}")
        if n is not None and n != self.n:
            raise CoefficientError(f"coefficient set is for a {self.n}x{self.n} grid, the loop runs {n}x{n}")
        if not isinstance(self.delay_frames, (int, np.integer)) or not 1 <= self.delay_frames <= 3:
            raise CoefficientError(f"delay_frames must be 1, 2 or 3, got {self.delay_frames!r}")
        if not (isinstance(self.delay_fraction, (int, float, np.floating)) and 0.0 <= self.delay_fraction < 1.0):
            raise CoefficientError(f"delay_fraction must be in [0, 1), got {self.delay_fraction!r}")
        if delay_frames is not None and delay_frames != self.delay_frames:
            raise CoefficientError(
                f"coefficient set was designed for a {self.delay_frames}-frame delay, the loop runs {delay_frames}"
            )
        if plant_gain is None and self._validated:
            return  # a set is a value: its arrays were frozen when it was first accepted
        grid = FourierGrid(int(self.n))
        half = grid.half_shape
        alphas = np.asarray(self.alphas)
        gains = np.asarray(self.gains)
        if alphas.ndim != 3 or alphas.shape[1:] != half or alphas.shape[0] < 1:
            raise CoefficientError(f"alphas has shape {alphas.shape}, expected (L>=1, {half[0]}, {half[1]})")
        if gains.shape != alphas.shape:
            raise CoefficientError(f"gains has shape {gains.shape}, expected {alphas.shape} like alphas")
        if self.kind == "dc-lqg" and alphas.shape[0] != 1:
            raise CoefficientError(f"a dc-lqg set has exactly one (static) layer, got {alphas.shape[0]}")
        controlled = _as_bool_half(self.controlled, half, "controlled")
        g = np.asarray(self.measurement_gain)
        if g.shape != half:
            raise CoefficientError(f"measurement_gain has shape {g.shape}, expected {half}")
        for name, arr in (("alphas", alphas), ("gains", gains), ("measurement_gain", g)):
            if not np.issubdtype(arr.dtype, np.number):
                raise CoefficientError(f"{name} is not numeric (dtype {arr.dtype})")
            if not np.all(np.isfinite(arr)):
                bad = int(np.count_nonzero(~np.isfinite(arr)))
                raise CoefficientError(f"{name} has {bad} non-finite value(s) (NaN or inf)")
        if np.iscomplexobj(g) and np.any(g.imag != 0):
            raise CoefficientError("measurement_gain must be real")
        mag = np.abs(alphas)
        if np.any(mag >= 1.0):
            j, row, col = np.unravel_index(int(np.argmax(mag)), mag.shape)
            raise CoefficientError(
                f"|alpha| >= 1 (max {mag.max():.6g} in layer {j}, mode k={grid.k[row, col]}, l={grid.l[row, col]}): "
                "the layer model would not be stationary"
            )
        scale = max(1.0, float(np.max(np.abs(gains), initial=0.0)))
        for name, arr in (("alphas", alphas), ("gains", gains), ("measurement_gain", g)):
            mis = hermitian_mismatch(arr, grid)
            if mis > 1e-9 * scale:
                raise CoefficientError(
                    f"{name} breaks Hermitian symmetry in the k=0 or k=N/2 column (mismatch {mis:.3g}): "
                    "entries l and -l there must be complex conjugates"
                )
        nyq = grid.nyquist_mask
        for name, arr in (("alphas", alphas), ("gains", gains)):
            im = float(np.max(np.abs(np.imag(arr[:, nyq])), initial=0.0))
            if im > 1e-9 * scale:
                raise CoefficientError(f"{name} must be real at the Nyquist modes (max |imag| {im:.3g})")
        if np.any(gains[:, ~controlled] != 0):
            raise CoefficientError("gains must be zero for modes that are not controlled (piston, unseen modes)")
        if plant_gain is None:
            gp = g.real.astype(float)
        else:
            try:
                gp = np.broadcast_to(np.asarray(plant_gain, dtype=float), half)
            except (TypeError, ValueError):
                raise CoefficientError(f"plant_gain must be a real scalar or a {half} array") from None
            if not np.all(np.isfinite(gp)):
                raise CoefficientError("plant_gain contains non-finite values")
        self._check_stability(grid, controlled, gp)
        if self.tip_tilt is not None:
            if not isinstance(self.tip_tilt, TipTiltCoefficients):
                raise CoefficientError(f"tip_tilt must be TipTiltCoefficients, got {type(self.tip_tilt).__name__}")
            self.tip_tilt.validate(delay_frames=self.delay_frames)
        if plant_gain is None:
            self._freeze()

    def __setstate__(self, state: dict) -> None:
        # an accepted set sent to another process (pickled) arrives accepted and frozen again
        self.__dict__.update(state)
        if state.get("_accepted"):
            self._freeze()

    @property
    def _validated(self) -> bool:
        return self.__dict__.get("_accepted", False)

    def _freeze(self) -> None:
        """Make the accepted set immutable, so that accepting it again needs no new check."""
        for name in ("alphas", "gains", "controlled", "measurement_gain"):
            arr = getattr(self, name)
            if isinstance(arr, np.ndarray):
                arr.setflags(write=False)
        object.__setattr__(self, "_accepted", True)

    def _check_stability(self, grid: FourierGrid, controlled: np.ndarray, plant_gain: np.ndarray) -> None:
        if not np.any(controlled):
            return
        a = np.asarray(self.alphas)[:, controlled]
        k = np.asarray(self.gains)[:, controlled]
        g = np.asarray(self.measurement_gain).real[controlled]
        num, den = transfer.pfc_poly(a, k, self.delay_frames, g, self.delay_fraction)
        poles = transfer.closed_loop_poles(num, den, self.delay_frames, plant_gain[controlled], self.delay_fraction)
        radius = np.abs(poles).max(axis=-1) if poles.shape[-1] else np.zeros(poles.shape[:-1])
        unstable = radius >= 1.0 - 1e-9
        if np.any(unstable):
            worst = int(np.argmax(radius))
            kk = grid.k[controlled][worst]
            ll = grid.l[controlled][worst]
            raise CoefficientError(
                f"closed loop unstable for a {self.delay_frames}-frame delay in {int(unstable.sum())} mode(s); "
                f"worst mode k={kk}, l={ll} has a pole at |z| = {radius[worst]:.6g}"
            )

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """Plain Python scalars/lists and numpy arrays (``services.wire`` encodes it)."""
        return {
            "version": int(self.version),
            "kind": str(self.kind),
            "n": int(self.n),
            "delay_frames": int(self.delay_frames),
            "delay_fraction": float(self.delay_fraction),
            "alphas": np.ascontiguousarray(self.alphas, dtype=np.complex128),
            "gains": np.ascontiguousarray(self.gains, dtype=np.complex128),
            "controlled": np.ascontiguousarray(self.controlled, dtype=bool),
            "measurement_gain": np.ascontiguousarray(np.real(self.measurement_gain), dtype=np.float64),
            "wind_layers": [w.to_dict() for w in self.wind_layers],
            "source": str(self.source),
            "created_unix": float(self.created_unix),
            **({} if self.tip_tilt is None else {"tip_tilt": self.tip_tilt.to_dict()}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "CoefficientSet":
        """Inverse of :meth:`to_dict`; raises :class:`CoefficientError` on missing fields."""
        required = ("version", "kind", "n", "delay_frames", "alphas", "gains", "controlled", "measurement_gain")
        missing = [key for key in required if key not in d]
        if missing:
            raise CoefficientError(f"coefficient set is missing field(s): {', '.join(missing)}")
        try:
            layers = tuple(w if isinstance(w, WindLayer) else WindLayer.from_dict(w) for w in d.get("wind_layers", ()))
        except (KeyError, TypeError, ValueError) as exc:
            raise CoefficientError(f"invalid wind_layers entry: {exc}") from None
        return cls(
            version=int(d["version"]),
            kind=str(d["kind"]),
            n=int(d["n"]),
            delay_frames=int(d["delay_frames"]),
            alphas=np.asarray(d["alphas"], dtype=np.complex128),
            gains=np.asarray(d["gains"], dtype=np.complex128),
            controlled=np.asarray(d["controlled"], dtype=bool),
            measurement_gain=np.asarray(d["measurement_gain"], dtype=np.float64),
            wind_layers=layers,
            source=str(d.get("source", "")),
            created_unix=float(d.get("created_unix", time.time())),
            delay_fraction=float(d.get("delay_fraction", 0.0)),
            tip_tilt=None if d.get("tip_tilt") is None else TipTiltCoefficients.from_dict(d["tip_tilt"]),
        )
