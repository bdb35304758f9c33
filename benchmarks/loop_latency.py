"""Real-time loop latency: free-running bench, fast loop, wind ID and recorder as processes.

For each frame rate the bench free-runs (it never waits) and timestamps, on
its own monotonic clock, the time from just before it puts the slopes of
frame n to the arrival of the commands computed from frame n; it publishes
those latencies on ``telemetry/bench``. This script collects them, asks the
bench for its in-time/late/missing counts, triggers a controller swap in the
middle of the run (``pfc swap pfc`` over Zenoh) and checks the frames around
it, and writes a JSON summary and a latency histogram PNG.

With ``--floor`` it also runs the bare end-to-end loop of
``benchmarks/e2e_floor.py`` at each rate, in the same invocation, and judges
the project against it (docs/BENCHMARKS.md, "Real-time loop"): in time within
0.5 points of the floor at 1 kHz (1 point at 2 kHz), p50 <= 1.3 x and p99 <=
2 x the floor's, no frame lost by the fast loop, none dropped by the recorder
on the streams it records, no frame late around the swap. Each service's CPU
share and resident memory (start and end of the run) are reported too.

Usage::

    python benchmarks/loop_latency.py                                  # smoke run: 1 and 2 kHz, 10 s each
    python benchmarks/loop_latency.py --rates 1000 2000 --duration 60 --floor --out results/latency
    python benchmarks/loop_latency.py --rates 1000 --duration 600 --floor   # soak: drift and memory
"""

from __future__ import annotations

import argparse
import json
import os
import signal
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _procinfo import cpu_s as _cpu_s, free_port as _free_port, rss_mb as _rss_mb, start_cli  # noqa: E402


def _growth(samples: dict[str, list[tuple[float, float]]], after_s: float) -> dict[str, float]:
    out = {}
    for name, v in samples.items():
        settled = [mb for t, mb in v if t >= after_s]
        if len(settled) >= 2:
            out[name] = round(settled[-1] - settled[0], 1)
    return out


def _config(base: Path, rate: float, port: int, loop: str, telemetry: dict | None = None,
            overrides: list[str] = ()) -> str:
    d = tomllib.loads(base.read_text())
    d.setdefault("system", {})["frame_rate_hz"] = float(rate)
    d.setdefault("bench", {})["clock"] = "free"
    d.setdefault("windid", {})["interval_s"] = 5.0  # an identification every 5 s, as the conditions say
    # The fast loop is the hub (the default): it is up before the bench, so every
    # other process can connect and be waited for before frame 0.
    # and, as `pfc up` does, the telemetry publisher listens on a port of its own that every reader dials
    d["zenoh"] = {"loop": loop, "mode": "peer", "hub": "fastloop", "hub_listen": [f"tcp/127.0.0.1:{port}"],
                  "connect": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False,
                  "telemetry_listen": [f"tcp/127.0.0.1:{_free_port()}"]}
    if telemetry:
        d.setdefault("telemetry", {}).update(telemetry)
    for item in overrides:  # "section.key=value", value as TOML (e.g. fastloop.wait="nap"), applied last
        dotted, _, value = item.partition("=")
        section, _, key = dotted.partition(".")
        if not (section and key and value):
            raise SystemExit(f"--set {item!r}: expected section.key=value")
        d.setdefault(section, {})[key] = tomllib.loads(f"v = {value}")["v"]
    return dump_config_toml(d)


def _http_up(port: int, timeout_s: float) -> bool:
    """Whether an HTTP server answers on 127.0.0.1:``port`` within ``timeout_s``."""
    import urllib.request

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2.0):
                return True
        except OSError:
            time.sleep(0.2)
    return False


def measure(base: Path, rate: float, duration_s: float, workdir: Path, swap: bool = True,
            windid: bool = True, recorder: bool = True, telemetry: dict | None = None,
            overrides: list[str] = (), view: bool = False) -> dict:
    from services import transport, wire
    from services.config import load_config, load_config_text

    port = _free_port()
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = workdir / f"latency_{int(rate)}.toml"
    text = _config(base, rate, port, f"lat{int(rate)}-{os.getpid()}", telemetry, overrides)
    if load_config_text(text).zenoh.auth == "on":
        # measured as `pfc up` runs: authenticated TLS links and the ACL (the default)
        from services.security import write_credentials

        creds = write_credentials(workdir / f"credentials_{int(rate)}", overwrite=True)
        text = text.replace("[zenoh]\n", f"[zenoh]\ncredentials_dir = {json.dumps(str(creds))}\n", 1)
    cfg_path.write_text(text)
    cfg = load_config(cfg_path)
    keys = wire.Keys(cfg.zenoh.loop)
    frames = int(rate * duration_s)
    procs = []

    def start(*args, name):
        return start_cli(procs, workdir / f"{name}_{int(rate)}.log", *args, name=name)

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
    view_port = None
    if view:
        # the dashboard's server side, as `pfc up --view` runs it (no browser attached). It is a client
        # that never listens, so its liveliness reaches only the sessions it dials (the hub): it is
        # waited for on its HTTP port instead
        view_port = _free_port()
        start("view", "--config", str(cfg_path), "--port", str(view_port), "--no-browser", name="view")
    session = None
    fl_status: dict = {}
    cpu: dict = {}
    run_cores: dict = {}
    rss: dict[str, list[tuple[float, float]]] = {}
    try:
        session = transport.open_session(cfg.zenoh, "bench-client", hub=False)
        if not transport.wait_for_alive(session, keys, others, timeout_s=60):
            missing = sorted(set(others) - transport.alive_services(session, keys, 2.0))
            raise RuntimeError(f"services {missing} of {others} did not come up; logs in {workdir}")
        if view_port is not None and not _http_up(view_port, 60.0):
            raise RuntimeError(f"the dashboard did not answer on port {view_port}; logs in {workdir}")
        st0 = transport.get_status(session, keys, "fastloop", 3.0).get("fastloop", {})
        pids = {name: p.pid for name, p in procs}
        if st0.get("telemetry_publisher_pid"):
            pids["telemetry"] = int(st0["telemetry_publisher_pid"])
        sub = transport.ring_subscriber(session, keys.telemetry("bench"), capacity=4096)
        cpu0 = {name: _cpu_s(pid) for name, pid in pids.items()}
        t_cpu0 = time.monotonic()
        bench = start("serve", "bench", "--config", str(cfg_path), "--frames", str(frames), name="bench")
        pids["bench"] = bench.pid
        lat: dict[int, float] = {}
        swap_reply = None
        t0 = time.monotonic()
        t_rss = 0.0
        bench_cpu = None
        bench_status = None
        while bench.poll() is None and time.monotonic() - t0 < duration_s + 60:
            bench_cpu = _cpu_s(bench.pid) or bench_cpu
            if time.monotonic() - t_rss >= 5.0:
                t_rss = time.monotonic()
                for name, pid in pids.items():
                    v = _rss_mb(pid)
                    if v is not None:
                        rss.setdefault(name, []).append((round(t_rss - t0, 1), v))
            s = sub.try_recv()
            if s is None:
                if swap and swap_reply is None and lat and max(lat) > frames // 2:
                    swap_reply = transport.request(session, keys, wire.ControllerRequest(controller="pfc"), 5.0)
                if bench_status is None and lat and max(lat) > 0.9 * frames:
                    # the bench exits after its last frame: its own figures are asked for before
                    bench_status = transport.get_status(session, keys, "bench", 3.0).get("bench")
                time.sleep(0.005)
                continue
            m = wire.decode_telemetry(s.payload, "bench")
            for f, v in zip(m.arrays["frame"], m.arrays["latency_us"]):
                lat[int(f)] = float(v)
        t_cpu1 = time.monotonic()
        cpu_end = {name: _cpu_s(pid) for name, pid in pids.items() if name != "bench"}
        fl_status = transport.get_status(session, keys, "*", 3.0)
        if bench_status:
            fl_status.setdefault("bench", bench_status)
        cpu = dict(cpu_end)
        cpu["bench"] = bench_cpu
        # cores used while the bench ran (start-up excluded; the bench's own includes its start-up)
        run_cores = {name: round((cpu_end[name] - cpu0[name]) / (t_cpu1 - t_cpu0), 3)
                     for name in cpu_end if cpu_end[name] is not None and cpu0.get(name) is not None}
        if bench_cpu is not None:
            run_cores["bench"] = round(bench_cpu / (t_cpu1 - t_cpu0), 3)
        # the bench exits after --frames; its final counts are in its log line "bench done: {...}"
        bench.wait(30)
        while (s := sub.try_recv()) is not None:
            m = wire.decode_telemetry(s.payload, "bench")
            for f, v in zip(m.arrays["frame"], m.arrays["latency_us"]):
                lat[int(f)] = float(v)
    finally:
        if session is not None:
            session.close()
        for name, p in reversed(procs):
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
        # resident memory (MB) sampled every 5 s: [(seconds into the run, MB), ...] per process
        "rss_mb": rss,
        # growth after start-up: from the first sample at least a third into the run (or 60 s) to the last
        "rss_growth_mb": _growth(rss, min(60.0, duration_s / 3)),
        "services": {
            name: {k: st.get(k) for k in keys_ if k in st}
            for name, st in fl_status.items()
            for keys_ in [("frames", "frames_lost", "frames_unsent", "telemetry_dropped", "telemetry_backlog", "wait", "step_us_p50", "step_us_p99",
                           "recv_to_publish_us_p50", "recv_to_publish_us_p99", "decode_us_p50", "decode_us_p99",
                           "encode_us_p50", "put_us_p50", "put_us_p99", "slopes_transit_us_p50", "slopes_transit_us_p99",
                           "latency_us_p50", "commands_transit_us_p50", "commands_transit_us_p99", "identifications", "last_error",
                           "version", "controller", "state", "streams", "dropped", "rejected", "cpu")]
        },
    }
    in_time_frames = {f for f, v in lat.items() if v < period_us}

    def around(frame: int, half_width: int = 50) -> dict:
        """Frames within +-half_width of a swap whose commands were not back within the period."""
        window = range(max(0, frame - half_width), min(published, frame + half_width))
        late = [f - frame for f in window if f not in in_time_frames]
        # offsets from the swap's first frame: a swap that costs frames shows them at 0..+2, while
        # the run's background rate of late frames scatters them over the window
        return {"frame": frame, "frames": len(window), "late_or_missing": len(late), "late_offsets": late,
                "background_late_per_window": round((1 - in_time / max(1, published)) * len(window), 2)}

    if swap_reply is not None:
        res["swap"] = {"applied": swap_reply.applied, "reason": swap_reply.reason, **around(swap_reply.frame)}
    # every swap the fast loop installed (the operator's and the wind ID's hot swaps)
    swaps = fl_status.get("fastloop", {}).get("swaps", [])
    res["swaps_installed"] = [dict(around(int(w["frame"])), what=w.get("what"), controller=w.get("controller"),
                                   version=w.get("version")) for w in swaps if int(w.get("frame", -1)) >= 0]
    rec = fl_status.get("recorder", {}).get("streams", {})
    recorded = set(cfg.recorder.streams)
    res["recorder_dropped"] = {k: v.get("dropped") for k, v in rec.items() if k in recorded}
    res["_latencies"] = finite
    return res


# --------------------------------------------------------------------------- transport floor
def floor(rate: float, duration_s: float) -> dict:
    """The bare end-to-end loop (benchmarks/e2e_floor.py) at ``rate`` for ``duration_s``, with the
    machine's own stalls (benchmarks/cpu_stalls.py, one real-time probe per CPU) measured meanwhile."""
    import threading

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import cpu_stalls
    import e2e_floor

    probes: dict = {}
    t = threading.Thread(target=lambda: probes.update(r=cpu_stalls.measure(duration_s)), daemon=True)
    t.start()
    res = e2e_floor.measure(rate, duration_s)
    t.join(duration_s + 60)
    if "r" in probes:
        res["cpu_stalls"] = cpu_stalls.summary(probes["r"], [rate])
    return res


def rate_key(run: dict) -> str:
    return f"{run['rate_hz']:.0f}"


VERDICT_POINTS = {1000.0: 0.5, 2000.0: 1.0}  # allowed in-time shortfall against the floor, points


def verdict(run: dict, fl: dict | None) -> dict:
    """Each criterion of docs/BENCHMARKS.md against the floor measured in the same invocation (``all``), and
    the frames the loop's core's own stalls would cost any loop (``frames_lost_by_machine_stalls_expected``)."""
    out: dict = {"frames_lost": run["services"].get("fastloop", {}).get("frames_lost") == 0,
                 "recorder_dropped": all(v == 0 for v in run.get("recorder_dropped", {}).values()),
                 "swap_hitless": all(w["late_or_missing"] == 0 for w in run.get("swaps_installed", []))}
    if fl:
        points = VERDICT_POINTS.get(run["rate_hz"], 1.0)
        out["in_time"] = 100 * run["in_time_fraction"] >= 100 * fl["in_time_fraction"] - points
        if run["latency_us_p50"] is not None:
            out["p50"] = run["latency_us_p50"] <= 1.3 * fl["latency_us_p50"]
            out["p99"] = run["latency_us_p99"] <= 2.0 * fl["latency_us_p99"]
    out["all"] = all(out.values())
    # not a criterion: whether the loop lost more frames than its core's stalls (measured beside the
    # floor, scaled to the run) leave waiting for any loop on this machine
    stalls = (fl or {}).get("cpu_stalls") or {}
    cpu = run["services"].get("fastloop", {}).get("cpu")
    if stalls and cpu is not None and str(cpu) in stalls:
        cost = stalls[str(cpu)]["frames_cost"][rate_key(run)] * run["duration_s"] / max(fl["duration_s"], 1e-9)
        out["frames_lost_by_machine_stalls_expected"] = round(cost)
    return out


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
                label=f"bare floor {f['rate_hz']:.0f} Hz: p50 {f['latency_us_p50']:.0f} us, "
                      f"p99 {f['latency_us_p99']:.0f} us")
    for r in results:
        ax.axvline(1e6 / r["rate_hz"], color="grey", ls="--", lw=0.8)
    ax.set_xlabel("slopes put -> commands back at the bench (us, clipped at 3 ms; dashed: frame period)")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "paper.toml"))
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per rate (the acceptance run: 60)")
    ap.add_argument("--out", default=None, help="directory for latency.json and latency_hist.png")
    ap.add_argument("--no-swap", action="store_true")
    ap.add_argument("--no-windid", action="store_true", help="diagnosis only: without the wind ID")
    ap.add_argument("--no-recorder", action="store_true", help="diagnosis only: without the recorder")
    ap.add_argument("--decimation", type=int, default=10,
                    help="telemetry.decimation of residual/commands/timing/state (default 10; POL stays at every "
                         "frame, the wind ID needs it)")
    ap.add_argument("--pol-decimation", type=int, default=None, help="diagnosis only: override telemetry.pol_decimation")
    ap.add_argument("--floor", action="store_true",
                    help="after each rate, run the bare end-to-end loop (benchmarks/e2e_floor.py) at that rate for "
                         "the same duration (at most 60 s) and judge the project against it")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="diagnosis: override a configuration value for every service, value in TOML syntax, "
                         "e.g. --set 'fastloop.wait=\"nap\"' or --set 'scheduling.slow_services=\"nice\"' (repeatable)")
    ap.add_argument("--view", action="store_true",
                    help="also run the dashboard (pfc view, no browser) beside the loop; --view-compare runs "
                         "each rate with and without it")
    ap.add_argument("--view-compare", action="store_true", help="each rate twice: without and with pfc view")
    a = ap.parse_args(argv)
    tel = {k: v for k, v in (("decimation", a.decimation), ("pol_decimation", a.pol_decimation)) if v} or None
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pfc-latency-"))
    out.mkdir(parents=True, exist_ok=True)
    results, floors = [], []
    for rate in a.rates:
        for view in ((False, True) if a.view_compare else (a.view,)):
            r = measure(Path(a.config), rate, a.duration, out / ("view" if view else "."), swap=not a.no_swap,
                        windid=not a.no_windid, recorder=not a.no_recorder, telemetry=tel, overrides=a.set, view=view)
            r["view"] = view
            results.append(r)
            if a.floor:
                floors.append(floor(rate, min(a.duration, 60.0)))
    histogram(results, out / "latency_hist.png", floors)
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    floors = [{k: v for k, v in f.items() if not k.startswith("_")} for f in floors]
    for r, f in zip(clean, floors or [None] * len(clean)):
        r["floor"] = f
        r["verdict"] = verdict(r, f)
    (out / "latency.json").write_text(json.dumps({"runs": clean, "floor": floors}, indent=1))
    for r in clean:
        f = r["floor"]
        print(f"{r['rate_hz']:.0f} Hz{' with pfc view' if r.get('view') else ''}, {r['frames']} frames: in time {100 * r['in_time_fraction']:.2f} %, "
              f"p50 {r['latency_us_p50']:.0f} us, p99 {r['latency_us_p99']:.0f} us, p99.9 {r['latency_us_p999']:.0f} us; "
              f"counts {r['counts']}")
        if f:
            print(f"    bare floor, same invocation: in time {100 * f['in_time_fraction']:.2f} %, "
                  f"p50 {f['latency_us_p50']:.0f} us, p99 {f['latency_us_p99']:.0f} us")
            for cpu, st in (f.get("cpu_stalls") or {}).items():
                print(f"    CPU {cpu} meanwhile (a real-time probe): {st['stalls_per_s']} stalls/s over 1 ms, longest "
                      f"{st['longest_us'] / 1e3:.1f} ms, {st['stalled_ms']} ms in all: frames a loop at this rate "
                      f"would find waiting {st['frames_cost'][f'{rate_key(r)}']} (scaled to the run: "
                      f"{round(st['frames_cost'][f'{rate_key(r)}'] * r['duration_s'] / f['duration_s'])})")
        print(f"    verdict: {r['verdict']}")
        print(f"    operator swap: {r['swap']}; swaps installed: {r['swaps_installed']}")
        print(f"    recorder dropped: {r['recorder_dropped']}")
        print(f"    cores used during the run: {r['cores_during_run']}; RSS growth (MB): {r['rss_growth_mb']}")
        for name, st in r["services"].items():
            print(f"    {name}: {st}")
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
