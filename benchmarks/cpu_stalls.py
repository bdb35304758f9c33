"""How long this machine takes a core away from a real-time thread that asks for almost nothing.

One process per CPU, pinned to it, under ``SCHED_FIFO`` above every thread of
the project, sleeps ``--sleep-us`` at a time (timer slack 1 ns) and records each
wake-up that came more than ``--threshold-us`` after the previous one. Nothing
of the project runs in it and it uses well under 1 % of a core: what it sees
is time the kernel or the hypervisor did not give to the highest-priority
thread of the guest. A fast loop whose core stalls for ``d`` at a frame period
``T`` finds ``d / T`` frames waiting and can only compute the newest; those
frames are lost however little the loop itself costs.

``benchmarks/loop_latency.py --floor`` runs it beside the bare floor, in the
same invocation, and reports the frames such stalls cost at each rate.

Usage::

    python benchmarks/cpu_stalls.py --duration 20            # every usable CPU, prints JSON
    python benchmarks/cpu_stalls.py --duration 20 --cpus 1

Needs ``SCHED_FIFO`` (root or CAP_SYS_NICE); without it the probe runs in the
normal class and says so. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def probe(cpu: int, duration_s: float, sleep_us: float, threshold_us: float, priority: int) -> dict:
    """Run on ``cpu`` for ``duration_s``; the stalls seen (wall time of their end, µs beyond the sleep)."""
    os.sched_setaffinity(0, {cpu})
    realtime = True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        realtime = False
    try:
        import ctypes

        ctypes.CDLL(None).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK: wake on time
    except (OSError, AttributeError):
        pass
    perf = time.perf_counter_ns
    threshold_ns = int(threshold_us * 1e3)
    nap = sleep_us / 1e6
    sleep_ns = int(sleep_us * 1e3)
    end = perf() + int(duration_s * 1e9)
    stalls: list[tuple[float, float]] = []
    wakeups = 0
    prev = perf()
    while prev < end:
        time.sleep(nap)
        now = perf()
        wakeups += 1
        late_ns = now - prev - sleep_ns  # beyond the sleep asked for
        if late_ns > threshold_ns:
            stalls.append((round(time.time(), 4), round(late_ns / 1e3, 1)))
        prev = now
    return {"cpu": cpu, "realtime": realtime, "duration_s": duration_s, "wakeups": wakeups, "stalls": stalls}


def frames_cost(stalls_us: list[float], rate_hz: float) -> int:
    """Frames a loop at ``rate_hz`` finds waiting, beyond the one it expects, after these stalls."""
    period_us = 1e6 / rate_hz
    return int(sum(int(s // period_us) for s in stalls_us))


def summary(results: list[dict], rates_hz: list[float] = ()) -> dict:
    """Per CPU: stalls per second, the longest, and the frames they would cost at each rate."""
    out = {}
    for r in results:
        lengths = [s for _, s in r["stalls"]]
        out[str(r["cpu"])] = {
            "realtime": r["realtime"],
            "stalls": len(lengths),
            "stalls_per_s": round(len(lengths) / r["duration_s"], 2),
            "stalled_ms": round(sum(lengths) / 1e3, 1),
            "longest_us": max(lengths, default=0.0),
            "frames_cost": {f"{rate:.0f}": frames_cost(lengths, rate) for rate in rates_hz},
        }
    return out


def measure(duration_s: float, cpus: list[int] | None = None, *, sleep_us: float = 1000.0,
            threshold_us: float = 1000.0, priority: int = 50) -> list[dict]:
    """One probe process per CPU (every usable one by default), all at once; their results."""
    cpus = sorted(os.sched_getaffinity(0)) if cpus is None else cpus
    procs = [subprocess.Popen([sys.executable, __file__, "--_probe", str(c), str(duration_s), str(sleep_us),
                               str(threshold_us), str(priority)], stdout=subprocess.PIPE, text=True)
             for c in cpus]
    results = []
    for p in procs:
        out, _ = p.communicate(timeout=duration_s + 30)
        results.append(json.loads(out))
    return results


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_probe"]:
        cpu, dur, nap, thr, prio = argv[1:6]
        print(json.dumps(probe(int(cpu), float(dur), float(nap), float(thr), int(prio))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds")
    ap.add_argument("--cpus", type=int, nargs="+", default=None, help="default: every usable CPU")
    ap.add_argument("--sleep-us", type=float, default=1000.0)
    ap.add_argument("--threshold-us", type=float, default=1000.0, help="a wake-up this much late is a stall")
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0], help="frame rates to cost the stalls at")
    args = ap.parse_args(argv)
    results = measure(args.duration, args.cpus, sleep_us=args.sleep_us, threshold_us=args.threshold_us)
    print(json.dumps({"summary": summary(results, args.rates), "stalls": {r["cpu"]: r["stalls"] for r in results}},
                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
