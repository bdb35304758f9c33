"""Pure numerics of Predictive Fourier Control: arrays in, arrays out, no I/O.

The main entry points, re-exported here:

* :class:`FourierGrid` — the Fourier conventions (half plane, mode numbers, frozen-flow sign).
* :class:`FourierReconstructor`, :func:`pupil_mask` — the FTR and pupils.
* :class:`LeakyIntegrator`, :class:`PredictiveController` — the controllers (one interface).
* :class:`WindLayer`, :func:`frozen_flow_model`, :func:`design_pfc`, :class:`CoefficientSet` —
  the per-mode Kalman model, its design and the validated coefficient value.
* :class:`FastLoop` — one fast-loop step: slopes → FTR → controller → DM chain → commands.
* :func:`identify_wind`, :func:`coefficients_from_identification` — Fourier Wind Identification.
"""

from importlib import import_module

# Where each re-exported name lives. Imported on first use, so that importing one
# submodule (e.g. pfc_core.windid in a worker process) does not pull in the fast
# loop's compiled kernels.
_EXPORTS = {
    "FourierGrid": "pfc_core.fourier",
    "FourierReconstructor": "pfc_core.ftr",
    "pupil_mask": "pfc_core.aperture",
    "LeakyIntegrator": "pfc_core.controllers",
    "PredictiveController": "pfc_core.controllers",
    "WindLayer": "pfc_core.coefficients",
    "frozen_flow_model": "pfc_core.kalman",
    "design_pfc": "pfc_core.kalman",
    "CoefficientSet": "pfc_core.coefficients",
    "CoefficientError": "pfc_core.coefficients",
    "FastLoop": "pfc_core.loop",
    "identify_wind": "pfc_core.windid",
    "coefficients_from_identification": "pfc_core.wind_model",
}

__all__ = [
    "FourierGrid",
    "FourierReconstructor",
    "pupil_mask",
    "LeakyIntegrator",
    "PredictiveController",
    "WindLayer",
    "frozen_flow_model",
    "design_pfc",
    "CoefficientSet",
    "CoefficientError",
    "FastLoop",
    "identify_wind",
    "coefficients_from_identification",
]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'pfc_core' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
