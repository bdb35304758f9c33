"""Per-frame Python work of the fast loop's path (decode slopes, encode commands, put) when it
runs back to back, paced at 1 kHz with a sleep in between, or paced with a yielding spin in between.

On this VM code that runs once per millisecond after a sleep runs 2-3x slower than back to back
(cold caches / TLB after the vCPU halted). A Zenoh peer in a child process subscribes to the
commands so the put really sends.

    flock /tmp/pfc_bench.lock python benchmarks/paced_cost.py

Not part of the test suite.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _child(port: int) -> int:
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    with zenoh.open(c) as s:
        sub = s.declare_subscriber("pc/commands", zenoh.handlers.RingChannel(4))  # noqa: F841
        time.sleep(30)
    return 0


def main() -> int:
    if sys.argv[1:2] == ["--_child"]:
        return _child(int(sys.argv[2]))
    import zenoh

    from services import scheduling, transport, wire

    scheduling.tight_timers()
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    n = 36
    rng = np.random.default_rng(1)
    slopes = bytes(wire.encode_slopes(7, rng.normal(size=(n, n)).astype(np.float32),
                                      rng.normal(size=(n, n)).astype(np.float32), t_ns=time.time_ns()))
    woofer, tweeter, tt = rng.normal(size=97), rng.normal(size=(n, n)), rng.normal(size=2)
    with zenoh.open(c) as s:
        pub = transport.declare_publisher(s, "pc/commands", "loop")
        child = subprocess.Popen([sys.executable, __file__, "--_child", str(port)], start_new_session=True)
        try:
            while not pub.matching_status.matching:
                time.sleep(0.05)
            time.sleep(0.5)
            perf = time.perf_counter_ns
            for mode in ("back to back", "paced 1 ms, sleep", "paced 1 ms, yielding spin"):
                t_dec, t_enc, t_put = [], [], []
                t_next = perf()
                for i in range(2000):
                    if mode != "back to back":
                        t_next += 1_000_000
                        if mode.endswith("sleep"):
                            time.sleep(max(0, t_next - perf()) / 1e9)
                        else:
                            while perf() < t_next:
                                os.sched_yield()
                    t0 = perf()
                    msg = wire.decode_slopes(slopes, n)
                    t1 = perf()
                    payload = wire.encode_commands(msg.frame, woofer, tweeter, tt, t_slopes_ns=msg.t_ns)
                    t2 = perf()
                    pub.put(payload)
                    t3 = perf()
                    t_dec.append(t1 - t0)
                    t_enc.append(t2 - t1)
                    t_put.append(t3 - t2)
                med = lambda v: np.median(v) / 1e3  # noqa: E731
                p99 = lambda v: np.percentile(v, 99) / 1e3  # noqa: E731
                print(f"{mode:28s} decode {med(t_dec):6.1f} (p99 {p99(t_dec):6.1f})  encode {med(t_enc):6.1f} "
                      f"(p99 {p99(t_enc):6.1f})  put {med(t_put):6.1f} (p99 {p99(t_put):6.1f}) us", flush=True)
        finally:
            child.kill()
            child.wait()
    print("load average", os.getloadavg())
    return 0


if __name__ == "__main__":
    sys.exit(main())
