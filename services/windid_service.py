"""`pfc serve windid`: the slow loop as a process — POL telemetry in, coefficient sets out.

Threads and processes
---------------------
main thread
    Drains the ``telemetry/pol`` ``RingChannel`` (never blocks the fast loop:
    the fast loop publishes telemetry with ``DROP``; a slow wind ID loses
    samples, it does not slow anybody), keeps the last ``cfg.windid.frames``
    frames of pseudo-open-loop modes in a ring buffer, and every
    ``cfg.windid.interval_s`` (or on a ``control/identify`` request) hands a
    copy to the worker.
worker process (spawned, at the service's CPU priority)
    :func:`pfc_core.windid.identify_wind` then
    :func:`pfc_core.wind_model.coefficients_from_identification` (which validates
    the set, closed-loop stability included). In its own process the numerics
    never hold this service's GIL, so the Zenoh I/O stays responsive, and at a
    lower priority it yields the two cores to the bench and the fast loop.
control thread (``Service`` base)
    Answers ``status/windid`` and ``control/identify``; receives the fast
    loop's acknowledgements on ``control/coefficients/ack``.

Each result is published as the wind ID's own telemetry on
``telemetry/windid`` (layers, metric, timings, the version published, the
message of the identification). A designed set (validated in the worker, where
it was made; only its grid and delay are compared here) is stamped with a
version newer than any the loop has seen, and published on
``control/coefficients`` when ``auto_swap`` is on and the wind changed (or no
set of ours is in force yet): the fast loop installs it between two frames and
acknowledges it.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
from concurrent.futures.process import BrokenProcessPool
import multiprocessing as mp
import os
import threading
import warnings
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from services import scheduling, wire
from services.config import PfcConfig, load_config
from services.frame_trust import FrameGate
from services.transport import Service, declare_publisher, get_status

__all__ = ["WindIdService", "PolBuffer", "SlopeStore", "identify_job", "warm_worker", "serve", "wind_changed"]

SERVICE = "windid"
#: POL samples buffered between drains of the main thread: the publisher's blocks of 32 frames make it
#: 16 384 frames (~90 MB at N = 36 when the service falls that far behind; older samples are dropped)
RING_CAPACITY = 512
#: POL-slope blocks buffered between drains (32 frames each)
SLOPE_RING_CAPACITY = 64
#: with the judge, an identification waits until the POL slopes cover this much of the buffer ...
SLOPE_COVERAGE = 0.98
#: ... or this many identification intervals, and at least SLOPE_WAIT_MIN_S (the publisher builds the
#: loop's interaction model at the first subscriber: ~1 s, several on a loaded host)
SLOPE_WAIT_INTERVALS = 2.0
SLOPE_WAIT_MIN_S = 15.0
#: with windid.listening = "bursts": a burst starts this long more than the buffer's frames take
#: before an identification is due (a subscription reaches the publisher within tens of ms) ...
LISTEN_MARGIN_S = 0.5
#: ... and, with the judge, this much more: the POL slopes start after the publisher sees the subscriber
SLOPE_START_S = 0.5
#: gaps up to this many frames are bridged by holding the last frame; longer ones are marked missing
MAX_BRIDGED_GAP = 4
#: an identification needs at least this fraction of its Welch segments free of missing frames
MIN_USABLE_SEGMENTS = 0.5
#: a new identification replaces the set in force only if a velocity moved this much (subap/frame)
VELOCITY_CHANGE = 0.02
#: with the judge: while a judged set of ours is in force and the wind is unchanged, the candidates are
#: trained and replayed again only every this many identifications (a set made from an unchanged wind
#: is not installed, and the training and replays were most of the wind ID's CPU: docs/BENCHMARKS.md)
REJUDGE_EVERY = 12


class PolBuffer:
    """The last ``capacity`` frames of POL modes by frame number, with the frames that never arrived marked.

    Parameters
    ----------
    capacity : int
        Frames kept (``cfg.windid.frames``).
    shape : tuple
        Half-plane shape ``(N, N//2+1)``.

    Notes
    -----
    Welch PSDs assume uniform sampling. A frame lost on the way is bridged by
    repeating the previous one when the gap is short (a few frames in
    thousands bias nothing measurable). A longer gap is kept as missing
    frames (zeros, flagged in :attr:`valid`): the identification then averages
    only the Welch segments without a missing frame, so telemetry that arrives
    with holes (a publisher short of CPU at a high frame rate) still gets
    identified. A gap longer than the buffer starts it over.
    """

    def __init__(self, capacity: int, shape: tuple[int, int], gate: FrameGate | None = None):
        self.capacity = int(capacity)
        self.shape = tuple(shape)
        # frame-number and epoch rules (services/frame_trust.py): a hostile frame number
        # must neither blind the buffer nor restart it
        self.gate = gate if gate is not None else FrameGate(256, 3)
        self.data = np.zeros((self.capacity, *self.shape), dtype=np.complex64)
        self.present = np.zeros(self.capacity, dtype=bool)  # per slot: the frame really arrived
        self.count = 0  # frames in the window, missing ones included (<= capacity)
        self.head = 0  # next write index
        self.last_frame = -1
        self.bridged = 0
        self.missing_total = 0  # frames marked missing since the start
        self.restarts = 0
        self._resumed = False

    def resume(self) -> None:
        """The receiver did not listen for a while: the frames kept are dropped and the next one taken
        starts a new series, however far ahead of the last one it is (:meth:`FrameGate.resume`)."""
        self.gate.resume()
        self.count = 0
        self._resumed = True

    def push(self, frame: int, modes: np.ndarray, epoch: int = 0) -> tuple[str, str] | None:
        """Add the POL modes of ``frame`` of ``epoch``; returns None, or why the frame was refused."""
        refused = self.gate.check(frame, self.last_frame, epoch)
        if refused is not None:
            return refused
        if self.gate.restarted and self.last_frame >= 0:
            # the bench restarted: the frames before are another series
            self.count = 0
            self.restarts += 1
            self.last_frame = -1
        if self._resumed:
            self._resumed = False
            self.last_frame = -1  # a new series: no gap to bridge or count
        if self.last_frame >= 0:
            gap = frame - self.last_frame - 1
            if gap >= self.capacity:
                self.count = 0
                self.restarts += 1
            elif gap > MAX_BRIDGED_GAP:
                self._skip(gap)
                self.missing_total += gap
            elif gap > 0:
                prev = self.data[(self.head - 1) % self.capacity].copy()
                for _ in range(gap):
                    self._put(prev)
                self.bridged += gap
        self._put(modes)
        self.last_frame = frame
        return None

    def push_block(self, frames: np.ndarray, modes: np.ndarray, epoch: int = 0) -> list[tuple[str, str]]:
        """Add the POL modes ``(K, N, N//2+1)`` of increasing ``frames`` (K,); returns the refusals.

        The same as :meth:`push` frame by frame, with one array copy for the
        common case (consecutive frames after a taken first one): at 2 kHz the
        wind ID, at idle priority, fell behind its input when it paid Python
        per frame, and the holes it then left made its Welch segments unusable.
        """
        refused = []
        k = int(frames.size)
        first = self.push(int(frames[0]), modes[0], epoch)
        if first is not None:
            refused.append(first)
        if k == 1:
            return refused
        if first is None and int(frames[-1]) - int(frames[0]) == k - 1:
            # consecutive after a taken frame: each one is in the window of the one before, as the
            # gate would find for every one of them (its state after the second is the state after all)
            second = self.gate.check(int(frames[1]), int(frames[0]), epoch)
            if second is not None:  # cannot happen for frame + 1 of the same epoch; stay exact anyway
                refused.append(second)
                return refused + [r for f, m in zip(frames[2:], modes[2:]) if (r := self.push(int(f), m, epoch))]
            rest = modes[1:]
            idx = (self.head + np.arange(k - 1)) % self.capacity
            self.data[idx] = rest
            self.present[idx] = True
            self.head = (self.head + k - 1) % self.capacity
            self.count = min(self.count + k - 1, self.capacity)
            self.last_frame = int(frames[-1])
            return refused
        for f, m in zip(frames[1:], modes[1:]):
            r = self.push(int(f), m, epoch)
            if r is not None:
                refused.append(r)
        return refused

    def _put(self, modes: np.ndarray) -> None:
        self.data[self.head] = modes
        self.present[self.head] = True
        self.head = (self.head + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def _skip(self, frames: int) -> None:
        idx = (self.head + np.arange(frames)) % self.capacity
        self.data[idx] = 0
        self.present[idx] = False
        self.head = (self.head + frames) % self.capacity
        self.count = min(self.count + frames, self.capacity)

    def _order(self) -> np.ndarray:
        start = (self.head - self.count) % self.capacity
        return (start + np.arange(self.count)) % self.capacity

    def snapshot(self) -> np.ndarray:
        """The frames in time order, ``(count, N, N//2+1)`` complex64 (a copy; missing frames are 0)."""
        return self.data[self._order()]

    @property
    def valid(self) -> np.ndarray:
        """``(count,)`` bool in the order of :meth:`snapshot`: True where the frame arrived."""
        return self.present[self._order()]

    @property
    def missing(self) -> int:
        """Frames of the window that never arrived."""
        return int(self.count - self.valid.sum())

    def usable(self, segment_length: int) -> bool:
        """Enough Welch segments without a missing frame for an identification."""
        from pfc_core.psd import n_segments, usable_segments

        valid = self.valid
        if valid.all():
            return True
        total = n_segments(valid.size, segment_length)
        return total > 0 and usable_segments(valid, segment_length) >= max(3, MIN_USABLE_SEGMENTS * total)

    @property
    def full(self) -> bool:
        return self.count >= self.capacity


class SlopeStore:
    """The fast loop's POL slopes and tilt POL (``telemetry/pol_slopes``) of the last ``capacity`` frames, by frame number.

    The judge (``windid.judge``) trains and replays the slope predictor on them beside the POL
    modes of :class:`PolBuffer`; the two streams arrive separately, so each frame's slopes are
    kept in slot ``frame % capacity`` with the frame number, and looked up by it: a frame whose
    slopes did not arrive (or were overwritten) is simply not there.
    """

    def __init__(self, capacity: int, n: int):
        self.capacity = int(capacity)
        self.frames = np.full(self.capacity, -1, dtype=np.int64)
        self.slopes = np.zeros((self.capacity, 2, n, n), dtype=np.float32)
        self.tilt = np.zeros((self.capacity, 2), dtype=np.float64)
        self.received = 0

    def push(self, frames: np.ndarray, slopes: np.ndarray, tilt: np.ndarray) -> None:
        """Keep frames ``frames`` (K,) with their POL slopes (K, 2, N, N) nm/subap and tilt POL (K, 2)."""
        idx = np.asarray(frames, np.int64) % self.capacity
        self.frames[idx] = frames
        self.slopes[idx] = slopes
        self.tilt[idx] = tilt
        self.received += int(idx.size)

    def lookup(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(slopes (T, 2, N, N) float32, tilt (T, 2), present (T,) bool)`` of ``frames`` (zeros where absent)."""
        frames = np.asarray(frames, np.int64)
        idx = frames % self.capacity
        present = (self.frames[idx] == frames) & (frames >= 0)
        slopes = self.slopes[idx]
        tilt = self.tilt[idx]
        slopes[~present] = 0.0
        tilt[~present] = 0.0
        return slopes, tilt, present

    def reset(self) -> None:
        self.frames.fill(-1)


def wind_changed(old: list[tuple[float, float]], new: list[tuple[float, float]], tol: float = VELOCITY_CHANGE) -> bool:
    """True if the layer velocities (subap/frame) differ in number or by more than ``tol``."""
    if len(old) != len(new):
        return True
    used: set[int] = set()
    for v in new:
        best = None
        for i, u in enumerate(old):
            if i in used:
                continue
            d = float(np.hypot(v[0] - u[0], v[1] - u[1]))
            if best is None or d < best[0]:
                best = (d, i)
        if best is None or best[0] > tol:
            return True
        used.add(best[1])
    return False


def should_rejudge(our_version: int, version_in_force: int, identifications: int, last_judged: int,
                   every: int = REJUDGE_EVERY) -> bool:
    """Whether the next identification judges the candidates again (else only if its wind changed).

    Always, unless a set of ours is in force (``our_version``, -1 for none, is ``version_in_force``)
    and the last judged identification (``last_judged``, -1 for none) is fewer than ``every``
    identifications ago: an operator's swap, the watchdog's revert or a new kind from elsewhere
    takes ours out of force and the next identification judges.
    """
    ours_in_force = our_version >= 0 and version_in_force == our_version
    return not ours_in_force or last_judged < 0 or identifications - last_judged >= every


# --------------------------------------------------------------------------- worker (runs in the spawned process)
def _worker_init() -> None:
    # the worker inherits the service's CPU priority (SCHED_IDLE or niced, cfg.scheduling)
    global _WATCHDOG
    if _WATCHDOG is None:
        scheduling.return_freed_memory()
        # A pool worker whose service was killed (SIGKILL, a crash) would wait on
        # its call queue forever: leave when the parent is gone.
        parent = os.getppid()
        _WATCHDOG = threading.Thread(target=_exit_with_parent, args=(parent,), name="windid-watchdog", daemon=True)
        _WATCHDOG.start()


_WATCHDOG = None

#: the warm-up's synthetic frozen flow: a layer the identification finds and designs PFC for
_WARM_VELOCITY_SUBAP_PER_FRAME = (0.25, 0.1)


def warm_worker(cfg_json: str) -> dict:
    """One identification and design on synthetic frozen flow, so the worker's first real one is cheap.

    A worker's first job pays for its imports, FFT plans and the design's compiled
    kernels: ~0.8 s of CPU at N = 36 against ~0.15 s for the next ones. The wind ID
    runs in the idle class, and at 2 kHz on two cores it gets a few per cent of a
    core: paid inside the first real identification, that took ~25 s (docs/BENCHMARKS.md).
    Paid here, at the start of an idle-class wind ID (a free-running bench), it
    overlaps the fill of the POL buffer. Returns the job's
    result (:func:`identify_job`) with ``warm_cpu_s``, the CPU seconds it took.
    """
    from pfc_core.fourier import FourierGrid, frozen_flow_alpha
    from services.config import PfcConfig

    t0 = time.process_time()
    cfg = PfcConfig.model_validate_json(cfg_json)
    n = cfg.system.grid_size
    frames = min(cfg.windid.frames, 2 * cfg.windid.segment_length)
    rng = np.random.default_rng(0)
    shape = (n, n // 2 + 1)
    alpha = frozen_flow_alpha(FourierGrid(n), 0.999, velocity_subap_per_frame=_WARM_VELOCITY_SUBAP_PER_FRAME)
    start = rng.standard_normal(shape) + 1j * rng.standard_normal(shape)
    modes = start * alpha ** np.arange(frames)[:, None, None]
    modes += 0.05 * (rng.standard_normal(modes.shape) + 1j * rng.standard_normal(modes.shape))
    result = identify_job(cfg_json, modes.astype(np.complex64), frames - 1, 0)
    return {**result, "warm_cpu_s": time.process_time() - t0}


def _exit_with_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)


def downsample_metric_map(metric_map: np.ndarray, vx: np.ndarray, vy: np.ndarray,
                          max_side: int = wire.WINDID_MAP_MAX_SIDE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The metric map for ``telemetry/windid``: float32, at most ``max_side`` velocities a side.

    A finer map is reduced by the maximum over blocks of ``ceil(n / max_side)`` velocities (a
    layer's peak survives; NaN where the whole block is NaN); each axis becomes the mean of
    its blocks' velocities.
    """
    m = np.asarray(metric_map, dtype=np.float64)
    axes = [np.asarray(vy, dtype=np.float64), np.asarray(vx, dtype=np.float64)]
    for ax in (0, 1):
        n = m.shape[ax]
        b = -(-n // max_side)
        if b > 1:
            pad = (-n) % b
            widths = [(0, 0), (0, 0)]
            widths[ax] = (0, pad)
            mm = np.pad(m, widths, constant_values=np.nan)
            shape = (mm.shape[0] // b, b, mm.shape[1]) if ax == 0 else (mm.shape[0], mm.shape[1] // b, b)
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks stay NaN
                m = np.nanmax(mm.reshape(shape), axis=1 if ax == 0 else 2)
            a = np.pad(axes[ax], (0, pad), mode="edge").reshape(-1, b)
            # the padded tail repeats the last velocity; average the real ones only
            counts = np.minimum(b, n - b * np.arange(a.shape[0]))
            axes[ax] = np.array([row[:c].mean() for row, c in zip(a, counts)])
    return m.astype(np.float32), axes[1], axes[0]


def identify_job(cfg_json: str, modes: np.ndarray, last_frame: int, version: int,
                 valid: np.ndarray | None = None, pol_slopes: np.ndarray | None = None,
                 tilt_pol: np.ndarray | None = None, slopes_present: np.ndarray | None = None,
                 unchanged_wind: list[tuple[float, float]] | None = None) -> dict:
    """Identify the wind in ``modes`` and design the coefficient set (worker-process entry point).

    Parameters
    ----------
    cfg_json : str
        The configuration as JSON (``PfcConfig.model_dump_json``).
    modes : (T, N, N//2+1) complex
        POL modes, consecutive frames ending at ``last_frame``.
    version : int
        Version to stamp on the set.
    valid : (T,) bool, optional
        The frames that arrived (default: all); missing ones are left out of the spectra.
    pol_slopes, tilt_pol, slopes_present : (T, 2, N, N) float32, (T, 2), (T,) bool, optional
        The loop's POL slopes and tilt POL of the same frames (``telemetry/pol_slopes``) and where
        they arrived: with them the judge trains and replays the full predictor (measured slopes,
        tilt predicted); without, the modal one that leaves the tilt to the loop's integrator.
    unchanged_wind : list of (vx, vy), optional
        The wind of the judged set in force: if the identified wind is the same (:func:`wind_changed`)
        the judge is skipped (``judge_skipped`` True, no ``candidates``), since a set for an unchanged
        wind would not be installed (:func:`should_rejudge` decides when to pass it); if it changed
        and no ``pol_slopes`` came, the judge is deferred (``judge_deferred`` True, no ``candidates``):
        the service listens to the POL slopes for its next identification, which judges.

    Returns
    -------
    dict
        Plain values: ``layers`` (list of dicts), ``vibrations`` (lines found on Fourier
        modes: ``frequency_cycles_per_frame``, ``target``, ``rms_nm``; modelled in the set
        when ``windid.model_vibrations``), ``alias_counts``, ``metric_map`` (the map, its vx and
        vy axes: :func:`downsample_metric_map`), ``message``, ``metric``,
        ``identify_s``, ``design_s``, ``coefficients`` (the validated set or None: pickled,
        it keeps its validation mark), ``reason``.
    """
    from services.assembly import identify_and_design
    from services.config import PfcConfig

    cfg = PfcConfig.model_validate_json(cfg_json)
    result, out, timings = identify_and_design(cfg, modes, version=version, source=f"windid frames..{last_frame}",
                                               valid=valid)
    cs, reason = out.coefficients, out.reason
    layers = [
        {
            "vx": float(L.velocity_subap_per_frame[0]),
            "vy": float(L.velocity_subap_per_frame[1]),
            "metric": float(L.diagnostics.metric),
            # the fitted |alpha|, NaN when no matched mode was counted: 0 on the wire, where every number is finite
            "alpha_magnitude": (float(L.diagnostics.fitted_alpha_magnitude)
                                if np.isfinite(L.diagnostics.fitted_alpha_magnitude) else 0.0),
            "power_fraction": float(L.power_fraction),
            "n_matched": int(L.diagnostics.n_matched),
            "n_possible": int(L.diagnostics.n_possible),
        }
        for L in result.layers
    ]
    judged = {}
    wind = [(L["vx"], L["vy"]) for L in layers]
    if cfg.windid.judge and unchanged_wind is not None and result.layers and not wind_changed(unchanged_wind, wind):
        judged = {"judge_skipped": True}
    elif cfg.windid.judge and unchanged_wind is not None and pol_slopes is None and result.layers:
        judged = {"judge_deferred": True}  # a new wind: judged on the next burst's POL slopes
    elif cfg.windid.judge and cs is not None and result.layers:
        # a replay runs the loop frame by frame: it needs the frames that really came, in a row
        ok = np.ones(modes.shape[0], bool) if valid is None else np.asarray(valid, bool)
        with_slopes = slopes_present is not None and pol_slopes is not None and tilt_pol is not None
        if with_slopes:
            both = ok & np.asarray(slopes_present, bool)
            run_s = _last_unbroken_run(both)
            # the slopes are worth more than a longer run of modes alone (docs/REPRODUCE.md, experiment 8)
            with_slopes = run_s.stop - run_s.start >= 4 * cfg.windid.segment_length
        run = _last_unbroken_run(both) if with_slopes else _last_unbroken_run(ok)
        if run.stop - run.start >= 4 * cfg.windid.segment_length:
            judged = _judge(cfg, modes[run], cs, result,
                            pol_slopes=pol_slopes[run] if with_slopes else None,
                            tilt_pol=tilt_pol[run] if with_slopes else None)
    return {
        **judged,
        "layers": layers,
        "message": result.message,
        "metric": layers[0]["metric"] if layers else 0.0,
        "frames": int(modes.shape[0]),
        "frames_missing": 0 if valid is None else int(modes.shape[0] - np.count_nonzero(valid)),
        "segment_length": int(result.segment_length),
        "last_frame": int(last_frame),
        "identify_s": timings["identify"],
        "design_s": timings["design"],
        "vibrations": [v.to_dict() for v in result.vibrations],
        "alias_counts": [int(c) for c in result.alias_counts],
        "metric_map": downsample_metric_map(result.metric_map, result.vx_grid, result.vy_grid),
        "coefficients": cs,
        "reason": reason,
    }


def _last_unbroken_run(valid: np.ndarray) -> slice:
    """The longest stretch of valid frames that ends the series' last valid frame."""
    v = np.asarray(valid, dtype=bool)
    end = int(np.flatnonzero(v)[-1]) + 1 if v.any() else 0
    gaps = np.flatnonzero(~v[:end])
    return slice(int(gaps[-1]) + 1 if gaps.size else 0, end)


def _judge(cfg, modes: np.ndarray, pfc_set, result, *, pol_slopes: np.ndarray | None = None,
           tilt_pol: np.ndarray | None = None) -> dict:
    """Train the flow-following predictor on the older part of ``modes`` and judge the candidates on the rest.

    Candidates: the integrator, the PFC set just designed and the predictor (trained on the frames
    before the held-out part, its windows steered by the first identified layer). With the loop's
    POL slopes and tilt POL (``telemetry/pol_slopes``) it is the full predictor, the one
    ``pfc design lmmse`` makes from a recording: trained on the measured slopes, predicting the tilt
    itself, and every candidate is replayed with the tilt. Without them it is trained on the slopes
    the POL modes make and leaves the tilt to the loop's integrator (which the replay then leaves out
    for all). Returns ``candidates`` (kind -> predicted residual, nm), ``judged_best``,
    ``slope_source`` and ``coefficients_lmmse`` (the validated set); {} if it cannot train.
    """
    from pfc_core.replay import judge
    from services.assembly import build_controller, lmmse_coefficients, measurement_gain, build_reconstructor

    t = modes.shape[0]
    held = max(32, int(round(cfg.windid.judge_holdout * t)))
    train = modes[: t - held]
    measured = pol_slopes is not None
    try:
        lm = lmmse_coefficients(cfg, train, None if tilt_pol is None else tilt_pol[: t - held],
                                tuple(result.layers[0].velocity_subap_per_frame),
                                history_frames=min(16, max(1, train.shape[0] // 64)),
                                pol_slopes=pol_slopes[: t - held] if measured else None,
                                source=f"windid judge, {train.shape[0]} frames of "
                                       + ("measured POL slopes" if measured else "POL modes"))
    except ValueError:
        return {}
    cands = {"integrator": build_controller(cfg, "integrator"), "pfc": build_controller(cfg, pfc_set.kind, pfc_set),
             "lmmse": build_controller(cfg, "lmmse", lm)}
    tt = getattr(cfg.bench.dm, "tip_tilt", None) or cfg.controller.integrator
    j = judge(cands, modes[t - held:], measurement_gain=measurement_gain(build_reconstructor(cfg)),
              tilt_pol=None if tilt_pol is None else tilt_pol[t - held:],
              pol_slopes=pol_slopes[t - held:] if measured else None,
              skip_frames=min(64, held // 4), tip_tilt_gain=tt.gain, tip_tilt_leak=tt.leak)
    return {"candidates": j["predicted_residual_nm"], "judged_best": j["best"], "coefficients_lmmse": lm,
            "slope_source": lm.slope_source, "judged_frames": int(held), "trained_frames": int(t - held)}


# --------------------------------------------------------------------------- the service
@dataclass
class _Pending:
    future: cf.Future
    version: int
    requested_by: str
    started: float


class WindIdService(Service):
    """Wind-identification process: ``WindIdService(cfg).main()``."""

    def __init__(self, cfg: PfcConfig, *, interval_s: float | None = None):
        super().__init__(cfg, SERVICE)
        self.n = cfg.system.grid_size
        self.interval_s = float(interval_s if interval_s is not None else cfg.windid.interval_s)
        self.buffer = PolBuffer(cfg.windid.frames, (self.n, self.n // 2 + 1),
                                FrameGate(cfg.fastloop.frame_window, cfg.fastloop.resync_frames))
        # the loop's POL slopes, for the judge only: the fast loop publishes them while someone subscribes
        # (a margin over the POL buffer: the two streams arrive a block apart)
        self.slopes = SlopeStore(cfg.windid.frames + 4 * 32, self.n) if cfg.windid.judge else None
        self._slope_ring = None
        self._ring = None  # the POL subscriber, while listening (setup, then _listen / _stop_listening)
        self._slopes_wait_since: float | None = None
        self.version_seen = -1  # newest coefficient version seen anywhere (telemetry, acks, status)
        self.next_version = 0
        self.controller_in_force = ""
        self.version_in_force = -1
        self.identifications = 0
        self.published: list[dict] = []
        self.acks: list[dict] = []
        # our sets the fast loop's divergence watchdog took out, with the wind they were for
        self.reverted: list[dict] = []
        self.last_result: dict = {}
        self.last_error = ""
        self._our_wind: list[tuple[float, float]] = []
        self._our_version = -1
        self._last_judged = -1  # self.identifications when the candidates were last judged
        # an identification found a new wind in a burst without the POL slopes: the next one judges
        self._judge_deferred = False
        self._last_judge: dict = {}  # what that identification judged (status: last_judge)
        self._identify_requests = 0
        self._pending: _Pending | None = None
        self._pool: cf.ProcessPoolExecutor | None = None
        self._next_t = 0.0

    # ---------------------------------------------------------------- setup
    def setup(self) -> None:
        if self.cfg.telemetry.pol_decimation != 1:
            # Welch PSDs in cycles/frame need every frame; a decimated series would alias the wind.
            self.last_error = (
                f"telemetry.pol_decimation = {self.cfg.telemetry.pol_decimation}: wind ID needs every frame's POL"
            )
            self.log.error("%s", self.last_error)
        self._listen()
        self.pub_coefficients = declare_publisher(self.session, self.keys.coefficients, "control")
        self.pub_result = declare_publisher(self.session, self.keys.telemetry(SERVICE), "control")
        self.add_subscription(self.keys.coefficients_ack, self._on_ack)
        self.add_subscription(self.keys.telemetry("watchdog"), self._on_watchdog)
        self.add_queryable(self.keys.control("identify"), self._on_identify)
        self._start_pool()

    # ---------------------------------------------------------------- listening
    @property
    def _bursts(self) -> bool:
        return self.cfg.windid.listening == "bursts"

    def _listen(self) -> None:
        """Subscribe to the POL (and, with the judge, the POL slopes) for the next identification.

        With ``windid.listening = "bursts"`` the subscriptions last only while the
        buffer fills for an identification (~2.5 s of each 5 s at 1 kHz with 2048
        frames, ~1.5 s at 2 kHz): the wind ID, the telemetry publisher and the links
        then carry and decode the POL a fraction of the time. At 2 kHz on two cores, where the
        idle class gets a few per cent of a core, that CPU is what the
        identifications need (docs/BENCHMARKS.md).
        """
        if self._ring is not None:
            return
        if self.buffer.last_frame >= 0:
            self.buffer.resume()  # the frames kept are older than the gap to come
        self._ring = self.session.declare_subscriber(
            self.keys.telemetry("pol"), zenoh.handlers.RingChannel(RING_CAPACITY)
        )
        if self._wants_slopes():
            # ~330 kB a block at N = 36: a few seconds' worth, the main thread drains it every few ms
            self._slope_ring = self.session.declare_subscriber(
                self.keys.telemetry(wire.POL_SLOPES_STREAM), zenoh.handlers.RingChannel(SLOPE_RING_CAPACITY))

    def _wants_slopes(self) -> bool:
        """Whether the next burst subscribes to the POL slopes: with the judge, only for an
        identification that will judge (the first, every ``REJUDGE_EVERY``-th, after our set left
        force or a new wind was found without them); ``listening = "continuous"`` always.

        The POL slopes cost the telemetry publisher a mirror model per frame and the network
        ~330 kB a block; an identification that only confirms the wind in force does not use them.
        """
        if self.slopes is None:
            return False
        if not self._bursts or self._judge_deferred:
            return True
        done = self.identifications + (1 if self._pending is not None else 0)  # before this burst's one
        return should_rejudge(self._our_version, self.version_in_force, done, self._last_judged)

    def _stop_listening(self) -> None:
        """Between bursts: undeclare the POL subscriptions (the publisher stops sending them here)."""
        for name in ("_ring", "_slope_ring"):
            sub = getattr(self, name)
            if sub is not None:
                try:
                    sub.undeclare()
                except Exception as exc:  # noqa: BLE001 - a closing session: nothing left to undeclare
                    self.log.debug("undeclaring the %s subscriber: %s", name, exc)
                setattr(self, name, None)

    def _listen_lead_s(self) -> float:
        """How long before an identification is due the burst starts: the buffer's frames at the
        configured rate, plus the subscription's set-up (and, with the judge, the POL slopes' start)."""
        lead = self.buffer.capacity / self.cfg.system.frame_rate_hz + LISTEN_MARGIN_S
        return lead + (SLOPE_START_S if self._wants_slopes() else 0.0)

    def _start_pool(self) -> None:
        self._pool = cf.ProcessPoolExecutor(
            max_workers=1, mp_context=mp.get_context("spawn"), initializer=_worker_init
        )
        # In the idle class (a free-running bench) the worker may get a few per cent of a core once the
        # loop runs: warm it (imports, FFT plans, kernels) now, rather than inside the first identification.
        # Niced (lockstep) it gets its share whenever it asks, and a warm-up would only slow `pfc up`'s
        # start (0.5 s measured): the initializer alone.
        if self.cfg.scheduling.resolved(self.cfg.bench.clock) == "idle":
            self._pool.submit(warm_worker, self.cfg.model_dump_json())
        else:
            self._pool.submit(_worker_init)

    def close(self) -> None:
        self.stop.set()
        if self._pool is not None:
            workers = list((getattr(self._pool, "_processes", None) or {}).values())
            # The worker holds no session: end it first, so the pool's shutdown below never
            # waits on a long fit nor on a worker that is still starting up on a loaded host.
            for p in workers:
                if p.is_alive():
                    p.terminate()
            for p in workers:
                p.join(timeout=1.0)
                if p.is_alive():
                    p.kill()
                    p.join(timeout=1.0)
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        super().close()

    def _on_ack(self, sample) -> None:
        reply = wire.decode_reply(sample.payload)
        self.acks.append(reply.model_dump())
        del self.acks[:-20]
        if reply.version >= 0:
            self.version_seen = max(self.version_seen, reply.version)
        if not reply.applied and "not newer" in reply.reason:
            # another publisher got ahead; the next identification will be numbered past it
            self._refresh_versions()

    def _on_watchdog(self, sample) -> None:
        self.note_revert(wire.decode_telemetry(sample.payload, "watchdog"))

    def note_revert(self, msg: wire.TelemetryMsg) -> None:
        """The fast loop reverted a set after it made the residual run away: if it was ours, do not propose it again.

        The same wind would give the same set: it is held back until the wind changes
        (an operator can still install it with ``pfc swap``).
        """
        version = int(msg.fields["reverted_from_version"])
        mine = next((p for p in reversed(self.published) if p["version"] == version), None)
        if mine is None:
            return  # somebody else's set, or one from before this process
        wind = [(L["vx"], L["vy"]) for L in mine["layers"]]
        self.reverted.append({"version": version, "frame": msg.frame, "layers": mine["layers"],
                              "back_to": {"controller": msg.controller, "version": msg.version}})
        del self.reverted[:-20]
        if self._our_version == version:
            self._our_version = -1  # not in force any more
        self.log.warning("the fast loop's watchdog reverted our set %d (wind %s) at frame %d: it is not proposed "
                         "again until the wind changes", version, wind, msg.frame)

    def _on_identify(self, query) -> bytes:
        payload = query.payload
        if payload is not None and len(payload.to_bytes()):
            try:
                wire.decode_request(payload, "identify")  # an empty query, or an `identify` request: nothing else
            except wire.WireError as exc:
                self.reject("identify", exc)
                return wire.encode_reply(wire.ControlReply(request="identify", applied=False, reason=str(exc),
                                                           version=self._our_version))
        self._identify_requests += 1
        busy = self._pending is not None
        return wire.encode_reply(
            wire.ControlReply(
                request="identify", applied=True,
                reason=("identification running; another one follows" if busy else "identification scheduled")
                + f" with the last {self.buffer.count} frames",
                version=self._our_version,
            )
        )

    # ---------------------------------------------------------------- status
    def status(self) -> dict:
        s = super().status()
        s.update(
            frame=self.buffer.last_frame,
            buffer_frames=self.buffer.count,
            buffer_capacity=self.buffer.capacity,
            frames_bridged=self.buffer.bridged,
            frames_missing=self.buffer.missing,
            frames_missing_total=self.buffer.missing_total,
            buffer_restarts=self.buffer.restarts,
            listening=self._ring is not None,
            interval_s=self.interval_s,
            auto_swap=self.cfg.windid.auto_swap,
            identifications=self.identifications,
            busy=self._pending is not None,
            controller_in_force=self.controller_in_force,
            version_in_force=self.version_in_force,
            version_published=self._our_version,
            published=self.published[-10:],
            last=self.last_result,
            # the candidates of the last identification that judged them (later ones may skip the judge)
            last_judge=self._last_judge,
            last_error=self.last_error,
            acks=self.acks[-5:],
            reverted=self.reverted[-5:],
            slopes_frames=0 if self.slopes is None else int(self.slopes.received),
        )
        return s

    # ---------------------------------------------------------------- main loop
    def run(self) -> None:
        self._refresh_versions()
        self._next_t = time.monotonic() + self.interval_s
        while not self.stop.is_set():
            n = self._drain()
            self._collect()
            now = time.monotonic()
            requested = self._identify_requests > 0
            # between bursts the buffer holds the last burst's frames: an identification waits for fresh ones
            if (self._pending is None and self._ring is not None and self.buffer.count >= self._min_frames()
                    and (requested or now >= self._next_t) and self.buffer.usable(self.cfg.windid.segment_length)
                    and (requested or self._slopes_ready(now))):
                self._identify_requests = 0
                self._slopes_wait_since = None
                self._submit("request" if requested else "interval")
                self._next_t = now + self.interval_s
                if self._bursts and self._next_t - now > self._listen_lead_s():
                    self._stop_listening()
            elif self._ring is None and (requested or now >= self._next_t - self._listen_lead_s()):
                self._listen()
            if n == 0:
                self.stop.wait(0.005)

    def _slopes_ready(self, now: float) -> bool:
        """With the judge: whether the POL slopes cover most of the buffer, or we waited long enough for them.

        The slopes start a little after the POL (the publisher sees our subscription within a
        quarter of a second, then builds the loop's interaction model); a judged identification on
        the modes alone would settle for the modal predictor. So an identification waits for them
        to cover ``SLOPE_COVERAGE`` of the buffer, at most ``SLOPE_WAIT_INTERVALS`` intervals or
        ``SLOPE_WAIT_MIN_S`` (a loop that does not publish them is then judged on the modes).
        """
        if self._slope_ring is None or self.buffer.count == 0:  # not judging on them in this burst
            return True
        frames = self.buffer.last_frame - self.buffer.count + 1 + np.arange(self.buffer.count)
        idx = frames % self.slopes.capacity
        if np.count_nonzero(self.slopes.frames[idx] == frames) >= SLOPE_COVERAGE * frames.size:
            return True
        if self._slopes_wait_since is None:
            self._slopes_wait_since = now
        return now - self._slopes_wait_since >= max(SLOPE_WAIT_INTERVALS * self.interval_s, SLOPE_WAIT_MIN_S)

    def _min_frames(self) -> int:
        # a first identification as soon as the buffer is full; on request with at least 4 segments
        return self.buffer.capacity if self._identify_requests == 0 else min(
            self.buffer.capacity, 4 * self.cfg.windid.segment_length
        )

    def _drain_slopes(self) -> int:
        """Keep the POL slopes that arrived (``telemetry/pol_slopes``); a malformed block is counted and dropped."""
        if self._slope_ring is None:
            return 0
        n = 0
        shape = (2, self.n, self.n)
        while n < SLOPE_RING_CAPACITY:
            sample = self._slope_ring.try_recv()
            if sample is None:
                break
            n += 1
            try:
                msg = wire.decode_telemetry(sample.payload, wire.POL_SLOPES_STREAM)
                if "frames" not in msg.arrays or "slopes" not in msg.arrays or "tilt" not in msg.arrays:
                    raise wire.WireError("field", "pol_slopes needs arrays frames, slopes and tilt")
                # the block's frames (1-D, increasing, >= 0) and leading axes, checked where every block is
                frames, arrays = wire.telemetry_block_arrays(msg)
                sl, tilt = arrays["slopes"], arrays["tilt"]
                k = frames.size
                if sl.shape != (k, *shape) or tilt.shape != (k, 2):
                    raise wire.WireError("shape", f"pol_slopes {sl.shape} / {tilt.shape} for {frames.shape} frames, "
                                                  f"expected (K, {', '.join(map(str, shape))}) / (K, 2)")
                if sl.dtype.kind != "f" or tilt.dtype.kind != "f":
                    raise wire.WireError("dtype", "pol_slopes must be float slopes and tilt")
                if not (np.isfinite(sl).all() and np.isfinite(tilt).all()):
                    raise wire.WireError("nonfinite", "pol_slopes must be finite")
            except wire.WireError as exc:
                self.reject(wire.POL_SLOPES_STREAM, exc)
                continue
            self.slopes.push(frames, sl, tilt)
        return n

    def _drain(self) -> int:
        restarts = self.buffer.restarts
        n = self._drain_slopes()
        while self._ring is not None and n < RING_CAPACITY:
            sample = self._ring.try_recv()
            if sample is None:
                break
            n += 1
            try:
                # the fast loop sends POL in blocks of frames; any client may send single frames
                msg = wire.decode_telemetry(sample.payload, "pol")
                frames, arrays = wire.telemetry_block_arrays(msg)
                body = {n: a for n, a in arrays.items() if n not in (msg.fields.get("per_frame") or ())}
                modes = body.get("modes")
                if modes is None and len(body) == 1:
                    modes = next(iter(body.values()))
                if modes is None or modes.shape[1:] != self.buffer.shape:
                    raise wire.WireError(
                        "shape", f"pol modes {None if modes is None else modes.shape[1:]}, expected {self.buffer.shape}"
                    )
                if modes.dtype.kind != "c" or not np.isfinite(modes).all():
                    raise wire.WireError("nonfinite", "pol modes must be finite complex numbers")
            except wire.WireError as exc:
                self.reject("pol", exc)
                continue
            refusals = self.buffer.push_block(frames, modes, msg.epoch)
            for refused in refusals:
                self.reject("pol", wire.WireError(*refused))
            if len(refusals) == frames.size:
                continue  # what a refused frame says about the loop is not believed either
            self.log.frame = self.buffer.last_frame
            taken = msg
            self.controller_in_force = taken.controller
            self.version_in_force = taken.version
            if taken.version > self.version_seen:
                self.version_seen = taken.version
        if self.slopes is not None and self.buffer.restarts != restarts:
            self.slopes.reset()  # frame numbers count again: slopes kept by number would pass for the new ones
        return n

    def _refresh_versions(self) -> None:
        try:
            st = get_status(self.session, self.keys, "fastloop", timeout_s=0.5).get("fastloop", {})
        except Exception:  # noqa: BLE001 - the fast loop may not be up yet
            return
        versions = list((st.get("coefficient_versions") or {}).values()) + [st.get("version", -1)]
        best = max([int(v) for v in versions if isinstance(v, int)] + [-1])
        self.version_seen = max(self.version_seen, best)

    def _submit(self, why: str) -> None:
        if self.last_error.startswith("telemetry.pol_decimation"):
            return
        version = max(self.next_version, self.version_seen + 1)
        modes, valid = self.buffer.snapshot(), self.buffer.valid
        missing = int(valid.size - np.count_nonzero(valid))
        extra = {}
        with_slopes = self._slope_ring is not None  # this burst listened to them (see _wants_slopes)
        if with_slopes and self.slopes.received:
            # the buffer's slot i holds frame last_frame - count + 1 + i (gaps are bridged or kept as missing)
            frames = self.buffer.last_frame - self.buffer.count + 1 + np.arange(self.buffer.count)
            sl, tilt, present = self.slopes.lookup(frames)
            extra = {"pol_slopes": sl, "tilt_pol": tilt, "slopes_present": present}
        due = self._judge_deferred or should_rejudge(self._our_version, self.version_in_force,
                                                     self.identifications, self._last_judged)
        if self.cfg.windid.judge and not (due and with_slopes):
            # the worker skips the judge if the wind is the one in force, and defers it (to a burst
            # with the POL slopes) if the wind changed and it has none
            extra["unchanged_wind"] = list(self._our_wind)
        try:
            fut = self._pool.submit(identify_job, self.cfg.model_dump_json(), modes, self.buffer.last_frame, version,
                                    valid if missing else None, **extra)
        except BrokenProcessPool:
            # the worker died (killed, out of memory; or the service's stop signal reached it first)
            if self.stop.is_set():
                return
            self.last_error = "the identification worker died; a new one is started"
            self.log.error("%s", self.last_error)
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._start_pool()
            return
        self._pending = _Pending(fut, version, why, time.monotonic())
        self.log.info("identifying the wind on %d frames%s (%s), candidate version %d", modes.shape[0],
                      f", {missing} of them missing" if missing else "", why, version)

    def _collect(self) -> None:
        p = self._pending
        if p is None or not p.future.done():
            return
        self._pending = None
        self.identifications += 1
        try:
            self._handle_result(p)
        finally:
            # the job's snapshot and the worker's training arrays are free now: give their pages back
            # (else each process keeps its high-water mark; scheduling.trim_freed_memory)
            scheduling.trim_freed_memory()
            if self._pool is not None:
                try:
                    self._pool.submit(scheduling.trim_freed_memory)
                except Exception:  # noqa: BLE001 - a broken pool is restarted by the next _submit
                    pass

    def _handle_result(self, p: "_Pending") -> None:
        """Book a finished identification: publish the result, install (or not) what it designed."""
        try:
            res = p.future.result()
        except Exception as exc:  # noqa: BLE001 - a failed fit is reported, the service goes on
            self.last_error = f"identification failed: {type(exc).__name__}: {exc}"
            self.log.error("%s", self.last_error)
            self._publish_result({"message": self.last_error, "layers": []}, published=False, version=-1)
            return
        res["wall_s"] = time.monotonic() - p.started
        cs = res.pop("coefficients")
        lm = res.pop("coefficients_lmmse", None)
        published, version, why = False, -1, res.get("reason", "")
        kind = self._judged_kind(res) if res.get("candidates") else "pfc"
        if res.get("candidates"):
            self._judge_deferred = False
            self._last_judged = self.identifications
            self._last_judge = {"identification": self.identifications, "last_frame": res.get("last_frame"),
                                **{k: res[k] for k in ("candidates", "judged_best", "slope_source", "judged_frames",
                                                       "trained_frames") if k in res}}
            self.log.info("judged on %d + %d frames of %s: %s", res.get("trained_frames", 0), res.get("judged_frames", 0),
                          "measured POL slopes" if res.get("slope_source") == "measured" else "POL modes",
                          ", ".join(f"{k} {v:.2f} nm" for k, v in res["candidates"].items()))
        if res.get("judge_deferred"):
            # a new wind, found without the POL slopes: nothing installed; the next burst takes them
            self._judge_deferred = True
            if self._our_version >= 0 and self.version_in_force == self._our_version:
                version = self._our_version
            why = "the wind changed; judged at the next identification, on the POL slopes"
        elif res.get("judge_skipped"):
            # nothing to install: the judged set for this wind is in force (the worker saw the wind unchanged)
            if self._our_version >= 0 and self.version_in_force == self._our_version:
                version = self._our_version
                why = (f"wind unchanged; version {version} stays in force (not judged again: the candidates are "
                       f"judged at least every {REJUDGE_EVERY} identifications, and whenever the wind changes)")
            else:  # our set left force while the job ran (an operator's swap, the watchdog): judge next time
                why = "wind unchanged, not judged; the set in force changed meanwhile: the next identification judges"
        elif kind == "lmmse" and lm is not None:
            published, version, why = self._maybe_publish(lm, res, p.version, kind="lmmse")
        elif kind != "pfc":
            why = (f"judged: {kind} stays in force ("
                   + ", ".join(f"{k} {v:.2f} nm" for k, v in res["candidates"].items()) + ")")
        elif cs is not None:
            published, version, why = self._maybe_publish(cs, res, p.version)
        res["decision"] = why
        # the map travels on telemetry/windid; the status stays a few hundred bytes
        self.last_result = {k: v for k, v in res.items() if k != "metric_map"}
        self._publish_result(res, published=published, version=version)

    def _judged_kind(self, res: dict) -> str:
        """The kind to have in force after a judged identification: the best candidate if it beats
        the kind in force by ``windid.judge_margin``, else the kind in force (PFC if that is none of them)."""
        c = res["candidates"]
        best = min(c, key=c.get)
        now = self.controller_in_force
        if now not in c:
            return best
        return best if best != now and c[best] < (1.0 - self.cfg.windid.judge_margin) * c[now] else now

    def _maybe_publish(self, cs, res: dict, version: int, kind: str = "pfc") -> tuple[bool, int, str]:
        """Publish the worker's set ``cs`` (validated where it was designed) if the policy says so.

        Returns ``(published, version in force or proposed, why)``.
        """
        from pfc_core.coefficients import require_validated

        try:
            require_validated(cs, n=self.n, delay_frames=self.cfg.system.delay_frames)
        except ValueError as exc:
            self.last_error = f"designed set rejected: {exc}"
            return False, -1, self.last_error
        wind = [(L["vx"], L["vy"]) for L in res["layers"]]
        ours_in_force = self._our_version >= 0 and self.version_in_force == self._our_version
        if not self.cfg.windid.auto_swap:
            return False, -1, "auto_swap is off: set designed, not published"
        same_kind = self.controller_in_force in ("", kind) or not res.get("candidates")
        if ours_in_force and same_kind and not wind_changed(self._our_wind, wind):
            return False, self._our_version, f"wind unchanged; version {self._our_version} stays in force"
        for r in reversed(self.reverted):
            if not wind_changed([(L["vx"], L["vy"]) for L in r["layers"]], wind):
                return False, -1, (f"wind unchanged since the fast loop's watchdog reverted version {r['version']}: "
                                   "not proposed again")
        version = max(version, self.version_seen + 1)
        if cs.version != version:
            cs = cs.with_version(version)
        self.pub_coefficients.put(wire.encode_coefficients(cs))
        self._our_wind, self._our_version = wind, version
        self.next_version = version + 1
        self.version_seen = max(self.version_seen, version)
        self.published.append({"version": version, "frame": res.get("last_frame"), "layers": res["layers"],
                               "t_unix": time.time()})
        self.last_error = ""
        self.log.info("published coefficient set %d: %s", version, res.get("message"))
        judged = res.get("candidates")
        return True, version, (f"published version {version}" + (f" ({kind}; judged: " + ", ".join(
            f"{k} {v:.2f} nm" for k, v in judged.items()) + ")" if judged else ""))

    def _publish_result(self, res: dict, *, published: bool, version: int) -> None:
        fields = {
            "layers": res.get("layers", []),
            "n_layers": len(res.get("layers", [])),
            "vibrations": res.get("vibrations", []),
            "alias_counts": res.get("alias_counts", []),
            "metric": float(res.get("metric", 0.0)),
            "message": str(res.get("message", "")),
            "decision": str(res.get("decision", "")),
            "published": bool(published),
            "identify_s": float(res.get("identify_s", 0.0)),
            "design_s": float(res.get("design_s", 0.0)),
            "wall_s": float(res.get("wall_s", 0.0)),
            "frames_used": int(res.get("frames", 0)),
            "candidates": {str(k): float(v) for k, v in res.get("candidates", {}).items() if np.isfinite(v)},
        }
        metric_map = res.get("metric_map")
        arrays = dict(zip(wire.WINDID_MAP_ARRAYS, metric_map)) if metric_map is not None else {}
        try:
            self.pub_result.put(
                wire.encode_telemetry(
                    SERVICE, max(0, int(res.get("last_frame", self.buffer.last_frame))),
                    controller=self.controller_in_force, version=version, arrays=arrays, **fields,
                )
            )
        except Exception as exc:  # noqa: BLE001
            self.log.warning("could not publish the result: %s", exc)


# --------------------------------------------------------------------------- entry points
def serve(cfg: PfcConfig, args: argparse.Namespace) -> int:
    """`pfc serve windid` entry point (services/cli_serve.py table)."""
    scheduling.leave_loop_core(cfg.scheduling)
    scheduling.background_priority(cfg.scheduling.resolved(cfg.bench.clock))
    scheduling.return_freed_memory()
    return WindIdService(cfg, interval_s=getattr(args, "interval", None)).main()


if __name__ == "__main__":  # `python -m services.windid_service --config FILE`
    import sys

    _p = argparse.ArgumentParser(prog="python -m services.windid_service")
    _p.add_argument("--config", default=None)
    _a = _p.parse_args()
    sys.exit(serve(load_config(_a.config), _a))
