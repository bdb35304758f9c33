"""The controller kinds, named once for the numerics, the configuration, the wire and the CLI.

* ``integrator``: the per-DM leaky integrators alone;
* ``dc-lqg``: the Kalman predictor with its static layer only (no frozen flow);
* ``pfc``: Predictive Fourier Control, a static layer plus frozen-flow layers per mode;
* ``lmmse``: the learned, flow-following slope predictor (:mod:`pfc_core.lmmse`).
"""

from __future__ import annotations

__all__ = ["CONTROLLER_KINDS", "COEFFICIENT_KINDS", "DESIGNED_KINDS", "SELECTABLE_KINDS", "SWAPPABLE_KINDS"]

#: every kind the fast loop can run
CONTROLLER_KINDS = ("integrator", "dc-lqg", "pfc", "lmmse")
#: kinds that run from a coefficient set (sent on the wire, stored in files)
COEFFICIENT_KINDS = ("pfc", "dc-lqg", "lmmse")
#: kinds the system designs by itself from the configuration (a default set, no telemetry needed)
DESIGNED_KINDS = ("pfc", "dc-lqg")
#: kinds an operator can select (or start with) without supplying a set: the learned one needs training
SELECTABLE_KINDS = ("integrator", "dc-lqg", "pfc")
#: kinds an operator can swap to in a running loop: the learned one once the loop holds a trained set
SWAPPABLE_KINDS = CONTROLLER_KINDS
