"""`pfc serve fastloop`: the real-time loop as a process on the Zenoh network.

All numerics come from ``pfc_core`` through :mod:`services.assembly` (the same
``FastLoop`` the offline runner uses); this module only moves bytes and
decides *when* things happen.

Threads
-------
main (the loop)
    Polls ``try_recv()`` of the slopes ``RingChannel`` (taking the freshest
    if several are queued), decodes, installs any staged change, steps the
    loop, publishes the commands, hands a copy of what telemetry needs to a
    bounded queue (dropped and counted when full), and goes back to polling.
    With a free-running bench it sleeps until shortly before the next slopes
    are expected, spins (yielding the CPU, ``os.sched_yield``) for at most
    ``_SPIN_MAX_NS``, then polls in short sleeps; in lockstep it polls with
    ``time.sleep(0)`` (a ~100 us nap) as before.
control (``Service`` base)
    Answers ``control/controller|gain|leak|loop`` and ``status/fastloop``
    queries and receives ``control/coefficients`` puts. It decodes and
    validates, BUILDS the new controller, stages it and waits (<= 2 s) for the
    main thread to install it between two frames; the reply (or, for a
    coefficient set, an acknowledgement on ``control/coefficients/ack``) carries
    the first frame computed with the change and the version in force.
    A rejected request leaves the running state untouched; it is counted.
telemetry
    Encodes and publishes ``telemetry/residual|pol|commands|timing|state``
    with the decimation of ``cfg.telemetry``.

Policy for coefficient sets: a valid set (right grid and delay, stable,
version newer than the last received) is installed at once as the running
controller of its kind (``pfc`` or ``dc-lqg``) -- publishing a set is the
wind ID's way of hot-swapping -- and is kept for later ``pfc swap`` requests.
"""

from __future__ import annotations

import collections
import gc
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from services import wire
from services.config import IntegratorConfig, PfcConfig
from services.transport import Service, declare_publisher, ring_subscriber, tight_timers

__all__ = ["FastLoopService", "serve"]

_INSTALL_TIMEOUT_S = 2.0
_TIMING_RING = 8192
#: free clock: start spinning for the next slopes this long before they are expected (tick +
#: the 25th percentile of the recent tick -> receive delays; the wake-up after a sleep is exact
#: to ~50 us once the timer slack is tight, see transport.tight_timers)
_SPIN_GUARD_NS = 100_000
#: frames between two updates of the expected tick -> receive delay
_EXPECT_EVERY = 256
#: free clock: spin at most this long per frame; after that wait in short sleeps (a loop
#: spinning for late slopes takes the core the late bench needs)
_SPIN_MAX_NS = 150_000
#: free clock: the short sleep once the spin budget is spent
_NAP_NS = 50_000
#: the telemetry thread stops this long before the loop starts spinning for the next frame
_TELEMETRY_MARGIN_NS = 50_000
_FOREVER_NS = 1 << 62
#: POL frames per telemetry message (see :class:`_PolBlock`)
POL_BLOCK_FRAMES = 8
#: timings the status percentiles are taken over (cheap enough for the control thread)
_STATUS_WINDOW = 2048


@dataclass
class _Change:
    """A validated, fully built change waiting for a frame boundary."""

    what: str
    apply: Callable[[], None]
    controller: str
    version: int
    done: threading.Event = field(default_factory=threading.Event)
    frame: int = -1


class _PolBlock:
    """POL frames waiting to go out as one telemetry block (owned by the telemetry thread)."""

    def __init__(self, capacity: int, half_shape: tuple[int, int]):
        self.capacity = capacity
        self.modes = np.empty((capacity, *half_shape), dtype=np.complex128)
        self.frames = np.empty(capacity, dtype=np.int64)
        self.rms = np.empty(capacity)
        self.count = 0
        self.header = ("", -1)

    def add(self, frame: int, kind: str, version: int, modes: np.ndarray, rms_nm: float) -> None:
        i = self.count
        self.modes[i] = modes
        self.frames[i] = frame
        self.rms[i] = rms_nm
        self.header = (kind, version)
        self.count = i + 1

    def encode(self) -> bytes:
        k = self.count
        return wire.encode_telemetry_block(
            "pol", self.frames[:k], controller=self.header[0], version=self.header[1],
            arrays={"modes": self.modes[:k]}, per_frame_fields={"rms_nm": self.rms[:k]},
        )


class FastLoopService(Service):
    """Fast-loop process: ``FastLoopService(cfg).main()``."""

    #: free-running bench: sleep between frames until the spin window (True), or stay awake,
    #: yielding the CPU, all the time (False). Awake makes the frame's own work 2-5x faster on
    #: this VM (benchmarks/paced_cost.py: decode / encode / put right after a 1 ms sleep), but
    #: a loop that takes a whole core leaves the bench, Zenoh's threads, the wind ID and the
    #: recorder one core between them, and it was not better in the loop benchmark.
    sleep_between_frames = True

    def __init__(self, cfg: PfcConfig):
        super().__init__(cfg, "fastloop")
        if cfg.bench.clock == "free":
            # before the session opens: Zenoh's threads inherit it. Not in lockstep, whose
            # time.sleep(0) poll would then stop being a ~100 us nap and become a spin.
            tight_timers()
        # Not SCHED_FIFO: it cut the loop's p99 from ~60 to ~5 ms, but at 1 kHz the loop and its
        # threads take ~1 core, and as FIFO they starved the wind ID's worker, the recorder
        # and (spinning for late slopes) the bench (docs/BENCHMARKS.md, "Real-time loop").
        from services import assembly
        from pfc_core.fourier import FourierGrid

        self.assembly = assembly
        self.n = cfg.system.grid_size
        self.delay = cfg.system.delay_frames
        self.grid = FourierGrid(self.n)
        self.integrator = cfg.controller.integrator
        kind = cfg.controller.initial
        self.loop = assembly.build_fast_loop(cfg, kind)
        # Every layer count a swap can bring (the wind ID's sets, the bench's known wind, DC-LQG's
        # static layer alone) is built now, before the token: a kernel built during a hot swap
        # would hold the interpreter for milliseconds (cache) to seconds (first compile).
        most_layers = max(cfg.windid.max_layers, len(cfg.bench.atmosphere.layers)) + 1
        self.warm_up_s = self.loop.warm_up(layers=range(1, most_layers + 1))
        self.controller_kind = kind
        self.version = self._version_of(getattr(self.loop, "controller", None))
        self.latest: dict[str, Any] = {}  # kind -> last accepted CoefficientSet
        self.wire_version = -1  # newest coefficient version received on the wire
        self._pending: collections.deque[_Change] = collections.deque()
        self._telemetry_q: queue.Queue = queue.Queue(maxsize=256)
        self._telemetry_thread: threading.Thread | None = None
        # Telemetry is encoded and put only while the loop is not expecting slopes
        # (perf-clock ns): a telemetry put holding the GIL when a frame arrives
        # would delay that frame by up to the switch interval.
        self._quiet_until_ns = _FOREVER_NS
        self._published = threading.Event()
        self.last_frame = -1
        self.frames_done = 0
        self.frames_lost = 0
        self.frames_skipped = 0
        self.telemetry_dropped = 0
        self.swaps: list[dict] = []
        self._step_us = np.full(_TIMING_RING, np.nan)
        self._loop_us = np.full(_TIMING_RING, np.nan)
        # received -> step (decode, install), encode, put: where the frame's time goes besides the step
        self._stage_us = np.full((_TIMING_RING, 3), np.nan)
        self._rate_t0 = time.perf_counter()
        self._rate_f0 = 0
        self.rate_hz = 0.0

    @staticmethod
    def _version_of(controller) -> int:
        cs = getattr(controller, "coefficients", None)
        return int(cs.version) if cs is not None else -1

    # ------------------------------------------------------------------ zenoh
    def setup(self) -> None:
        k = self.keys
        self.sub_slopes = ring_subscriber(self.session, k.slopes, capacity=4)
        self.pub_commands = declare_publisher(self.session, k.commands, "loop")
        self.pub_ack = declare_publisher(self.session, k.coefficients_ack, "control")
        self.pub_tel = {s: declare_publisher(self.session, k.telemetry(s), "telemetry") for s in wire.TELEMETRY_STREAMS}
        for name in ("controller", "gain", "leak", "loop"):
            self.add_queryable(k.control(name), self._make_control_handler(name))
        self.add_subscription(k.coefficients, self._on_coefficients)
        self._telemetry_thread = threading.Thread(target=self._telemetry_loop, name="fastloop-telemetry", daemon=True)
        self._telemetry_thread.start()

    def close(self) -> None:
        self.stop.set()
        if self._telemetry_thread is not None:
            self._telemetry_thread.join(timeout=2.0)
        super().close()

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        s = super().status()
        recent = np.arange(self.frames_done - _STATUS_WINDOW, self.frames_done + 1) % _TIMING_RING
        st = self._step_us[recent]
        st = st[~np.isnan(st)]
        lt = self._loop_us[recent]
        lt = lt[~np.isnan(lt)]
        s.update(
            frame=self.last_frame,
            frames=self.frames_done,
            frames_lost=self.frames_lost,
            frames_skipped=self.frames_skipped,
            frame_rate_hz=round(self.rate_hz, 2),
            kernel_warm_up_s=round(self.warm_up_s, 3),
            controller=self.controller_kind,
            version=self.version,
            loop_closed=bool(getattr(self.loop, "loop_closed", True)),
            gain=self.integrator.gain,
            leak=self.integrator.leak,
            telemetry_dropped=self.telemetry_dropped,
            step_us_p50=float(np.percentile(st, 50)) if st.size else None,
            step_us_p99=float(np.percentile(st, 99)) if st.size else None,
            recv_to_publish_us_p50=float(np.percentile(lt, 50)) if lt.size else None,
            recv_to_publish_us_p99=float(np.percentile(lt, 99)) if lt.size else None,
            **self._stage_percentiles(recent),
            swaps=self.swaps[-20:],
            swaps_total=len(self.swaps),
            coefficient_versions={k: int(v.version) for k, v in self.latest.items()},
        )
        return s

    def _stage_percentiles(self, recent: np.ndarray) -> dict:
        out = {}
        for j, name in enumerate(("decode", "encode", "put")):
            v = self._stage_us[recent, j]
            v = v[~np.isnan(v)]
            out[f"{name}_us_p50"] = float(np.percentile(v, 50)) if v.size else None
            out[f"{name}_us_p99"] = float(np.percentile(v, 99)) if v.size else None
        return out

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        # A short switch interval bounds how long the telemetry/control threads
        # can keep the GIL from the loop (default 5 ms would be 5-10 frames).
        sys.setswitchinterval(2e-4)
        # A full garbage collection walks every object of the process (numpy, numba, Zenoh,
        # pydantic: ~130 000) and took 67 ms here, in the middle of some frame. Everything
        # allocated so far lives as long as the process: freeze it out of the collector.
        gc.collect()
        gc.freeze()
        self.log.info("fast loop ready: N=%d, D=%d, controller %s", self.n, self.delay, self.controller_kind)
        sub = self.sub_slopes
        pending = self._pending
        stop = self.stop
        sleep = time.sleep
        perf = time.perf_counter_ns
        dec = self.cfg.telemetry.decimation
        pol_dec = self.cfg.telemetry.pol_decimation
        # Free-running bench: the next slopes come one period after the bench's
        # tick of the last ones (their t_ns), so sleep until shortly before that
        # and spin only in the window (on 2 cores a loop spinning all the time
        # takes the core that Zenoh's I/O threads, the bench, the wind ID and the
        # recorder need). Lockstep: the next slopes follow our commands at once:
        # always poll.
        # The spin is try_recv + os.sched_yield(): the yield releases the GIL and
        # lets any runnable thread on this CPU (Zenoh's) go first, but the
        # process stays awake. time.sleep(0) is not a yield on Linux: it is a
        # ~100 us timed sleep (timer slack + wake-up), which alone doubled the
        # round trip (benchmarks/zenoh_floor.py).
        period_ns = int(1e9 / self.cfg.system.frame_rate_hz) if self.cfg.bench.clock == "free" else 0
        guard_ns = min(period_ns // 2, _SPIN_GUARD_NS)
        wake_ns = 0  # perf time until which the loop may sleep
        # Lockstep keeps its old poll: time.sleep(0), a ~100 us nap that leaves the
        # core to others (two lockstep test systems side by side with yielding
        # spinners took both cores and the bench missed its 0.5 s timeout).
        yield_cpu = os.sched_yield if period_ns else (lambda: sleep(0))
        nap = self.sleep_between_frames and period_ns > 0
        wall = time.time_ns
        delays = np.zeros(_EXPECT_EVERY, dtype=np.int64)  # tick (bench's t_ns) -> received, ns
        expect_ns = 0
        sx_buf = np.empty((self.n, self.n))
        sy_buf = np.empty((self.n, self.n))
        while not stop.is_set():
            sample = sub.try_recv()
            if sample is None:
                if pending:
                    self._install(self.last_frame + 1)
                if nap:
                    now = perf()
                    rest = wake_ns - now
                    if rest > 0:
                        sleep(rest / 1e9)
                        continue
                    if now - wake_ns > _SPIN_MAX_NS:
                        sleep(_NAP_NS / 1e9)
                        continue
                yield_cpu()
                continue
            t_recv = perf()
            newer = sub.try_recv()
            if newer is None:
                try:
                    msg = wire.decode_slopes(sample.payload.to_bytes(), self.n)
                except wire.WireError as exc:
                    self.reject("slopes", exc)
                    continue
            else:
                msg = self._freshest(sample, newer)
                if msg is None:
                    continue
            frame = msg.frame
            if period_ns:
                # the next slopes are due one period after this frame's tick (bench's
                # wall-clock stamp) plus the usual transport delay; clamped so a bad
                # stamp can't make the loop oversleep
                now_wall = wall()
                k = self.frames_done % _EXPECT_EVERY
                delays[k] = now_wall - msg.t_ns - (perf() - t_recv)
                if k == _EXPECT_EVERY - 1:
                    expect_ns = int(min(max(np.percentile(delays, 25), 0), period_ns // 2))
                ahead = msg.t_ns + period_ns + expect_ns - guard_ns - now_wall
                wake_ns = t_recv + min(max(ahead, 0), period_ns - guard_ns)
            if frame <= self.last_frame and frame != 0:
                self.reject("slopes", wire.WireError("stale", f"frame {frame} after {self.last_frame}"))
                continue
            if self.last_frame >= 0 and frame > self.last_frame + 1:
                self.frames_lost += frame - self.last_frame - 1
            if pending:
                self._install(frame)
            self.log.frame = frame
            t0 = perf()
            if msg.sx.dtype == np.float64:
                out = self.loop.step(msg.sx, msg.sy)
            else:
                # float32 on the wire; the loop's buffers are float64 (widening here is
                # ~1 us, a float32 step would cast inside every stage)
                np.copyto(sx_buf, msg.sx)
                np.copyto(sy_buf, msg.sy)
                out = self.loop.step(sx_buf, sy_buf)
            t1 = perf()
            payload = wire.encode_commands(
                frame,
                out.woofer_command,
                out.tweeter_command,
                out.tip_tilt_command,
                t_slopes_ns=msg.t_ns,
                controller=self.controller_kind,
                version=self.version,
            )
            t_enc = perf()
            self.pub_commands.put(payload)
            t2 = perf()
            # the telemetry thread may work until we start spinning for the next frame
            self._quiet_until_ns = wake_ns - _TELEMETRY_MARGIN_NS if period_ns else _FOREVER_NS
            self._published.set()
            self.last_frame = frame
            self.frames_done += 1
            i = self.frames_done % _TIMING_RING
            self._step_us[i] = (t1 - t0) / 1e3
            self._loop_us[i] = (t2 - t_recv) / 1e3
            self._stage_us[i, 0] = (t0 - t_recv) / 1e3
            self._stage_us[i, 1] = (t_enc - t1) / 1e3
            self._stage_us[i, 2] = (t2 - t_enc) / 1e3
            want = frame % dec == 0
            want_pol = frame % pol_dec == 0
            if want or want_pol:
                item = (
                    frame,
                    self.controller_kind,
                    self.version,
                    out.residual_modes.copy() if want else None,
                    (out.pol_modes if out.pol_modes is not None else out.residual_modes).copy() if want_pol else None,
                    (np.array(out.woofer_command), np.array(out.tweeter_command), np.array(out.tip_tilt_command))
                    if want
                    else None,
                    ((t1 - t0) / 1e3, (t2 - t_recv) / 1e3, msg.t_ns, time.time_ns()) if want else None,
                )
                try:
                    self._telemetry_q.put_nowait(item)
                except queue.Full:
                    self.telemetry_dropped += 1
            if self.frames_done % 256 == 0:
                now = time.perf_counter()
                if now - self._rate_t0 >= 1.0:
                    self.rate_hz = (self.frames_done - self._rate_f0) / (now - self._rate_t0)
                    self._rate_t0, self._rate_f0 = now, self.frames_done

    def _freshest(self, first, second):
        """Behind by several frames: use the newest valid one (garbage must not hide a good frame)."""
        samples = [first, second]
        while (more := self.sub_slopes.try_recv()) is not None:
            samples.append(more)
        msg = None
        for sample in samples:  # all decoded: every bad one is counted, the newest good one wins
            try:
                m = wire.decode_slopes(sample.payload.to_bytes(), self.n)
            except wire.WireError as exc:
                self.reject("slopes", exc)
                continue
            if msg is not None:
                self.frames_skipped += 1
            msg = m
        return msg

    def _install(self, frame: int) -> None:
        """Apply every staged change; ``frame`` is the first one computed with it."""
        while self._pending:
            ch = self._pending.popleft()
            try:
                ch.apply()
            except Exception as exc:  # noqa: BLE001 - keep running on the previous state
                self.log.error("could not install %s: %s", ch.what, exc)
                ch.frame = -2
                ch.done.set()
                continue
            if ch.what in ("controller", "coefficients", "gain", "leak"):
                self.controller_kind, self.version = ch.controller, ch.version
            ch.frame = frame
            self.swaps.append({"what": ch.what, "frame": frame, "controller": ch.controller, "version": ch.version})
            self.log.info("installed %s: controller %s, version %d, from frame %d", ch.what, ch.controller, ch.version, frame)
            ch.done.set()

    # ------------------------------------------------------------------ telemetry thread
    def _wait_quiet(self) -> None:
        """Return when the loop is between frames with time to spare (at most ~20 ms of waiting).

        A loop that never has a quiet window (overloaded) would make telemetry
        drop everything, the wind ID's POL included: once the queue is half
        full, telemetry goes out regardless.
        """
        q = self._telemetry_q
        for _ in range(20):
            if time.perf_counter_ns() < self._quiet_until_ns or self.stop.is_set() or 2 * q.qsize() > q.maxsize:
                return
            self._published.clear()
            if time.perf_counter_ns() < self._quiet_until_ns:
                return
            self._published.wait(0.001)

    def _flush_pol(self, blk: "_PolBlock") -> None:
        if blk.count:
            self._wait_quiet()
            self.pub_tel["pol"].put(blk.encode())
            blk.count = 0

    def _telemetry_loop(self) -> None:
        q = self._telemetry_q
        rms = self.grid.rms_from_modes
        blk = _PolBlock(POL_BLOCK_FRAMES, self.grid.half_shape)
        while not self.stop.is_set():
            try:
                item = q.get(timeout=0.05)
            except queue.Empty:
                self._flush_pol(blk)  # the loop is idle: don't sit on a partial block
                continue
            frame, kind, version, res, pol, cmds, timing = item
            quiet = self._wait_quiet
            try:
                if pol is not None:
                    # POL goes out every frame (the wind ID needs each one) in blocks of
                    # POL_BLOCK_FRAMES frames: one message instead of K for the network and
                    # for each subscriber; a block never mixes controllers or versions.
                    if blk.count and blk.header != (kind, version):
                        self._flush_pol(blk)
                    blk.add(frame, kind, version, pol, float(rms(pol)))
                    if blk.count == blk.capacity:
                        self._flush_pol(blk)
                if res is not None:
                    quiet()
                    self.pub_tel["residual"].put(
                        wire.encode_telemetry(
                            "residual", frame, controller=kind, version=version,
                            arrays={"modes": res}, rms_nm=float(rms(res)),
                        )
                    )
                if cmds is not None:
                    quiet()
                    self.pub_tel["commands"].put(
                        wire.encode_telemetry(
                            "commands", frame, controller=kind, version=version,
                            arrays={"woofer": cmds[0], "tweeter": cmds[1], "tip_tilt": cmds[2]},
                        )
                    )
                if timing is not None:
                    step_us, loop_us, t_slopes_ns, t_pub_ns = timing
                    quiet()
                    self.pub_tel["timing"].put(
                        wire.encode_telemetry(
                            "timing", frame, controller=kind, version=version,
                            step_us=step_us, recv_to_publish_us=loop_us,
                            t_slopes_ns=t_slopes_ns, t_commands_ns=t_pub_ns,
                        )
                    )
                    self.pub_tel["state"].put(
                        wire.encode_telemetry(
                            "state", frame, controller=kind, version=version,
                            loop_closed=bool(getattr(self.loop, "loop_closed", True)),
                            gain=self.integrator.gain, leak=self.integrator.leak,
                            telemetry_dropped=self.telemetry_dropped, frames_lost=self.frames_lost,
                            rejected_total=sum(self.rejects.values()),
                        )
                    )
            except Exception as exc:  # noqa: BLE001 - telemetry must never take the loop down
                self.log.warning("telemetry publish failed: %s", exc)

    # ------------------------------------------------------------------ control thread
    def _stage(self, ch: _Change) -> _Change:
        self._pending.append(ch)
        if not ch.done.wait(_INSTALL_TIMEOUT_S):
            ch.frame = -1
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

    def _integrator_change(self, what: str, icfg: IntegratorConfig) -> _Change:
        cfg = self.cfg.model_copy(
            update={"controller": self.cfg.controller.model_copy(update={"integrator": icfg})}
        )
        ctrl = self.assembly.build_controller(cfg, "integrator")

        def apply() -> None:
            self.loop.set_controller(ctrl, bumpless=True)
            self.integrator = icfg

        return _Change(what, apply, "integrator", -1)

    def _handle(self, name: str, req) -> bytes:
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
                # remembered for the next swap to the integrator
                self.integrator = icfg
                return self._reply(name, applied=True, reason="stored; the integrator is not running, used when swapped in")
            return self._reply(name, self._stage(self._integrator_change(name, icfg)))
        # controller selection
        kind = req.controller
        if kind == "integrator":
            return self._reply("controller", self._stage(self._integrator_change("controller", self.integrator)))
        cs = self.latest.get(kind)
        ctrl = self.assembly.build_controller(self.cfg, kind, coefficients=cs)
        version = self._version_of(ctrl)
        return self._reply(
            "controller", self._stage(_Change("controller", lambda: self.loop.set_controller(ctrl, bumpless=True), kind, version))
        )

    def _on_coefficients(self, sample) -> None:
        try:
            cs = wire.decode_coefficients(sample.payload, n=self.n, delay_frames=self.delay)
            if cs.version <= self.wire_version:
                raise wire.WireError("stale", f"version {cs.version} is not newer than {self.wire_version}")
            ctrl = self.assembly.build_controller(self.cfg, cs.kind, coefficients=cs)
        except Exception as exc:  # noqa: BLE001 - anything wrong with the set is a rejection
            if not isinstance(exc, wire.WireError):
                exc = wire.WireError("invalid", f"{type(exc).__name__}: {exc}")
            self.reject("coefficients", exc)
            self.pub_ack.put(self._reply("coefficients", applied=False, reason=str(exc)))
            return
        self.wire_version = int(cs.version)
        self.latest[cs.kind] = cs
        ch = self._stage(
            _Change("coefficients", lambda: self.loop.set_controller(ctrl, bumpless=True), cs.kind, int(cs.version))
        )
        self.pub_ack.put(self._reply("coefficients", ch))


def serve(cfg: PfcConfig, args) -> int:  # noqa: ARG001 - uniform serve-target signature
    """Entry point of ``pfc serve fastloop``."""
    return FastLoopService(cfg).main()
