"""The fast loop's telemetry publisher: a process of its own that empties the telemetry ring.

The fast loop (:mod:`services.fastloop_service`) writes every frame into a
:class:`~services.telemetry_ring.TelemetryRing` and spawns this process at
start-up with the ring's descriptor. Here, at the lowest CPU priority
(``SCHED_IDLE``, :func:`services.scheduling.background_priority`), the ring is
polled every few milliseconds and the records are turned into the
``telemetry/*`` messages of docs/PROTOCOL.md:

* ``pol`` every ``telemetry.pol_decimation``-th frame, in blocks of
  :data:`POL_BLOCK_FRAMES` frames (one message instead of K for the network and
  every subscriber; a block never mixes controllers or versions);
* ``residual``, ``commands``, ``timing`` and ``state`` every
  ``telemetry.decimation``-th frame;
* ``pol_slopes`` (the POL slopes and tilt POL, blocks like ``pol``, every
  ``telemetry.pol_decimation``-th frame) only while it has a subscriber: the
  publisher then sets the ring's ``slopes_wanted`` and the loop copies its
  measured slopes into the ring; the POL slopes are made here, off the frame
  path, as the loop makes them: the measured slopes of record ``i`` plus the
  interaction model's slopes of the commands of record ``i - D``
  (:func:`services.assembly.build_mirror_model`, the loop's own model).

Publishing uses the ``reliable`` QoS (congestion control ``BLOCK``): a slow
subscriber such as the recorder slows this process down, never the loop.
With a free-running bench, while this process is more than a quarter of the ring behind (its CPU share
is what the frame path leaves, which at 2 kHz on two cores may not be
enough), it publishes only the POL of the records it catches up on: the POL
feeds the wind ID, which needs it unbroken, and is one message per
:data:`POL_BLOCK_FRAMES` frames, while the per-frame streams cost four
messages a frame. Those records are counted (``thinned`` in the ring header,
the fast loop's ``telemetry_thinned``). If it falls more than the ring's
capacity behind, the oldest records are lost; they are counted (``dropped``,
the fast loop's ``telemetry_dropped``) and never published torn.

Run by the fast loop only: ``python -m services.telemetry_publisher --fd FD
--capacity C --n-woofer W --parent PID`` with the configuration TOML on
standard input. It exits when the parent is gone or on SIGTERM.

Not a :class:`services.transport.Service` (and so no ``serve()``): it is a part
of the fast-loop process, with no ``status/*`` queryable, liveliness token or
control requests of its own; the access-control list lets its identity put the
telemetry streams and nothing else, and the fast loop reports on it in its own
status (``telemetry_publisher``, ``telemetry_dropped``). :func:`main` is the
child's entry point and owns its session directly.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from services import scheduling, transport, wire
from services.config import PfcConfig, dump_config_toml, load_config_text
from services.telemetry_ring import FLOAT_FIELDS, HEADER_FIELDS, INT_FIELDS, TILT_FIELDS, RingLayout, TelemetryRing

__all__ = ["POL_BLOCK_FRAMES", "TelemetryPublisher", "spawn", "wait_ready", "main"]

#: POL frames per telemetry message at most (32: 31 messages a second at 1 kHz for the wind ID and the
#: recorder to decode, a quarter of what 8 cost them and the publisher)
POL_BLOCK_FRAMES = 32
#: how often the ring is polled (s): each poll publishes what came since in as few messages as it can, and
#: a viewer refreshing 5 times a second or a wind ID identifying every few seconds needs no faster
_POLL_S = 0.008

#: how often the publisher asks Zenoh whether ``telemetry/pol_slopes`` has a subscriber (s)
_MATCHING_POLL_S = 0.25

_I = {name: i for i, name in enumerate(INT_FIELDS)}
_T = {name: i for i, name in enumerate(TILT_FIELDS)}
_F = {name: i for i, name in enumerate(FLOAT_FIELDS)}
_H = {name: i for i, name in enumerate(HEADER_FIELDS)}


class _PolBlock:
    """POL frames waiting to go out as one telemetry block."""

    def __init__(self, capacity: int, half_shape: tuple[int, int]):
        self.capacity = capacity
        # complex64 on the wire: what every reader keeps (the wind ID's buffer, recordings), and half
        # the bytes to copy, encrypt and send to each of them (at 2 kHz, 11 MB/s instead of 22 per reader)
        self.modes = np.empty((capacity, *half_shape), dtype=np.complex64)
        self.frames = np.empty(capacity, dtype=np.int64)
        self.count = 0
        self.header = ("", -1, 0)  # (controller, version, epoch) of the frames in the block

    def add(self, frame: int, kind: str, version: int, epoch: int, modes: np.ndarray) -> None:
        i = self.count
        self.modes[i] = modes
        self.frames[i] = frame
        self.header = (kind, version, epoch)
        self.count = i + 1


class _SlopeBlock:
    """POL slopes and tilt POL waiting to go out as one ``pol_slopes`` block."""

    def __init__(self, capacity: int, n: int):
        self.capacity = capacity
        self.slopes = np.empty((capacity, 2, n, n), dtype=np.float32)
        self.tilt = np.empty((capacity, 2), dtype=np.float64)
        self.frames = np.empty(capacity, dtype=np.int64)
        self.count = 0
        self.header = ("", -1, 0)


class TelemetryPublisher:
    """Reads records from a ring and publishes them (see the module docstring)."""

    def __init__(self, cfg: PfcConfig, ring: TelemetryRing, session, parent_pid: int | None = None):
        from pfc_core.fourier import FourierGrid

        self.cfg = cfg
        self.ring = ring
        self.keys = wire.Keys(cfg.zenoh.loop)
        self.grid = FourierGrid(cfg.system.grid_size)
        self.parent_pid = parent_pid
        self.stop = threading.Event()
        self.pub = {s: transport.declare_publisher(session, self.keys.telemetry(s), "reliable")
                    for s in (*wire.TELEMETRY_STREAMS, wire.POL_SLOPES_STREAM)}
        self.block = _PolBlock(POL_BLOCK_FRAMES, self.grid.half_shape)
        self.slope_block = _SlopeBlock(POL_BLOCK_FRAMES, cfg.system.grid_size)
        self.delay_frames = cfg.system.delay_frames
        self._mirror = None  # the loop's interaction model, built at the first subscriber
        self._mirror_builder: threading.Thread | None = None
        self._matching_t = 0.0
        self.next_index = ring.written  # records written before we came up are not replayed twice
        # thinning is for a free-running loop short of CPU; in lockstep nothing has a deadline to keep
        self.shed_backlog = ring.capacity // 4 if cfg.bench.clock == "free" else ring.capacity
        self.dec = cfg.telemetry.decimation
        self.pol_dec = cfg.telemetry.pol_decimation
        self.kinds = wire.CONTROLLER_KINDS

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        header = self.ring.header
        header[_H["reader_pid"]] = os.getpid()
        header[_H["reader_ready"]] = 1
        while not self.stop.is_set():
            if self.parent_pid is not None and os.getppid() != self.parent_pid:
                break  # the fast loop is gone: nothing more will be written
            self._check_slopes_wanted()
            if not self.drain():
                self._flush_pol()  # the loop is idle: don't sit on a partial block
                self._flush_slopes()
                self.stop.wait(_POLL_S)
        self.drain()
        self._flush_pol()
        self._flush_slopes()

    def _check_slopes_wanted(self) -> None:
        """Ask the loop for its measured slopes while ``telemetry/pol_slopes`` has a subscriber, only then."""
        now = time.monotonic()
        if now - self._matching_t < _MATCHING_POLL_S:
            return
        self._matching_t = now
        try:
            wanted = bool(self.pub[wire.POL_SLOPES_STREAM].matching_status.matching)
        except Exception:  # noqa: BLE001 - a session going away: publish nothing more
            wanted = False
        if wanted and self._mirror is None:
            # ~0.8 s of imports and model building: in a thread, so the POL keeps flowing meanwhile (at
            # 2 kHz the ring holds ~1 s); the loop is asked for its slopes once the model is there
            if self._mirror_builder is None:
                self._mirror_builder = threading.Thread(target=self._build_mirror, name="mirror-model", daemon=True)
                self._mirror_builder.start()
            wanted = False
        self.ring.header[_H["slopes_wanted"]] = int(wanted)

    def _build_mirror(self) -> None:
        from services.assembly import build_mirror_model  # noqa: PLC0415 - only with a subscriber

        try:
            self._mirror = build_mirror_model(self.cfg)
        except Exception as exc:  # noqa: BLE001 - no POL slopes then; the other streams go on
            transport.get_logger("fastloop-telemetry").error("no POL slopes: interaction model failed: %s", exc)
        self._matching_t = 0.0  # ask again at once

    def drain(self) -> int:
        """Publish every record written since the last call; returns how many were taken."""
        ring, header = self.ring, self.ring.header
        written = int(header[_H["written"]])
        start = self.next_index
        if written - start > ring.capacity - 1:
            # fell behind by a whole ring: the oldest records are gone
            lost = written - (ring.capacity - 1) - start
            header[_H["dropped"]] += lost
            start += lost
        index = start
        while index < written:
            index = self._publish_run(index, written)
        if self._mirror is not None and self.ring.header[_H["slopes_wanted"]]:
            index = start
            while index < written:
                index = self._publish_slopes(index, written)
        self.next_index = written
        header[_H["read"]] = written
        return written - start

    def _publish_run(self, index: int, written: int) -> int:
        """Publish from record ``index`` on; returns the next record to publish.

        A record with per-frame streams to send goes through :meth:`_publish`.
        A run of records that only feed the POL block (decimated, or thinned
        while far behind) is copied into the block with one array copy: at
        2 kHz those are most records, and per-record Python was the
        publisher's whole cost.
        """
        ring, blk = self.ring, self.block
        cap = ring.capacity
        slot = index & (cap - 1)
        n = min(written - index, cap - slot, blk.capacity - blk.count)  # no ring wrap, no block overflow
        ints = ring.ints[slot: slot + n].copy()
        frames = ints[:, _I["frame"]]
        behind = written - (index + np.arange(n))
        per_frame = frames % self.dec == 0
        send = per_frame & (behind <= self.shed_backlog)
        if send[0]:
            self._publish(index)
            return index + 1
        head = ints[0, [_I["controller"], _I["version"], _I["epoch"]]]
        same = (ints[:, [_I["controller"], _I["version"], _I["epoch"]]] == head).all(axis=1)
        stop = np.flatnonzero(send | ~same)
        m = int(stop[0]) if stop.size else n  # >= 1: record `index` itself is in the run
        code, version, epoch = (int(v) for v in head)
        kind = self.kinds[code] if 0 <= code < len(self.kinds) else ""
        want_pol = frames[:m] % self.pol_dec == 0
        q = int(want_pol.sum())
        self.ring.header[_H["thinned"]] += int(per_frame[:m].sum())  # per-frame streams shed (behind)
        if q:
            if blk.count and blk.header != (kind, version, epoch):
                self._flush_pol()  # a block never spans a swap or a new epoch
            c = blk.count
            if q == m:  # every record of the run (pol_decimation 1): one casting copy
                blk.modes[c: c + q] = ring.pol[slot: slot + m]
            else:
                blk.modes[c: c + q] = np.compress(want_pol, ring.pol[slot: slot + m], axis=0)
            blk.frames[c: c + q] = frames[:m][want_pol]
            if ring.overwritten(index):
                # the loop lapped us while we copied: some of these records may be torn
                self.ring.header[_H["dropped"]] += q
            else:
                blk.count = c + q
                blk.header = (kind, version, epoch)
                if blk.count == blk.capacity:
                    self._flush_pol()
        return index + m

    def _publish(self, index: int, pol_only: bool = False) -> None:
        ints, floats, residual, pol, woofer, tweeter, tip_tilt = (
            a[index & (self.ring.capacity - 1)] for a in (
                self.ring.ints, self.ring.floats, self.ring.residual, self.ring.pol, self.ring.woofer,
                self.ring.tweeter, self.ring.tip_tilt)
        )
        iv = ints.copy()
        frame = int(iv[_I["frame"]])
        want = frame % self.dec == 0
        want_pol = frame % self.pol_dec == 0
        if want and pol_only:
            self.ring.header[_H["thinned"]] += 1
            want = False
        if not (want or want_pol):
            return
        code = int(iv[_I["controller"]])
        kind = self.kinds[code] if 0 <= code < len(self.kinds) else ""
        version = int(iv[_I["version"]])
        epoch = int(iv[_I["epoch"]])
        fv = floats.copy()
        res = residual.copy() if want else None
        if want_pol:
            blk = self.block
            if blk.count and blk.header != (kind, version, epoch):
                self._flush_pol()  # a block never spans a swap or a new epoch
            blk.add(frame, kind, version, epoch, pol)
        cmds = (woofer.copy(), tweeter.copy(), tip_tilt.copy()) if want else None
        if self.ring.overwritten(index):
            # the loop lapped us while we copied: this record may be torn
            self.ring.header[_H["dropped"]] += 1
            if want_pol:
                self.block.count -= 1
            return
        if want_pol and self.block.count == self.block.capacity:
            self._flush_pol()
        if not want:
            return
        put = self._put
        put("residual", wire.encode_telemetry(
            "residual", frame, controller=kind, version=version, epoch=epoch, arrays={"modes": res},
            rms_nm=float(self.grid.rms_from_modes(res))))
        put("commands", wire.encode_telemetry(
            "commands", frame, controller=kind, version=version, epoch=epoch,
            arrays={"woofer": cmds[0], "tweeter": cmds[1], "tip_tilt": cmds[2]}))
        put("timing", wire.encode_telemetry(
            "timing", frame, controller=kind, version=version, epoch=epoch,
            step_us=float(fv[_F["step_us"]]), recv_to_publish_us=float(fv[_F["recv_to_publish_us"]]),
            t_slopes_ns=int(iv[_I["t_slopes_ns"]]), t_commands_ns=int(iv[_I["t_commands_ns"]])))
        put("state", wire.encode_telemetry(
            "state", frame, controller=kind, version=version, epoch=epoch,
            loop_closed=bool(iv[_I["loop_closed"]]), gain=float(fv[_F["gain"]]), leak=float(fv[_F["leak"]]),
            telemetry_dropped=int(self.ring.header[_H["dropped"]]), frames_lost=int(iv[_I["frames_lost"]]),
            rejected_total=int(iv[_I["rejected_total"]])))

    def _publish_slopes(self, index: int, written: int) -> int:
        """Add the POL slopes of records ``index`` on to the ``pol_slopes`` block; returns the next record.

        Record ``i``'s POL slopes are its measured slopes plus the interaction model's slopes of
        record ``i - D``'s commands (zero if the loop was open then), its tilt POL the removed
        mean slopes plus record ``i - D``'s tilt state: what the loop computes
        (:attr:`pfc_core.loop.FastLoop.pol_slopes`), here for a whole run of records at once. A
        record is left out when its slopes, or those of ``i - D``, were not copied (nobody
        subscribed yet), or when the loop lapped us while we read.
        """
        ring, blk = self.ring, self.slope_block
        cap, d = ring.capacity, self.delay_frames
        slot = index & (cap - 1)
        n = min(written - index, cap - slot, blk.capacity - blk.count)
        idx = index + np.arange(n)
        src = (idx - d) & (cap - 1)
        ints = ring.ints[slot: slot + n].copy()
        frames = ints[:, _I["frame"]]
        src_ints = ring.ints[src]
        ok = ((ring.slopes_frame[slot: slot + n] == frames) & (ring.slopes_frame[src] == src_ints[:, _I["frame"]])
              & (idx - d >= 0) & (frames % self.pol_dec == 0))
        head = ints[0, [_I["controller"], _I["version"], _I["epoch"]]]
        same = (ints[:, [_I["controller"], _I["version"], _I["epoch"]]] == head).all(axis=1)
        stop = np.flatnonzero(~same)
        m = int(stop[0]) if stop.size else n  # a block never spans a swap or a new epoch
        ok = ok[:m]
        q = int(ok.sum())
        if q:
            code, version, epoch = (int(v) for v in head)
            kind = self.kinds[code] if 0 <= code < len(self.kinds) else ""
            if blk.count and blk.header != (kind, version, epoch):
                self._flush_slopes()
            take = np.flatnonzero(ok)
            rec, old = slot + take, src[take]
            closed = src_ints[take, _I["loop_closed"]] != 0
            mirrors = self._mirror.slopes_batch(ring.woofer[old], ring.tweeter[old], ring.tip_tilt[old])
            mirrors[~closed] = 0.0  # an open loop's mirrors are flat: the POL slopes are the measured ones
            tilt, tilt_src = ring.tilt[rec], ring.tilt[old]
            measured = ring.slopes[rec]
            if ring.overwritten(index - d) or ring.overwritten(index):
                self.ring.header[_H["dropped"]] += q  # lapped while we read: nothing torn goes out
            else:
                c = blk.count
                np.add(measured, mirrors, out=blk.slopes[c: c + q], casting="same_kind")
                blk.tilt[c: c + q, 0] = tilt[:, _T["residual_x"]] + np.where(closed, tilt_src[:, _T["state_x"]], 0.0)
                blk.tilt[c: c + q, 1] = tilt[:, _T["residual_y"]] + np.where(closed, tilt_src[:, _T["state_y"]], 0.0)
                blk.frames[c: c + q] = frames[take]
                blk.count = c + q
                blk.header = (kind, version, epoch)
                if blk.count == blk.capacity:
                    self._flush_slopes()
        return index + m

    def _flush_slopes(self) -> None:
        blk = self.slope_block
        if not blk.count:
            return
        k = blk.count
        self._put(wire.POL_SLOPES_STREAM, wire.encode_telemetry_block(
            wire.POL_SLOPES_STREAM, blk.frames[:k], controller=blk.header[0], version=blk.header[1],
            epoch=blk.header[2], arrays={"slopes": blk.slopes[:k], "tilt": blk.tilt[:k]}))
        blk.count = 0

    def _flush_pol(self) -> None:
        blk = self.block
        if not blk.count:
            return
        k = blk.count
        self._put("pol", wire.encode_telemetry_block(
            "pol", blk.frames[:k], controller=blk.header[0], version=blk.header[1], epoch=blk.header[2],
            arrays={"modes": blk.modes[:k]},
            per_frame_fields={"rms_nm": self.grid.rms_from_modes(blk.modes[:k])}))
        blk.count = 0

    def _put(self, stream: str, payload: bytes) -> None:
        self.pub[stream].put(payload)
        self.ring.header[_H["published_messages"]] += 1


def spawn(cfg: PfcConfig, ring: TelemetryRing) -> subprocess.Popen:
    """Start the publisher process on ``ring`` (it inherits the ring's descriptor and gets ``cfg`` on stdin)."""
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
    layout = ring.layout
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.telemetry_publisher", "--fd", str(ring.fd), "--capacity",
         str(layout.capacity), "--n-woofer", str(layout.n_woofer), "--parent", str(os.getpid())],
        stdin=subprocess.PIPE, pass_fds=(ring.fd,), env=env,
    )
    proc.stdin.write(dump_config_toml(cfg).encode())
    proc.stdin.close()
    return proc


def wait_ready(ring: TelemetryRing, proc: subprocess.Popen, timeout_s: float, stop: threading.Event | None = None) -> bool:
    """Wait until the publisher has its session and publishers (True), or it died / timed out (False)."""
    deadline = time.monotonic() + timeout_s
    while not ring.header[_H["reader_ready"]]:
        if proc.poll() is not None or time.monotonic() > deadline or (stop is not None and stop.is_set()):
            return False
        time.sleep(0.02)
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.telemetry_publisher", description=__doc__.split("\n\n")[0])
    ap.add_argument("--fd", type=int, required=True, help="inherited descriptor of the telemetry ring")
    ap.add_argument("--capacity", type=int, required=True)
    ap.add_argument("--n-woofer", type=int, required=True)
    ap.add_argument("--parent", type=int, default=None, help="exit when this process is no longer our parent")
    a = ap.parse_args(argv)
    cfg = load_config_text(sys.stdin.read(), "<fast loop's configuration>")
    sc = cfg.scheduling
    scheduling.leave_loop_core(sc)
    # Real time below the whole frame path when the frame path is real time: the POL it carries is the
    # wind ID's input, and at 2 kHz on two cores an idle-class publisher got too little of the CPU the
    # frame path leaves (it then dropped whole records). Otherwise the lowest class, as before.
    rt = sc.telemetry_rt_priority if sc.wants_realtime(cfg.bench.clock) and not scheduling.realtime_available() else None
    if rt is None:
        scheduling.background_priority(sc.resolved(cfg.bench.clock))
    else:
        scheduling.single_threaded_math()
        scheduling.set_realtime(rt)  # threads started from here on (Zenoh's) inherit it
    log = transport.get_logger("fastloop-telemetry")
    ring = TelemetryRing.attach(RingLayout(a.capacity, cfg.system.grid_size, a.n_woofer), a.fd)
    stop = threading.Event()
    transport.install_stop_signals(stop)
    with transport.open_session(cfg.zenoh, transport.TELEMETRY_SESSION,
                                scouting_delay_ms=transport.SERVICE_SCOUTING_DELAY_MS) as session:
        pub = TelemetryPublisher(cfg, ring, session, parent_pid=a.parent)
        pub.stop = stop
        if rt is not None:
            scheduling.promote_realtime(rt, rt)  # Zenoh starts some threads lazily, from its own threads
        log.info("publishing telemetry from a ring of %d frames (%s)", a.capacity,
                 f"SCHED_FIFO {rt}" if rt is not None else "lowest priority")
        try:
            pub.run()
        finally:
            transport.arm_shutdown_watchdog()  # a session that will not close must not keep us alive
    log.info("stopped (%d records dropped)", int(ring.header[_H["dropped"]]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
