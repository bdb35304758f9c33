"""``pfc calibrate --offline``: the poke plan run against the bench twin, through the same FastLoop code.

Lockstep, one process: the loop (built by :func:`services.assembly.build_fast_loop`) runs closed
for ``warm_frames``, then hands the mirrors to a :class:`pfc_core.calibration.PokeSession`
(:meth:`pfc_core.loop.FastLoop.start_calibration`) exactly as the fast-loop service does on a
``control/calibrate`` request; the bench applies whatever the loop outputs. When the session is
done the loop is back in its previous state, and the responses are fitted into an
:class:`pfc_core.calibration.InteractionModel` for this configuration.
"""

from __future__ import annotations

import time
from typing import Callable

from pfc_core.calibration import InteractionModel, PokeSession, config_fingerprint, fit_interaction
from services.config import PfcConfig

__all__ = ["calibrate_offline"]


def calibrate_offline(cfg: PfcConfig, *, warm_frames: int = 50, controller: str | None = None,
                      progress: Callable[[int, int], None] | None = None, bench=None, loop=None,
                      source: str = "pfc calibrate --offline") -> tuple[InteractionModel, dict]:
    """Measure the interaction model of ``cfg``'s bench twin.

    Parameters
    ----------
    cfg : PfcConfig
        The system; ``calibration`` is the poke plan.
    warm_frames : int
        Closed-loop frames before the pokes (the calibration takes over a running loop).
    controller : str, optional
        The loop's controller kind (default ``controller.initial``).
    progress : callable, optional
        ``progress(frames_done, frames_total)`` every 100 frames of the session.
    bench, loop : optional
        Ready-built ones (tests); default: built from ``cfg``.

    Returns
    -------
    model : InteractionModel
    info : dict
        ``frames`` (of the session), ``seconds``, ``loop_closed_after`` (the loop state restored).
    """
    from services.assembly import build_bench, build_fast_loop, calibration_identity, poke_plan

    bench = build_bench(cfg, camera=False) if bench is None else bench
    loop = build_fast_loop(cfg, controller) if loop is None else loop
    plan = poke_plan(cfg)
    session = PokeSession(plan, tip_tilt=loop.tip_tilt_mirror)

    def frame() -> None:
        sx, sy = bench.measure()
        out = loop.step(sx, sy)
        bench.apply(out.woofer_command, out.tweeter_command, out.tip_tilt_command)
        bench.advance()

    for _ in range(int(warm_frames)):
        frame()
    t0 = time.perf_counter()
    loop.start_calibration(session)
    while not session.done:
        frame()
        if progress is not None and session.frame % 100 == 0:
            progress(session.frame, session.total_frames)
    frame()  # the first frame after the session: the loop takes its mirrors back
    seconds = time.perf_counter() - t0
    responses, null = session.responses()
    identity = calibration_identity(cfg, tip_tilt_mirror=loop.tip_tilt_mirror)
    model = fit_interaction(plan, responses, bench.aperture, tip_tilt=loop.tip_tilt_mirror, spare_responses=null,
                            fingerprint=config_fingerprint(identity), identity=identity, source=source)
    return model, {"frames": session.total_frames, "seconds": seconds, "loop_closed_after": loop.loop_closed,
                   "modes": session.n_modes}
