"""The viewer's Zenoh side: telemetry, status and control replies kept as a small live state.

One :class:`Feed` per viewer process, shared by every browser tab. It only
listens (``RingChannel`` subscribers, so a slow viewer drops samples, it never
holds the fast loop back) and asks (status queries, control requests), exactly
like the ``pfc status`` / ``pfc swap`` clients:

* a *drain thread* polls the subscribers at :data:`DRAIN_HZ` and keeps what the
  page draws: the RMS timeline and the swaps on it, the latest residual phase
  map, mirror shapes, timing, loop state, bench counters, wind-ID result and a
  rolling buffer of POL modes for the temporal PSDs;
* a *status thread* queries ``status/*`` and the liveliness tokens once a second;
* a single *request worker* sends the control requests the page's buttons make,
  so a slow reply never blocks the page, and logs each reply.

Nothing here imports Bokeh: the page (:mod:`services.view.page`) reads the feed
through the ``*_since`` / ``latest`` accessors under its lock.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from pfc_core import fourier, psd
from services import transport, wire
from services.config import PfcConfig

__all__ = ["Feed", "TimelinePoint", "ActionRecord", "DRAIN_HZ", "POL_FRAMES"]

#: how often the drain thread empties the subscribers (the page refreshes at 5 Hz)
DRAIN_HZ = 20.0
#: frames of POL modes per PSD run (1 s at 1 kHz; resolution 1/256 cycles/frame with S = 256)
POL_FRAMES = 1024
#: seconds between two POL runs: the viewer subscribes to ``telemetry/pol`` only while it collects a
#: run, so the fast loop sends its largest stream to the viewer a third of the time at 1 kHz
POL_PAUSE_S = 2.0
#: longest hole (in POL steps) bridged by holding the last modes; a longer one restarts the buffer
MAX_HELD = 8
#: requested Welch segment length (shortened by :func:`pfc_core.psd.fit_segment_length` when few frames)
PSD_SEGMENT = 256
#: frames of RMS timeline kept
TIMELINE_POINTS = 2000
#: ring capacities: the freshest samples of a drain period survive; the timeline and timing plots
#: are sampled (up to capacity x DRAIN_HZ per second), POL runs must be contiguous
_RINGS = {
    "residual": 8, "pol": 64, "commands": 1, "timing": 8, "state": 1, "bench": 4, "windid": 4,
}
#: thread-pool sizes of the numerical libraries, reported in the viewer's status
_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
#: period of the status/liveliness queries (s)
STATUS_PERIOD_S = 1.0


@dataclass(frozen=True)
class TimelinePoint:
    """One residual sample on the timeline."""

    seq: int
    frame: int
    rms_nm: float
    controller: str
    version: int


@dataclass(frozen=True)
class ActionRecord:
    """One control request from the page and the loop's reply."""

    seq: int
    t_unix: float
    request: str
    applied: bool
    text: str


@dataclass
class _State:
    timeline: deque = field(default_factory=lambda: deque(maxlen=TIMELINE_POINTS))
    swaps: list = field(default_factory=list)  # (frame, controller, version)
    timing: deque = field(default_factory=lambda: deque(maxlen=TIMELINE_POINTS))  # (seq, frame, step, r2p)
    tip_tilt: deque = field(default_factory=lambda: deque(maxlen=200))
    actions: deque = field(default_factory=lambda: deque(maxlen=50))
    residual_frame: int = -1
    residual_controller: str = ""
    residual_version: int = -1
    phase_map_nm: np.ndarray | None = None
    commands_frame: int = -1
    woofer_nm: np.ndarray | None = None
    tweeter_nm: np.ndarray | None = None
    state: dict = field(default_factory=dict)
    bench: dict = field(default_factory=dict)
    bench_latency_us: np.ndarray | None = None
    windid: dict = field(default_factory=dict)
    windid_frame: int = -1
    windid_map: tuple | None = None  # (metric (n_vy, n_vx), vx, vy) of the latest result that had one
    status: dict = field(default_factory=dict)
    alive: set = field(default_factory=set)
    status_t: float = 0.0
    rate_hz: float = float("nan")
    received: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)


class Feed:
    """Live state of one loop, fed by Zenoh only.

    Parameters
    ----------
    cfg : PfcConfig
        Only ``cfg.zenoh`` is used (endpoints, loop name): the grid size is
        taken from the telemetry itself, so the viewer can attach to a system
        whose configuration file it does not have.
    request_timeout_s : float
        Seconds to wait for the fast loop's reply to a control request.
    """

    def __init__(self, cfg: PfcConfig, *, request_timeout_s: float = 5.0):
        self.cfg = cfg
        self.keys = wire.Keys(cfg.zenoh.loop)
        self.request_timeout_s = float(request_timeout_s)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self._s = _State()
        self._seq = 0
        self.n: int | None = None
        self.grid: fourier.FourierGrid | None = None
        # POL ring: frames and modes of the latest contiguous run
        self._pol_modes: np.ndarray | None = None
        self._pol_frames = np.full(POL_FRAMES, -1, dtype=np.int64)
        self._pol_count = 0  # frames stored in the current contiguous run (<= POL_FRAMES)
        self._pol_head = 0
        self._pol_last = -1
        self._pol_step = 1
        self._pol_done: tuple[int, np.ndarray, int] | None = None  # (run id, (T, N, N//2+1) modes, step)
        self._pol_run_complete = False
        self._pol_next = 0.0  # monotonic time of the next POL subscription
        self._psd_cache: dict = {}
        #: POL frames filled in by holding the previous modes (lost frames, dropped samples)
        self.pol_held = 0
        self._rate_ref: tuple[float, int] | None = None
        self.session = transport.open_session(cfg.zenoh, "view", hub=False,
                                              scouting_delay_ms=transport.SERVICE_SCOUTING_DELAY_MS)
        self._subs = {
            name: transport.ring_subscriber(self.session, self.keys.telemetry(name), cap)
            for name, cap in _RINGS.items() if name != "pol"  # POL: by runs, in the drain thread
        }
        self._subs["ack"] = transport.ring_subscriber(self.session, self.keys.coefficients_ack, 8)
        # seen by `pfc status` and `pfc up` like a service (answered on the drain thread)
        self._status_q = self.session.declare_queryable(self.keys.status("view"), zenoh.handlers.FifoChannel(8))
        self._token = transport.declare_alive(self.session, self.keys, "view")
        self.started_unix = time.time()
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="view-request")
        self._threads = [
            threading.Thread(target=self._drain_loop, name="view-drain", daemon=True),
            threading.Thread(target=self._status_loop, name="view-status", daemon=True),
        ]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Stop the threads and close the session (idempotent)."""
        self.stop.set()
        for t in self._threads:
            t.join(timeout=3.0)
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self.session is not None:
            try:
                self._token.undeclare()
            except zenoh.ZError:
                pass
            try:
                self.session.close()
            except Exception:  # noqa: BLE001 - closing is best effort at exit
                pass
            self.session = None

    def __enter__(self) -> "Feed":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ page-side accessors
    def timeline_since(self, seq: int) -> list[TimelinePoint]:
        """Timeline points newer than ``seq`` (all kept points for ``seq < 0``)."""
        with self.lock:
            return [p for p in self._s.timeline if p.seq > seq]

    def timing_since(self, seq: int) -> list[tuple[int, int, float, float]]:
        """``(seq, frame, step_us, recv_to_publish_us)`` newer than ``seq``."""
        with self.lock:
            return [p for p in self._s.timing if p[0] > seq]

    def actions_since(self, seq: int) -> list[ActionRecord]:
        """Control actions (with their replies) newer than ``seq``."""
        with self.lock:
            return [a for a in self._s.actions if a.seq > seq]

    def latest(self) -> dict[str, Any]:
        """A shallow copy of everything else (maps are the feed's own arrays: read, never write)."""
        with self.lock:
            s = self._s
            return dict(
                n=self.n,
                residual_frame=s.residual_frame,
                residual_controller=s.residual_controller,
                residual_version=s.residual_version,
                phase_map_nm=s.phase_map_nm,
                commands_frame=s.commands_frame,
                woofer_nm=s.woofer_nm,
                tweeter_nm=s.tweeter_nm,
                tip_tilt=list(s.tip_tilt),
                swaps=list(s.swaps),
                state=dict(s.state),
                bench=dict(s.bench),
                bench_latency_us=s.bench_latency_us,
                windid=dict(s.windid),
                windid_frame=s.windid_frame,
                windid_map=s.windid_map,
                status=dict(s.status),
                alive=set(s.alive),
                status_age_s=time.monotonic() - s.status_t if s.status_t else None,
                rate_hz=s.rate_hz,
                received=dict(s.received),
                rejected=dict(s.rejected),
                pol_frames=self._pol_done[1].shape[0] if self._pol_done is not None else self._pol_count,
                pol_held=self.pol_held,
            )

    def mode_psd(self, k: int, l: int) -> tuple[np.ndarray, np.ndarray, int] | None:
        """Welch PSD of POL mode ``(k, l)`` over the last complete run of POL frames.

        Before the first run is complete, over the frames collected so far.
        Returns ``(freqs_cycles_per_frame ascending, psd_nm2_per_bin, frames_used)``,
        or None while fewer than 64 contiguous frames are buffered. Raises
        ``ValueError`` for a mode outside the grid.
        """
        with self.lock:
            if self.grid is None:
                return None
            if self._pol_done is not None:
                run, modes, step = self._pol_done
                key = (k, l, run)
                if key in self._psd_cache:
                    return self._psd_cache[key]
                series = self.grid.mode(modes, k, l).copy()
            elif self._pol_modes is not None and self._pol_count >= 64:
                key = None
                count, head = self._pol_count, self._pol_head
                idx = (head - count + np.arange(count)) % POL_FRAMES
                series = self.grid.mode(self._pol_modes[idx], k, l)  # fancy indexing copies
                step = self._pol_step
            else:
                return None
        seg = psd.fit_segment_length(PSD_SEGMENT, series.shape[0])
        freqs, p = psd.welch_psd(series, seg, shifted=True)
        out = (freqs / step, p, int(series.shape[0]))
        if key is not None:
            with self.lock:
                self._psd_cache = {kk: v for kk, v in self._psd_cache.items() if kk[2] == key[2]}
                self._psd_cache[key] = out
        return out

    def frozen_flow_peaks(self, k: int, l: int) -> list[tuple[float, float, float]]:
        """``(f cycles/frame, vx, vy)`` of mode ``(k, l)`` for each layer the wind ID reported."""
        with self.lock:
            layers = list(self._s.windid.get("layers") or [])
            n = self.n
        if n is None:
            return []
        out = []
        for L in layers:
            try:
                v = (float(L["vx"]), float(L["vy"]))
            except (KeyError, TypeError, ValueError):
                continue
            out.append((float(fourier.frozen_flow_frequency(k, l, v, n)), *v))
        return out

    def vibration_lines(self, k: int, l: int) -> list[tuple[float, str]]:
        """``(f cycles/frame, label)`` at ``+-f0`` of each vibration line the wind ID reported on mode ``(k, l)``.

        A line is a real pattern times a real series, so it shows at both ``+f0`` and ``-f0`` in
        the mode and in its partner ``(-k, -l)``.
        """
        with self.lock:
            lines = list(self._s.windid.get("vibrations") or [])
        out = []
        for vb in lines:
            t = vb.get("target")
            if not isinstance(t, list) or (k, l) not in ((t[0], t[1]), (-t[0], -t[1])):
                continue
            f0 = float(vb["frequency_cycles_per_frame"])
            label = f"line {f0:.4f} ({float(vb['rms_nm']):.1f} nm)"
            out += [(f0, label), (-f0, "")]
        return out

    # ------------------------------------------------------------ control requests
    def submit(self, req: wire.ControllerRequest | wire.ValueRequest | wire.LoopRequest) -> cf.Future:
        """Send ``req`` to the fast loop on the request worker; the reply lands in :meth:`actions_since`."""
        return self._pool.submit(self._do_request, req)

    def _do_request(self, req) -> ActionRecord:
        what = _describe(req)
        try:
            reply = transport.request(self.session, self.keys, req, self.request_timeout_s)
        except (transport.TransportError, Exception) as exc:  # noqa: BLE001 - shown on the page, not raised
            return self._log_action(what, False, f"{what}: no reply ({exc})")
        if reply.applied:
            where = f" from frame {reply.frame}" if reply.frame >= 0 else ""
            note = f" ({reply.reason})" if reply.reason else ""
            text = f"applied: {what}{where}; controller {reply.controller}, version {reply.version}{note}"
        else:
            text = f"rejected: {what}: {reply.reason}"
        return self._log_action(what, bool(reply.applied), text)

    def _log_action(self, what: str, applied: bool, text: str) -> ActionRecord:
        with self.lock:
            self._seq += 1
            rec = ActionRecord(self._seq, time.time(), what, applied, text)
            self._s.actions.append(rec)
        return rec

    # ------------------------------------------------------------ threads
    def _drain_loop(self) -> None:
        period = 1.0 / DRAIN_HZ
        while not self.stop.is_set():
            t0 = time.monotonic()
            self._answer_status()
            if "pol" not in self._subs and t0 >= self._pol_next:
                self._subs["pol"] = transport.ring_subscriber(self.session, self.keys.telemetry("pol"), _RINGS["pol"])
            for name, sub in self._subs.items():
                try:
                    self._drain(name, sub)
                except Exception:  # noqa: BLE001 - the viewer never dies of one bad sample
                    with self.lock:
                        self._s.rejected[name] = self._s.rejected.get(name, 0) + 1
            if self._pol_run_complete:
                self._pol_run_complete = False
                self._pol_next = time.monotonic() + POL_PAUSE_S
                try:
                    self._subs.pop("pol").undeclare()
                except zenoh.ZError:
                    pass
            self.stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def _answer_status(self) -> None:
        while (q := self._status_q.try_recv()) is not None:
            with self.lock:
                received, rejected = dict(self._s.received), dict(self._s.rejected)
            st = {"state": "running", "pid": os.getpid(), "uptime_s": round(time.time() - self.started_unix, 3),
                  "frame": self._s.residual_frame, "rejected_total": sum(rejected.values()), "rejected": rejected,
                  "received": received, "sched_idle": os.sched_getscheduler(0) == getattr(os, "SCHED_IDLE", -1),
                  "threads_env": {k: os.environ.get(k) for k in _THREAD_ENV}}
            try:
                q.reply(self.keys.status("view"), wire.encode_status("view", st))
            except zenoh.ZError:
                pass
            finally:
                q.drop()

    def _drain(self, name: str, sub) -> None:
        samples = []
        while (s := sub.try_recv()) is not None:
            samples.append(s)
        if not samples:
            return
        if name == "ack":
            for s in samples:
                try:
                    r = wire.decode_reply(s.payload)
                except wire.WireError:
                    continue
                verdict = "applied" if r.applied else f"rejected ({r.reason})"
                where = f" from frame {r.frame}" if r.frame >= 0 else ""
                self._log_action("coefficients", r.applied,
                                 f"coefficient set {verdict}{where}; controller {r.controller}, version {r.version}")
            return
        msgs = []
        for s in samples:
            try:
                msgs.append(wire.decode_telemetry(s.payload, name))
            except wire.WireError:
                with self.lock:
                    self._s.rejected[name] = self._s.rejected.get(name, 0) + 1
        if not msgs:
            return
        with self.lock:
            self._s.received[name] = self._s.received.get(name, 0) + len(msgs)
        getattr(self, f"_on_{name}")(msgs)

    def _set_grid(self, modes: np.ndarray) -> bool:
        n = int(modes.shape[-2])
        if modes.shape[-1] != n // 2 + 1 or n < 4 or n % 2:
            return False
        if self.n != n:
            with self.lock:
                self.n, self.grid = n, fourier.FourierGrid(n)
                self._pol_modes, self._pol_done, self._psd_cache = None, None, {}
        return True

    def _on_residual(self, msgs: list[wire.TelemetryMsg]) -> None:
        last = msgs[-1]
        modes = last.arrays.get("modes")
        phase = None
        if modes is not None and modes.ndim == 2 and self._set_grid(modes):
            phase = fourier.from_modes(modes, self.n)
        now = time.monotonic()
        with self.lock:
            s = self._s
            for m in msgs:
                rms = m.fields.get("rms_nm")
                if not isinstance(rms, (int, float)):
                    continue
                key = (m.controller, m.version)
                if s.timeline and (s.timeline[-1].controller, s.timeline[-1].version) != key:
                    s.swaps.append((m.frame, m.controller, m.version))
                    del s.swaps[:-50]
                elif not s.timeline and not s.swaps:
                    s.swaps.append((m.frame, m.controller, m.version))
                self._seq += 1
                s.timeline.append(TimelinePoint(self._seq, m.frame, float(rms), m.controller, m.version))
            s.residual_frame, s.residual_controller, s.residual_version = last.frame, last.controller, last.version
            if phase is not None:
                s.phase_map_nm = phase
            # frame rate from the telemetry's frame numbers over >= 1 s of local time
            if self._rate_ref is None or last.frame < self._rate_ref[1]:
                self._rate_ref = (now, last.frame)
            elif now - self._rate_ref[0] >= 1.0:
                s.rate_hz = (last.frame - self._rate_ref[1]) / (now - self._rate_ref[0])
                self._rate_ref = (now, last.frame)

    def _on_pol(self, msgs: list[wire.TelemetryMsg]) -> None:
        for block in msgs:
            for m in wire.split_telemetry_block(block):
                modes = m.arrays.get("modes")
                if modes is None or modes.ndim != 2 or not self._set_grid(modes):
                    continue
                with self.lock:
                    self._push_pol(m.frame, modes)

    def _push_pol(self, frame: int, modes: np.ndarray) -> None:
        if self._pol_modes is None or self._pol_modes.shape[1:] != modes.shape:
            self._pol_modes = np.zeros((POL_FRAMES,) + modes.shape, dtype=np.complex128)
            self._pol_count = 0
        step = frame - self._pol_last
        if self._pol_count >= 1 and step > 0 and (self._pol_count == 1 or step == self._pol_step):
            if self._pol_count == 1:
                self._pol_step = step  # 1, or telemetry.pol_decimation
        elif self._pol_count >= 2 and step > 0 and step % self._pol_step == 0 and step // self._pol_step <= MAX_HELD:
            # a few frames the fast loop lost or the ring dropped: hold the last modes through the
            # hole (a display PSD, not an identification), so one lost frame does not reset the run
            prev = self._pol_modes[(self._pol_head - 1) % POL_FRAMES]
            for j in range(1, step // self._pol_step):
                self._pol_modes[self._pol_head] = prev
                self._pol_frames[self._pol_head] = self._pol_last + j * self._pol_step
                self._pol_head = (self._pol_head + 1) % POL_FRAMES
                self._pol_count = min(self._pol_count + 1, POL_FRAMES)
            self.pol_held += step // self._pol_step - 1
        else:
            # a long gap or a restart: a PSD needs evenly spaced frames
            self._pol_count = 0
        self._pol_modes[self._pol_head] = modes
        self._pol_frames[self._pol_head] = frame
        self._pol_head = (self._pol_head + 1) % POL_FRAMES
        self._pol_count = min(self._pol_count + 1, POL_FRAMES)
        self._pol_last = frame
        if self._pol_count == POL_FRAMES:
            # a complete run: the PSDs use it until the next one; collecting starts afresh
            idx = (self._pol_head - POL_FRAMES + np.arange(POL_FRAMES)) % POL_FRAMES
            run = 0 if self._pol_done is None else self._pol_done[0] + 1
            self._pol_done = (run, self._pol_modes[idx], self._pol_step)
            self._pol_count = 0
            self._pol_run_complete = True

    def _on_commands(self, msgs: list[wire.TelemetryMsg]) -> None:
        last = msgs[-1]
        with self.lock:
            s = self._s
            s.commands_frame = last.frame
            s.woofer_nm = last.arrays.get("woofer")
            s.tweeter_nm = last.arrays.get("tweeter")
            for m in msgs:
                tt = m.arrays.get("tip_tilt")
                if tt is not None and tt.shape == (2,):
                    s.tip_tilt.append((m.frame, float(tt[0]), float(tt[1])))

    def _on_timing(self, msgs: list[wire.TelemetryMsg]) -> None:
        with self.lock:
            for m in msgs:
                step, r2p = m.fields.get("step_us"), m.fields.get("recv_to_publish_us")
                if not isinstance(step, (int, float)) or not isinstance(r2p, (int, float)):
                    continue
                self._seq += 1
                self._s.timing.append((self._seq, m.frame, float(step), float(r2p)))

    def _on_state(self, msgs: list[wire.TelemetryMsg]) -> None:
        last = msgs[-1]
        with self.lock:
            self._s.state = dict(last.fields, frame=last.frame, controller=last.controller, version=last.version)

    def _on_bench(self, msgs: list[wire.TelemetryMsg]) -> None:
        last = msgs[-1]
        with self.lock:
            self._s.bench = dict(last.fields, frame=last.frame)
            lat = last.arrays.get("latency_us")
            if lat is not None and lat.ndim == 1:
                self._s.bench_latency_us = lat

    def _on_windid(self, msgs: list[wire.TelemetryMsg]) -> None:
        last = msgs[-1]
        with self.lock:
            self._s.windid = dict(last.fields, controller=last.controller, version=last.version)
            self._s.windid_frame = last.frame
            # decode_telemetry has checked the map's shape, axes and values (wire.WINDID_MAP_ARRAYS)
            if all(k in last.arrays for k in wire.WINDID_MAP_ARRAYS):
                self._s.windid_map = tuple(last.arrays[k] for k in wire.WINDID_MAP_ARRAYS)
            else:
                self._s.windid_map = None

    def _status_loop(self) -> None:
        while not self.stop.is_set():
            t0 = time.monotonic()
            try:
                alive = transport.alive_services(self.session, self.keys, 0.5)
                status = transport.get_status(self.session, self.keys, "*", 1.0)
            except Exception:  # noqa: BLE001 - the system may be down; the page says so
                alive, status = set(), {}
            with self.lock:
                self._s.alive, self._s.status, self._s.status_t = alive, status, time.monotonic()
            self.stop.wait(max(0.05, STATUS_PERIOD_S - (time.monotonic() - t0)))


def _describe(req) -> str:
    if isinstance(req, wire.ControllerRequest):
        return f"swap {req.controller}"
    if isinstance(req, wire.ValueRequest):
        return f"set {req.type} {req.value:g}"
    if isinstance(req, wire.LoopRequest):
        return f"loop {req.state}"
    return str(req)
