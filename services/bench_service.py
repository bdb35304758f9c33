"""`pfc serve bench`: the simulated bench as a process on the Zenoh network.

Per frame it publishes the WFS slopes on ``wfs/slopes`` and applies the DM
commands received on ``dm/commands`` (the bench applies them with the
configured delay, :class:`bench_sim.bench.Bench`). All physics is in
``bench_sim``; this module only moves bytes and keeps time.

Clocks (``cfg.bench.clock``)
---------------------------
``lockstep``
    Frame ``n + 1`` is produced only after the commands of frame ``n`` have
    arrived (deterministic, like the paper's bench). After
    ``cfg.zenoh.command_timeout_s`` without them the frame is counted as
    ``missing`` and the bench goes on holding the previous commands.
``free``
    Frames are published at ``cfg.system.frame_rate_hz`` on an absolute
    schedule; the bench never waits. Commands of frame ``n`` received before
    frame ``n + 1`` is put are ``in_time``; later ones are ``late`` (still
    applied, for the earliest frame not yet computed); frames whose commands
    were not in time are ``missing``. The frame's path is only a re-stamp and
    a put: the slopes of frame ``n + 1`` (open-loop part drawn for that frame
    minus the mirrors' linear response to the commands in force) are
    computed and encoded (float32) after frame ``n``'s commands arrived,
    while the bench would otherwise wait.

Latency is measured with the bench's own monotonic clock: from just before
the slopes of frame ``n`` are put to the arrival of the commands of frame
``n`` (timestamped in the subscriber callback, which does no Zenoh call).
Every ``LATENCY_BATCH`` frames the per-frame latencies go out on
``telemetry/bench`` (arrays ``frame`` and ``latency_us``).
"""

from __future__ import annotations

import collections
import gc
import sys
import threading
import time

import numpy as np
import zenoh

from services import wire
from services.config import PfcConfig
from services.scheduling import tight_timers
from services.transport import Service, declare_publisher

__all__ = ["BenchService", "LATENCY_BATCH", "serve"]

LATENCY_BATCH = 100
_LATENCY_RING = 1 << 16
#: free clock: time kept after the commands' deadline to decode, apply and prepare the next frame
_PREPARE_BUDGET_NS = 250_000
#: latencies the status percentiles are taken over (a status query must not hold the GIL for ms)
_STATUS_WINDOW = 4096


class BenchService(Service):
    """Bench process: ``BenchService(cfg).main()``.

    Parameters
    ----------
    cfg : PfcConfig
        Whole configuration (``system``, ``bench``, ``zenoh``).
    frames : int
        Stop after this many frames (0: run until SIGINT/SIGTERM).
    wait_for : tuple of str
        Services whose liveliness token must be present before frame 0 (the
        fast loop by default), so that a start-up race loses no frame.
    """

    frame_path = True

    def __init__(self, cfg: PfcConfig, *, frames: int = 0, wait_for: tuple[str, ...] = ("fastloop",)):
        super().__init__(cfg, "bench")
        if cfg.bench.clock == "free":
            tight_timers()  # before the session opens: Zenoh's threads inherit it
        from services.assembly import build_bench  # heavy import: only in the process that runs it

        self.bench = build_bench(cfg, camera=False)
        self.n = cfg.system.grid_size
        self.n_woofer = int(self.bench.woofer.n_actuators)
        self.clock = cfg.bench.clock
        self.frames = int(frames)
        self.wait_for = tuple(wait_for)
        # this run's epoch: frame numbers count from 0 within it (services/frame_trust.py)
        self.epoch = time.time_ns()
        self.counts = collections.Counter(published=0, in_time=0, late=0, missing=0, stale=0, overrun=0)
        self._inbox: collections.deque = collections.deque(maxlen=64)
        self._arrived = threading.Event()
        self._t_pub = np.zeros(_LATENCY_RING, dtype=np.int64)  # perf_counter_ns by frame % ring
        self._lat_us = np.full(_LATENCY_RING, np.nan)  # latency of the frame, by frame % ring
        self._in_time = np.zeros(_LATENCY_RING, dtype=bool)  # free clock: commands of the frame in time
        # free clock: the commands' transit, from the loop's encoding to their arrival here (wall clocks)
        self._transit_us = np.full(_LATENCY_RING, np.nan)
        # free clock: the frame was already counted missing. Its commands can still carry an arrival
        # stamp from before the next put (the subscriber callback stamps, then the GIL moves on
        # before it queues them): they are then late for this bench, never in time as well.
        self._counted_missing = np.zeros(_LATENCY_RING, dtype=bool)
        self._batch_frames: list[int] = []
        self._batch_lat: list[float] = []
        self._last_applied = -1
        self._late: wire.CommandsMsg | None = None
        self._rate_t0 = time.perf_counter()
        self._rate_f0 = 0
        self.rate_hz = 0.0

    def realtime_main_priority(self) -> int:
        # the bench is the frame clock: above the loop's thread, below Zenoh's I/O threads
        return self.cfg.scheduling.io_rt_priority - 1

    # ------------------------------------------------------------------ zenoh
    def setup(self) -> None:
        self.pub_slopes = declare_publisher(self.session, self.keys.slopes, "loop")
        self.pub_bench = declare_publisher(self.session, self.keys.telemetry("bench"), "telemetry")
        # The callback only timestamps and queues bytes (no Zenoh call in it),
        # so arrival times are not delayed by the main loop's work. It runs on
        # Zenoh's receiving thread itself (not indirect): one thread wake-up
        # per frame fewer between the commands' arrival and the bench.
        self.sub_commands = self.session.declare_subscriber(
            self.keys.commands, zenoh.handlers.Callback(self._on_commands, indirect=False)
        )

    def _on_commands(self, sample: zenoh.Sample) -> None:
        self._inbox.append((time.perf_counter_ns(), sample.payload.to_bytes()))
        self._arrived.set()

    # ------------------------------------------------------------------ status
    def status(self) -> dict:
        s = super().status()
        f = int(self.bench.frame)
        recent = self._lat_us[np.arange(f - _STATUS_WINDOW, f) % _LATENCY_RING]
        lat = recent[~np.isnan(recent)]
        s.update(
            clock=self.clock,
            epoch=self.epoch,
            frame=int(self.bench.frame),
            frame_rate_hz=round(self.rate_hz, 2),
            target_rate_hz=self.cfg.system.frame_rate_hz if self.clock == "free" else None,
            counts=dict(self.counts),
            latency_us_p50=float(np.percentile(lat, 50)) if lat.size else None,
            latency_us_p99=float(np.percentile(lat, 99)) if lat.size else None,
            **_percentiles("commands_transit_us", self._transit_us[np.arange(f - _STATUS_WINDOW, f) % _LATENCY_RING]),
            clip_counts=self.bench.clip_counts,
        )
        return s

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        if self.wait_for:
            self.log.info("waiting for %s", ", ".join(self.wait_for))
            from services.transport import alive_services

            while not self.stop.is_set():
                if set(self.wait_for) <= alive_services(self.session, self.keys, 0.5) and (
                    self.pub_slopes.matching_status
                ):
                    break
                self.stop.wait(0.05)
        if self.stop.is_set():
            return
        # a full garbage collection over the process's ~130 000 objects takes 70-180 ms here:
        # what exists now lives as long as the process, so keep it out of the collector
        gc.collect()
        gc.freeze()
        sys.setswitchinterval(5e-5)  # the commands' callback (on a Zenoh thread) gets the GIL within 50 us
        self.enter_realtime()
        self.log.info("running, %s clock, scheduling %s%s", self.clock, self.realtime,
                      "" if self.cpu is None else f" on CPU {self.cpu}")
        self.state = "running"
        if self.clock == "lockstep":
            self._run_lockstep()
        else:
            self._run_free()
        self._flush_batch()
        self.log.info("bench done: %s", dict(self.counts))

    def _done(self) -> bool:
        return self.stop.is_set() or (self.frames > 0 and self.counts["published"] >= self.frames)

    def _publish(self) -> int:
        frame = self.bench.frame
        sx, sy = self.bench.measure()
        payload = wire.encode_slopes(frame, sx, sy, epoch=self.epoch)
        self._t_pub[frame % _LATENCY_RING] = time.perf_counter_ns()
        self.pub_slopes.put(payload)
        self.counts["published"] += 1
        self.log.frame = frame
        return frame

    def _decoded_commands(self):
        """Queued commands messages as ``(arrival_ns, CommandsMsg)``; bad ones are rejected and counted."""
        while self._inbox:
            t_arr, payload = self._inbox.popleft()
            try:
                msg = wire.decode_commands(payload, self.n, self.n_woofer)
            except wire.WireError as exc:
                self.reject("commands", exc)
                continue
            if msg.epoch != self.epoch:
                # computed from another run's slopes (this bench restarted, or a stray sender)
                self.reject("commands", wire.WireError("epoch", f"commands of epoch {msg.epoch}, this bench "
                                                                f"runs epoch {self.epoch}"))
                continue
            yield t_arr, msg

    def _drain(self, frame: int):
        """Decode queued commands; returns the commands of ``frame`` if they are among them.

        Older frames' commands are counted ``late`` and the freshest of them is
        kept in ``self._late`` in case nothing in time arrives.
        """
        got = None
        for t_arr, msg in self._decoded_commands():
            if msg.frame == frame:
                if got is not None:
                    self.counts["stale"] += 1  # duplicate for the same frame
                    continue
                got = msg
                lat = (t_arr - self._t_pub[frame % _LATENCY_RING]) / 1e3
                self._lat_us[frame % _LATENCY_RING] = lat
                self._batch_frames.append(frame)
                self._batch_lat.append(lat)
            elif msg.frame < frame and msg.frame > self._last_applied:
                self.counts["late"] += 1
                self._late = msg
            else:
                # already applied, or from a frame not yet published (another bench?)
                self.counts["stale"] += 1
        return got

    def _apply_and_advance(self, frame: int, got) -> None:
        if got is not None:
            self.counts["in_time"] += 1
            self.bench.apply(got.woofer, got.tweeter, got.tip_tilt)
            self._last_applied = frame
        else:
            self.counts["missing"] += 1
            late = self._late
            if late is not None and late.frame > self._last_applied:
                # a real DM takes a command when it comes: late means one more frame of delay
                self.bench.apply(late.woofer, late.tweeter, late.tip_tilt)
                self._last_applied = late.frame
        self._late = None
        self.bench.advance()
        if len(self._batch_frames) >= LATENCY_BATCH:
            self._flush_batch()
        now = time.perf_counter()
        if now - self._rate_t0 >= 1.0:
            self.rate_hz = (self.counts["published"] - self._rate_f0) / (now - self._rate_t0)
            self._rate_t0, self._rate_f0 = now, self.counts["published"]

    def _flush_batch(self) -> None:
        if not self._batch_frames:
            return
        c = self.counts
        self.pub_bench.put(
            wire.encode_telemetry(
                "bench",
                self._batch_frames[-1],
                arrays={
                    "frame": np.asarray(self._batch_frames, dtype=np.int64),
                    "latency_us": np.asarray(self._batch_lat, dtype=np.float64),
                },
                published=c["published"],
                in_time=c["in_time"],
                late=c["late"],
                missing=c["missing"],
                clock=self.clock,
            )
        )
        self._batch_frames.clear()
        self._batch_lat.clear()

    def _run_lockstep(self) -> None:
        timeout_ns = int(self.cfg.zenoh.command_timeout_s * 1e9)
        while not self._done():
            frame = self._publish()
            deadline = time.perf_counter_ns() + timeout_ns
            got = None
            while not self.stop.is_set():
                self._arrived.clear()
                got = self._drain(frame)
                if got is not None:
                    break
                remaining = (deadline - time.perf_counter_ns()) / 1e9
                if remaining <= 0:
                    self.log.warning("no commands for frame %d within %.3g s", frame, remaining + timeout_ns / 1e9)
                    break
                self._arrived.wait(min(remaining, 0.1))
            if self.stop.is_set() and got is None:
                break
            self._apply_and_advance(frame, got)

    # ------------------------------------------------------------------ free-running clock
    def _prepare(self) -> bytearray:
        """Encoded slopes of the current frame: the open-loop part was drawn ahead, minus the mirrors.

        float32 on the wire (half the bytes of float64; the fast loop widens them
        into its own buffers). Re-stamped just before the put.
        """
        bench = self.bench
        bench.open_loop_measurement(bench.frame, out=self._open_loop)
        bench.mirror_slopes(out=self._mirrors)
        pair = self._pair
        np.subtract(self._open_loop, self._mirrors, out=pair, casting="same_kind")
        return wire.encode_slopes(bench.frame, pair[0], pair[1], t_ns=time.time_ns(), epoch=self.epoch)

    def _collect(self, frame: int, deadline_ns: int) -> None:
        """Take arriving commands until those of ``frame`` are in or ``deadline_ns`` (perf clock) passes.

        Waiting is an ``Event.wait`` (the GIL is free for Zenoh's threads and
        the other processes get the core); the callback only queues bytes.
        Staying awake instead (spinning on ``os.sched_yield()`` from shortly
        before the commands were expected) would save ~100 us of the last hop
        on an idle machine (benchmarks/zenoh_floor.py), but in the loop
        benchmark, where bench and fast loop already use ~1.5 of the 2 cores,
        it changed nothing but the CPU used.
        """
        perf = time.perf_counter_ns
        while True:
            self._arrived.clear()
            self._take_arrivals()
            if self._last_applied >= frame or self.stop.is_set():
                return
            remaining = deadline_ns - perf()
            if remaining <= 0:
                return
            self._arrived.wait(remaining / 1e9)

    def _take_arrivals(self) -> None:
        """Decode queued commands, classify them (in time / late / stale) and apply them.

        Commands of frame ``f`` are in time when they arrived before the slopes
        of ``f + 1`` were put (with a one-frame delay, also before the bench
        computed frame ``f + 1``). They are applied for ``f + D`` whenever they
        come, unless newer ones were applied already.
        """
        bench = self.bench
        current = bench.frame
        wall_minus_perf = time.time_ns() - time.perf_counter_ns()
        for t_arr, msg in self._decoded_commands():
            f = msg.frame
            if f > current or f <= self._last_applied:
                self.counts["stale"] += 1  # a duplicate, an older frame, or a frame not yet published
                continue
            i = f % _LATENCY_RING
            lat = (t_arr - self._t_pub[i]) / 1e3
            self._lat_us[i] = lat
            self._transit_us[i] = (t_arr + wall_minus_perf - msg.t_ns) / 1e3
            self._batch_frames.append(f)
            self._batch_lat.append(lat)
            on_time = f == current or (self.bench.delay_frames > 1 and t_arr < self._t_pub[(f + 1) % _LATENCY_RING])
            if on_time and not self._counted_missing[i]:
                self.counts["in_time"] += 1
                self._in_time[i] = True
            else:
                self.counts["late"] += 1
            bench.apply(msg.woofer, msg.tweeter, msg.tip_tilt, frame=f)
            self._last_applied = f

    def _run_free(self) -> None:
        """Free-running clock: put at the tick, wait (sleeping) for the commands, then prepare the next frame.

        Per frame the path from the tick to the put is a re-stamp and a put:
        the slopes of frame ``n + 1`` were computed after frame ``n``'s commands
        came in (atmosphere and noise drawn for that frame, minus the mirrors'
        slopes; the mirrors are linear in the commands). Deadline for that
        work: ``period - prepare budget`` after the tick; commands arriving
        later are still taken (and counted by their arrival time) at the
        next frame.
        """
        period_ns = int(round(1e9 / self.cfg.system.frame_rate_hz))
        budget_ns = min(period_ns // 2, _PREPARE_BUDGET_NS)
        perf = time.perf_counter_ns
        put = self.pub_slopes.put
        bench = self.bench
        # _prepare's buffers: open-loop part and mirrors (float64), the float32 slopes it encodes
        self._open_loop = np.empty((2, self.n, self.n))
        self._mirrors = np.empty((2, self.n, self.n))
        self._pair = np.empty((2, self.n, self.n), dtype=np.float32)
        payload = self._prepare()
        t_tick = perf()
        rate_t0, rate_f0 = t_tick, 0
        while not self._done():
            frame = bench.frame
            rest = t_tick - perf()
            if rest > 0:
                # Sleep, not spin: on 2 cores the fast loop and Zenoh's I/O threads
                # need the CPU more than the bench's schedule needs microseconds
                # (the timer slack is tight, so the sleep ends on time).
                time.sleep(rest / 1e9)
            wire.restamp_slopes(payload)
            i = frame % _LATENCY_RING
            self._in_time[i] = False
            self._counted_missing[i] = False
            self._lat_us[i] = np.nan
            self._transit_us[i] = np.nan
            self._t_pub[i] = perf()
            put(payload)
            self.counts["published"] += 1
            self.log.frame = frame
            if frame > 0 and not self._in_time[(frame - 1) % _LATENCY_RING]:
                self._take_arrivals()  # anything that came just before this put
                if not self._in_time[(frame - 1) % _LATENCY_RING]:
                    self.counts["missing"] += 1
                    self._counted_missing[(frame - 1) % _LATENCY_RING] = True
            if len(self._batch_frames) >= LATENCY_BATCH:
                # now, while the loop computes this frame: after the commands, the flush
                # could push the next put past its tick
                self._flush_batch()
            self._collect(frame, t_tick + period_ns - budget_ns)
            bench.advance()
            payload = self._prepare()
            t_tick += period_ns
            now = perf()
            if now - t_tick > period_ns:
                # fell behind by more than a frame: restart the schedule rather than burst
                self.counts["overrun"] += 1
                t_tick = now
            if now - rate_t0 >= 1_000_000_000:
                self.rate_hz = (self.counts["published"] - rate_f0) * 1e9 / (now - rate_t0)
                rate_t0, rate_f0 = now, self.counts["published"]
        # the last frame: its commands get one more period to arrive
        last = bench.frame - 1
        if last >= 0:
            self._collect(last, perf() + period_ns)
            if not self._in_time[last % _LATENCY_RING]:
                self.counts["missing"] += 1
                self._counted_missing[last % _LATENCY_RING] = True


def _percentiles(name: str, values: np.ndarray) -> dict:
    v = values[~np.isnan(values)]
    return {f"{name}_p50": float(np.percentile(v, 50)) if v.size else None,
            f"{name}_p99": float(np.percentile(v, 99)) if v.size else None}


#: services the bench can wait for before frame 0 (``--wait-for``)
_WAITABLE = frozenset({"fastloop", "windid", "recorder"})


def serve(cfg: PfcConfig, args) -> int:
    """Entry point of ``pfc serve bench`` (options: ``--frames``, ``--clock``, ``--no-wait``, ``--wait-for``)."""
    clock = getattr(args, "clock", None)
    if clock:
        cfg = cfg.model_copy(update={"bench": cfg.bench.model_copy(update={"clock": clock})})
    names = getattr(args, "wait_for", None)
    if getattr(args, "no_wait", False):
        wait_for: tuple[str, ...] = ()
    elif names:
        wait_for = tuple(n.strip() for n in str(names).split(",") if n.strip())
        unknown = sorted(set(wait_for) - _WAITABLE)
        if unknown:
            print(f"pfc serve bench: --wait-for: unknown service(s) {', '.join(unknown)}; "
                  f"expected some of {', '.join(sorted(_WAITABLE))}", file=sys.stderr)
            return 2
    else:
        wait_for = ("fastloop",)
    return BenchService(cfg, frames=int(getattr(args, "frames", 0) or 0), wait_for=wait_for).main()
