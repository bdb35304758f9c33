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

from pfc_core.aperture import pupil_mask
from pfc_core.coefficients import CoefficientError, CoefficientSet, WindLayer
from pfc_core.controllers import LeakyIntegrator, PredictiveController
from pfc_core.fourier import FourierGrid
from pfc_core.ftr import FourierReconstructor
from pfc_core.kalman import design_pfc, frozen_flow_model
from pfc_core.loop import FastLoop
from pfc_core.windid import coefficients_from_identification, identify_wind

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
