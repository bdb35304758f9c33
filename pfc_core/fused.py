"""The contract of the fused fast-loop frame: what each stage exports to :class:`pfc_core.loop.FastLoop`.

The fused frame (closed loop, a predictive controller with an integer delay,
compiled kernels) runs the reconstructor's forward FFT, the controller's
recursion, the POL and the tip/tilt integrator in one kernel call, then the DM
chain in another. The loop must not reach into its parts to do that: each part
exports a *plan*, a frozen record of the buffers and entry points the fused
frame may use, and keeps every other detail private. Buffers in a plan are the
part's own (no copies): the kernels update them in place, exactly as the part's
own ``step`` would (tests/test_kernels.py compares the two paths value for
value).

A part returns ``None`` instead of a plan when it cannot take part (numpy
path, fractional delay, a layer count beyond the compiled range).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["FusedReconstruction", "FusedPredictor", "FusedChain"]


@dataclass(frozen=True, eq=False)
class FusedReconstruction:
    """What a :class:`pfc_core.ftr.FourierReconstructor` exports to the fused frame.

    Attributes
    ----------
    forward : callable ``(sx, sy) -> (spectrum, pending)``
        Loads C-contiguous float64 (N, N) slopes as ``sx + i sy`` and returns
        its complex forward FFT (an internal (N, N) buffer) and ``pending``:
        True when the mean slopes and the finiteness check are left to the
        fused kernel (it derives them from the (0, 0) bin), False when they
        were done already.
    check : callable ``(sx, sy) -> None``
        After the kernel reported non-finite slopes: raises, naming the bad map.
    filters : (2, N, N//2+1) complex
        The reconstruction filters applied to the ``sx + i sy`` spectrum.
    count : float
        Number of illuminated subapertures (the mean slopes' normaliser).
    mean_slopes : (2,) float64
        Where the kernel writes the removed mean slopes ``(tx, ty)`` nm/subap
        (the reconstructor's ``last_tip_tilt`` when it manages tip/tilt).
    """

    forward: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, bool]]
    check: Callable[[np.ndarray, np.ndarray], None]
    filters: np.ndarray
    count: float
    mean_slopes: np.ndarray


@dataclass(frozen=True, eq=False)
class FusedPredictor:
    """What a :class:`pfc_core.controllers.PredictiveController` exports to the fused frame.

    The controller's state (layer estimates, innovation history) lives in the
    buffers below; ``head`` and ``advance`` are the only access to the position
    of the newest innovation in its ring.

    Attributes
    ----------
    kernel : callable
        The fused loop kernel specialised for this number of layers.
    filters : (m, N, N//2+1) complex
        ``c_i``, the innovation filters of the delay compensation (m = D - 1).
    history : (max(m, 1), N, N//2+1) complex
        Innovation ring buffer, updated in place.
    alphas : (L, N, N//2+1) complex
    static_alpha : (N, N//2+1) float64
        Layer 0's alpha as real numbers (used when ``static_alpha_is_real``).
    static_alpha_is_real : bool
    gains : (L, N, N//2+1) complex
        ``beta_j K_j`` per layer.
    layers : (L, N, N//2+1) complex
        Layer estimates, updated in place.
    layer_count_token : tuple
        ``(0,) * L``: makes L a compile-time constant of the kernel.
    head : callable ``() -> int``
        Slot of the newest innovation before the frame.
    advance : callable ``() -> None``
        Move the ring by one frame (after the kernel wrote the new innovation).
    """

    kernel: Callable
    filters: np.ndarray
    history: np.ndarray
    alphas: np.ndarray
    static_alpha: np.ndarray
    static_alpha_is_real: bool
    gains: np.ndarray
    layers: np.ndarray
    layer_count_token: tuple
    head: Callable[[], int]
    advance: Callable[[], None]


@dataclass(frozen=True, eq=False)
class FusedChain:
    """What a :class:`pfc_core.dm_chain.DmChain` exports to the fused frame.

    Attributes
    ----------
    step : callable ``(position, position_flat, use_tilt, act_out) -> (woofer, tweeter)``
        The chain's step on the loop's (N, N) position buffer and a flat view of
        it; ``act_out`` (n_act + 2,) receives the woofer and tilt commands.
    tilt_command : (2,) float64
        Where the fused kernel writes the tilt command the chain reads when
        ``use_tilt`` (the tilt goes to the woofer).
    """

    step: Callable[[np.ndarray, np.ndarray, bool, np.ndarray], tuple[np.ndarray, np.ndarray]]
    tilt_command: np.ndarray
