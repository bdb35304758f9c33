"""Real-time loop latency: free-running bench, fast loop, wind ID and recorder as processes.

For each frame rate the bench free-runs (it never waits) and timestamps, on
its own monotonic clock, the time from just before it puts the slopes of
frame n to the arrival of the commands computed from frame n; it publishes
those latencies on ``telemetry/bench``. This script collects them, asks the
bench for its in-time/late/missing counts, triggers a controller swap in the
middle of the run (``pfc swap pfc`` over Zenoh) and checks the frames around
it, and writes a JSON summary and a latency histogram PNG.

Targets (issue 5): >= 99.9 % of frames with commands in time, p50 <= 100 us,
p99 <= 200 us, a swap loses no frame.

Usage::

    python benchmarks/loop_latency.py                       # smoke run: 1 and 2 kHz, 10 s each
    python benchmarks/loop_latency.py --duration 60         # the issue's measurement
    python benchmarks/loop_latency.py --rates 1000 --duration 20 --out results/latency
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.config import dump_config_toml  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system, all threads, waited-for children) of a live process, from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    ticks = sum(int(x) for x in fields[11:15])
    return round(ticks / os.sysconf("SC_CLK_TCK"), 2)


def _config(base: Path, rate: float, port: int, loop: str, telemetry: dict | None = None) -> str:
    d = tomllib.loads(base.read_text())
    d.setdefault("system", {})["frame_rate_hz"] = float(rate)
    d.setdefault("bench", {})["clock"] = "free"
    # The fast loop is the hub (the default): it is up before the bench, so every
    # other process can connect and be waited for before frame 0.
    d["zenoh"] = {"loop": loop, "mode": "peer", "hub": "fastloop", "hub_listen": [f"tcp/127.0.0.1:{port}"],
                  "connect": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}
    if telemetry:
        d.setdefault("telemetry", {}).update(telemetry)
    return dump_config_toml(d)


def measure(base: Path, rate: float, duration_s: float, workdir: Path, swap: bool = True,
            windid: bool = True, recorder: bool = True, telemetry: dict | None = None) -> dict:
    from services import transport, wire
    from services.config import load_config

    port = _free_port()
    cfg_path = workdir / f"latency_{int(rate)}.toml"
    cfg_path.write_text(_config(base, rate, port, f"lat{int(rate)}-{os.getpid()}", telemetry))
    cfg = load_config(cfg_path)
    keys = wire.Keys(cfg.zenoh.loop)
    frames = int(rate * duration_s)
    procs = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")

    def start(*args, name):
        log = open(workdir / f"{name}_{int(rate)}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                             env=env, cwd=REPO, start_new_session=True)
        log.close()
        procs.append((name, p))
        return p

    start("serve", "fastloop", "--config", str(cfg_path), name="fastloop")
    others = ["fastloop"]
    if windid:
        start("serve", "windid", "--config", str(cfg_path), name="windid")
        others.append("windid")
    if recorder:
        # records the whole run (residual, pol, timing: the configuration's recorder.streams)
        start("serve", "recorder", "--config", str(cfg_path), "--output", str(workdir / f"rec_{int(rate)}.h5"),
              name="recorder")
        others.append("recorder")
    session = None
    fl_status: dict = {}
    cpu: dict = {}
    try:
        session = transport.open_session(cfg.zenoh, "bench-client", hub=False)
        if not transport.wait_for_alive(session, keys, others, timeout_s=60):
            raise RuntimeError(f"services {others} did not come up; logs in {workdir}")
        sub = transport.ring_subscriber(session, keys.telemetry("bench"), capacity=4096)
        cpu0 = {name: _cpu_s(p.pid) for name, p in procs}
        t_cpu0 = time.monotonic()
        bench = start("serve", "bench", "--config", str(cfg_path), "--frames", str(frames), name="bench")
        lat: dict[int, float] = {}
        swap_reply = None
        t0 = time.monotonic()
        bench_cpu = None
        while bench.poll() is None and time.monotonic() - t0 < duration_s + 60:
            bench_cpu = _cpu_s(bench.pid) or bench_cpu
            s = sub.try_recv()
            if s is None:
                if swap and swap_reply is None and lat and max(lat) > frames // 2:
                    swap_reply = transport.request(session, keys, wire.ControllerRequest(controller="pfc"), 5.0)
                time.sleep(0.005)
                continue
            m = wire.decode_telemetry(s.payload, "bench")
            for f, v in zip(m.arrays["frame"], m.arrays["latency_us"]):
                lat[int(f)] = float(v)
        t_cpu1 = time.monotonic()
        cpu_end = {name: _cpu_s(p.pid) for name, p in procs if name != "bench"}
        fl_status = transport.get_status(session, keys, "*", 3.0)
        cpu = dict(cpu_end)
        cpu["bench"] = bench_cpu
        # cores used while the bench ran (start-up excluded; the bench's own includes its start-up)
        run_cores = {name: round((cpu_end[name] - cpu0[name]) / (t_cpu1 - t_cpu0), 2)
                     for name in cpu_end if cpu_end[name] is not None and cpu0.get(name) is not None}
        # the bench exits after --frames; its final counts are in its log line "bench done: {...}"
        bench.wait(30)
        while (s := sub.try_recv()) is not None:
            m = wire.decode_telemetry(s.payload, "bench")
            for f, v in zip(m.arrays["frame"], m.arrays["latency_us"]):
                lat[int(f)] = float(v)
    finally:
        if session is not None:
            session.close()
        for name, p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for name, p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
    counts = {}
    for line in (workdir / f"bench_{int(rate)}.log").read_text().splitlines():
        if "bench done:" in line:
            counts = eval(line.split("bench done:", 1)[1].strip(), {"__builtins__": {}})  # noqa: S307 - our own log
    arr = np.array([lat[f] for f in sorted(lat)])
    fr = np.array(sorted(lat))
    finite = arr[np.isfinite(arr)]
    period_us = 1e6 / rate
    in_time = counts.get("in_time", int(np.sum(finite < period_us)))
    published = counts.get("published", frames)
    res = {
        "rate_hz": rate,
        "duration_s": duration_s,
        "frames": published,
        "counts": counts,
        "in_time_fraction": in_time / max(1, published),
        "latency_us_p50": float(np.percentile(finite, 50)) if finite.size else None,
        "latency_us_p99": float(np.percentile(finite, 99)) if finite.size else None,
        "latency_us_p999": float(np.percentile(finite, 99.9)) if finite.size else None,
        "latency_samples": int(finite.size),
        "swap": None,
        # CPU seconds per process (with its threads and children) over the whole process life
        "cpu_s": cpu,
        # cores (CPU s per wall s) used by each service while the bench ran
        "cores_during_run": run_cores,
        "services": {
            name: {k: st.get(k) for k in keys_ if k in st}
            for name, st in fl_status.items()
            for keys_ in [("frames", "frames_lost", "frames_skipped", "telemetry_dropped", "step_us_p50", "step_us_p99",
                           "recv_to_publish_us_p50", "recv_to_publish_us_p99", "decode_us_p50", "decode_us_p99",
                           "encode_us_p50", "put_us_p50", "put_us_p99", "identifications", "last_error",
                           "version", "controller", "state", "streams", "dropped", "rejected")]
        },
    }
    if swap_reply is not None:
        sf = swap_reply.frame
        window = (fr >= sf - 50) & (fr < sf + 50)
        res["swap"] = {
            "applied": swap_reply.applied, "frame": sf, "reason": swap_reply.reason,
            "frames_with_latency_around_swap": int(np.sum(window & np.isfinite(np.array([lat[f] for f in fr])))),
            "late_around_swap": int(np.sum(np.array([lat[f] for f in fr[window]]) >= period_us)),
        }
    res["_latencies"] = finite
    return res


# --------------------------------------------------------------------------- transport floor
def _floor_zcfg(port: int, hub: bool):
    from services.config import ZenohConfig

    ep = [f"tcp/127.0.0.1:{port}"]
    return ZenohConfig(loop="floor", mode="peer", hub="bench", hub_listen=ep, connect=ep, multicast_scouting=False)


def _echo(port: int, duration_s: float) -> int:
    """The fast loop's transport without its work: spin on try_recv (yielding), answer each message at once."""
    from services import transport

    transport.tight_timers()
    with transport.open_session(_floor_zcfg(port, False), "fastloop", hub=False) as s:
        sub = transport.ring_subscriber(s, "floor/slopes", 4)
        pub = transport.declare_publisher(s, "floor/commands", "loop")
        t_end = time.monotonic() + duration_s + 10
        while time.monotonic() < t_end:
            x = sub.try_recv()
            if x is None:
                os.sched_yield()  # like the fast loop's window (time.sleep(0) is a ~100 us sleep here)
                continue
            pub.put(x.payload.to_bytes())
    return 0


def floor(rate: float, duration_s: float, size: int = 10_400) -> dict:
    """Round trip through Zenoh alone: the bench's side (callback timestamps, awake and yielding until
    the reply is in, asleep until the next tick) and an echo spinning (yielding) like the fast loop in
    its window, same QoS and payload size as the slopes, no decoding or work.

    This is the least slopes->commands latency any design on these processes can have here.
    """
    import zenoh

    from services import transport

    port = _free_port()
    rx: list[tuple[int, int]] = []
    transport.tight_timers()
    sys.setswitchinterval(5e-5)
    with transport.open_session(_floor_zcfg(port, True), "bench", hub=True) as s:
        sub = s.declare_subscriber(  # noqa: F841 - kept alive for the run
            "floor/commands",
            zenoh.handlers.Callback(lambda smp: rx.append((time.perf_counter_ns(), int.from_bytes(smp.payload.to_bytes()[:8], "little")))),
        )
        pub = transport.declare_publisher(s, "floor/slopes", "loop")
        echo = subprocess.Popen([sys.executable, __file__, "--_echo", str(port), str(duration_s)], cwd=REPO,
                                start_new_session=True)
        try:
            time.sleep(3.0)  # the echo's session and routes
            body = bytes(size - 8)
            n = int(rate * duration_s)
            sent = np.zeros(n, dtype=np.int64)
            t = time.perf_counter()
            for i in range(n):
                t += 1.0 / rate
                rest = t - time.perf_counter()
                if rest > 0:
                    time.sleep(rest)
                sent[i] = time.perf_counter_ns()
                pub.put(i.to_bytes(8, "little") + body)
                awake = sent[i] + int(0.6e9 / rate)
                while len(rx) <= i and time.perf_counter_ns() < awake:
                    os.sched_yield()
            time.sleep(0.2)
        finally:
            echo.terminate()
            echo.wait(15)
    lat = np.array([(ta - sent[k]) / 1e3 for ta, k in rx if k < n])
    return {"_latencies": lat, "rate_hz": rate, "sent": n, "received": int(lat.size), "lost_fraction": 1 - lat.size / n,
            "rtt_us_p50": float(np.percentile(lat, 50)), "rtt_us_p99": float(np.percentile(lat, 99)),
            "in_period_fraction": float(np.sum(lat < 1e6 / rate)) / n}


def histogram(results: list[dict], path: Path, floors: list[dict] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        lat = r["_latencies"]
        if lat.size:
            ax.hist(np.clip(lat, 0, 3000), bins=np.linspace(0, 3000, 151), histtype="step", log=True,
                    label=f"{r['rate_hz']:.0f} Hz: p50 {r['latency_us_p50']:.0f} us, p99 {r['latency_us_p99']:.0f} us")
    for f in floors or []:
        ax.hist(np.clip(f["_latencies"], 0, 3000), bins=np.linspace(0, 3000, 151), histtype="step", log=True, ls=":",
                label=f"transport floor {f['rate_hz']:.0f} Hz (echo, no work): p50 {f['rtt_us_p50']:.0f} us")
    for t, s in ((100, "p50 target"), (200, "p99 target")):
        ax.axvline(t, color="k", ls="--" if t == 100 else ":", lw=1)
    ax.set_xlabel("slopes published -> commands received at the bench (us, clipped at 3 ms)")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_echo"]:
        return _echo(int(argv[1]), float(argv[2]))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "paper.toml"))
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per rate (issue: 60)")
    ap.add_argument("--out", default=None, help="directory for latency.json and latency_hist.png")
    ap.add_argument("--no-swap", action="store_true")
    ap.add_argument("--no-windid", action="store_true", help="diagnosis only: without the wind ID")
    ap.add_argument("--no-recorder", action="store_true", help="diagnosis only: without the recorder")
    ap.add_argument("--decimation", type=int, default=10,
                    help="telemetry.decimation of residual/commands/timing/state (default 10; POL stays at every "
                         "frame, the wind ID needs it)")
    ap.add_argument("--pol-decimation", type=int, default=None, help="diagnosis only: override telemetry.pol_decimation")
    ap.add_argument("--floor", action="store_true",
                    help="also measure the transport floor: the same QoS and payload echoed without any work")
    a = ap.parse_args(argv)
    tel = {k: v for k, v in (("decimation", a.decimation), ("pol_decimation", a.pol_decimation)) if v} or None
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pfc-latency-"))
    out.mkdir(parents=True, exist_ok=True)
    results = [measure(Path(a.config), r, a.duration, out, swap=not a.no_swap, windid=not a.no_windid,
                       recorder=not a.no_recorder, telemetry=tel) for r in a.rates]
    floors = [floor(r, min(a.duration, 20.0)) for r in a.rates] if a.floor else []
    histogram(results, out / "latency_hist.png", floors)
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    floors = [{k: v for k, v in f.items() if not k.startswith("_")} for f in floors]
    (out / "latency.json").write_text(json.dumps({"runs": clean, "floor": floors}, indent=1))
    for f in floors:
        print(f"floor {f['rate_hz']:.0f} Hz (Zenoh round trip, no work): p50 {f['rtt_us_p50']:.0f} us, "
              f"p99 {f['rtt_us_p99']:.0f} us, lost {100 * f['lost_fraction']:.2f} %, "
              f"back within the period {100 * f['in_period_fraction']:.2f} %")
    for r in clean:
        ok = (r["in_time_fraction"] >= 0.999 and (r["latency_us_p50"] or 1e9) <= 100 and (r["latency_us_p99"] or 1e9) <= 200)
        print(f"{r['rate_hz']:.0f} Hz, {r['frames']} frames: in time {100 * r['in_time_fraction']:.2f} %, "
              f"p50 {r['latency_us_p50']:.0f} us, p99 {r['latency_us_p99']:.0f} us, p99.9 {r['latency_us_p999']:.0f} us; "
              f"counts {r['counts']}; swap {r['swap']}; {'MEETS' if ok else 'MISSES'} targets")
        print(f"    CPU seconds: {r['cpu_s']}; cores used during the run: {r['cores_during_run']}")
        for name, st in r["services"].items():
            print(f"    {name}: {st}")
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
