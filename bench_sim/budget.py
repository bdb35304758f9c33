"""The paper's error budget (tables 1 and 2) estimated from the simulation.

Terms and how each is estimated
-------------------------------
* **Wavefront sensing** — WFS-measured RMS with no atmosphere, loop open
  (the paper measured it the same way: 10.0 nm).
* **Mirror fitting** — RMS over the fine pupil of the part of the open-loop
  phase the mirrors cannot represent: the phase minus its least-squares fit by
  the tweeter's pixels, the woofer's influence functions and the tip/tilt
  mirror's planes (when the bench has one) together.
* **Spatial aliasing** — the same high-pass part (phase minus tweeter fit)
  seen by the WFS (noise-free slopes) and reconstructed by the loop's FTR: the
  phase the loop wrongly puts on the mirrors.
* **Time delay** — ``sqrt(resid_wfs(v)^2 - resid_wfs(still)^2)`` with the same
  controller (built for the run's true wind): what the motion costs beyond
  what the controller leaves on a still plate (noise propagation).
* **Static uncorrectable (NCP)** and **calibration** — aberrations the camera
  sees and the WFS does not. The bench models both as one static
  non-common-path map (``bench.camera.non_common_path_rms_nm``; the paper's
  49.5 nm and 44.0 nm in quadrature = 66.2 nm), so they form one row.

Totals as in the paper: the WFS column is ``sqrt(sensing^2 + delay^2)``; the
far-field column adds fitting, aliasing, static and calibration in quadrature,
and the predicted Strehl is the extended Maréchal approximation at the camera
wavelength.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "PAPER_TABLE2",
    "BudgetTerm",
    "ErrorBudget",
    "time_delay_term",
    "mirror_fit",
    "fitting_and_aliasing",
    "error_budget",
]

#: The paper's table 2 (nm; Strehl dimensionless): (integrator, PFC).
PAPER_TABLE2 = {
    "wavefront_sensing": (10.0, 10.0),
    "mirror_fitting": (8.8, 8.8),
    "spatial_aliasing": (3.5, 3.5),
    "time_delay": (40.5, 8.1),
    "static_uncorrectable": (49.5, 49.5),
    "calibration": (44.0, 44.0),
    "rms_wfs": (41.7, 12.9),
    "rms_far_field": (78.8, 68.1),
    "predicted_strehl": (0.471, 0.522),
    "measured_rms_wfs": (35.0, 11.2),
    "measured_rms_far_field": (77.1, 68.5),
    "measured_strehl": (0.479, 0.520),
}


@dataclass(frozen=True)
class BudgetTerm:
    """One row of the budget: value (nm), the paper's value, whether the WFS sees it, and how it was estimated."""

    name: str
    value_nm: float
    paper_nm: float | None
    seen_by_wfs: bool
    method: str


@dataclass(frozen=True)
class ErrorBudget:
    """A controller's error budget and its totals."""

    controller: str
    terms: tuple[BudgetTerm, ...]
    rms_wfs_nm: float
    rms_far_field_nm: float
    predicted_strehl: float
    wavelength_nm: float

    def to_dict(self) -> dict:
        d = asdict(self)
        d["terms"] = [asdict(t) for t in self.terms]
        return d


def time_delay_term(resid_moving_nm: float, resid_still_nm: float) -> float | None:
    """``sqrt(moving^2 - still^2)`` (nm): the residual the wind's motion adds.

    ``None`` when the still-plate residual exceeds the moving one: the
    controller is then limited by something other than the delay and the
    term is not defined (reported as such, never as 0).
    """
    if resid_still_nm > resid_moving_nm:
        return None
    return math.sqrt(resid_moving_nm**2 - resid_still_nm**2)


def mirror_fit(fine_phases: np.ndarray, n: int, oversampling: int, extra_influence: np.ndarray | None = None,
               ridge: float = 1e-9) -> np.ndarray:
    """Least-squares fit of fine-grid phases by the tweeter pixels plus the other mirrors' influence functions.

    The tweeter surface is ``U C U^T`` (``U`` the box upsampler of
    :mod:`bench_sim.mirrors`), so its Gram matrix is ``kron(U^T U, U^T U)``;
    with the woofer's few influence functions appended the normal equations
    are one small dense solve (a direct least squares on the fine grid would
    be ~100x slower). The fit is over the whole fine grid, where the mirrors
    are defined.

    Parameters
    ----------
    fine_phases : (F, M, M) nm
    n, oversampling : int
    extra_influence : (A, M, M), optional
        Influence functions of the other mirrors on the fine grid (woofer
        actuators, tip/tilt planes), nm per unit command.
    ridge : float
        Relative Tikhonov term: the woofer lies almost inside the tweeter's span.

    Returns
    -------
    (F, M, M) the mirrors' best surfaces (nm).
    """
    from bench_sim.mirrors import box_upsampler

    u = box_upsampler(n, oversampling)                  # (M, N)
    utu = u.T @ u
    g_tt = np.kron(utu, utu)                             # (N^2, N^2), row-major C.ravel()
    rhs_t = np.einsum("ai,fab,bj->fij", u, fine_phases, u).reshape(len(fine_phases), -1)
    if extra_influence is None or len(extra_influence) == 0:
        gram, rhs = g_tt, rhs_t
    else:
        w = np.asarray(extra_influence, float)
        a_ = w.shape[0]
        g_tw = np.einsum("ai,kab,bj->ijk", u, w, u).reshape(n * n, a_)
        g_ww = np.einsum("kab,lab->kl", w, w)
        gram = np.block([[g_tt, g_tw], [g_tw.T, g_ww]])
        rhs = np.hstack([rhs_t, np.einsum("kab,fab->fk", w, fine_phases)])
    gram = gram + ridge * np.trace(gram) / gram.shape[0] * np.eye(gram.shape[0])
    coef = np.linalg.solve(gram, rhs.T).T                # (F, N^2 [+ A])
    c_t = coef[:, : n * n].reshape(-1, n, n)
    fit = u @ c_t @ u.T
    if gram.shape[0] > n * n:
        fit = fit + np.einsum("fk,kab->fab", coef[:, n * n:], extra_influence)
    return fit


def fitting_and_aliasing(fine_phases: np.ndarray, *, n: int, oversampling: int, wfs, reconstructor,
                         extra_influence: np.ndarray | None = None, fine_pupil: np.ndarray | None = None,
                         aperture: np.ndarray | None = None) -> tuple[float, float]:
    """Fitting and aliasing RMS (nm) from open-loop fine-grid phases.

    Parameters
    ----------
    fine_phases : (F, M, M) array
        Open-loop phase (nm) on the fine pupil grid, ``M = N*os + 1``, at a few
        frames (atmosphere only).
    n, oversampling : int
        Phase grid N and fine samples per subaperture.
    wfs : bench_sim.wfs.ShackHartmann
        The bench's sensor (noise-free slopes of the high-pass part).
    reconstructor : pfc_core.ftr.FourierReconstructor
        The loop's reconstructor.
    extra_influence : (A, M, M), optional
        The other mirrors' influence functions on the fine grid (woofer
        actuators, tip/tilt planes): part of the fit.
    fine_pupil : (M, M) bool, optional
        Fine-grid points over which fitting RMS is taken (default: all).
    aperture : (N, N) bool, optional
        Phase-grid points over which the aliased reconstruction's RMS is taken.

    Returns
    -------
    (fitting_nm, aliasing_nm)
    """
    from pfc_core.aperture import masked_rms

    phases = np.asarray(fine_phases, float)
    if phases.ndim == 2:
        phases = phases[None]
    m = n * oversampling + 1
    if phases.shape[-2:] != (m, m):
        raise ValueError(f"fine phases must end with ({m}, {m}) for N={n}, oversampling={oversampling}; got {phases.shape}")
    high = phases - mirror_fit(phases, n, oversampling, extra_influence)
    pupil = np.ones((m, m), bool) if fine_pupil is None else np.asarray(fine_pupil, bool)
    fitting = float(np.sqrt(np.mean(masked_rms(high, pupil) ** 2)))
    ap = np.ones((n, n), bool) if aperture is None else np.asarray(aperture, bool)
    alias = [masked_rms(reconstructor.reconstruct(*wfs.slopes(h)), ap) for h in high]
    return fitting, float(np.sqrt(np.mean(np.square(alias))))


def error_budget(cfg, controller: str, *, sensing_nm: float, time_delay_nm: float | None, fitting_nm: float,
                 aliasing_nm: float) -> ErrorBudget:
    """Assemble a controller's budget (the paper's table 2 column pair) from the estimated terms."""
    from bench_sim.camera import marechal_strehl

    col = 1 if controller == "pfc" else 0
    ncp = float(cfg.bench.camera.non_common_path_rms_nm)
    terms = (
        BudgetTerm("wavefront_sensing", sensing_nm, PAPER_TABLE2["wavefront_sensing"][col], True,
                   "WFS-measured RMS, no atmosphere, loop open"),
        BudgetTerm("mirror_fitting", fitting_nm, PAPER_TABLE2["mirror_fitting"][col], False,
                   "fine-grid phase minus its least-squares fit by all mirrors"),
        BudgetTerm("spatial_aliasing", aliasing_nm, PAPER_TABLE2["spatial_aliasing"][col], False,
                   "FTR reconstruction of the WFS slopes of that high-pass part"),
        BudgetTerm("time_delay", float("nan") if time_delay_nm is None else time_delay_nm,
                   PAPER_TABLE2["time_delay"][col], True,
                   "sqrt(resid_wfs(v)^2 - resid_wfs(still)^2), same controller"
                   + (" -- UNDEFINED: still-plate residual > moving" if time_delay_nm is None else "")),
        BudgetTerm("static_ncp_and_calibration", ncp, math.hypot(PAPER_TABLE2["static_uncorrectable"][col],
                                                                 PAPER_TABLE2["calibration"][col]), False,
                   "bench.camera.non_common_path_rms_nm (the paper's static 49.5 nm and calibration 44.0 nm "
                   "in quadrature)"),
    )
    wfs = math.sqrt(sum(t.value_nm**2 for t in terms if t.seen_by_wfs))  # nan if the delay term is undefined
    ff = math.sqrt(sum(t.value_nm**2 for t in terms))
    lam = float(cfg.bench.camera.wavelength_nm)
    return ErrorBudget(controller, terms, wfs, ff, float(marechal_strehl(ff, lam)), lam)
