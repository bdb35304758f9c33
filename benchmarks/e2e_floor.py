"""The bare end-to-end loop: the least a Python loop over Zenoh can cost on this machine.

Two processes and nothing of the project's: a *bench* that sleeps to its tick
and puts 2 x N x N float32 slopes behind a 16-byte header (frame, stamp), and
a *fast loop* that spins on ``try_recv``, does ``rfft2``, a 3-layer per-mode
state update and ``irfft2``, and puts its commands (the header, its own stamp
and an N x N float32 map) plus one telemetry message per frame. Same Zenoh
version, peer mode on loopback TCP, same QoS as the project's loop topics, no
validation. The bench counts a frame *answered* when its commands arrive
before the next frame's slopes are put, and its latency from its put to that
arrival.

``benchmarks/loop_latency.py --floor`` runs it beside the project's loop, in
the same invocation: only a ratio against the floor measured alongside means
anything on a shared machine.

Usage::

    python benchmarks/e2e_floor.py --rate 1000 --duration 20     # both processes, prints JSON
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from _procinfo import free_port as _free_port  # noqa: E402

N = 36
LAYERS = 3


def _session(port: int, listen: bool):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(conf)


def _loop_qos():
    import zenoh

    return dict(express=True, priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.DROP)


def bench(rate_hz: float, duration_s: float, port: int) -> dict:
    """Put slopes at ``rate_hz`` for ``duration_s``; collect commands between ticks; return the counts."""
    import zenoh

    period = 1.0 / rate_hz
    frames = int(round(duration_s * rate_hz))
    slopes = np.random.default_rng(1).standard_normal((2, N, N)).astype(np.float32).tobytes()
    put_ns = np.zeros(frames, dtype=np.int64)
    answered = np.zeros(frames, dtype=bool)
    latency_us = np.full(frames, np.nan)
    with _session(port, listen=True) as s:
        pub = s.declare_publisher("floor/wfs/slopes", **_loop_qos())
        sub = s.declare_subscriber("floor/dm/commands", zenoh.handlers.RingChannel(64))
        time.sleep(2.0)  # the fast loop connects and declares its subscriber

        def take(now_frame: int) -> None:
            while (smp := sub.try_recv()) is not None:
                t_arr = time.perf_counter_ns()
                f = int.from_bytes(smp.payload.to_bytes()[:8], "little")
                # in time: commands of the frame last put, before the next put
                if f == now_frame and not answered[f]:
                    answered[f] = True
                    latency_us[f] = (t_arr - put_ns[f]) / 1e3

        t0 = time.perf_counter()
        for i in range(frames):
            tick = t0 + i * period
            while (rest := tick - time.perf_counter()) > 0:
                take(i - 1)
                if rest > 2e-4:
                    time.sleep(min(rest - 1.5e-4, 2e-4))
            take(i - 1)
            put_ns[i] = time.perf_counter_ns()
            pub.put(i.to_bytes(8, "little") + put_ns[i].item().to_bytes(8, "little") + slopes)
        time.sleep(max(period, 0.005))
        take(frames - 1)
    lat = latency_us[answered]
    return {"rate_hz": rate_hz, "duration_s": duration_s, "frames": frames, "answered": int(answered.sum()),
            "in_time_fraction": float(answered.mean()), "latency_us_p50": float(np.percentile(lat, 50)),
            "latency_us_p99": float(np.percentile(lat, 99)), "latency_us_max": float(lat.max()),
            "_latencies": lat}


def fast(port: int, duration_s: float) -> None:
    """Spin on the slopes, do an FTR-sized FFT pair and a 3-layer update, put commands and telemetry."""
    import scipy.fft as sfft
    import zenoh

    rng = np.random.default_rng(2)
    half = (N, N // 2 + 1)
    filt = rng.standard_normal((2, *half)) + 1j * rng.standard_normal((2, *half))
    alpha = 0.1 * (rng.standard_normal((LAYERS, *half)) + 0j)
    gain = alpha.copy()
    state = np.zeros((LAYERS, *half), dtype=complex)
    with _session(port, listen=False) as s:
        sub = s.declare_subscriber("floor/wfs/slopes", zenoh.handlers.RingChannel(4))
        pub = s.declare_publisher("floor/dm/commands", **_loop_qos())
        tel = s.declare_publisher("floor/telemetry/residual", priority=zenoh.Priority.DATA_LOW)
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            smp = sub.try_recv()
            if smp is None:
                continue
            b = smp.payload.to_bytes()
            slopes = np.frombuffer(b, np.float32, offset=16).reshape(2, N, N)
            modes = sfft.rfft2(slopes, axes=(1, 2))
            estimate = filt[0] * modes[0] + filt[1] * modes[1]
            state *= alpha
            state += gain * estimate
            phase = sfft.irfft2(state.sum(axis=0), s=(N, N)).astype(np.float32)
            stamp = time.perf_counter_ns().to_bytes(8, "little")
            pub.put(b[:16] + stamp + phase.tobytes())
            tel.put(b[:16] + phase.tobytes())


def measure(rate_hz: float, duration_s: float) -> dict:
    """Run both processes (the fast loop as a child) and return the bench's figures."""
    port = _free_port()
    child = subprocess.Popen([sys.executable, __file__, "--_fast", str(port), str(duration_s + 5.0)],
                             start_new_session=True)
    try:
        time.sleep(0.3)
        return bench(rate_hz, duration_s, port)
    finally:
        child.terminate()
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait(5)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_fast"]:
        fast(int(argv[1]), float(argv[2]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0, help="frame rate, Hz")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds")
    a = ap.parse_args(argv)
    r = measure(a.rate, a.duration)
    print(json.dumps({k: v for k, v in r.items() if not k.startswith("_")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
