"""The fast loop's telemetry path: shared-memory ring -> publisher process -> Zenoh.

The ring is checked on its own (layout, commit order, lapping), then with the
real publisher process on a real Zenoh session: every POL frame arrives once
and in order with the values written, the decimated streams carry the right
frames and fields, and records the publisher could not keep up with are
counted, never published torn.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
import zenoh

from conftest import free_port, small_config, wait_until
from services import telemetry_publisher, transport, wire
from services.config import load_config_text, dump_config_toml
from services.telemetry_ring import FLOAT_FIELDS, HEADER_FIELDS, INT_FIELDS, RingLayout, TelemetryRing

H = {name: i for i, name in enumerate(HEADER_FIELDS)}
N, N_WOOFER = 16, 5
EPOCH = 1_790_000_000_000_000_000


def _fill(ring: TelemetryRing, index: int, frame: int, kind: str = "pfc", version: int = 3) -> None:
    """Record ``index`` for ``frame`` with values derived from the frame number."""
    ints, floats, residual, pol, woofer, tweeter, tip_tilt = ring.slot(index)
    residual[...] = frame + 1j * np.arange(residual.size).reshape(residual.shape)
    pol[...] = -frame + 0.5j
    woofer[...] = frame + np.arange(woofer.size)
    tweeter[...] = 2.0 * frame
    tip_tilt[...] = (frame, -frame)
    # the epoch changes at frame 150: a POL block never spans two
    ints[:] = (frame, wire.CONTROLLER_KINDS.index(kind), version, 1000 + frame, 2000 + frame, 1, 7, 9,
               EPOCH if frame < 150 else EPOCH + 1)
    floats[:] = (10.0 + frame, 20.0 + frame, 0.5, 0.99)
    ring.commit(index)


def test_ring_layout_commit_and_lapping():
    layout = RingLayout(8, N, N_WOOFER)
    assert layout.nbytes % os.sysconf("SC_PAGE_SIZE") == 0
    writer = TelemetryRing.create(layout)
    reader = TelemetryRing.attach(layout, os.dup(writer.fd))
    try:
        assert reader.written == 0
        _fill(writer, 0, frame=5)
        assert reader.written == 1  # the reader's mapping sees the writer's commit
        assert reader.ints[0, INT_FIELDS.index("frame")] == 5
        assert reader.floats[0, FLOAT_FIELDS.index("step_us")] == 15.0
        np.testing.assert_array_equal(reader.tweeter[0], np.full((N, N), 10.0))
        for i in range(1, 7):
            _fill(writer, i, frame=5 + i)
        assert not reader.overwritten(0)
        # with 8 committed the writer may already be filling record 8, in slot 0
        _fill(writer, 7, frame=12)
        assert reader.overwritten(0) and not reader.overwritten(1)
        _fill(writer, 8, frame=13)
        assert reader.ints[0, INT_FIELDS.index("frame")] == 13  # slot 0 holds record 8 now
    finally:
        reader.close()
        writer.close()


@pytest.mark.parametrize("capacity", [1, 3, 6])
def test_ring_capacity_must_be_a_power_of_two(capacity):
    with pytest.raises(ValueError, match="power of two"):
        RingLayout(capacity, N, N_WOOFER)


def test_attach_refuses_a_too_small_mapping():
    small = TelemetryRing.create(RingLayout(4, N, N_WOOFER))
    try:
        with pytest.raises(ValueError, match="smaller than its layout"):
            TelemetryRing.attach(RingLayout(64, N, N_WOOFER), small.fd)
    finally:
        small.close()


class _System:
    """A hub session standing in for the fast loop, a ring, and the real publisher process."""

    def __init__(self, tmp_path, capacity: int, decimation: int, clock: str = "lockstep"):
        port = free_port()
        d = small_config(port, loop=f"ring{port}")
        d["bench"]["clock"] = clock
        d["telemetry"] = {"decimation": decimation, "ring_frames": max(capacity, 64)}
        self.cfg = load_config_text(dump_config_toml(d))
        self.keys = wire.Keys(self.cfg.zenoh.loop)
        self.session = transport.open_session(self.cfg.zenoh, "fastloop")
        self.subs = {s: self.session.declare_subscriber(self.keys.telemetry(s), zenoh.handlers.FifoChannel(100_000))
                     for s in wire.TELEMETRY_STREAMS}
        self.ring = TelemetryRing.create(RingLayout(capacity, N, N_WOOFER))
        self.proc = telemetry_publisher.spawn(self.cfg, self.ring)
        assert telemetry_publisher.wait_ready(self.ring, self.proc, 30.0), "publisher did not start"
        self.received: dict[str, list[wire.TelemetryMsg]] = {s: [] for s in wire.TELEMETRY_STREAMS}

    def collect(self) -> None:
        for stream, sub in self.subs.items():
            while (s := sub.try_recv()) is not None:
                for m in wire.split_telemetry_block(wire.decode_telemetry(s.payload, stream)):
                    self.received[stream].append(m)

    def pol_frames(self) -> list[int]:
        self.collect()
        return [m.frame for m in self.received["pol"]]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except Exception:
                self.proc.kill()
                self.proc.wait(5)
        self.session.close()
        self.ring.close()


@pytest.fixture
def system(tmp_path, request):
    capacity, decimation, *clock = request.param
    s = _System(tmp_path, capacity, decimation, *clock)
    yield s
    s.close()
    assert s.proc.returncode is not None


@pytest.mark.parametrize("system", [(256, 10)], indirect=True)
def test_publisher_sends_every_pol_frame_once_in_order_and_decimates_the_rest(system):
    # a first record proves the routes are up (a put before the subscriber is known is lost)
    _fill(system.ring, 0, frame=0)
    wait_until(lambda: system.pol_frames(), 20, what="the first POL frame")
    frames = 200
    for i in range(1, frames):
        _fill(system.ring, i, frame=i, version=3 if i < 120 else 4)
        if i % 16 == 0:
            # a writer the publisher keeps up with (one far behind thins the per-frame streams: the next
            # tests), however loaded the machine is
            wait_until(lambda: system.ring.header[H["read"]] >= i - 16, 20, what="the publisher to keep up")
    wait_until(lambda: len(system.pol_frames()) >= frames, 20, what=lambda: f"{len(system.pol_frames())} POL frames")
    time.sleep(0.2)
    system.collect()
    pol = system.received["pol"]
    assert [m.frame for m in pol] == list(range(frames))
    grid_rms = __import__("pfc_core.fourier", fromlist=["FourierGrid"]).FourierGrid(N).rms_from_modes
    for m in pol[::37]:
        np.testing.assert_array_equal(m.arrays["modes"], np.full((N, N // 2 + 1), -m.frame + 0.5j))
        assert m.fields["rms_nm"] == pytest.approx(float(grid_rms(m.arrays["modes"])))
        assert m.controller == "pfc" and m.version == (3 if m.frame < 120 else 4)
        assert m.epoch == (EPOCH if m.frame < 150 else EPOCH + 1)
    res = system.received["residual"]
    assert [m.frame for m in res] == list(range(0, frames, 10))
    for m in res:
        assert m.arrays["modes"][0, 0] == m.frame
    cmds = system.received["commands"]
    assert [m.frame for m in cmds] == list(range(0, frames, 10))
    f = cmds[5].frame
    np.testing.assert_array_equal(cmds[5].arrays["woofer"], f + np.arange(N_WOOFER))
    np.testing.assert_array_equal(cmds[5].arrays["tip_tilt"], [f, -f])
    timing = system.received["timing"][3]
    assert (timing.fields["step_us"], timing.fields["t_slopes_ns"]) == (10.0 + timing.frame, 1000 + timing.frame)
    state = system.received["state"][3]
    every = [*res, *cmds, *system.received["timing"], *system.received["state"]]
    assert {m.epoch for m in every} == {EPOCH, EPOCH + 1}
    assert all(m.epoch == (EPOCH if m.frame < 150 else EPOCH + 1) for m in every)
    assert state.fields["frames_lost"] == 7 and state.fields["rejected_total"] == 9 and state.fields["loop_closed"]
    assert system.ring.header[H["dropped"]] == 0


def _write_while_stopped(system, total: int) -> None:
    """Records 1..total-1 written while the publisher is stopped (one that fell behind), then its catching up."""
    os.kill(system.proc.pid, signal.SIGSTOP)
    try:
        for i in range(1, total):
            _fill(system.ring, i, frame=i)
    finally:
        os.kill(system.proc.pid, signal.SIGCONT)
    wait_until(lambda: system.ring.header[H["read"]] == total, 20, what="the publisher to catch up")
    time.sleep(0.3)


@pytest.mark.parametrize("system", [(64, 1)], indirect=True)
def test_records_the_publisher_could_not_keep_up_with_are_counted_not_published(system):
    _fill(system.ring, 0, frame=0)
    wait_until(lambda: system.pol_frames(), 20, what="the first POL frame")
    total = 1 + 64 + 40
    _write_while_stopped(system, total)
    frames = system.pol_frames()
    # it keeps the newest capacity - 1 records (the slot being written is never read)
    kept = list(range(total - 63, total))
    assert frames == [0] + kept
    assert system.ring.header[H["dropped"]] == total - 1 - len(kept)
    assert len(set(frames)) == len(frames)


@pytest.mark.parametrize("system", [(256, 1, "free")], indirect=True)
def test_a_publisher_far_behind_sends_every_pol_frame_and_thins_the_other_streams(system):
    """With a free-running bench, more than a quarter of the ring behind, the publisher sends the POL of
    every record it catches up on and counts the others' residual/commands/timing/state as thinned;
    near the head it sends all."""
    _fill(system.ring, 0, frame=0)
    wait_until(lambda: system.pol_frames(), 20, what="the first POL frame")
    total = 201
    _write_while_stopped(system, total)
    assert system.pol_frames() == list(range(total))
    near = list(range(total - 256 // 4, total))  # within a quarter of the ring of the newest record
    for stream in ("residual", "commands", "timing", "state"):
        assert [m.frame for m in system.received[stream]] == [0] + near, stream
    assert system.ring.header[H["thinned"]] == total - 1 - len(near)
    assert system.ring.header[H["dropped"]] == 0


def test_background_priority_moves_every_thread_to_sched_idle(tmp_path):
    """The slow services' priority: SCHED_IDLE on every thread, those that existed before the call too."""
    import subprocess
    import sys

    code = (
        "import os, threading, time\n"
        "ev = threading.Event()\n"
        "t = threading.Thread(target=ev.wait, daemon=True); t.start()\n"
        "from services import scheduling\n"
        "ok = scheduling.background_priority()\n"
        "late = threading.Thread(target=ev.wait, daemon=True); late.start()\n"
        "pol = {int(tid): os.sched_getscheduler(int(tid)) for tid in os.listdir('/proc/self/task')}\n"
        "print(ok, len(pol), sorted(set(pol.values())), os.environ['OPENBLAS_NUM_THREADS'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=str(__import__("conftest").REPO)).stdout.split()
    assert out[0] == "True"
    assert int(out[1]) >= 3
    assert out[2:4] == [f"[{os.SCHED_IDLE}]", "1"]


def test_pol_slopes_stream_carries_the_fast_loops_own_pol_slopes_and_tilt_pol(tmp_path):
    """Round trip of ``telemetry/pol_slopes``: a real loop on a real bench writes the ring through the fast
    loop service's own hand-off, the real publisher process rebuilds the POL slopes; they must be the
    loop's own (``FastLoop.pol_slopes``, computed in its step) and the tilt POL the removed mean slopes
    plus the tilt state in force. Before anyone subscribes, the loop copies no slopes."""
    from types import SimpleNamespace

    from services import assembly
    from services.fastloop_service import FastLoopService

    port = free_port()
    cfg = load_config_text(dump_config_toml(small_config(port, loop=f"pols{port}", telemetry={"ring_frames": 256})))
    n, d = cfg.system.grid_size, cfg.system.delay_frames
    bench = assembly.build_bench(cfg, camera=False)
    loop = assembly.build_fast_loop(cfg, "integrator")
    loop.record_pol_slopes = True  # the loop's own POL slopes, the reference
    ring = TelemetryRing.create(RingLayout(256, n, loop.dm_chain.woofer.n_actuators))
    session = transport.open_session(cfg.zenoh, "fastloop")
    proc = telemetry_publisher.spawn(cfg, ring)
    stub = SimpleNamespace(ring=ring, _ring_index=0, controller_kind="integrator", version=-1, frames_lost=0,
                           rejects={}, integrator=SimpleNamespace(gain=0.25, leak=0.99))
    try:
        assert telemetry_publisher.wait_ready(ring, proc, 30.0), "publisher did not start"
        expected: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        state = {}

        def frame(i: int) -> None:
            sx, sy = bench.measure()
            out = loop.step(sx, sy)
            bench.apply(out.woofer_command, out.tweeter_command, out.tip_tilt_command)
            bench.advance()
            state[i] = out.tip_tilt_state.copy()
            tilt_pol = out.tip_tilt_residual + (state[i - d] if i >= d else 0.0)
            expected[i] = (loop.pol_slopes.copy(), tilt_pol)
            FastLoopService._hand_off(stub, i, 0, out, 0, 1.0, 2.0, sx.astype(np.float32), sy.astype(np.float32))

        for i in range(20):
            frame(i)
        assert (ring.slopes_frame == -1).all(), "slopes copied while nobody subscribed"
        sub = session.declare_subscriber(f"pfc/{cfg.zenoh.loop}/telemetry/{wire.POL_SLOPES_STREAM}",
                                         zenoh.handlers.FifoChannel(10_000))
        wait_until(lambda: ring.header[H["slopes_wanted"]] == 1, 20, what="the publisher to ask for slopes")
        for i in range(20, 220):
            frame(i)
            if i % 16 == 0:
                wait_until(lambda: ring.header[H["read"]] >= i - 16, 20, what="the publisher to keep up")
        got: dict[int, tuple[np.ndarray, np.ndarray]] = {}

        def collect():
            while (s := sub.try_recv()) is not None:
                for m in wire.split_telemetry_block(wire.decode_telemetry(s.payload, wire.POL_SLOPES_STREAM)):
                    assert m.arrays["slopes"].dtype == np.float32 and m.arrays["slopes"].shape == (2, n, n)
                    got[m.frame] = (m.arrays["slopes"], m.arrays["tilt"])
            return 219 in got

        wait_until(collect, 20, what="the POL slopes up to the last frame")
        first = min(got)
        # from the first frame whose own slopes and those D records before were copied, every frame, in order
        assert 20 < first <= 20 + d + 8 and sorted(got) == list(range(first, 220))
        scale = float(np.sqrt(np.mean(np.stack([e[0] for e in expected.values()]) ** 2)))
        for f, (slopes, tilt) in got.items():
            want_slopes, want_tilt = expected[f]
            # float32 on the wire: the slopes to its rounding of the measurement
            assert np.abs(slopes - want_slopes).max() <= 1e-5 * scale, f
            np.testing.assert_allclose(tilt, want_tilt, rtol=1e-6, atol=1e-6 * scale)
        # the tilt POL is the mean of the POL slopes over the pupil (the tilt mirror takes back the woofer's)
        assert np.allclose(got[219][1], got[219][0].reshape(2, -1).mean(axis=1), atol=1e-3 * scale)
        sub.undeclare()
        wait_until(lambda: ring.header[H["slopes_wanted"]] == 0, 20, what="the publisher to stop asking")
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except Exception:  # noqa: BLE001
            proc.kill()
            proc.wait(5)
        session.close()
        ring.close()
