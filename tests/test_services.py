"""The bench and fast-loop services as real processes over real Zenoh (loopback, free ports).

Each test starts ``pfc serve fastloop`` and ``pfc serve bench`` (tiny N=16
lockstep system) and talks to them as any client would.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from conftest import REPO, Procs, check_stopped, free_port, small_config, wait_until, write_config

pytest.importorskip("services.assembly")

from services import scheduling, transport, wire  # noqa: E402

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    """One running fast loop + bench shared by the tests that leave it as they found it.

    Yields ``(path, cfg, session, keys, procs)``; teardown checks that SIGTERM
    stops both with status 0 and leaves no process.
    """
    from services.config import load_config

    tmp = tmp_path_factory.mktemp("system")
    path = write_config(tmp / "pfc.toml", small_config(free_port(), loop=f"m{time.time_ns() % 10**9}"))
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    procs = Procs(tmp)
    session = transport.open_session(cfg.zenoh, "pytest", hub=False)
    try:
        _start(procs, path)
        _wait_running(session, keys, procs)
        yield path, cfg, session, keys, procs
    finally:
        session.close()
        codes = procs.stop_all()
        check_stopped(procs, codes)
        assert all(c == 0 for c in codes.values()), codes


def _start(procs, path):
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    procs.start("serve", "bench", "--config", str(path), name="bench")


def _wait_running(session, keys, procs):
    ok = transport.wait_for_alive(session, keys, ["fastloop", "bench"], timeout_s=60)
    assert ok, "services did not come alive:\n" + procs.log("fastloop") + procs.log("bench")

    def frames_flowing():
        st = transport.get_status(session, keys, "fastloop").get("fastloop", {})
        return st.get("frames", 0) > 5 and st

    return wait_until(frames_flowing, 60, what="frames through the fast loop")


def _collect(sub, n: int, timeout_s: float = 30.0, until=None) -> list[wire.TelemetryMsg]:
    out: list[wire.TelemetryMsg] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.002)
            continue
        out.append(wire.decode_telemetry(s.payload))
        if (until is None and len(out) >= n) or (until is not None and until(out[-1])):
            return out
    pytest.fail(f"telemetry: got {len(out)} messages, wanted {n if until is None else 'a condition'}")


def _pfc(path, *args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args, "--config", str(path)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )


def test_telemetry_arrives_with_increasing_frames(running):
    path, cfg, zclient, keys, _ = running
    res = transport.ring_subscriber(zclient, keys.telemetry("residual"), 1024)
    timing = transport.ring_subscriber(zclient, keys.telemetry("timing"), 1024)
    pol = transport.ring_subscriber(zclient, keys.telemetry("pol"), 1024)
    cmds = transport.ring_subscriber(zclient, keys.telemetry("commands"), 1024)
    msgs = _collect(res, 40)
    frames = [m.frame for m in msgs]
    assert all(b > a for a, b in zip(frames, frames[1:])), frames
    assert frames[-1] - frames[0] == len(frames) - 1, "lockstep + decimation 1: no frame missing"
    for m in msgs:
        assert m.controller in wire.CONTROLLER_KINDS and isinstance(m.version, int)
        assert m.arrays["modes"].shape == (16, 9) and m.arrays["modes"].dtype == np.complex128
        assert np.isfinite(m.fields["rms_nm"]) and m.fields["rms_nm"] > 0
    t = _collect(timing, 5)
    assert all(m.fields["step_us"] > 0 and m.fields["recv_to_publish_us"] >= m.fields["step_us"] for m in t)
    # POL: every frame, in blocks of frames (one message per block)
    p = [f for m in _collect(pol, 3) for f in wire.split_telemetry_block(m)]
    assert all(m.arrays["modes"].shape == (16, 9) and m.fields["rms_nm"] > 0 for m in p)
    pf = [m.frame for m in p]
    assert pf == list(range(pf[0], pf[0] + len(pf))), "POL of every frame, in order"
    # the tilt goes to the bench's tip/tilt mirror (the default), so the commands carry it
    c = _collect(cmds, 20)
    tt = np.array([m.arrays["tip_tilt"] for m in c])
    assert tt.shape == (20, 2) and np.isfinite(tt).all() and np.abs(tt).max() > 0
    assert all(m.arrays["woofer"].shape == (16,) and m.arrays["tweeter"].shape == (16, 16) for m in c)

    st = transport.get_status(zclient, keys)
    assert set(st) >= {"fastloop", "bench"}
    assert st["bench"]["counts"]["missing"] == 0 and st["bench"]["counts"]["in_time"] > 0
    assert st["bench"]["latency_us_p50"] > 0
    assert st["fastloop"]["frames_lost"] == 0

    # the CLI sees the same
    out = _pfc(path, "status")
    assert out.returncode == 0, out.stderr
    rows = {line.split()[0]: line.split()[1] for line in out.stdout.splitlines()[2:] if line.strip()}
    assert rows.get("fastloop") == "running" and rows.get("bench") == "running", out.stdout
    out = _pfc(path, "tail", "timing", "-n", "3")
    assert out.returncode == 0 and out.stdout.count("timing frame=") == 3, out.stdout + out.stderr


def test_swaps_take_effect_on_the_next_frame_and_bad_ones_are_refused(running):
    from services import assembly

    path, cfg, zclient, keys, _ = running
    transport.request(zclient, keys, wire.ControllerRequest(controller="integrator"))
    res = transport.ring_subscriber(zclient, keys.telemetry("residual"), 4096)
    before = _collect(res, 3)  # the subscription is live before the swap is requested

    # (the default PFC set is designed in a worker at start-up: the first swap may wait for it)
    reply = transport.request(zclient, keys, wire.ControllerRequest(controller="pfc"), 60.0)
    assert reply.applied and reply.controller == "pfc" and reply.frame > 0, reply
    swap = reply.frame
    msgs = before + _collect(res, 0, until=lambda m: m.frame >= swap + 5)
    by_frame = {m.frame: m for m in msgs}
    assert by_frame[swap].controller == "pfc", "the reply's frame is the first computed by the new controller"
    assert by_frame[swap - 1].controller == "integrator", "and the frame before was not"
    # Telemetry itself may drop under load (DROP congestion control); the frames around the swap
    # must all be there, and the loop's own counter says none was lost.
    around = range(swap - 3, swap + 6)
    assert all(f in by_frame for f in around), ("no frame lost around the swap", sorted(by_frame)[:20])
    assert all(m.controller == ("pfc" if m.frame >= swap else "integrator") for m in msgs)

    # the command line: applied -> exit 0, rejected -> exit 1 with the reason
    out = _pfc(path, "swap", "integrator")
    assert out.returncode == 0 and out.stdout.startswith("applied: controller from frame"), out.stdout + out.stderr
    out = _pfc(path, "set", "gain", "7")
    assert out.returncode == 1 and "rejected: gain" in out.stdout, out.stdout + out.stderr
    # the same requests from a library client (the CLI is a thin shell around transport.request)
    r = transport.request(zclient, keys, wire.ValueRequest(type="leak", value=0.98))
    assert r.applied and r.frame > 0 and r.controller == "integrator", r
    opened = transport.request(zclient, keys, wire.LoopRequest(state="open"))
    closed = transport.request(zclient, keys, wire.LoopRequest(state="close"))
    # equal when both were installed between the same two frames (the open was in force for none)
    assert opened.applied and closed.applied and closed.frame >= opened.frame
    st = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    assert st["leak"] == 0.98 and st["gain"] == 0.25 and st["loop_closed"] is True
    assert st["frames_lost"] == 0
    assert transport.request(zclient, keys, wire.ValueRequest(type="leak", value=cfg.controller.integrator.leak)).applied

    # the operator's swaps pinned the controller: a coefficient set put on control/coefficients (as the
    # wind ID does) is validated and kept, not installed, and the reply says why
    assert transport.get_status(zclient, keys, "fastloop")["fastloop"]["auto"] is False
    acks = transport.ring_subscriber(zclient, keys.coefficients_ack, 16)
    pub = transport.declare_publisher(zclient, keys.coefficients, "control")
    cs = assembly.known_wind_coefficients(cfg).with_version(7)
    pub.put(wire.encode_coefficients(cs))
    ack = wire.decode_reply(wait_until(acks.try_recv, 30, what="coefficient ack").payload)
    assert not ack.applied and "pinned" in ack.reason and ack.controller == "integrator", ack
    # `pfc auto on` hands the loop back: the kept set is installed and acknowledged with its first frame
    out = _pfc(path, "auto", "on")
    assert out.returncode == 0 and out.stdout.startswith("applied: auto from frame"), out.stdout + out.stderr
    st = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    assert st["auto"] is True and st["version"] == 7 and st["controller"] == cs.kind, st
    first = st["swaps"][-1]["frame"]
    later = _collect(res, 0, until=lambda m: m.frame >= first)
    assert later[-1].version == 7 and later[-1].controller == cs.kind

    # unstable (gains x 50), for another grid, or not newer: refused, version 7 stays in force
    bad = [
        (cs.__class__.from_dict({**cs.to_dict(), "gains": cs.gains * 50, "version": 8}), "unstable"),
        (cs.with_version(7), "stale"),
    ]
    for bad_cs, word in bad:
        pub.put(wire.encode_coefficients(bad_cs))
        a = wire.decode_reply(wait_until(acks.try_recv, 30, what="rejection ack").payload)
        assert not a.applied and word in a.reason and a.version == 7, a
    st = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    assert st["version"] == 7 and st["rejected"].get("coefficients:invalid", 0) >= 1
    assert st["rejected"].get("coefficients:stale", 0) == 1
    # leave the shared system as found
    assert transport.request(zclient, keys, wire.ControllerRequest(controller="integrator")).applied


def test_coefficient_sets_are_checked_in_a_worker_process_and_still_checked_when_it_dies(procs, tmp_path):
    """Every arriving set is decoded and validated in the fast loop's coefficient worker (a child
    process), so the loop's interpreter never spends the ~2 ms; killed, the control thread takes over:
    good sets are still installed, bad ones still refused."""
    import os
    import signal

    from services import assembly
    from services.config import load_config

    path = write_config(tmp_path / "pfc.toml", small_config(free_port(), loop=f"cw{os.getpid()}"))
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    _start(procs, path)
    with transport.open_session(cfg.zenoh, "pytest", hub=False) as s:
        _wait_running(s, keys, procs)
        st = transport.get_status(s, keys, "fastloop")["fastloop"]
        worker = st["coefficient_worker_pid"]
        assert st["coefficient_worker"] == "running" and worker != st["pid"]
        assert int(open(f"/proc/{worker}/stat").read().rsplit(")", 1)[1].split()[1]) == st["pid"]  # its child
        acks = transport.ring_subscriber(s, keys.coefficients_ack, 16)
        pub = transport.declare_publisher(s, keys.coefficients, "control")
        cs = assembly.known_wind_coefficients(cfg)

        def put(c):
            pub.put(wire.encode_coefficients(c))
            return wire.decode_reply(wait_until(acks.try_recv, 30, what="coefficient ack").payload)

        assert put(cs.with_version(3)).applied
        os.kill(worker, signal.SIGKILL)
        wait_until(lambda: transport.get_status(s, keys, "fastloop")["fastloop"]["coefficient_worker"] != "running",
                   10, what="the worker's death in status")
        ack = put(cs.with_version(4))
        assert ack.applied and ack.version == 4, ack
        unstable = cs.__class__.from_dict({**cs.to_dict(), "gains": cs.gains * 50, "version": 5})
        ack = put(unstable)
        assert not ack.applied and "unstable" in ack.reason, ack
        st = transport.get_status(s, keys, "fastloop")["fastloop"]
        assert st["coefficient_worker"].startswith("exited") and st["version"] == 4
        assert st["frames_lost"] == 0


def test_garbage_on_every_input_is_rejected_and_counted(running):
    path, cfg, zclient, keys, _ = running
    before = transport.get_status(zclient, keys, "fastloop")["fastloop"]["frames"]
    n = cfg.system.grid_size
    z = np.zeros((n, n))
    nan = z.copy()
    nan[1, 2] = np.nan
    schema_99 = bytearray(wire.encode_slopes(10**9, z, z))
    schema_99[4:6] = (99).to_bytes(2, "little")  # the header's schema field
    slopes = [b"", b"\xc1\xc1", bytes(schema_99),
              wire.encode_slopes(10**9, nan, z), wire.encode_slopes(10**9, np.zeros((4, 4)), np.zeros((4, 4)))]
    commands = [b"junk", wire.encode_commands(10**9, np.zeros(3), z, np.zeros(2)),
                wire.encode_commands(10**9, np.zeros(16), nan, np.zeros(2)),
                wire.encode_commands(10**9, np.zeros(16), z, np.array([np.nan, 0.0]))]
    # spaced out: the inputs are RingChannels that keep only the freshest few samples
    for p in slopes:
        zclient.put(keys.slopes, p)
        time.sleep(0.05)
    for p in commands:
        zclient.put(keys.commands, p)
        time.sleep(0.05)
    zclient.put(keys.coefficients, b"\x00not msgpack")
    for name in ("controller", "gain", "leak", "loop"):
        for payload in (b"\xff\xfe", msgpack.packb({"schema": wire.SCHEMA_VERSION, "type": name, "value": "x", "state": 3})):
            replies = transport.query(zclient, keys.control(name), payload, 5.0)
            assert replies, f"no reply on control/{name}"
            r = wire.decode_reply(replies[0][1])
            assert not r.applied and r.reason, r

    last = {}

    def counted():
        st = transport.get_status(zclient, keys)
        last.update(st)
        fl, b = st["fastloop"]["rejected"], st["bench"]["rejected"]
        ok = (
            fl.get("slopes:garbage", 0) >= 2 and fl.get("slopes:schema", 0) >= 1
            and fl.get("slopes:nonfinite", 0) >= 1 and fl.get("slopes:shape", 0) >= 1
            and fl.get("coefficients:garbage", 0) >= 1
            and all(fl.get(f"{k}:garbage", 0) >= 1 and fl.get(f"{k}:field", 0) >= 1
                    for k in ("controller", "gain", "leak", "loop"))
            and b.get("commands:garbage", 0) >= 1 and b.get("commands:shape", 0) >= 1
            and b.get("commands:nonfinite", 0) >= 1
        )
        return ok and st

    st = wait_until(counted, 30, what=lambda: f"every rejection counted in the status (last: {last})")
    # ... and the loop kept running on the good frames, the DMs never saw the bad ones
    after = wait_until(
        lambda: (s := transport.get_status(zclient, keys)) and s["fastloop"]["frames"] > st["fastloop"]["frames"] + 20 and s,
        30, what="frames after the garbage",
    )
    assert after["fastloop"]["frames"] > before
    assert after["fastloop"]["frames_lost"] == 0
    assert after["bench"]["counts"]["missing"] == 0
    assert after["bench"]["clip_counts"] == {"woofer": 0, "tweeter": 0, "tip_tilt": 0}


def test_shutdown_is_clean_and_leaves_no_process(procs, system_config, zclient):
    path, cfg = system_config
    keys = wire.Keys(cfg.zenoh.loop)
    _start(procs, path)
    _wait_running(zclient, keys, procs)
    codes = {}
    for name, p in procs.procs:
        t0 = time.monotonic()
        codes[name] = procs.terminate(p)
        assert time.monotonic() - t0 < 8.0
    assert codes == {"fastloop": 0, "bench": 0}, codes
    for name, _ in procs.procs:
        assert "stopped" in procs.log(name), procs.log(name)
    assert not any(p.poll() is None for _, p in procs.procs)


def test_free_running_bench_precompute_is_the_measurement():
    """What the free-running bench publishes (open-loop part drawn ahead, minus the mirrors) is
    Bench.measure(), frame by frame, with commands applied for their own frame after the bench moved on."""
    import pathlib
    import tempfile

    from services.assembly import build_bench
    from services.config import load_config

    with tempfile.TemporaryDirectory() as d:
        cfg = load_config(write_config(pathlib.Path(d) / "c.toml", small_config(free_port())))
    ref, ahead = build_bench(cfg, camera=False), build_bench(cfg, camera=False)
    rng = np.random.default_rng(3)
    n_act = ref.woofer.n_actuators
    for n in range(80):
        sx, sy = ref.measure()
        ox, oy = ahead.open_loop_measurement(ahead.frame)
        mx, my = ahead.mirror_slopes()
        np.testing.assert_allclose(ox - mx, sx, atol=1e-9)
        np.testing.assert_allclose(oy - my, sy, atol=1e-9)
        w, t, tt = rng.normal(size=n_act), rng.normal(size=(16, 16)), rng.normal(size=2)
        ref.apply(w, t, tt)
        ref.advance()
        ahead.advance()  # the free bench takes frame n's commands after it moved to n + 1 ...
        ahead.apply(w, t, tt, frame=ahead.frame - 1)  # ... and they still land on n + D
    assert ref.frame == ahead.frame == 80


def test_free_running_bench_counts_every_frame(tmp_path, procs):
    """A free-running bench (200 Hz, 300 frames) never waits: every frame is published, each one's
    commands are counted in time or missing, latencies are measured, and the fast loop follows."""
    import ast

    from services.config import load_config

    cfg_d = small_config(free_port(), loop=f"f{time.time_ns() % 10**9}",
                         system={"frame_rate_hz": 200.0}, bench={"clock": "free"})
    path = write_config(tmp_path / "free.toml", cfg_d)
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    session = transport.open_session(cfg.zenoh, "pytest", hub=False)
    try:
        assert transport.wait_for_alive(session, keys, ["fastloop"], 60), procs.log("fastloop")
        lat_sub = transport.ring_subscriber(session, keys.telemetry("bench"), 64)
        bench = procs.start("serve", "bench", "--config", str(path), "--frames", "300", name="bench")
        assert bench.wait(60) == 0, procs.log("bench")
        lat = []
        while (s := lat_sub.try_recv()) is not None:
            lat.extend(wire.decode_telemetry(s.payload, "bench").arrays["latency_us"].tolist())
        fl = transport.get_status(session, keys, "fastloop")["fastloop"]
    finally:
        session.close()
    line = next(ln for ln in procs.log("bench").splitlines() if "bench done:" in ln)
    counts = ast.literal_eval(line.split("bench done:", 1)[1].strip())
    assert counts["published"] == 300
    assert counts["in_time"] + counts["missing"] == 300, counts
    assert counts["in_time"] > 0 and counts["stale"] == 0, counts
    assert lat and all(0 < v < 1e6 for v in lat), lat[:10]
    assert fl["frames"] > 0 and fl["rejected_total"] == 0, fl  # float32 slopes accepted


def test_tight_timers_sets_this_threads_timer_slack():
    """scheduling.tight_timers sets the calling thread's Linux timer slack (what its sleeps may overshoot by)."""
    import ctypes
    import threading

    if not sys.platform.startswith("linux"):
        pytest.skip("timer slack is a Linux prctl")
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    out = {}

    def worker():  # in a thread of its own: the test process's main thread keeps its slack
        out["before"] = prctl(30, 0, 0, 0, 0)  # PR_GET_TIMERSLACK
        scheduling.tight_timers(7)
        out["after"] = prctl(30, 0, 0, 0, 0)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert out["before"] != 7
    assert out["after"] == 7


def test_free_bench_never_counts_a_frame_both_missing_and_in_time(tmp_path):
    """Commands stamped before the next put but queued after the bench counted the frame missing
    (the subscriber callback stamps, then the GIL moves on) are late, not in time as well."""
    from services.bench_service import _LATENCY_RING, BenchService
    from services.config import load_config

    cfg = load_config(write_config(tmp_path / "free.toml", small_config(
        free_port(), system={"frame_rate_hz": 200.0, "delay_frames": 2}, bench={"clock": "free"})))
    svc = BenchService(cfg)  # not opened: no session, only the counting logic
    n, n_w = svc.n, svc.n_woofer
    svc._t_pub[0], svc._t_pub[1] = 1_000, 2_000  # frames 0 and 1 put at t = 1 and 2 us
    svc.bench.advance()  # the bench is at frame 1; frame 0's commands are not in
    svc.counts["missing"] += 1  # what the free clock does at the put of frame 1 ...
    svc._counted_missing[0] = True  # ... and marks
    late_queued = wire.encode_commands(0, np.zeros(n_w), np.zeros((n, n)), np.zeros(2), epoch=svc.epoch)
    svc._inbox.append((1_500, late_queued))  # stamped before frame 1's put, queued after the check
    svc._take_arrivals()
    assert svc.counts["in_time"] == 0 and svc.counts["late"] == 1 and svc.counts["missing"] == 1
    assert not svc._in_time[0 % _LATENCY_RING]
    svc.close()


def _policies_by_kind(pid: int) -> tuple[set[int], set[int]]:
    """Scheduling policies of a live process's Python threads and of its Zenoh threads."""
    import os

    from services.scheduling import ZENOH_THREAD_PREFIXES

    py, io = set(), set()
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            name = open(f"/proc/{pid}/task/{t}/comm").read().strip()
            policy = os.sched_getscheduler(int(t))
        except (FileNotFoundError, ProcessLookupError):
            continue
        (io if name.startswith(ZENOH_THREAD_PREFIXES) else py).add(policy)
    return py, io


def _policies(pid: int) -> set[int]:
    """Scheduling policies of every thread of a live process."""
    import os

    return {os.sched_getscheduler(int(t)) for t in os.listdir(f"/proc/{pid}/task")}


def test_telemetry_leaves_through_a_background_publisher_process_and_the_loop_stays_normal(running):
    """The loop process runs at normal priority; its telemetry publisher (a child) below it: in lockstep
    niced (cfg.scheduling "auto"), with a free-running bench at SCHED_IDLE (the next test)."""
    import os

    path, cfg, zclient, keys, procs = running
    st = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    assert st["telemetry_publisher"] == "running"
    pub_pid = st["telemetry_publisher_pid"]
    assert os.getpriority(os.PRIO_PROCESS, pub_pid) >= 10
    assert os.SCHED_IDLE not in _policies(st["pid"]) and os.getpriority(os.PRIO_PROCESS, st["pid"]) < 10
    # the lockstep test system naps between frames; a free-running one would spin
    assert st["wait"] == "nap"


@pytest.mark.parametrize("clock, idle", [("free", True), ("lockstep", False)])
def test_the_wind_id_and_the_telemetry_publisher_run_below_the_loop(procs, tmp_path, clock, idle):
    """cfg.scheduling "auto": SCHED_IDLE on every thread of the slow services with a free-running bench,
    niced in lockstep; the fast loop's threads under SCHED_FIFO (Zenoh's above the loop's) with a free
    clock where the system allows it, the normal class in lockstep."""
    import os

    from services.config import load_config
    from services.scheduling import realtime_available

    d = small_config(free_port(), loop=f"prio{clock}{os.getpid()}")
    d["bench"]["clock"] = clock
    path = write_config(tmp_path / "pfc.toml", d)
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    fl = procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    wid = procs.start("serve", "windid", "--config", str(path), name="windid")
    with transport.open_session(cfg.zenoh, "pytest", hub=False) as s:
        assert transport.wait_for_alive(s, keys, ["fastloop", "windid"], timeout_s=60), procs.log("windid")
        time.sleep(1.5)  # one sweep of the control thread over threads Zenoh started late
        st = transport.get_status(s, keys, "fastloop")["fastloop"]
        wst = transport.get_status(s, keys, "windid")["windid"]
    pub = st["telemetry_publisher_pid"]
    # the publisher carries the wind ID's POL: real time below the whole frame path when the frame path
    # is real time, else the slow services' class
    rt_publisher = clock == "free" and not realtime_available()
    for pid in (wid.pid, pub):
        if pid == pub and rt_publisher:
            assert _policies(pid) == {os.SCHED_FIFO}
            assert {os.sched_getparam(int(t)).sched_priority for t in os.listdir(f"/proc/{pid}/task")} == {
                cfg.scheduling.telemetry_rt_priority}
        elif idle:
            # every Python thread idle; Zenoh's socket readers in the normal class where that is permitted
            # (a starved reader would block the publisher for every subscriber), idle otherwise
            want_io = {os.SCHED_IDLE} if realtime_available() or pid == pub else {os.SCHED_OTHER}
            # (threads Zenoh starts late are moved at the service's next sweep: checked until it holds)
            seen = wait_until(lambda: (k := _policies_by_kind(pid)) == ({os.SCHED_IDLE}, want_io) and k,
                              timeout_s=20, what=lambda: f"policies {_policies_by_kind(pid)} of {pid}")
            assert seen[0] == {os.SCHED_IDLE}
        else:
            assert os.SCHED_IDLE not in _policies(pid) and os.getpriority(os.PRIO_PROCESS, pid) >= 10
    assert os.SCHED_IDLE not in _policies(fl.pid)
    assert wst["realtime"] == "off"  # not on the frame path
    assert st["wait"] == ("paced" if clock == "free" else "nap")
    if clock == "lockstep":
        assert st["realtime"] == "off" and _policies(fl.pid) == {os.SCHED_OTHER}
    elif realtime_available():
        assert st["realtime"].startswith("unavailable")
    else:
        assert st["realtime"] == "fifo"
        # The service moves the threads Zenoh starts late on its control thread's next sweep: under load
        # that can take a while, so the placement is checked until it holds (bounded), not at one instant.
        last: list[str] = []

        def placed() -> bool:
            last[:] = _realtime_placement_problems(fl.pid, cfg, st, (wid.pid, pub))
            return not last

        wait_until(placed, timeout_s=20, what=lambda: f"the fast loop's threads placed ({'; '.join(last)})")


def _realtime_placement_problems(fl_pid: int, cfg, st: dict, others: tuple[int, ...]) -> list[str]:
    """What is wrong with the real-time placement of the fast loop's threads (empty: nothing)."""
    import os

    prio: dict[str, set[int]] = {}
    masks: dict[str, list[int]] = {}
    for t in os.listdir(f"/proc/{fl_pid}/task"):
        try:
            name = open(f"/proc/{fl_pid}/task/{t}/comm").read().strip()
            policy, param = os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority
            masks[t] = sorted(os.sched_getaffinity(int(t)))
        except (FileNotFoundError, ProcessLookupError):
            continue  # a thread that just ended
        zenoh_thread = name.startswith(("rx-", "tx-", "acc-", "net-", "app-"))
        if policy == os.SCHED_FIFO:
            group = name.split("-")[0] if zenoh_thread else ("main" if int(t) == fl_pid else "other")
            prio.setdefault(group, set()).add(param)
    io, loop_prio = cfg.scheduling.io_rt_priority, cfg.scheduling.loop_rt_priority
    problems = []
    if prio.get("rx") != {io} or prio.get("tx") != {io}:
        problems.append(f"Zenoh's threads not all at {io}: {prio}")
    # the loop's thread below Zenoh's; the control thread (and any other Python thread) one below the
    # loop's, so that the loop takes their shared core from them the moment a frame arrives
    if prio.get("main") != {loop_prio} or prio.get("other") != {loop_prio - 1}:
        problems.append(f"loop {loop_prio} and its other threads {loop_prio - 1} expected: {prio}")
    # every thread of the loop on a core of its own (the last usable one); the slow services and the
    # loop's own background processes (started before the pinning) free to run anywhere
    usable = sorted(os.sched_getaffinity(0))
    if len(usable) > 1:
        if st["cpu"] != usable[-1]:
            problems.append(f"status cpu {st['cpu']}, expected {usable[-1]}")
        if set(map(tuple, masks.values())) != {(usable[-1],)}:
            problems.append(f"threads not all on CPU {usable[-1]}: {masks}")
        for pid in (*others, st["coefficient_worker_pid"]):
            if sorted(os.sched_getaffinity(pid)) != usable:
                problems.append(f"process {pid} pinned: {sorted(os.sched_getaffinity(pid))}")
    return problems


def test_a_lone_bad_frame_number_or_absurd_slopes_neither_stall_halt_nor_kill_the_loop(running):
    """Frame trust and physical range: a frame 1000 ahead, a frame near 2**63 and finite 1.8e308
    slopes (all in the bench's epoch), and frame 0 of a forged epoch, are each rejected and counted;
    the lockstep loop keeps every frame of the real bench and stays in its epoch."""
    path, cfg, zclient, keys, _ = running
    n = cfg.system.grid_size
    st0 = transport.get_status(zclient, keys)
    frame, epoch = st0["fastloop"]["frame"], st0["bench"]["epoch"]
    assert st0["fastloop"]["epoch"] == epoch
    z = np.zeros((n, n))
    huge = np.full((n, n), 1.797e308)
    for payload in (wire.encode_slopes(frame + 1000, z, z, epoch=epoch), wire.encode_slopes(2**63 - 1, z, z, epoch=epoch),
                    wire.encode_slopes(frame + 3, huge, huge, epoch=epoch), wire.encode_slopes(0, z, z, epoch=epoch + 1)):
        zclient.put(keys.slopes, payload)
        time.sleep(0.05)

    def counted():
        st = transport.get_status(zclient, keys)
        r = st["fastloop"]["rejected"]
        return (r.get("slopes:window", 0) >= 2 and r.get("slopes:range", 0) >= 1 and r.get("slopes:epoch", 0) >= 1
                and st)

    st1 = wait_until(counted, 30, what="the window and range rejections in the status")
    after = wait_until(
        lambda: (s := transport.get_status(zclient, keys)) and s["fastloop"]["frames"] > st1["fastloop"]["frames"] + 50 and s,
        60, what="frames after the bad ones",
    )
    assert after["fastloop"]["frames_lost"] == st0["fastloop"]["frames_lost"] == 0
    assert after["bench"]["counts"]["missing"] == 0
    assert after["fastloop"]["frame"] < 10**6  # the loop follows the real bench, not the bad numbers
    assert after["fastloop"]["epoch"] == epoch and after["fastloop"]["epochs"] == st0["fastloop"]["epochs"]


def test_an_integrator_gain_that_would_leave_no_stability_margin_is_refused(running):
    """The exact closed loop decides (delay, the FTR's per-mode gains, fastloop.gain_margin), for the
    running integrator and for one stored while another controller runs."""
    path, cfg, zclient, keys, _ = running
    before = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    for gain in (1.0, 1.2, 1.99, 0.7):  # unstable at D = 2 (or within the 1.5x margin: 0.7 -> 1.05)
        r = transport.request(zclient, keys, wire.ValueRequest(type="gain", value=gain), 10.0)
        assert not r.applied and "unstable" in r.reason, (gain, r)
    r = transport.request(zclient, keys, wire.ValueRequest(type="gain", value=0.5), 10.0)
    assert r.applied, r
    st = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    assert st["gain"] == 0.5
    assert transport.request(zclient, keys, wire.ControllerRequest(controller="dc-lqg"), 60.0).applied
    r = transport.request(zclient, keys, wire.ValueRequest(type="gain", value=1.5), 10.0)
    assert not r.applied and "unstable" in r.reason, r
    # leave the shared system as found
    assert transport.request(zclient, keys, wire.ValueRequest(type="gain", value=before["gain"]), 10.0).applied
    assert transport.request(zclient, keys, wire.ControllerRequest(controller="integrator"), 10.0).applied


def test_a_set_that_diverges_on_the_real_plant_is_replaced_by_the_last_good_controller(running):
    """A set stable on its own model (it claims a plant gain 20x too small, with gains 20x too large)
    passes validation but runs away on the bench: the watchdog puts the previous controller back
    within a bounded number of frames and reports it on telemetry/watchdog and in the status."""
    import dataclasses

    from services import assembly

    path, cfg, zclient, keys, _ = running
    events = transport.ring_subscriber(zclient, keys.telemetry("watchdog"), 16)
    assert transport.request(zclient, keys, wire.ControllerRequest(controller="integrator"), 10.0).applied
    assert transport.request(zclient, keys, wire.AutoRequest(state="on"), 10.0).applied
    st = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    good_kind, good_version = st["controller"], st["version"]
    base = assembly.known_wind_coefficients(cfg)
    bad = dataclasses.replace(base, version=max(st["coefficient_versions"].values(), default=0) + 100,
                              gains=np.asarray(base.gains) * 20, measurement_gain=np.asarray(base.measurement_gain) / 20)
    bad.validate(n=cfg.system.grid_size, delay_frames=cfg.system.delay_frames)  # stable on paper
    acks = transport.ring_subscriber(zclient, keys.coefficients_ack, 16)
    transport.declare_publisher(zclient, keys.coefficients, "control").put(wire.encode_coefficients(bad))
    ack = wire.decode_reply(wait_until(acks.try_recv, 30, what="the bad set's ack").payload)
    assert ack.applied and ack.version == bad.version, ack
    ev = wire.decode_telemetry(wait_until(events.try_recv, 60, what="a watchdog event").payload, "watchdog")
    assert ev.fields["reverted_from_version"] == bad.version
    assert (ev.controller, ev.version) == (good_kind, good_version)
    assert ev.frame - ack.frame <= cfg.fastloop.divergence_frames + 50  # bounded: it runs away within frames
    st = transport.get_status(zclient, keys, "fastloop")["fastloop"]
    assert (st["controller"], st["version"]) == (good_kind, good_version)
    assert st["reverts"][-1]["reverted_from"]["version"] == bad.version
    # leave the shared system as found
    assert transport.request(zclient, keys, wire.ControllerRequest(controller="integrator"), 10.0).applied


def test_a_restarted_bench_is_a_new_epoch_that_the_loop_and_the_wind_id_follow(procs, tmp_path):
    """Kill the bench and start a new one: its frames count from 0 in a new epoch. The fast loop takes
    the new epoch (no frame counted lost across the restart) and so does the wind ID, whose buffer
    starts again instead of waiting for frames beyond the old run's last one."""
    import os

    from services.config import load_config

    # listening all the time: the wind ID sees the restart as it happens (in bursts it would see it at its
    # next burst, seconds later: tests/test_frame_trust.py and the bursts test cover a resume across epochs)
    d = small_config(free_port(), loop=f"epoch{os.getpid()}",
                     windid={"frames": 512, "segment_length": 128, "listening": "continuous"})
    path = write_config(tmp_path / "pfc.toml", d)
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    procs.start("serve", "windid", "--config", str(path), name="windid")
    bench = procs.start("serve", "bench", "--config", str(path), name="bench")
    with transport.open_session(cfg.zenoh, "pytest", hub=False) as s:
        assert transport.wait_for_alive(s, keys, ["fastloop", "windid", "bench"], timeout_s=60)
        st = wait_until(lambda: (x := transport.get_status(s, keys)) and x["windid"]["frame"] > 600 and x, 120,
                        what="600 frames through the wind ID")
        old_epoch, old_frame = st["bench"]["epoch"], st["windid"]["frame"]
        assert st["fastloop"]["epoch"] == old_epoch and st["fastloop"]["epochs"] == 1
        assert procs.terminate(bench) == 0
        procs.start("serve", "bench", "--config", str(path), name="bench2")

        def followed():
            x = transport.get_status(s, keys)
            if "bench" not in x or x["bench"]["epoch"] == old_epoch:
                return None
            ok = (x["fastloop"]["epoch"] == x["bench"]["epoch"] and 100 < x["windid"]["frame"] < old_frame
                  and x["windid"]["buffer_restarts"] >= 1)
            return ok and x

        st2 = wait_until(followed, 120, what="the loop and the wind ID in the new bench's epoch")
    fl = st2["fastloop"]
    assert fl["epochs"] == 2 and fl["frames_lost"] == 0, fl
    assert fl["rejected"].get("slopes:epoch", 0) == cfg.fastloop.resync_frames - 1  # the price of a restart


def test_a_service_is_a_context_manager_whose_exit_leaves_no_token(tmp_path):
    """``with Service(cfg, name):`` serves its status and liveliness inside the block, nothing after it."""
    from services.config import load_config

    cfg = load_config(write_config(tmp_path / "ctx.toml", small_config(free_port(), loop=f"ctx{os.getpid()}")))
    keys = wire.Keys(cfg.zenoh.loop)
    with transport.Service(cfg, "windid", hub=True) as svc:
        assert svc.state == "running" and svc.session is not None
        with transport.open_session(cfg.zenoh, "pytest", hub=False) as client:
            assert transport.wait_for_alive(client, keys, ["windid"], timeout_s=30)
            assert transport.get_status(client, keys, "windid", 5.0)["windid"]["state"] == "running"
    assert svc.session is None and svc.state == "stopping"
    with transport.open_session(cfg.zenoh, "pytest", hub=True) as client:
        assert "windid" not in transport.alive_services(client, keys, 1.0)


def test_frames_that_waited_are_all_stepped_and_only_the_newest_one_is_sent(system_config, zclient):
    """Slopes messages waiting at once (the loop was held up): all go through the controller, in
    order (no hole in its history or in the POL), only the newest one's commands are sent, none is lost.
    A burst of 12 (a 12 ms stall at 1 kHz) fits in the slopes queue: none is evicted."""
    from services.fastloop_service import FastLoopService

    path, cfg = system_config
    keys = wire.Keys(cfg.zenoh.loop)
    n = cfg.system.grid_size
    commands = transport.ring_subscriber(zclient, keys.commands, capacity=16)
    rng = np.random.default_rng(0)
    slopes = [rng.standard_normal((2, n, n)) for _ in range(16)]
    assert cfg.fastloop.slopes_queue_frames >= 12
    svc = FastLoopService(cfg)
    with svc:  # its session, publishers and subscribers; its frame loop is driven from here
        wait_until(lambda: transport.alive_services(zclient, keys, 0.5) >= {"fastloop"}, 30, what="the loop")
        # the same frames through a loop of the same configuration, one at a time: the reference
        from services import assembly

        ref = assembly.build_fast_loop(cfg, cfg.controller.initial)
        expected = [ref.step(s[0], s[1]).tweeter_command.copy() for s in slopes]

        def deliver(*frames):
            for f in frames:
                zclient.put(keys.slopes, wire.encode_slopes(f, slopes[f][0], slopes[f][1], epoch=7))
            first = wait_until(svc.sub_slopes.try_recv, 10, what="slopes at the loop")
            time.sleep(0.3)  # the others arrive behind it
            svc._run_frame(first, time.perf_counter_ns())

        deliver(0)
        deliver(1)
        deliver(2, 3)  # both waiting: 2 is stepped without its commands, 3 is sent
        assert svc._watchdog._hold == 0  # a backlog of two is judged as usual
        deliver(*range(4, 16))  # 4-14 stepped unsent, 15 sent
        # the mirrors missed 11 frames' commands: the catch-up is not judged for 2 x 11 frames
        # (the 12 stepped frames took 12 of them)
        assert svc._watchdog._hold == 2 * 11 - 12
        n_act = int(svc.loop.dm_chain.woofer.n_actuators)
        sent = []

        def take():
            while (s := commands.try_recv()) is not None:
                sent.append(wire.decode_commands(s.payload.to_bytes(), n, n_act))
            return len(sent) >= 4

        wait_until(take, 10, what="the commands")
        time.sleep(0.3)
        take()
        assert [c.frame for c in sent] == [0, 1, 3, 15]
        np.testing.assert_allclose(sent[2].tweeter, expected[3], rtol=1e-12, atol=1e-9)  # 2 went through first
        np.testing.assert_allclose(sent[3].tweeter, expected[15], rtol=1e-12, atol=1e-9)  # so did 4-14
        st = svc.status()
        assert (st["frames"], st["frames_lost"], st["frames_unsent"]) == (16, 0, 12)


def test_a_set_arriving_while_the_worker_still_designs_its_defaults_gets_the_whole_check_budget(monkeypatch):
    """The coefficient worker answers in turn, its default sets first: a set sent before they are in
    used to share the 10 s check budget with their design and time out on a cold checkout (CI)."""
    import logging
    import multiprocessing as mp
    import threading

    from services import assembly, fastloop_service
    from services.config import load_config_text

    from services.config import dump_config_toml

    cfg = load_config_text(dump_config_toml(small_config(free_port())))
    ours, theirs = mp.Pipe(duplex=True)

    def slow_worker():  # the worker's protocol (services.fastloop_service._coefficient_worker), its defaults late
        time.sleep(0.8)  # designing the default sets; the set sent meanwhile waits in the pipe
        theirs.send(("defaults", {"pfc": None}))
        payload = theirs.recv_bytes()
        theirs.send(("ok", wire.decode_coefficients(payload, n=cfg.system.grid_size,
                                                    delay_frames=cfg.system.delay_frames)))

    class Alive:
        exitcode = None

        def is_alive(self):
            return True

    monkeypatch.setattr(fastloop_service, "_CHECK_WAIT_S", 0.5)  # shorter than the defaults' design
    svc = object.__new__(fastloop_service.FastLoopService)
    svc._worker, svc._worker_conn, svc._default_sets = Alive(), ours, None
    svc.log, svc.n, svc.delay = logging.getLogger("test"), cfg.system.grid_size, cfg.system.delay_frames
    payload = wire.encode_coefficients(assembly.known_wind_coefficients(cfg).with_version(3))
    t = threading.Thread(target=slow_worker, daemon=True)
    t.start()
    checked = svc._checked_coefficients(payload)
    t.join(5)
    assert checked.version == 3 and svc._default_sets == {"pfc": None}
