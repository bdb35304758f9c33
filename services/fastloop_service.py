"""`pfc serve fastloop`: the real-time loop as a process on the Zenoh network.

All numerics come from ``pfc_core`` through :mod:`services.assembly` (the same
``FastLoop`` the offline runner uses); this module only moves bytes and
decides *when* things happen.

Per frame, on the main thread, three parts:

wait, the pacer (:meth:`FastLoopService._wait_for_slopes`)
    Polls ``try_recv()`` of the slopes ``RingChannel``. With ``fastloop.wait =
    "paced"`` (the default with a free-running bench) it sleeps until
    ``fastloop.spin_margin_us`` before the next slopes are due
    (:class:`services.scheduling.ArrivalPacer`), then polls, so a frame is
    picked up within microseconds and the core is free the rest of the period;
    ``"spin"`` polls all the time; ``"nap"`` polls in ~100 us sleeps (the
    default in lockstep, where the bench waits for the loop anyway). Staged
    changes are installed here, between two frames.
step (:meth:`FastLoopService._run_frame`)
    Decode and check the slopes, step the loop, publish the commands.
hand-off (:meth:`FastLoopService._hand_off`)
    Copy what telemetry needs into the next slot of a shared-memory ring
    (:mod:`services.telemetry_ring`), a few microseconds. A separate process
    (:mod:`services.telemetry_publisher`, below the whole frame path) encodes and publishes
    it, so telemetry never holds this interpreter's GIL; frames it could not
    keep up with are counted (``telemetry_dropped``), the loop never waits.

The control thread (``Service`` base) answers ``control/controller|gain|leak|loop|auto|calibrate``
and ``status/fastloop`` queries and receives ``control/coefficients`` puts. It
has the coefficient worker process decode and validate a set (the only
validation a set gets in the fast loop), builds the new controller, stages it
and waits (<= 2 s) for the main thread to install it between two frames; the
reply (or, for a coefficient set, an acknowledgement on
``control/coefficients/ack``) carries the first frame computed with the change
and the version in force. A rejected request leaves the running state
untouched; it is counted.

Policy for coefficient sets: a valid set (right grid and delay, stable,
version newer than the last received) is installed at once as the running
controller of its kind (``pfc`` or ``dc-lqg``) -- publishing a set is the
wind ID's way of hot-swapping -- and is kept for later ``pfc swap`` requests.
"""

from __future__ import annotations

import collections
import gc
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from pfc_core.kinds import COEFFICIENT_KINDS, DESIGNED_KINDS
from pfc_core.watchdog import DivergenceWatchdog
from services import wire
from services.config import IntegratorConfig, PfcConfig, dump_config_toml, load_config_text
from services.frame_trust import FrameGate
from services.scheduling import ArrivalPacer, tight_timers
from services.telemetry_ring import HEADER_FIELDS, RingLayout, TelemetryRing
from services.transport import Service, declare_publisher, ring_subscriber

__all__ = ["FastLoopService", "serve"]

_INSTALL_TIMEOUT_S = 2.0
#: a backlog of more waiting frames than this, stepped with only the newest one's commands sent, is
#: not judged by the divergence watchdog (pfc_core.watchdog: interrupt)
_BACKLOG_UNJUDGED = 4
#: an installed change's control thread is woken after its frame, or after this long without one
_RELEASE_AFTER_NS = 20_000_000
#: a change staged mid-wait goes in only this far ahead of the next frame (free clock) ...
_INSTALL_ROOM_NS = 300_000
#: ... or once no frame has come for this long (lockstep)
_INSTALL_IDLE_NS = 5_000_000
_TIMING_RING = 8192
#: timings the status percentiles are taken over (cheap enough for the control thread)
_STATUS_WINDOW = 2048
#: how long start-up waits for the telemetry publisher's session before going alive without it
_PUBLISHER_START_S = 30.0
_H = {name: i for i, name in enumerate(HEADER_FIELDS)}
_KIND_CODE = {k: i for i, k in enumerate(wire.CONTROLLER_KINDS)}


#: how long a swap waits for a default coefficient set still being designed at start-up
_DEFAULT_DESIGN_WAIT_S = 60.0
#: how long the control thread waits for the coefficient worker to check one set
_CHECK_WAIT_S = 10.0


#: nice value of the coefficient worker (a background designer and checker, see below)
_WORKER_NICE = 10


def _coefficient_worker(config_toml: str, conn) -> None:
    """Worker process of the fast loop: designs the default sets, then checks every set that arrives.

    Decoding and validating a set (closed-loop poles of every mode) costs ~2 ms of
    Python and LAPACK at N = 36; on the loop's control thread that time would be
    shared with the loop through the GIL and stretch the frames around every swap.
    Here it costs the loop nothing: the control thread passes the bytes and waits in
    a ``select()``, and receives back a checked, frozen :class:`CoefficientSet`.

    Protocol on ``conn`` (a duplex pipe): first ``("defaults", {kind: set})`` or
    ``("defaults", {"error": message})``; then, for each payload received as bytes,
    ``("ok", set)`` or ``("rejected", reason, message)``. Niced, not ``SCHED_IDLE``:
    the design runs once, at start-up, and must finish even on a busy machine.
    """
    from services import assembly

    try:
        if os.getpriority(os.PRIO_PROCESS, 0) < _WORKER_NICE:  # the parent may have niced it already
            os.nice(_WORKER_NICE - os.getpriority(os.PRIO_PROCESS, 0))
    except OSError:
        pass
    cfg = None
    try:
        cfg = load_config_text(config_toml, "<fast loop's configuration>")
        defaults = {kind: assembly.default_coefficients(cfg, kind) for kind in DESIGNED_KINDS}  # validated by design
    except Exception as exc:  # noqa: BLE001 - reported to the request that needs the set
        defaults = {"error": f"{type(exc).__name__}: {exc}"}
    conn.send(("defaults", defaults))
    if cfg is None:
        return
    n, delay = cfg.system.grid_size, cfg.system.delay_frames
    while True:
        try:
            payload = conn.recv_bytes()
        except (EOFError, OSError):
            return  # the fast loop is gone
        try:
            conn.send(("ok", wire.decode_coefficients(payload, n=n, delay_frames=delay)))
        except wire.WireError as exc:
            conn.send(("rejected", exc.reason, str(exc)))
        except Exception as exc:  # noqa: BLE001 - whatever the set does to the decoder is a rejection
            conn.send(("rejected", "invalid", f"{type(exc).__name__}: {exc}"))


@dataclass
class _Change:
    """A validated, fully built change waiting for a frame boundary."""

    what: str
    apply: Callable[[], None]
    controller: str
    version: int
    done: threading.Event = field(default_factory=threading.Event)
    frame: int = -1


class FastLoopService(Service):
    """Fast-loop process: ``FastLoopService(cfg).main()``."""

    frame_path = True

    def __init__(self, cfg: PfcConfig):
        super().__init__(cfg, "fastloop")
        free = cfg.bench.clock == "free"
        wait = cfg.fastloop.wait
        if wait == "auto":
            wait = "paced" if free else "nap"
        self.wait_mode = wait
        self.spin = wait == "spin"
        self._pacer = (ArrivalPacer(int(round(1e9 / cfg.system.frame_rate_hz)), int(cfg.fastloop.spin_margin_us * 1e3))
                       if wait == "paced" else None)
        if free or wait == "paced":
            # before the session opens, so Zenoh's threads inherit it (lockstep naps would become a spin)
            tight_timers()
        from pfc_core.fourier import FourierGrid
        from services import assembly

        self.assembly = assembly
        self.n = cfg.system.grid_size
        self.ring: TelemetryRing | None = None
        self._publisher: subprocess.Popen | None = None
        # the publisher's start-up (an interpreter, its imports, a session) overlaps this one's
        self._spawn_publisher(int(assembly.build_woofer(cfg).n_actuators))
        self.delay = cfg.system.delay_frames
        self.grid = FourierGrid(self.n)
        self.integrator = cfg.controller.integrator
        kind = cfg.controller.initial
        self.loop = assembly.build_fast_loop(cfg, kind)
        # every layer count a swap can bring is compiled before the token, since a kernel built during a swap
        # would hold the interpreter for up to seconds
        most_layers = max(cfg.windid.max_layers, len(cfg.bench.atmosphere.layers)) + 1
        self.warm_up_s = self.loop.warm_up(layers=range(1, most_layers + 1))
        self.controller_kind = kind
        self.version = self._version_of(getattr(self.loop, "controller", None))
        self.latest: dict[str, Any] = {}  # kind -> last accepted CoefficientSet
        self.wire_version = -1  # newest coefficient version received on the wire
        # operator intent: a manual controller selection pins the controller until `pfc auto on`
        self.auto = True
        self._pending: collections.deque[_Change] = collections.deque()
        # installed changes whose control thread is woken only once their first frame is out
        # (_release_installed): woken at the install, it would log and reply while that frame runs
        self._installed: list[_Change] = []
        self._frame_out = threading.Event()
        self._turn_wanted = False
        self._installed_after = 0  # frames_done when they went in
        self._installed_ns = 0
        # the default pfc / dc-lqg sets are designed, and every set that arrives is checked,
        # in a worker process (the loop's interpreter only unpickles checked arrays)
        ctx = mp.get_context("spawn")
        self._worker_conn, theirs = ctx.Pipe(duplex=True)
        self._worker = ctx.Process(target=_coefficient_worker, args=(dump_config_toml(cfg), theirs),
                                   name="fastloop-coefficients", daemon=True)
        self._worker.start()
        try:
            # niced from its first instruction, not only once it has imported: its start-up (~0.6 s of
            # CPU) would otherwise compete with the bench's and this loop's while they get ready
            os.setpriority(os.PRIO_PROCESS, self._worker.pid, _WORKER_NICE)
        except OSError:
            pass
        theirs.close()
        self._default_sets: dict[str, Any] | None = None
        self._ring_index = 0
        self.last_frame = -1
        self.frames_done = 0
        self.frames_lost = 0
        # frames stepped without sending their commands: a newer frame was already waiting (see _run_frame)
        self.frames_unsent = 0
        self.swaps: list[dict] = []
        self._step_us = np.full(_TIMING_RING, np.nan)
        self._loop_us = np.full(_TIMING_RING, np.nan)
        # per frame: received -> step (decode, install), encode, put, and the slopes' transit from the bench
        # (wall clocks, so one host or synchronised hosts)
        self._stage_us = np.full((_TIMING_RING, 4), np.nan)
        fc = cfg.fastloop
        self._max_abs_slope = fc.max_abs_slope_nm
        self._gate = FrameGate(fc.frame_window, fc.resync_frames)
        self._watchdog = DivergenceWatchdog(fc.divergence_factor, fc.divergence_frames,
                                            watch_frames=max(fc.divergence_watch_frames, fc.divergence_frames))
        self._last_good: tuple[Any, str, int] | None = None  # (controller, kind, version) before the last swap
        self.reverts: list[dict] = []
        self._sx = np.empty((self.n, self.n))
        self._sy = np.empty((self.n, self.n))
        # the commands message is packed into one buffer made once (Zenoh copies it at the put), in the
        # float type the slopes came in: float32 from a free-running bench (half the bytes to encrypt and
        # send; 1e-7 relative, far below the mirrors' resolution), float64 in lockstep (bit-exact runs)
        n_act = int(self.loop.dm_chain.woofer.n_actuators)
        self._commands = {np.dtype(dt): wire.CommandsEncoder(self.n, n_act, dt) for dt in (np.float32, np.float64)}
        self._rate_t0 = time.perf_counter()
        self._rate_f0 = 0
        self.rate_hz = 0.0
        self._calibration: tuple[Any, int, str] | None = None  # (PokeSession, first frame, failure) of the last one

    @staticmethod
    def _version_of(controller) -> int:
        cs = getattr(controller, "coefficients", None)
        return int(cs.version) if cs is not None else -1

    # ------------------------------------------------------------------ zenoh
    def setup(self) -> None:
        k = self.keys
        self.sub_slopes = ring_subscriber(self.session, k.slopes, capacity=self.cfg.fastloop.slopes_queue_frames)
        self.pub_commands = declare_publisher(self.session, k.commands, "loop")
        self.pub_ack = declare_publisher(self.session, k.coefficients_ack, "control")
        self.pub_watchdog = declare_publisher(self.session, k.telemetry("watchdog"), "control")
        for name in ("controller", "gain", "leak", "loop", "auto", "calibrate"):
            self.add_queryable(k.control(name), self._make_control_handler(name))
        self.add_subscription(k.coefficients, self._on_coefficients)
        self._await_publisher()

    def _spawn_publisher(self, n_woofer: int) -> None:
        """The telemetry ring and the process that publishes it (see the module docstring)."""
        from services import telemetry_publisher

        layout = RingLayout(self.cfg.telemetry.ring_frames, self.n, n_woofer)
        self.ring = TelemetryRing.create(layout, f"pfc-{self.cfg.zenoh.loop}-telemetry")
        self._publisher = telemetry_publisher.spawn(self.cfg, self.ring)

    def _await_publisher(self) -> None:
        """Wait until the publisher has its session (it was spawned in ``__init__``)."""
        from services import telemetry_publisher

        layout = self.ring.layout
        if not telemetry_publisher.wait_ready(self.ring, self._publisher, _PUBLISHER_START_S, self.stop):
            self.log.error("telemetry publisher did not start (exit %s); the loop runs without telemetry",
                           self._publisher.poll())
            return
        self.log.info("telemetry publisher up (pid %d, ring of %d frames, %.0f MB)",
                      self._publisher.pid, layout.capacity, layout.nbytes / 2**20)

    def _worker_reply(self, timeout_s: float, *, defaults: bool = False):
        """The coefficient worker's next reply to a check, or None after ``timeout_s``.

        The defaults message, whenever it comes, is kept aside; with ``defaults``
        the wait ends as soon as they are in (and returns None).
        """
        conn = self._worker_conn
        deadline = time.monotonic() + timeout_s
        while not (defaults and self._default_sets is not None):
            if not conn.poll(max(deadline - time.monotonic(), 0.0)):  # a select(): the GIL is free meanwhile
                return None
            reply = conn.recv()
            if reply[0] != "defaults":
                return reply
            self._default_sets = reply[1]
        return None

    def _default_set(self, kind: str):
        """The default coefficient set of ``kind`` (waits, off the loop's GIL, while it is still being made)."""
        if self._default_sets is None:
            try:
                if self._worker_reply(_DEFAULT_DESIGN_WAIT_S, defaults=True) is not None:
                    raise ValueError("the coefficient worker answered out of turn")
            except (EOFError, OSError):
                self._default_sets = {"error": "the coefficient worker died"}
            if self._default_sets is None:
                raise ValueError(f"the default {kind} coefficient set is still being designed; try again")
        if "error" in self._default_sets:
            raise ValueError(f"the default {kind} coefficient set could not be designed: {self._default_sets['error']}")
        return self._default_sets[kind]

    def _checked_coefficients(self, payload: bytes):
        """Decode and validate a coefficient set in the worker process (here if the worker is gone)."""
        if self._worker.is_alive():
            try:
                if self._default_sets is None:
                    # the worker answers in turn: its default sets first (designed at start-up; on a cold
                    # checkout, compiling as it goes, >10 s); the check's own budget starts once they are in
                    self._worker_reply(_DEFAULT_DESIGN_WAIT_S, defaults=True)
                self._worker_conn.send_bytes(payload)
                reply = self._worker_reply(_CHECK_WAIT_S)
            except (EOFError, OSError, BrokenPipeError):
                reply = ("gone",)
            if reply is None:
                raise wire.WireError("timeout", f"the coefficient check took more than {_CHECK_WAIT_S:g} s")
            if reply[0] == "ok":
                return reply[1]  # validated in the worker; unpickling keeps the mark the controllers check
            if reply[0] == "rejected":
                raise wire.WireError(reply[1], reply[2])
        self.log.warning("coefficient worker not running (exit %s): checking the set on the control thread",
                         self._worker.exitcode)
        return wire.decode_coefficients(payload, n=self.n, delay_frames=self.delay)

    def close(self) -> None:
        self.stop.set()
        if self._worker.is_alive():
            self._worker.terminate()
            self._worker.join(2.0)
        p = self._publisher
        if p is not None and p.poll() is None:
            p.terminate()  # it drains what is left in the ring, then exits
            try:
                p.wait(3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(2.0)
        super().close()
        if self.ring is not None:
            self.ring.close()
            self.ring = None

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        s = super().status()
        recent = np.arange(self.frames_done - _STATUS_WINDOW, self.frames_done + 1) % _TIMING_RING
        st = self._step_us[recent]
        st = st[~np.isnan(st)]
        lt = self._loop_us[recent]
        lt = lt[~np.isnan(lt)]
        ring = self.ring
        p = self._publisher
        s.update(
            frame=self.last_frame,
            frames=self.frames_done,
            frames_lost=self.frames_lost,
            frames_unsent=self.frames_unsent,
            epoch=self._gate.epoch,
            epochs=self._gate.epochs,
            frame_rate_hz=round(self.rate_hz, 2),
            kernel_warm_up_s=round(self.warm_up_s, 3),
            wait=self.wait_mode,
            controller=self.controller_kind,
            version=self.version,
            auto=self.auto,
            loop_closed=bool(getattr(self.loop, "loop_closed", True)),
            gain=self.integrator.gain,
            leak=self.integrator.leak,
            telemetry_dropped=int(ring.header[_H["dropped"]]) if ring is not None else 0,
            telemetry_thinned=int(ring.header[_H["thinned"]]) if ring is not None else 0,
            telemetry_backlog=int(ring.header[_H["written"]] - ring.header[_H["read"]]) if ring is not None else 0,
            telemetry_publisher=("running" if p is not None and p.poll() is None
                                 else f"exited ({p.poll()})" if p is not None else "none"),
            telemetry_publisher_pid=p.pid if p is not None else None,
            coefficient_worker="running" if self._worker.is_alive() else f"exited ({self._worker.exitcode})",
            coefficient_worker_pid=self._worker.pid,
            step_us_p50=float(np.percentile(st, 50)) if st.size else None,
            step_us_p99=float(np.percentile(st, 99)) if st.size else None,
            recv_to_publish_us_p50=float(np.percentile(lt, 50)) if lt.size else None,
            recv_to_publish_us_p99=float(np.percentile(lt, 99)) if lt.size else None,
            **self._stage_percentiles(recent),
            swaps=self.swaps[-20:],
            swaps_total=len(self.swaps),
            reverts=self.reverts[-20:],
            watching_swap=self._watchdog.watching,
            coefficient_versions={k: int(v.version) for k, v in self.latest.items()},
        )
        return s

    def _stage_percentiles(self, recent: np.ndarray) -> dict:
        out = {}
        for j, name in enumerate(("decode", "encode", "put", "slopes_transit")):
            v = self._stage_us[recent, j]
            v = v[~np.isnan(v)]
            out[f"{name}_us_p50"] = float(np.percentile(v, 50)) if v.size else None
            out[f"{name}_us_p99"] = float(np.percentile(v, 99)) if v.size else None
        return out

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        """The pacer, then the frame (decode, step, commands, telemetry hand-off), until stopped."""
        self._enter_frame_path()
        stop = self.stop
        while not stop.is_set():
            sample, t_recv = self._wait_for_slopes()
            if sample is not None:
                self._run_frame(sample, t_recv)

    def _enter_frame_path(self) -> None:
        """Make the calling thread the loop's: short GIL slices, no garbage collection pauses, real time."""
        # the default 5 ms switch interval would let the control thread keep the GIL for several frames
        sys.setswitchinterval(5e-5)
        # everything allocated so far lives as long as the process; a full collection would walk it mid-frame
        gc.collect()
        gc.freeze()
        self.enter_realtime()
        self.log.info("fast loop ready: N=%d, D=%d, controller %s, %s between frames, scheduling %s%s",
                      self.n, self.delay, self.controller_kind, self.wait_mode, self.realtime,
                      "" if self.cpu is None else f" on CPU {self.cpu}")

    def _wait_for_slopes(self):
        """The next slopes sample and its arrival time (perf ns), or ``(None, 0)`` once stopping.

        Paced (free clock): sleep until shortly before the next slopes are due,
        then poll. Spinning is a bare poll: a ``sched_yield`` between polls
        would hand the core to any runnable task for a whole time slice. The
        control thread still gets the GIL within the switch interval.
        """
        try_recv = self.sub_slopes.try_recv
        pending = self._pending
        stop = self.stop
        pacer = self._pacer
        nap = None if self.spin or pacer is not None else time.sleep
        sleep = time.sleep
        perf = time.perf_counter_ns
        installed = self._installed
        t_entry = perf()
        if pending:
            # the last frame's commands have just gone out: the most room there will be before the next
            self._install(self.last_frame + 1)
        while True:
            sample = try_recv()
            if sample is not None:
                t_recv = perf()
                if pacer is not None:
                    pacer.arrived(t_recv)
                return sample, t_recv
            if pending and self._room_to_install(perf(), t_entry):
                self._install(self.last_frame + 1)
            if installed:
                self._release_installed(perf())
            if stop.is_set():
                self._release_installed(None)
                return None, 0
            if pacer is not None:
                rest_ns = pacer.sleep_ns(perf())
                if rest_ns:
                    sleep(rest_ns / 1e9)
            elif nap is not None:
                nap(0)  # ~100 us with the default timer slack

    def _decode(self, sample) -> list:
        """The valid, trusted slopes among the arrived samples, oldest first (``wire.SlopesMsg`` each).

        Every sample is decoded and checked: a bad or untrusted one is counted and
        never hides a good frame that came with it.
        """
        newer = self.sub_slopes.try_recv()
        samples = [sample] if newer is None else [sample, newer]
        if newer is not None:
            while (more := self.sub_slopes.try_recv()) is not None:
                samples.append(more)
        msgs = []
        last = self.last_frame
        for s in samples:
            try:
                m = wire.decode_slopes(s.payload.to_bytes(), self.n, max_abs=self._max_abs_slope)
            except wire.WireError as exc:
                self.reject("slopes", exc)
                continue
            # each frame is judged after the last one taken, the ones of this batch included
            if not self._trusted(m.frame, m.epoch, last):
                continue
            if self._gate.restarted:
                msgs.clear()  # a new epoch: frames of the old stream that came with it are not stepped
            msgs.append(m)
            last = m.frame
        return msgs

    def _run_frame(self, sample, t_recv: int) -> None:
        """Decode, step, publish the commands and hand the frame to telemetry.

        When several frames are waiting (the loop was held up), each is stepped in
        order, so that the controller's history (the predictor's state, the POL
        modes the wind ID fits) has no hole, but only the newest one's commands
        are sent: the older ones' would reach the bench after their deadline, and
        sending them would delay the newest by an encode and a put. The bench counts
        those frames' commands as missing; ``frames_unsent`` counts them here.
        """
        msgs = self._decode(sample)
        if len(msgs) > _BACKLOG_UNJUDGED:
            # the mirrors missed the commands of all but the newest: the residual of the catch-up is the
            # stall's, not the controller's (seen in a soak: an 80 ms stall, then a false "divergence")
            self._watchdog.interrupt(len(msgs) - 1)
        for msg in msgs[:-1]:
            self._step_frame(msg, t_recv, send=False)
        if msgs:
            self._step_frame(msgs[-1], t_recv, send=True)
        if self._turn_wanted:
            self._frame_out.set()  # the control thread's turn (_control_turn): the loop is about to idle

    def _step_frame(self, msg, t_recv: int, send: bool) -> None:
        frame = msg.frame
        if self.last_frame >= 0 and frame > self.last_frame + 1:
            lost = frame - self.last_frame - 1
            self.frames_lost += lost
            # a predictor that missed frames mispredicts for a while: that is not the controller diverging
            self._watchdog.interrupt(lost)
        self.log.frame = frame
        perf = time.perf_counter_ns
        t0 = perf()
        transit_us = (time.time_ns() - msg.t_ns) / 1e3 - (t0 - t_recv) / 1e3
        try:
            if msg.sx.dtype == np.float64:
                out = self.loop.step(msg.sx, msg.sy)
            else:
                # float32 on the wire: widened once here (~1 us), not cast inside every stage of the step
                np.copyto(self._sx, msg.sx)
                np.copyto(self._sy, msg.sy)
                out = self.loop.step(self._sx, self._sy)
        except (ValueError, ArithmeticError) as exc:
            # what the loop refuses (it raises before changing its state) costs this frame, not the run
            self.reject("slopes", wire.WireError("invalid", f"frame {frame}: {exc}"))
            return
        t1 = perf()
        self.last_frame = frame
        self.frames_done += 1
        if send:
            payload = self._commands[msg.sx.dtype].encode(
                frame, out.woofer_command, out.tweeter_command, out.tip_tilt_command,
                t_slopes_ns=msg.t_ns, controller=self.controller_kind, version=self.version, epoch=msg.epoch,
            )
            t_enc = perf()
            self.pub_commands.put(payload)
            t2 = perf()
            i = self.frames_done % _TIMING_RING
            self._step_us[i] = (t1 - t0) / 1e3
            self._loop_us[i] = (t2 - t_recv) / 1e3
            self._stage_us[i, 0] = (t0 - t_recv) / 1e3
            self._stage_us[i, 1] = (t_enc - t1) / 1e3
            self._stage_us[i, 2] = (t2 - t_enc) / 1e3
            self._stage_us[i, 3] = transit_us
        else:
            t2 = t1
            self.frames_unsent += 1
        self._hand_off(frame, msg.epoch, out, msg.t_ns, (t1 - t0) / 1e3, (t2 - t_recv) / 1e3, msg.sx, msg.sy)
        r = out.residual_modes
        if self._watchdog.observe(float(np.vdot(r, r).real)):
            self._revert(frame)
        if self.frames_done % 256 == 0:
            now = time.perf_counter()
            if now - self._rate_t0 >= 1.0:
                self.rate_hz = (self.frames_done - self._rate_f0) / (now - self._rate_t0)
                self._rate_t0, self._rate_f0 = now, self.frames_done

    def _trusted(self, frame: int, epoch: int, last: int) -> bool:
        """Frame-number and epoch rules (:mod:`services.frame_trust`) after frame ``last``; a rejected frame is counted."""
        refused = self._gate.check(frame, last, epoch)
        if refused is None:
            if self._gate.restarted:
                if self._gate.epochs > 1:
                    self.log.warning("the bench restarted (epoch %d): frames count again from %d", epoch, frame)
                    self._watchdog.interrupt()
                self.last_frame = -1  # a new stream: no gap to count
                return True
            if last >= 0 and frame > last + self._gate.window:
                self.log.warning("frames jumped from %d to %d: taken as a gap", last, frame)
            return True
        self.reject("slopes", wire.WireError(*refused))
        return False

    def _hand_off(self, frame: int, epoch: int, out, t_slopes_ns: int, step_us: float, loop_us: float,
                  sx: np.ndarray | None = None, sy: np.ndarray | None = None) -> None:
        """Copy the frame's telemetry into the ring (the publisher process takes it from there).

        ``sx``, ``sy``: the frame's measured slopes, from which the publisher rebuilds the POL
        slopes (``telemetry/pol_slopes``); copied only while someone subscribes to those.
        """
        ring = self.ring
        if ring is None:
            return
        index = self._ring_index
        ints, floats, residual, pol, woofer, tweeter, tip_tilt = ring.slot(index)
        np.copyto(residual, out.residual_modes)
        np.copyto(pol, out.pol_modes)
        np.copyto(woofer, out.woofer_command)
        np.copyto(tweeter, out.tweeter_command)
        np.copyto(tip_tilt, out.tip_tilt_command)
        ints[:] = (frame, _KIND_CODE.get(self.controller_kind, -1), self.version, t_slopes_ns, time.time_ns(),
                   out.loop_closed, self.frames_lost, sum(self.rejects.values()) if self.rejects else 0, epoch)
        floats[:] = (step_us, loop_us, self.integrator.gain, self.integrator.leak)
        if sx is not None:
            ring.put_slopes(index, frame, sx, sy, out.tip_tilt_residual, out.tip_tilt_state)
        ring.commit(index)
        self._ring_index = index + 1

    def _revert(self, frame: int) -> None:
        """The controller installed last diverged: put the one before it back, and say so."""
        bad = {"controller": self.controller_kind, "version": self.version}
        if self._last_good is None:
            self.log.error("divergence after the swap to %s v%d, and no previous controller to return to",
                           bad["controller"], bad["version"])
            return
        ctrl, kind, version = self._last_good
        self._last_good = None
        self.loop.set_controller(ctrl, bumpless=True)
        self.controller_kind, self.version = kind, version
        event = {"frame": frame + 1, "reverted_from": bad, "controller": kind, "version": version}
        self.reverts.append(event)
        self.swaps.append({"what": "revert", "frame": frame + 1, "controller": kind, "version": version})
        self.log.warning("divergence: %s v%d made the residual run away; back to %s v%d from frame %d",
                         bad["controller"], bad["version"], kind, version, frame + 1)
        try:
            self.pub_watchdog.put(wire.encode_telemetry(
                "watchdog", frame + 1, controller=kind, version=version,
                reverted_from_controller=bad["controller"], reverted_from_version=bad["version"]))
        except Exception as exc:  # noqa: BLE001 - the report must not take the loop down
            self.log.warning("could not publish the watchdog event: %s", exc)

    def _install(self, frame: int) -> None:
        """Apply every staged change; ``frame`` is the first one computed with it."""
        while self._pending:
            ch = self._pending.popleft()
            swaps_controller = ch.what in ("controller", "coefficients", "gain", "leak")
            previous = (self.loop.controller, self.controller_kind, self.version)
            try:
                ch.apply()
            except Exception as exc:  # noqa: BLE001 - keep running on the previous state
                self.log.error("could not install %s: %s", ch.what, exc)
                ch.frame = -2
                ch.done.set()
                continue
            if swaps_controller:
                self.controller_kind, self.version = ch.controller, ch.version
                self._last_good = previous
                self._watchdog.arm()
            else:
                self._watchdog.disarm()  # the operator changed the loop itself (open / close)
            ch.frame = frame
            self.swaps.append({"what": ch.what, "frame": frame, "controller": ch.controller, "version": ch.version})
            self._installed.append(ch)
            self._installed_after, self._installed_ns = self.frames_done, time.perf_counter_ns()

    def _room_to_install(self, now_ns: int, t_entry_ns: int) -> bool:
        """Whether a change staged while the loop waits may go in now, rather than after the next frame.

        An install costs the frame after it ~50-100 us (the controller's arrays swapped in, its
        first step on cold caches): done just before the frame arrives, it made the install's frame
        late at 2 kHz. Free-running, it goes in now if the next frame is at least
        ``_INSTALL_ROOM_NS`` away or no frames come; in lockstep, if none has come for
        ``_INSTALL_IDLE_NS``. Otherwise it waits for the next frame's commands to go out.
        """
        pacer = self._pacer
        if pacer is None:
            return now_ns - t_entry_ns > _INSTALL_IDLE_NS
        room = pacer.room_ns(now_ns)
        return room is None or room > _INSTALL_ROOM_NS

    def _release_installed(self, now_ns: int | None) -> None:
        """Wake the control threads of installed changes once the frame they went in for is out.

        Woken at the install, the control thread would take the interpreter for its log line and
        reply in the middle of that frame; between frames the wait has the time. With no frame
        coming (a paused bench) they are released after ``_RELEASE_AFTER_NS``; ``now_ns`` None
        releases at once (stopping).
        """
        if not self._installed:
            return
        if now_ns is not None and self.frames_done <= self._installed_after \
                and now_ns - self._installed_ns < _RELEASE_AFTER_NS:
            return
        for ch in self._installed:
            ch.done.set()  # the control thread logs it: a log line is a write the frame need not wait for
        self._installed.clear()

    # ------------------------------------------------------------------ control thread
    def _control_turn(self) -> None:
        """Start control work just after a frame's commands are out, when the loop is idle for most of a period.

        The control thread shares the interpreter with the loop: a coefficient
        set's unpickling and controller build (0.1-0.4 ms), or a status
        reply, started just before slopes arrive would hold them up to the
        switch interval. With a free-running bench the next frame is then
        most of a period away; with none running the wait ends after two
        periods.
        """
        if self._pacer is None:
            return  # lockstep: frames come when the bench has the commands, no period to keep
        # woken by the loop at the end of its next frame (_run_frame): polling for it instead, every
        # 50 us, took the interpreter from the frame each time
        self._frame_out.clear()
        self._turn_wanted = True
        try:
            self._frame_out.wait(2 * self._pacer.period_ns / 1e9)
        finally:
            self._turn_wanted = False

    def _stage(self, ch: _Change) -> _Change:
        self._pending.append(ch)
        if not ch.done.wait(_INSTALL_TIMEOUT_S):
            ch.frame = -1
        elif ch.frame >= 0:
            self.log.info("installed %s: controller %s, version %d, from frame %d", ch.what, ch.controller,
                          ch.version, ch.frame)
        return ch

    def _reply(self, request: str, ch: _Change | None = None, *, applied: bool = True, reason: str = "") -> bytes:
        if ch is not None and ch.frame < 0:
            applied = False
            reason = reason or "not installed (loop busy or install failed); previous state kept"
        return wire.encode_reply(
            wire.ControlReply(
                request=request,
                applied=applied,
                reason=reason,
                frame=ch.frame if ch is not None else -1,
                controller=ch.controller if ch is not None and applied else self.controller_kind,
                version=ch.version if ch is not None and applied else self.version,
            )
        )

    def _rejected(self, request: str, exc: Exception) -> bytes:
        self.reject(request, exc)
        return self._reply(request, applied=False, reason=str(exc))

    def _make_control_handler(self, name: str):
        def handler(query) -> bytes:
            try:
                req = wire.decode_request(query.payload, name)
            except wire.WireError as exc:
                return self._rejected(name, exc)
            try:
                return self._handle(name, req)
            except (ValueError, wire.WireError) as exc:
                return self._rejected(name, wire.WireError("invalid", str(exc)))

        return handler

    def _build_controller(self, kind: str, cs):
        """A controller for a checked set, stepped once here (then reset): the loop's first frame with it
        then finds its arrays paged in and warm instead of paying for that at the swap."""
        ctrl = self.assembly.build_controller(self.cfg, kind, coefficients=cs)
        ctrl.step(np.zeros(self.grid.half_shape, dtype=complex))
        ctrl.reset()
        return ctrl

    def _integrator_controller(self, icfg: IntegratorConfig):
        """The integrator of ``icfg``, if the loop keeps ``fastloop.gain_margin`` with it (else ValueError)."""
        def build(gain: float):
            ic = icfg.model_copy(update={"gain": gain})
            return self.assembly.build_controller(
                self.cfg.model_copy(update={"controller": self.cfg.controller.model_copy(update={"integrator": ic})}),
                "integrator")

        margin = self.cfg.fastloop.gain_margin
        radius = build(icfg.gain * margin).stability_radius()
        if radius >= 1.0:
            # the exact closed loop (this delay, the FTR's per-mode gains) at margin x the gain
            raise ValueError(
                f"integrator gain {icfg.gain:g}, leak {icfg.leak:g} with a {self.delay}-frame delay: the loop would "
                f"be unstable at {margin:g} x that gain (pole at |z| = {radius:.3f}); refused")
        return build(icfg.gain)

    def _integrator_change(self, what: str, icfg: IntegratorConfig) -> _Change:
        ctrl = self._integrator_controller(icfg)

        def apply() -> None:
            self.loop.set_controller(ctrl, bumpless=True)
            self.integrator = icfg

        return _Change(what, apply, "integrator", -1)

    def _calibrate(self, req) -> bytes:
        """``control/calibrate``: start the poke plan, report on it, or cancel it (docs/CALIBRATION.md).

        The session runs in the loop's thread (:meth:`pfc_core.loop.FastLoop.start_calibration`:
        the loop opens, its outputs carry the pokes, its state comes back when the plan ends);
        this thread only stages it and, once it is done, decodes nothing more than the sums the
        session kept. ``result`` replies with a ``calibration`` message.
        """
        cal = self._calibration
        if req.action == "result":
            if cal is None:
                return wire.encode_calibration("idle", reason="no calibration was started")
            session, first_frame, failed = cal
            common = {"frames_done": min(session.frame, session.total_frames), "frames_total": session.total_frames,
                      "plan": session.plan.to_dict(), "tip_tilt": session.tip_tilt, "first_frame": first_frame}
            if failed:
                return wire.encode_calibration("failed", reason=failed, **common)
            if not session.done:
                return wire.encode_calibration("running", **common)
            responses, spares = session.responses()
            return wire.encode_calibration("done", responses=responses, spares=spares,
                                           aperture=self.assembly.build_aperture(self.cfg), **common)
        if req.action == "cancel":
            if cal is None or cal[0].done or cal[2]:
                return self._reply("calibrate", applied=False, reason="no calibration is running")
            ch = self._stage(_Change("calibrate", self.loop.stop_calibration, self.controller_kind, self.version))
            if ch.frame >= 0:
                self._calibration = (cal[0], cal[1], "cancelled by the operator")
            return self._reply("calibrate", ch, reason="cancelled; the loop's state is restored")
        if self.loop.calibrating:
            raise ValueError("a calibration is already running (`pfc calibrate` follows it; cancel it first)")
        done = self.frames_done
        deadline = time.monotonic() + 1.0
        while self.frames_done == done and time.monotonic() < deadline:
            time.sleep(0.005)
        if self.frames_done == done:
            raise ValueError("the loop is not running: no slopes arrived in the last second (is the bench up?)")
        from pfc_core.calibration import PokeSession

        cfg = self.cfg
        if req.code_spread is not None:
            cfg = cfg.model_copy(update={"calibration": cfg.calibration.model_copy(
                update={"code_spread": req.code_spread})})
        session = PokeSession(self.assembly.poke_plan(cfg), tip_tilt=self.loop.tip_tilt_mirror)
        ch = self._stage(_Change("calibrate", lambda: self.loop.start_calibration(session), self.controller_kind,
                                 self.version))
        if ch.frame >= 0:
            self._calibration = (session, ch.frame, "")
            self.log.info("calibration: %d modes poked over %d frames from frame %d", session.n_modes,
                          session.total_frames, ch.frame)
        return self._reply("calibrate", ch, reason=f"{session.n_modes} modes over {session.total_frames} frames")

    def _handle(self, name: str, req) -> bytes:
        if name == "calibrate":
            return self._calibrate(req)
        if self.loop.calibrating and name in ("loop", "controller", "gain", "leak", "auto"):
            raise ValueError("a calibration has the mirrors: wait for it (or `pfc calibrate` cancel) and ask again")
        if name == "auto":
            return self._set_auto(req.state == "on")
        if name == "loop":
            closing = req.state == "close"
            fn = self.loop.close_loop if closing else self.loop.open_loop
            ch = self._stage(_Change("loop", fn, self.controller_kind, self.version))
            return self._reply("loop", ch)
        if name in ("gain", "leak"):
            values = self.integrator.model_dump()
            values[name] = req.value
            try:
                icfg = IntegratorConfig(**values)
            except Exception as exc:  # pydantic ValidationError: name the field
                msg = exc.errors()[0]["msg"] if hasattr(exc, "errors") else str(exc)
                raise ValueError(f"{name} {req.value}: {msg}") from None
            if self.controller_kind != "integrator":
                self._integrator_controller(icfg)  # refused now, not at the next swap
                # remembered for the next swap to the integrator
                self.integrator = icfg
                return self._reply(name, applied=True, reason="stored; the integrator is not running, used when swapped in")
            return self._reply(name, self._stage(self._integrator_change(name, icfg)))
        # controller selection: the operator's choice, which pins the controller
        kind = req.controller
        if kind == "integrator":
            ch = self._stage(self._integrator_change("controller", self.integrator))
        else:
            cs = self.latest.get(kind)
            if cs is None and kind not in DESIGNED_KINDS:
                # a learned kind has no set the configuration alone makes
                return self._reply("controller", applied=False,
                                   reason=f"no {kind} coefficient set received yet: the wind ID trains one "
                                          "with windid.judge, or put one made by `pfc design lmmse`")
            cs = cs or self._default_set(kind)
            ctrl = self._build_controller(kind, cs)
            ch = self._stage(_Change("controller", lambda: self.loop.set_controller(ctrl, bumpless=True), kind,
                                     self._version_of(ctrl)))
        if ch.frame >= 0 and self.auto:
            self.auto = False
            self.log.info("controller %s pinned by the operator: wind-ID sets are kept, not installed, until "
                          "`pfc auto on`", kind)
        return self._reply("controller", ch)

    def _set_auto(self, on: bool) -> bytes:
        """``pfc auto on|off``; back to auto, the wind ID's newest set (if any) goes in at once."""
        self.auto = on
        if not on:
            return self._reply("auto", applied=True, reason="controller pinned: wind-ID sets are kept, not installed")
        proposals = [cs for kind, cs in self.latest.items() if kind in COEFFICIENT_KINDS]
        newest = max(proposals, key=lambda cs: cs.version, default=None)
        if newest is None or (newest.kind == self.controller_kind and newest.version == self.version):
            return self._reply("auto", applied=True, reason="automatic: the wind ID's next set goes in")
        ctrl = self._build_controller(newest.kind, newest)
        ch = self._stage(_Change("coefficients", lambda: self.loop.set_controller(ctrl, bumpless=True), newest.kind,
                                 int(newest.version)))
        return self._reply("auto", ch, reason=f"automatic: the wind ID's set version {newest.version} installed"
                           if ch.frame >= 0 else "")

    def _on_coefficients(self, sample) -> None:
        try:
            cs = self._checked_coefficients(sample.payload.to_bytes())
            if cs.version <= self.wire_version:
                raise wire.WireError("stale", f"version {cs.version} is not newer than {self.wire_version}")
            ctrl = self._build_controller(cs.kind, cs)
        except Exception as exc:  # noqa: BLE001 - anything wrong with the set is a rejection
            if not isinstance(exc, wire.WireError):
                exc = wire.WireError("invalid", f"{type(exc).__name__}: {exc}")
            self.reject("coefficients", exc)
            self.pub_ack.put(self._reply("coefficients", applied=False, reason=str(exc)))
            return
        self.wire_version = int(cs.version)
        self.latest[cs.kind] = cs
        if not self.auto:
            self.pub_ack.put(self._reply(
                "coefficients", applied=False,
                reason=f"kept, not installed: the operator pinned the controller ({self.controller_kind}); "
                       "`pfc auto on` hands it back"))
            return
        ch = self._stage(
            _Change("coefficients", lambda: self.loop.set_controller(ctrl, bumpless=True), cs.kind, int(cs.version))
        )
        self.pub_ack.put(self._reply("coefficients", ch))


def serve(cfg: PfcConfig, args) -> int:  # noqa: ARG001 - uniform serve-target signature
    """Entry point of ``pfc serve fastloop``."""
    return FastLoopService(cfg).main()
