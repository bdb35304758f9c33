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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r}")


def _dump(d: dict, prefix: str = "") -> str:
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and not (isinstance(v, list) and v and isinstance(v[0], dict))}
    out = "".join(f"{k} = {_toml_value(v)}\n" for k, v in scalars.items())
    for k, v in d.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out += f"\n[{name}]\n" + _dump(v, name)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                out += f"\n[[{name}]]\n" + _dump(item, name)
    return out


def _config(base: Path, rate: float, port: int, loop: str) -> str:
    d = tomllib.loads(base.read_text())
    d.setdefault("system", {})["frame_rate_hz"] = float(rate)
    d.setdefault("bench", {})["clock"] = "free"
    d["zenoh"] = {"loop": loop, "mode": "peer", "hub": "bench", "hub_listen": [f"tcp/127.0.0.1:{port}"],
                  "connect": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}
    return _dump(d)


def measure(base: Path, rate: float, duration_s: float, workdir: Path, swap: bool = True) -> dict:
    from services import transport, wire
    from services.config import load_config

    port = _free_port()
    cfg_path = workdir / f"latency_{int(rate)}.toml"
    cfg_path.write_text(_config(base, rate, port, f"lat{int(rate)}"))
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
    start("serve", "windid", "--config", str(cfg_path), name="windid")
    start("serve", "recorder", "--config", str(cfg_path), "--output", str(workdir / f"rec_{int(rate)}.h5"), name="recorder")
    session = None
    try:
        session = transport.open_session(cfg.zenoh, "bench-client", hub=False)
        transport.wait_for_alive(session, keys, ["fastloop", "windid", "recorder"], timeout_s=60)
        sub = transport.ring_subscriber(session, keys.telemetry("bench"), capacity=4096)
        bench = start("serve", "bench", "--config", str(cfg_path), "--frames", str(frames), name="bench")
        lat: dict[int, float] = {}
        swap_reply = None
        t0 = time.monotonic()
        while bench.poll() is None and time.monotonic() - t0 < duration_s + 60:
            s = sub.try_recv()
            if s is None:
                if swap and swap_reply is None and lat and max(lat) > frames // 2:
                    swap_reply = transport.request(session, keys, wire.ControllerRequest(controller="pfc"), 5.0)
                time.sleep(0.005)
                continue
            m = wire.decode_telemetry(s.payload, "bench")
            for f, v in zip(m.arrays["frame"], m.arrays["latency_us"]):
                lat[int(f)] = float(v)
            status = None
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


def histogram(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        lat = r["_latencies"]
        if lat.size:
            ax.hist(np.clip(lat, 0, 3000), bins=np.linspace(0, 3000, 151), histtype="step", log=True,
                    label=f"{r['rate_hz']:.0f} Hz: p50 {r['latency_us_p50']:.0f} us, p99 {r['latency_us_p99']:.0f} us")
    for t, s in ((100, "p50 target"), (200, "p99 target")):
        ax.axvline(t, color="k", ls="--" if t == 100 else ":", lw=1)
    ax.set_xlabel("slopes published -> commands received at the bench (us, clipped at 3 ms)")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "paper.toml"))
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per rate (issue: 60)")
    ap.add_argument("--out", default=None, help="directory for latency.json and latency_hist.png")
    ap.add_argument("--no-swap", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pfc-latency-"))
    out.mkdir(parents=True, exist_ok=True)
    results = [measure(Path(a.config), r, a.duration, out, swap=not a.no_swap) for r in a.rates]
    histogram(results, out / "latency_hist.png")
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in results]
    (out / "latency.json").write_text(json.dumps(clean, indent=1))
    for r in clean:
        ok = (r["in_time_fraction"] >= 0.999 and (r["latency_us_p50"] or 1e9) <= 100 and (r["latency_us_p99"] or 1e9) <= 200)
        print(f"{r['rate_hz']:.0f} Hz, {r['frames']} frames: in time {100 * r['in_time_fraction']:.2f} %, "
              f"p50 {r['latency_us_p50']:.0f} us, p99 {r['latency_us_p99']:.0f} us, p99.9 {r['latency_us_p999']:.0f} us; "
              f"counts {r['counts']}; swap {r['swap']}; {'MEETS' if ok else 'MISSES'} targets")
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
