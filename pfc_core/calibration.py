"""A measured interaction model of the mirrors for the pseudo-open-loop slopes (``pfc calibrate``).

The POL slopes of the fast loop are the measured slopes plus the slopes the WFS sees of the
commands in force (:class:`pfc_core.lmmse.MirrorSlopeModel`). By default that model is built
from the loop's own mirror models; here it is *measured*, as a real RTC does: the loop opens,
pokes the mirrors' modes and records the slopes.

Poke plan (:class:`PokePlan`)
-----------------------------
Modes:

* woofer: each actuator (``n_act`` modes), amplitude ``woofer_amplitude_nm``;
* tweeter: sparse combs of pixels (``tweeter_spacing`` apart on both axes, one comb per offset
  ``(oy, ox)`` in ``range(spacing)**2``, so every pixel is in one comb), amplitude
  ``tweeter_amplitude_nm``. The tweeter is a grid of identical pixels and the Fourier
  reconstructor already assumes it is shift invariant, so one *kernel* is measured: the slopes
  (2, K, K), ``K = 2 radius + 1``, around a poked pixel. The pixels of a comb are at least
  ``2 radius + 1`` apart (periodically), so their windows do not overlap and every poked pixel
  whose window lies in the aperture is one more sample of the same kernel: at N = 36 with
  spacing 5, 25 modes instead of 1296 and a kernel averaged over ~1200 pokes. A full
  (2 N^2, N^2) matrix from pixel-by-pixel pokes would cost the per-frame POL a 3.4 M
  multiply-add product, for no better model where the pixels are identical;
* tip/tilt mirror (when there is one): the x and the y plane, ``tip_tilt_amplitude_nm`` nm/subap.

All modes are poked *at once*, each with its own sign sequence: ``M`` rows of low sequency of a
Sylvester-Hadamard matrix of order ``L`` (the smallest power of two >= ``code_spread (M + 1)``),
each element ``h`` played as two blocks ``(+h, -h)`` (:meth:`PokePlan.code`). A block is ``settle_frames + average_frames``
command frames; its slopes are kept from its ``settle_frames``-th frame on (``settle_frames >= D``:
a command given at frame ``n`` is in force from ``n + D``; one frame more is a margin for a
free-running bench, where a command can land a frame late). The rows are orthogonal, so each
mode's response is decoded exactly from the same frames as every other's (``M`` times the
evidence per mode of poking one mode at a time, for the same frames); each pair ``(+h, -h)``
cancels the turbulence's constant part and, because every row sums to zero, a linear drift
cancels over the code as well. One long code rather than a short one repeated: a repeated code
meets a periodic disturbance (a phase plate's reset, a vibration) at the same phase every time
and averages nothing of it, and a longer code narrows the band the modes' sequences occupy.
After the code, ``D`` frames of zeros, so the mirrors are flat when the loop takes over again. Simultaneous pokes stay within the
strokes: every actuator and pixel belongs to one mode only, so each carries ``+-amplitude``.

Fit
---
Per mode ``m`` of amplitude ``a``: ``response_m = -sum_b c_mb mean_b(slopes) / (a * blocks)``
(the WFS sees ``atmosphere - mirrors``; the model gives the mirrors' slopes with a plus sign,
as the bench's ``mirror_slopes``). Woofer and tip/tilt responses are kept as measured (zero
outside the aperture); the tweeter kernel is the mean of the windows around the poked pixels.

Accuracy: the error of a response is what the turbulence and the WFS noise leave in
``sum_b c_mb mean_b``, divided by the amplitude: about ``sigma_slopes / (a sqrt(blocks))``
where ``blocks = 2 L`` and ``sigma_slopes`` is the open-loop slopes' RMS (turbulence
decorrelates at small scales within a block). :attr:`InteractionModel.noise` carries an
estimate of it: the same decoding with ``M`` spare rows of the code, of sequencies interleaved
with the modes' ones, which no mode uses and which therefore hold the disturbance alone, with
the same statistics. Measured on the
test bench: docs/CALIBRATION.md.

Pure numerics: the file format is the services' (:mod:`services.calibration_file`).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CALIBRATION_VERSION",
    "CalibrationError",
    "PokePlan",
    "PokeSession",
    "InteractionModel",
    "fit_interaction",
    "fried_kernel",
    "config_fingerprint",
]

#: Version of the interaction model's contents (bumped when a field's meaning changes).
CALIBRATION_VERSION = 1



def hadamard(order: int) -> np.ndarray:
    """Sylvester-Hadamard matrix (order, order) of +-1, ``order`` a power of two; rows orthogonal."""
    if order < 1 or order & (order - 1):
        raise CalibrationError(f"Hadamard order must be a power of two, got {order}")
    h = np.ones((1, 1))
    while h.shape[0] < order:
        h = np.block([[h, h], [h, -h]])
    return h


class CalibrationError(ValueError):
    """A poke plan, a measurement or an interaction model that cannot be used (and why)."""


def config_fingerprint(identity: dict) -> str:
    """A short stable hash of what makes the interaction (grid, pupil, delay, mirrors' geometry).

    ``identity`` is a JSON-able dict (the services build it from the configuration).
    """
    text = json.dumps(identity, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fried_kernel(radius: int = 1) -> np.ndarray:
    """The tweeter kernel (2, K, K) of the Fried model: the slopes around a unit pixel poke.

    ``kernel[a, r + dy, r + dx]`` is slope ``a`` (x, y) at subaperture ``pixel + (dy, dx)``.
    Pixel ``(y, x)`` sits on corner ``(y, x)`` of subapertures ``(y-1..y, x-1..x)``.
    """
    r = int(radius)
    if r < 1:
        raise CalibrationError(f"the Fried kernel needs radius >= 1, got {radius}")
    k = np.zeros((2, 2 * r + 1, 2 * r + 1))
    # sx[y, x] = 0.5 (c[y, x+1] - c[y, x] + c[y+1, x+1] - c[y+1, x]): pixel (py, px) enters
    # sx at (py, px) and (py-1, px) with -1/2, at (py, px-1) and (py-1, px-1) with +1/2
    k[0, r, r] = k[0, r - 1, r] = -0.5
    k[0, r, r - 1] = k[0, r - 1, r - 1] = 0.5
    k[1, r, r] = k[1, r, r - 1] = -0.5
    k[1, r - 1, r] = k[1, r - 1, r - 1] = 0.5
    return k


# --------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class PokePlan:
    """Which modes of which mirror are poked, how hard, and for how many frames.

    Parameters
    ----------
    n : int
        Grid size ``N``.
    n_act : int
        Woofer actuators.
    delay_frames : int
        Loop delay ``D``.
    woofer_amplitude_nm, tweeter_amplitude_nm : float
        Poke amplitudes (nm of phase); 0 leaves that mirror out.
    tip_tilt_amplitude_nm : float
        Tip/tilt plane amplitude, nm/subap; 0 (or no tip/tilt mirror) leaves it out.
    settle_frames : int
        Frames of a block whose slopes are discarded (>= ``D``).
    average_frames : int
        Frames of a block whose slopes are kept and averaged (>= 1).
    code_spread : int
        The code's order ``L`` is at least this times the modes + 1: the modes' sign sequences
        then stay within ``1 / (2 code_spread)`` of the alternation, where the turbulence is
        weakest, and each response is decoded from ``2 L`` blocks. The plan's length and its
        accuracy are set by it (docs/CALIBRATION.md).
    tweeter_radius : int
        Half width of the measured tweeter kernel (its support is ``2 r + 1`` square).
    tweeter_spacing : int
        Distance between the poked pixels of a comb (>= ``2 r + 1``).
    """

    n: int
    n_act: int
    delay_frames: int
    woofer_amplitude_nm: float = 500.0
    tweeter_amplitude_nm: float = 200.0
    tip_tilt_amplitude_nm: float = 50.0
    settle_frames: int = 3
    average_frames: int = 1
    tweeter_radius: int = 2
    tweeter_spacing: int = 5
    code_spread: int = 16

    def __post_init__(self) -> None:
        if self.n < 4 or self.n_act < 0:
            raise CalibrationError(f"bad grid ({self.n}) or actuator count ({self.n_act})")
        if not 1 <= self.delay_frames <= 3:
            raise CalibrationError(f"delay_frames must be 1..3, got {self.delay_frames}")
        if self.settle_frames < self.delay_frames:
            raise CalibrationError(f"settle_frames ({self.settle_frames}) must be >= the loop delay "
                                   f"({self.delay_frames}): slopes of the previous poke would be kept")
        if self.average_frames < 1 or self.code_spread < 2:
            raise CalibrationError("average_frames must be >= 1 and code_spread >= 2")
        for name in ("woofer_amplitude_nm", "tweeter_amplitude_nm", "tip_tilt_amplitude_nm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise CalibrationError(f"{name} must be finite and >= 0, got {v}")
        if self.tweeter_radius < 1:
            raise CalibrationError(f"tweeter_radius must be >= 1 (the Fried kernel needs 1), got {self.tweeter_radius}")
        if self.tweeter_spacing < 2 * self.tweeter_radius + 1:
            raise CalibrationError(f"tweeter_spacing {self.tweeter_spacing} < 2 radius + 1 = "
                                   f"{2 * self.tweeter_radius + 1}: the pokes' windows would overlap")
        if self.tweeter_amplitude_nm > 0 and self.n < 2 * self.tweeter_spacing:
            raise CalibrationError(f"grid {self.n} too small for tweeter combs {self.tweeter_spacing} apart")

    # ------------------------------------------------------------------ modes
    @property
    def comb_offsets(self) -> list[tuple[int, int]]:
        """Offsets ``(oy, ox)`` of the tweeter combs (none when the tweeter is left out)."""
        if self.tweeter_amplitude_nm == 0:
            return []
        s = self.tweeter_spacing
        return [(oy, ox) for oy in range(s) for ox in range(s)]

    def comb_pixels(self, offset: tuple[int, int]) -> np.ndarray:
        """(P, 2) pixel indices ``(y, x)`` of one comb: ``offset + spacing * k``, ``N // spacing`` per axis.

        The last one is ``spacing * (N // spacing - 1)`` from the first, so the periodic gap back
        to the first is at least ``spacing`` too.
        """
        s = self.tweeter_spacing
        c = s * np.arange(self.n // s)
        ys = (offset[0] + c) % self.n
        xs = (offset[1] + c) % self.n
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        return np.stack([yy.ravel(), xx.ravel()], axis=1)

    def modes(self, tip_tilt: bool = True) -> list[tuple[str, object]]:
        """``(mirror, index)`` per mode: ``("woofer", a)``, ``("tweeter", (oy, ox))``, ``("tip_tilt", i)``."""
        out: list[tuple[str, object]] = []
        if self.woofer_amplitude_nm > 0:
            out += [("woofer", a) for a in range(self.n_act)]
        out += [("tweeter", o) for o in self.comb_offsets]
        if tip_tilt and self.tip_tilt_amplitude_nm > 0:
            out += [("tip_tilt", 0), ("tip_tilt", 1)]
        return out

    @property
    def block_frames(self) -> int:
        return self.settle_frames + self.average_frames

    def code_order(self, tip_tilt: bool = True) -> int:
        """``L``: the Hadamard order, the smallest power of two >= ``code_spread * (modes + 1)``."""
        m = len(self.modes(tip_tilt))
        return 1 << int(np.ceil(np.log2(max(self.code_spread * (m + 1), 2 * m + 2))))

    def code(self, tip_tilt: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Signs per block of one cycle: (M, 2L) for the modes and (M, 2L) for the spare rows.

        Each Walsh row ``h`` of sequency ``k`` (``k`` sign changes) is played as ``(+h, -h)``
        per element: an alternation at half the block rate, flipped ``k`` times. The
        turbulence is strongest at low temporal frequencies, so the rows of lowest sequency
        (played closest to the alternation) are used: modes get sequencies 1, 3, 5, ... and the
        spares 2, 4, 6, ..., the same band, so the spares' decoding has the modes' error statistics.
        """
        m = len(self.modes(tip_tilt))
        h = hadamard(self.code_order(tip_tilt))
        order = np.argsort(np.count_nonzero(np.diff(h, axis=1), axis=1), kind="stable")  # by sequency
        rows = h[order[1:2 * m + 1]]  # sequency 0 (all ones) would carry the constant turbulence
        pairs = np.stack([rows, -rows], axis=2).reshape(rows.shape[0], -1)
        return pairs[0::2], pairs[1::2]

    def total_frames(self, tip_tilt: bool = True) -> int:
        """Frames the plan takes over the loop (the blocks, then ``D`` frames of zeros)."""
        return 2 * self.code_order(tip_tilt) * self.block_frames + self.delay_frames

    def amplitude(self, mirror: str) -> float:
        return {"woofer": self.woofer_amplitude_nm, "tweeter": self.tweeter_amplitude_nm,
                "tip_tilt": self.tip_tilt_amplitude_nm}[mirror]

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


# --------------------------------------------------------------------------- the session
class PokeSession:
    """One run of a :class:`PokePlan`: the commands to send each frame and the decoded sums of the slopes.

    Per frame (the first frame of the session first): :meth:`observe` its slopes, then
    :meth:`command` writes the commands to send into :attr:`woofer_command`,
    :attr:`tweeter_command`, :attr:`tip_tilt_command`. The loop
    (:meth:`pfc_core.loop.FastLoop.start_calibration`) does both. A block's slopes are summed
    into one buffer and decoded into every mode's sum once per block.

    Parameters
    ----------
    plan : PokePlan
    tip_tilt : bool
        Whether there is a tip/tilt mirror to poke.
    """

    def __init__(self, plan: PokePlan, tip_tilt: bool = True) -> None:
        self.plan = plan
        self.tip_tilt = bool(tip_tilt)
        self.mode_list = plan.modes(self.tip_tilt)
        n = plan.n
        self.n_modes = len(self.mode_list)
        self.total_frames = plan.total_frames(self.tip_tilt)
        self._code, self._spare = plan.code(self.tip_tilt)  # (M, 2L), (S, 2L)
        self._cycle = self._code.shape[1]
        self.blocks = self._cycle
        self.sums = np.zeros((self.n_modes, 2 * n * n))  # sum over blocks of sign * block slopes
        self.spare_sums = np.zeros((self._spare.shape[0], 2 * n * n))
        self._block_sum = np.zeros(2 * n * n)
        self._block_kept = 0
        self.kept_frames = 0  # frames summed per block, over all blocks
        self.woofer_command = np.zeros(plan.n_act)
        self.tweeter_command = np.zeros((n, n))
        self.tip_tilt_command = np.zeros(2)
        # which mode drives each actuator: woofer actuator a, tweeter pixel (y, x), tip/tilt axis i
        self._woofer_mode = np.full(plan.n_act, -1)
        self._tweeter_mode = np.full((n, n), -1)
        self._tt_mode = np.full(2, -1)
        self._amp = np.zeros(self.n_modes)
        for m, (mirror, index) in enumerate(self.mode_list):
            self._amp[m] = plan.amplitude(mirror)
            if mirror == "woofer":
                self._woofer_mode[index] = m
            elif mirror == "tweeter":
                p = plan.comb_pixels(index)
                self._tweeter_mode[p[:, 0], p[:, 1]] = m
            else:
                self._tt_mode[index] = m
        self._shown = -2  # block whose commands are in the buffers
        self.frame = 0  # frames observed
        self.started_unix = time.time()

    @property
    def done(self) -> bool:
        return self.frame >= self.total_frames

    def _block_of(self, i: int) -> tuple[int, int]:
        """(block, frame within the block) of command frame ``i``; block -1 after the code."""
        b, o = divmod(i, self.plan.block_frames)
        return (b if b < self.blocks else -1), o

    def observe(self, sx: np.ndarray, sy: np.ndarray) -> None:
        """Take the slopes (N, N) nm/subap of the session's next frame."""
        i = self.frame
        b, o = self._block_of(i)
        h = self.plan.block_frames
        if b >= 0 and o >= self.plan.settle_frames:  # the block's own commands are in force (settle >= D)
            nn = self.plan.n * self.plan.n
            self._block_sum[:nn] += np.ravel(sx)
            self._block_sum[nn:] += np.ravel(sy)
            self._block_kept += 1
            if o == h - 1:  # the block is complete: decode it into every mode's sum
                c = b % self._cycle
                self.sums += self._code[:, c, None] * self._block_sum
                self.spare_sums += self._spare[:, c, None] * self._block_sum
                self.kept_frames += self._block_kept
                self._block_sum.fill(0.0)
                self._block_kept = 0
        self.frame = i + 1

    def command(self, i: int | None = None) -> None:
        """Write the commands of frame ``i`` (default: the frame just observed) into the command buffers."""
        i = self.frame - 1 if i is None else int(i)
        b, _ = self._block_of(i)
        if b == self._shown:
            return
        if b < 0:
            self.woofer_command.fill(0.0)
            self.tweeter_command.fill(0.0)
            self.tip_tilt_command.fill(0.0)
        else:
            signs = np.append(self._code[:, b % self._cycle] * self._amp, 0.0)  # index -1: not poked
            self.woofer_command[:] = signs[self._woofer_mode]
            self.tweeter_command[:] = signs[self._tweeter_mode]
            self.tip_tilt_command[:] = signs[self._tt_mode]
        self._shown = b

    def responses(self) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2, N, N) slopes per unit command of each mode, and (S, 2, N, N) of the spare rows (noise).

        The spare rows are decoded as a mode of unit amplitude would be: divided by a mirror's
        amplitude they are that mirror's response error (:func:`fit_interaction` does).
        """
        if not self.done:
            raise CalibrationError(f"the poke session is not finished ({self.frame} of {self.total_frames} frames)")
        if self.kept_frames == 0:
            raise CalibrationError("no frames were kept")
        n = self.plan.n
        per_block = self.kept_frames / self.blocks  # frames averaged per block
        unit = -1.0 / (self.blocks * per_block)  # mean over blocks of the signed block means, sign of the model
        r = (self.sums * (unit / self._amp)[:, None]).reshape(self.n_modes, 2, n, n)
        z = (self.spare_sums * unit).reshape(-1, 2, n, n)  # per unit amplitude: divide by a mirror's amplitude
        return r, z


# --------------------------------------------------------------------------- the model
@dataclass(frozen=True, eq=False)
class InteractionModel:
    """A measured interaction model: what the WFS sees (nm/subap) per unit mirror command.

    Attributes
    ----------
    n, n_act, delay_frames : int
    woofer_sx, woofer_sy : (n_act, N, N)
        Slopes per nm of each woofer actuator.
    tweeter_kernel : (2, K, K)
        Slopes around a pixel poked with 1 nm (:func:`fried_kernel` layout).
    tip_tilt_slopes : (2, 2, N, N) or None
        ``[i, a]``: slope ``a`` per nm/subap of tip/tilt command ``i``; None: no tip/tilt mirror.
    aperture : (N, N) bool
        Where the WFS measures (slopes are zero outside).
    fingerprint : str
        :func:`config_fingerprint` of the system it was measured on.
    identity : dict
        What the fingerprint hashes (so a mismatch can be named).
    noise : dict
        Estimated RMS error per mirror (nm/subap per unit command, and relative to the response's RMS).
    plan : dict
        The :class:`PokePlan` it was measured with.
    version : int
    created_unix : float
    source : str
    """

    n: int
    n_act: int
    delay_frames: int
    woofer_sx: np.ndarray
    woofer_sy: np.ndarray
    tweeter_kernel: np.ndarray
    tip_tilt_slopes: np.ndarray | None
    aperture: np.ndarray
    fingerprint: str = ""
    identity: dict = field(default_factory=dict)
    noise: dict = field(default_factory=dict)
    plan: dict = field(default_factory=dict)
    version: int = CALIBRATION_VERSION
    created_unix: float = field(default_factory=time.time)
    source: str = ""

    def validate(self) -> "InteractionModel":
        """Shapes and finiteness; raises :class:`CalibrationError` naming the bad field."""
        n, a = int(self.n), int(self.n_act)
        if self.version != CALIBRATION_VERSION:
            raise CalibrationError(f"interaction model version {self.version}, this software reads {CALIBRATION_VERSION}")
        shapes = {"woofer_sx": (a, n, n), "woofer_sy": (a, n, n), "aperture": (n, n)}
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise CalibrationError(f"{name} has shape {np.shape(getattr(self, name))}, expected {shape}")
        k = np.shape(self.tweeter_kernel)
        if len(k) != 3 or k[0] != 2 or k[1] != k[2] or k[1] % 2 != 1 or k[1] > n:
            raise CalibrationError(f"tweeter_kernel has shape {k}, expected (2, K, K) with K odd and <= {n}")
        if self.tip_tilt_slopes is not None and np.shape(self.tip_tilt_slopes) != (2, 2, n, n):
            raise CalibrationError(f"tip_tilt_slopes has shape {np.shape(self.tip_tilt_slopes)}, expected (2, 2, {n}, {n})")
        for name in ("woofer_sx", "woofer_sy", "tweeter_kernel", "tip_tilt_slopes"):
            v = getattr(self, name)
            if v is not None and not np.all(np.isfinite(v)):
                raise CalibrationError(f"{name} has non-finite values")
        return self

    def check_system(self, n: int, n_act: int, delay_frames: int, fingerprint: str | None = None,
                     identity: dict | None = None, what: str = "this interaction model") -> None:
        """Refuse a model made for another system, saying what differs."""
        diffs = []
        if int(self.n) != int(n):
            diffs.append(f"grid N = {self.n}, the loop's is {n}")
        if int(self.n_act) != int(n_act):
            diffs.append(f"{self.n_act} woofer actuators, the loop has {n_act}")
        if int(self.delay_frames) != int(delay_frames):
            diffs.append(f"delay {self.delay_frames} frames, the loop's is {delay_frames}")
        if not diffs and fingerprint is not None and self.fingerprint != fingerprint:
            named = []
            if identity:
                for key in sorted(set(identity) | set(self.identity)):
                    if identity.get(key) != self.identity.get(key):
                        named.append(f"{key}: file {self.identity.get(key)!r}, config {identity.get(key)!r}")
            diffs.append("configuration fingerprint " + self.fingerprint + " != " + fingerprint
                         + (" (" + "; ".join(named) + ")" if named else ""))
        if diffs:
            raise CalibrationError(f"{what} was made for another system: " + "; ".join(diffs)
                                   + " — run `pfc calibrate` on this one")

    def mirror_slope_model(self):
        """The :class:`pfc_core.lmmse.MirrorSlopeModel` of these measured responses."""
        from pfc_core.lmmse import MirrorSlopeModel  # noqa: PLC0415 - lmmse imports nothing of this module

        return MirrorSlopeModel(self.woofer_sx, self.woofer_sy, self.aperture, tweeter_kernel=self.tweeter_kernel,
                                tip_tilt_slopes=self.tip_tilt_slopes)

    def to_dict(self) -> dict:
        """Plain arrays and JSON-able metadata (the services write it; :meth:`from_dict` reads it)."""
        d = {
            "version": int(self.version), "n": int(self.n), "n_act": int(self.n_act),
            "delay_frames": int(self.delay_frames),
            "woofer_sx": np.asarray(self.woofer_sx, float), "woofer_sy": np.asarray(self.woofer_sy, float),
            "tweeter_kernel": np.asarray(self.tweeter_kernel, float),
            "aperture": np.asarray(self.aperture, bool),
            "fingerprint": self.fingerprint, "identity": json.dumps(self.identity, sort_keys=True),
            "noise": json.dumps(self.noise, sort_keys=True), "plan": json.dumps(self.plan, sort_keys=True),
            "created_unix": float(self.created_unix), "source": self.source,
        }
        if self.tip_tilt_slopes is not None:
            d["tip_tilt_slopes"] = np.asarray(self.tip_tilt_slopes, float)
        return d

    @classmethod
    def from_dict(cls, d) -> "InteractionModel":
        try:
            tt = d["tip_tilt_slopes"] if "tip_tilt_slopes" in d else None
            m = cls(
                n=int(d["n"]), n_act=int(d["n_act"]), delay_frames=int(d["delay_frames"]),
                woofer_sx=np.asarray(d["woofer_sx"], float), woofer_sy=np.asarray(d["woofer_sy"], float),
                tweeter_kernel=np.asarray(d["tweeter_kernel"], float),
                tip_tilt_slopes=None if tt is None else np.asarray(tt, float),
                aperture=np.asarray(d["aperture"], bool), fingerprint=str(d["fingerprint"]),
                identity=json.loads(str(d["identity"])), noise=json.loads(str(d["noise"])),
                plan=json.loads(str(d["plan"])), version=int(d["version"]),
                created_unix=float(d["created_unix"]), source=str(d["source"]),
            )
        except KeyError as exc:
            raise CalibrationError(f"not an interaction model: no field {exc.args[0]!r}") from None
        return m.validate()


def _kernel_samples(plan: PokePlan, offset, response: np.ndarray, aperture: np.ndarray) -> list[np.ndarray]:
    """The (2, K, K) windows around the comb's pixels whose window lies inside the aperture."""
    n, r = plan.n, plan.tweeter_radius
    d = np.arange(-r, r + 1)
    out = []
    for py, px in plan.comb_pixels(offset):
        rows = (py + d) % n
        cols = (px + d) % n
        if aperture[np.ix_(rows, cols)].all():
            out.append(response[:, rows][:, :, cols])
    return out


def fit_interaction(plan: PokePlan, responses: np.ndarray, aperture: np.ndarray, *, tip_tilt: bool = True,
                    spare_responses: np.ndarray | None = None, fingerprint: str = "", identity: dict | None = None,
                    source: str = "", woofer_support_sigma: float = 3.0) -> InteractionModel:
    """The interaction model of a finished poke session's responses (:meth:`PokeSession.responses`).

    Parameters
    ----------
    plan : PokePlan
    responses : (n_modes, 2, N, N)
        Slopes per unit command of each mode, in :meth:`PokePlan.modes` order.
    aperture : (N, N) bool
    tip_tilt : bool
        The plan poked a tip/tilt mirror.
    spare_responses : (S, 2, N, N), optional
        The decoding of the code's spare rows per unit amplitude (:meth:`PokeSession.responses`):
        disturbance alone, their RMS over an amplitude is the error estimate of a response.
    woofer_support_sigma : float
        With the spares: woofer slopes weaker than this many times one value's estimated error,
        and not next to a stronger one, are set to zero (an actuator's reach is local; what is
        measured beyond it is turbulence). 0 keeps every value as measured. The woofer's
        ``noise`` entry is the error *before* this step (an upper bound after it).
    """
    modes = plan.modes(tip_tilt)
    n = plan.n
    ap = np.asarray(aperture, bool)
    r = np.asarray(responses, float)
    if r.shape != (len(modes), 2, n, n) or ap.shape != (n, n):
        raise CalibrationError(f"responses {r.shape} / aperture {ap.shape} do not fit the plan "
                               f"({len(modes)} modes, N = {n})")
    r = r * ap  # the WFS measures nothing outside the aperture: what is there is not the mirrors'
    idx = {"woofer": [], "tweeter": [], "tip_tilt": []}
    for i, (mirror, _) in enumerate(modes):
        idx[mirror].append(i)
    if idx["woofer"]:
        wx, wy = r[idx["woofer"], 0], r[idx["woofer"], 1]
    else:
        wx = wy = np.zeros((plan.n_act, n, n))
    samples = []
    for i in idx["tweeter"]:
        samples += _kernel_samples(plan, modes[i][1], r[i], ap)
    if idx["tweeter"] and not samples:
        raise CalibrationError("no poked tweeter pixel has its whole window in the aperture: "
                               "use a smaller tweeter_radius")
    k = 2 * plan.tweeter_radius + 1
    kernel = np.mean(samples, axis=0) if samples else np.zeros((2, k, k))
    area = max(int(ap.sum()), 1)
    tt = None
    if idx["tip_tilt"]:
        # the tip/tilt mirror is a plane: its slopes are a constant per axis (a 2 x 2 matrix, cross-talk
        # and gain), averaged over the aperture rather than kept per subaperture (N^2 times less noise)
        plane = r[idx["tip_tilt"]].sum(axis=(2, 3)) / area  # (2 commands, 2 axes)
        tt = plane[:, :, None, None] * ap
    noise: dict = {}
    base = None
    if spare_responses is not None and len(spare_responses):
        # the spare rows hold the disturbance alone, per unit amplitude: per mirror, divide by its amplitude
        base = float(np.sqrt(np.sum((np.asarray(spare_responses, float) * ap) ** 2) / (len(spare_responses) * 2 * area)))
    if base is not None and idx["woofer"] and woofer_support_sigma > 0:
        # an actuator moves the mirror near itself only: where its measured slopes are below
        # woofer_support_sigma times the error of one value (and not next to such a place), what
        # was measured is the disturbance, and zero is the better estimate
        thresh = woofer_support_sigma * base / plan.woofer_amplitude_nm
        strong = (wx ** 2 + wy ** 2) > 2.0 * thresh ** 2
        near = strong.copy()
        near[:, 1:] |= strong[:, :-1]
        near[:, :-1] |= strong[:, 1:]
        near[:, :, 1:] |= near[:, :, :-1].copy()
        near[:, :, :-1] |= near[:, :, 1:].copy()
        wx, wy = wx * near, wy * near
    if base is not None:
        for mirror, ids in idx.items():
            if not ids:
                continue
            err = base / plan.amplitude(mirror)
            if mirror == "tip_tilt":  # the plane averages the aperture
                err /= np.sqrt(area)
            sig = float(np.sqrt(np.sum(r[ids] ** 2) / (len(ids) * 2 * area)))
            if mirror == "tweeter":  # the kernel is the mean of every poked pixel's window
                err_k = err / np.sqrt(max(len(samples), 1))
                noise["tweeter_kernel_rms"] = err_k
                noise["tweeter_kernel_relative"] = err_k / max(float(np.sqrt(np.mean(kernel ** 2))), 1e-300)
            noise[f"{mirror}_rms"] = err
            noise[f"{mirror}_relative"] = err / sig if sig > 0 else float("inf")
    return InteractionModel(
        n=n, n_act=plan.n_act, delay_frames=plan.delay_frames, woofer_sx=wx, woofer_sy=wy, tweeter_kernel=kernel,
        tip_tilt_slopes=tt, aperture=ap, fingerprint=fingerprint, identity=dict(identity or {}), noise=noise,
        plan=plan.to_dict(), source=source,
    ).validate()
