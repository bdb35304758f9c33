"""Objects several test files build the same way: mirror models, coefficient sets, phase screens.

Import from test files as ``from helpers import ...`` (``tests/`` is on the path, as for
``conftest``). Each helper is a plain function: the fixtures that cache them stay in their files.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pfc_core.coefficients import CoefficientSet, WindLayer
from pfc_core.dm import WooferModel
from pfc_core.fourier import FourierGrid
from pfc_core.kalman import design_pfc, frozen_flow_model


def woofer(n: int) -> WooferModel:
    """The default woofer (its actuator grid and influence) for an ``n`` x ``n`` loop."""
    return WooferModel(n)


def pfc_set(n: int, delay: int = 2, layers: Sequence[WindLayer] = (WindLayer((0.25, 0.0), 1.0),), *,
            mode_variance=100.0, noise_variance=1.0, static_fraction: float | None = None, version: int = 0,
            source: str = "test") -> CoefficientSet:
    """A designed (validated, stable) PFC set for frozen-flow ``layers`` on an ``n`` grid.

    ``mode_variance`` and ``noise_variance``: per-mode priors, scalars or ``(n, n//2+1)`` maps.
    """
    half = FourierGrid(n).half_shape
    v = np.broadcast_to(np.asarray(mode_variance, dtype=float), half).copy()
    extra = {} if static_fraction is None else {"static_fraction": static_fraction}
    model = frozen_flow_model(n, v, noise_variance, list(layers), **extra)
    return design_pfc(model, delay, version=version, source=source)


def dc_lqg_by_hand(n: int = 8, gain: float = 0.3, version: int = 1) -> CoefficientSet:
    """A one-layer set written out by hand (alpha 0.99, one gain on every controlled mode), no design."""
    g = FourierGrid(n)
    ctrl = ~g.piston_mask
    return CoefficientSet(
        version=version,
        kind="dc-lqg",
        n=n,
        delay_frames=2,
        alphas=np.full((1,) + g.half_shape, 0.99 + 0j),
        gains=np.where(ctrl, gain, 0)[None].astype(complex),
        controlled=ctrl,
        measurement_gain=np.ones(g.half_shape),
        source="test",
    )


def von_karman_screen(m: int, rng: np.random.Generator, outer_scale_px: float | None = None,
                      unit_rms: bool = False) -> np.ndarray:
    """A periodic phase screen on an ``m`` x ``m`` grid with a -11/3 power law, no piston.

    ``outer_scale_px``: von Karman outer scale in pixels (None: pure Kolmogorov). ``unit_rms``:
    scaled to unit *expected* rms (so that screens mixed by power shares add up exactly);
    otherwise arbitrary units.
    """
    f = np.fft.fftfreq(m)
    f2 = f[None, :] ** 2 + f[:, None] ** 2
    if outer_scale_px is None:
        f2[0, 0] = 1.0
    else:
        f2 = f2 + 1.0 / outer_scale_px**2
    amp = f2 ** (-11.0 / 12.0)
    amp[0, 0] = 0.0
    phi = np.fft.ifft2(amp * (rng.standard_normal((m, m)) + 1j * rng.standard_normal((m, m)))).real
    return phi / (np.sqrt(np.sum(amp**2)) / m**2) if unit_rms else phi
