"""Zenoh round trip between two Python processes, one knob at a time.

The "transport floor" of the real-time loop: a *bench* process puts a payload
on ``floor/slopes`` and an *echo* process puts it back on ``floor/commands``
with no work; the bench measures put -> arrival on its monotonic clock. Each
case changes one thing against the baseline (the setup of
``benchmarks/loop_latency.py --floor``):

=================  ===========================================================
knob               values
=================  ===========================================================
``qos``            ``loop`` (REAL_TIME / express / DROP, services.transport.QOS) or ``default``
``echo``           how the echo waits: ``spin`` (pure ``try_recv`` spin), ``sleep0``
                   (``try_recv`` + ``time.sleep(0)``), ``yield`` (+ ``os.sched_yield()``),
                   ``recv`` (blocking ``RingChannel.recv()``)
``bench_rx``       how the bench gets the reply: ``callback`` (stamped in a Callback handler,
                   main thread asleep until the next tick), ``cbyield`` (callback stamps, the main
                   thread spins on ``os.sched_yield()`` until the reply is in), ``spin`` (spins on a
                   RingChannel ``try_recv``), ``yield`` (``try_recv`` + ``os.sched_yield()``),
                   ``recv`` (blocking ``recv()``)
``pace``           bench between sends: ``sleep`` (absolute schedule, ``time.sleep``), ``spin``
                   (busy-wait to the tick), ``b2b`` (next put as soon as the reply is in)
``size``           payload bytes (10 400 = the float32 36x36 slopes message)
``zbytes``         put a ``zenoh.ZBytes`` built beforehand instead of ``bytes``
``topology``       ``ours`` (services.transport.zenoh_config: the bench listens, the echo
                   connects AND listens on an ephemeral port) or ``direct`` (echo only connects)
``endpoint``       ``tcp`` or ``unixsock`` (``unixsock-stream``)
``shm``            Zenoh shared memory (``transport/shared_memory/enabled``; on by default in
                   1.10, and payloads > 3 kB then go through it)
``lowlatency``     ``transport/unicast/lowlatency`` (and QoS off, which it requires): no
                   transmission pipeline / TX task between the put and the socket
``slack``          the processes' timer slack in ns (Linux default 50 000; ``prctl``)
``switch``         both processes' ``sys.setswitchinterval`` (s; Python default 0.005): how long a
                   thread that wants the GIL (e.g. Zenoh delivering a sample) waits for a
                   spinning thread to hand it over
=================  ===========================================================

Usage (each case ~3 s; under the bench lock)::

    flock /tmp/pfc_bench.lock python benchmarks/zenoh_floor.py                 # the study matrix
    flock /tmp/pfc_bench.lock python benchmarks/zenoh_floor.py --case echo=spin size=100
    python benchmarks/zenoh_floor.py --help

Not part of the test suite.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BASE = dict(qos="loop", echo="sleep0", bench_rx="callback", pace="sleep", size=10_400, zbytes=False,
            topology="ours", endpoint="tcp", shm=True, slack=50_000, switch=0.005, lowlatency=False, rate=1000.0, n=2000)

#: the study: (label, changes against BASE)
MATRIX = [
    ("baseline = loop_latency --floor", {}),
    ("echo pure spin", dict(echo="spin")),
    ("echo sched_yield", dict(echo="yield")),
    ("echo blocking recv", dict(echo="recv")),
    ("timer slack 1 ns, echo sleep0", dict(slack=1)),
    ("switch interval 10 us", dict(switch=1e-5)),
    ("echo spin, switch 10 us", dict(echo="spin", switch=1e-5)),
    ("echo yield, switch 10 us", dict(echo="yield", switch=1e-5)),
    ("echo recv, switch 10 us", dict(echo="recv", switch=1e-5)),
    ("lowlatency transport", dict(lowlatency=True)),
    ("echo yield + lowlatency", dict(echo="yield", lowlatency=True)),
    ("echo spin + lowlatency", dict(echo="spin", lowlatency=True)),
    ("echo yield + lowlatency, bench recv", dict(echo="yield", lowlatency=True, bench_rx="recv")),
    ("default QoS", dict(qos="default")),
    ("payload 100 B", dict(size=100)),
    ("ZBytes payload", dict(zbytes=True)),
    ("shared memory off", dict(shm=False)),
    ("echo connects only (direct)", dict(topology="direct")),
    ("unixsock-stream", dict(endpoint="unixsock")),
    ("bench spins on ring", dict(bench_rx="spin")),
    ("bench blocking recv", dict(bench_rx="recv")),
    ("bench paced by spin", dict(pace="spin")),
    ("back to back", dict(pace="b2b")),
    ("echo spin sw10us + bench spin rx sw10us", dict(echo="spin", bench_rx="spin", switch=1e-5)),
    ("echo spin sw10us + bench spin pace+rx", dict(echo="spin", bench_rx="spin", pace="spin", switch=1e-5)),
    ("echo yield sw10us + bench yield-free recv", dict(echo="yield", bench_rx="recv", switch=1e-5)),
    ("echo yield + bench cbyield", dict(echo="yield", bench_rx="cbyield")),
    ("echo yield + bench yield", dict(echo="yield", bench_rx="yield")),
    ("echo yield + bench cbyield + lowlatency", dict(echo="yield", bench_rx="cbyield", lowlatency=True)),
    ("echo yield + bench yield + lowlatency", dict(echo="yield", bench_rx="yield", lowlatency=True)),
    ("echo spin + bench cbyield + lowlatency", dict(echo="spin", bench_rx="cbyield", lowlatency=True)),
    ("RTC doc: both recv, b2b", dict(echo="recv", bench_rx="recv", pace="b2b")),
    ("RTC doc: echo spin, bench recv, b2b", dict(echo="spin", bench_rx="recv", pace="b2b")),
]


def set_timer_slack(ns: int) -> None:
    """``prctl(PR_SET_TIMERSLACK)`` for the calling thread (threads started later inherit it)."""
    ctypes.CDLL(None, use_errno=True).prctl(29, int(ns), 0, 0, 0)


def _conf(p: dict, role: str, addr: str):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", json.dumps(bool(p["shm"])))
    if p["lowlatency"]:
        # no transmission pipeline: the put writes the link itself (Zenoh requires QoS off for it)
        c.insert_json5("transport/unicast/lowlatency", "true")
        c.insert_json5("transport/unicast/qos/enabled", "false")
    if role == "bench":
        c.insert_json5("listen/endpoints", json.dumps([addr]))
        c.insert_json5("connect/endpoints", "[]")
    else:
        c.insert_json5("connect/endpoints", json.dumps([addr]))
        if p["topology"] == "ours":
            eph = "tcp/127.0.0.1:0" if p["endpoint"] == "tcp" else f"unixsock-stream/{addr.split('/', 1)[1]}.echo"
            c.insert_json5("listen/endpoints", json.dumps([eph]))
        else:
            c.insert_json5("listen/endpoints", "[]")
    return c


def _pub(session, key: str, p: dict):
    import zenoh

    if p["qos"] == "loop":
        from services.transport import QOS

        return session.declare_publisher(key, **QOS["loop"])
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)


def echo_main(p: dict, addr: str) -> int:
    import zenoh

    set_timer_slack(p["slack"])
    sys.setswitchinterval(p["switch"])
    from services.transport import QOS  # noqa: F401 - imported before the session (slow under load)

    with zenoh.open(_conf(p, "echo", addr)) as s:
        sub = s.declare_subscriber("floor/slopes", zenoh.handlers.RingChannel(4))
        pub = _pub(s, "floor/commands", p)
        t_end = time.monotonic() + p["n"] / p["rate"] + 15
        mode = p["echo"]
        wait = {"sleep0": lambda: time.sleep(0), "yield": os.sched_yield, "spin": None}.get(mode)
        while time.monotonic() < t_end:
            if mode == "recv":
                try:
                    x = sub.recv()
                except zenoh.ZError:
                    break
            else:
                x = sub.try_recv()
                if x is None:
                    if wait is not None:
                        wait()
                    continue
            t_got = time.perf_counter_ns()
            b = x.payload.to_bytes()
            # stamps for the bench's hop decomposition (CLOCK_MONOTONIC is shared by processes)
            pub.put(b[:8] + t_got.to_bytes(8, "little") + time.perf_counter_ns().to_bytes(8, "little") + b[24:])
    return 0


def run_case(p: dict) -> dict:
    """One bench/echo pair with parameters ``p`` (see :data:`BASE`); returns round-trip statistics (us)."""
    import zenoh

    set_timer_slack(p["slack"])
    sys.setswitchinterval(p["switch"])
    if p["endpoint"] == "tcp":
        with socket.socket() as so:
            so.bind(("127.0.0.1", 0))
            addr = f"tcp/127.0.0.1:{so.getsockname()[1]}"
    else:
        addr = f"unixsock-stream/{tempfile.mktemp(prefix='zfloor-', suffix='.sock')}"
    n = int(p["n"])
    rx = collections.deque()
    perf = time.perf_counter_ns
    with zenoh.open(_conf(p, "bench", addr)) as s:
        if p["bench_rx"] in ("callback", "cbyield"):
            sub = s.declare_subscriber(  # noqa: F841 - kept alive for the run
                "floor/commands",
                zenoh.handlers.Callback(lambda smp: rx.append((perf(), smp.payload.to_bytes()[:24]))),
            )
        else:
            sub = s.declare_subscriber("floor/commands", zenoh.handlers.RingChannel(16))
        pub = _pub(s, "floor/slopes", p)
        echo = subprocess.Popen([sys.executable, __file__, "--_echo", json.dumps(p), addr], cwd=REPO,
                                start_new_session=True)
        try:
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.05)
            # warm-up: until the echo answers (its routes and loop are up), then 0.5 s more
            deadline = time.monotonic() + 20
            warm = zenoh.ZBytes((1 << 62).to_bytes(8, "little"))
            while time.monotonic() < deadline:
                pub.put(warm)
                time.sleep(0.05)
                if p["bench_rx"] in ("callback", "cbyield"):
                    if rx:
                        break
                elif sub.try_recv() is not None:
                    break
            time.sleep(0.5)
            while p["bench_rx"] not in ("callback", "cbyield") and sub.try_recv() is not None:
                pass
            rx.clear()
            body = bytes(max(0, p["size"] - 8))
            sent = np.zeros(n, dtype=np.int64)
            got = np.full(n, -1, dtype=np.int64)
            echo_got = np.zeros(n, dtype=np.int64)  # echo: sample out of try_recv/recv
            echo_put = np.zeros(n, dtype=np.int64)  # echo: just before its put
            period = int(1e9 / p["rate"])
            waiting = [0]
            kick_stop = threading.Event()

            def kicker():
                while not kick_stop.wait(0.02):
                    if waiting[0] and perf() - waiting[0] > 50_000_000:
                        pub.put(zenoh.ZBytes((1 << 61).to_bytes(8, "little")))

            if p["bench_rx"] == "recv":
                threading.Thread(target=kicker, daemon=True).start()
            t = perf()
            for i in range(n):
                msg = i.to_bytes(8, "little") + body
                if p["zbytes"]:
                    msg = zenoh.ZBytes(msg)
                if p["pace"] != "b2b":
                    t += period
                    if p["pace"] == "sleep":
                        rest = t - perf()
                        if rest > 0:
                            time.sleep(rest / 1e9)
                    else:
                        while perf() < t:
                            pass
                sent[i] = perf()
                pub.put(msg)
                if p["bench_rx"] == "cbyield":
                    # stay awake (yielding the CPU and the GIL) until the callback has the reply
                    t_give = sent[i] + (50_000_000 if p["pace"] == "b2b" else period // 2)
                    while len(rx) <= i and perf() < t_give:
                        os.sched_yield()
                    continue
                if p["bench_rx"] == "callback":
                    if p["pace"] == "b2b":
                        t_give = perf() + 50_000_000
                        while len(rx) <= i and perf() < t_give:
                            time.sleep(0)  # lets the callback thread take the GIL
                    continue
                t_give = sent[i] + (50_000_000 if p["pace"] == "b2b" else period // 2)
                while True:
                    if p["bench_rx"] == "recv":
                        # a lost reply would block recv() for ever: the kicker thread puts a
                        # dummy message after 50 ms, whose echo unblocks it
                        waiting[0] = perf()
                        x = sub.recv()
                        waiting[0] = 0
                    else:
                        if perf() >= t_give:
                            break
                        x = sub.try_recv()
                        if x is None:
                            continue
                    t_arr = perf()
                    head = x.payload.to_bytes()[:24]
                    k = int.from_bytes(head[:8], "little")
                    if 0 <= k < n:
                        got[k] = t_arr
                        echo_got[k] = int.from_bytes(head[8:16], "little")
                        echo_put[k] = int.from_bytes(head[16:24], "little")
                    if k == i or (p["bench_rx"] == "recv" and perf() >= t_give):
                        break
            kick_stop.set()
            time.sleep(0.2)
        finally:
            echo.terminate()
            echo.wait(15)
    for ta, head in rx:
        k = int.from_bytes(head[:8], "little")
        if 0 <= k < n and got[k] < 0:
            got[k] = ta
            echo_got[k] = int.from_bytes(head[8:16], "little")
            echo_put[k] = int.from_bytes(head[16:24], "little")
    ok = got > 0
    lat = (got[ok] - sent[ok]) / 1e3
    hop1 = (echo_got[ok] - sent[ok]) / 1e3
    hop2 = (got[ok] - echo_put[ok]) / 1e3
    med = lambda v: round(float(np.median(v)), 1) if v.size else None  # noqa: E731
    return {"n": n, "received": int(ok.sum()),
            "p50_us": round(float(np.percentile(lat, 50)), 1) if lat.size else None,
            "p90_us": round(float(np.percentile(lat, 90)), 1) if lat.size else None,
            "p99_us": round(float(np.percentile(lat, 99)), 1) if lat.size else None,
            "min_us": round(float(lat.min()), 1) if lat.size else None,
            "within_200us": round(float(np.sum(lat <= 200) / n), 4),
            # one-way parts: bench put -> echo has the sample; echo's put -> bench has the reply
            "hop1_p50_us": med(hop1), "hop2_p50_us": med(hop2), "echo_p50_us": med(lat - hop1 - hop2)}


def _parse_case(items: list[str]) -> dict:
    p = dict(BASE)
    for it in items:
        k, v = it.split("=", 1)
        if k not in p:
            raise SystemExit(f"unknown knob {k!r}; knobs: {sorted(p)}")
        t = type(BASE[k])
        p[k] = (v.lower() in ("1", "true", "yes")) if t is bool else t(v)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_echo"]:
        return echo_main(json.loads(argv[1]), argv[2])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", nargs="*", default=None, help="one case: knob=value ... against the baseline")
    ap.add_argument("--only", nargs="*", default=None, help="matrix rows whose label contains one of these")
    ap.add_argument("--n", type=int, default=BASE["n"], help="round trips per case")
    ap.add_argument("--rate", type=float, default=BASE["rate"], help="sends per second when paced")
    ap.add_argument("--json", default=None, help="write the results here")
    a = ap.parse_args(argv)
    cases = [("case " + " ".join(a.case), _parse_case(a.case))] if a.case is not None else [
        (label, dict(BASE, **ch)) for label, ch in MATRIX if not a.only or any(o in label for o in a.only)]
    out = []
    print(f"load average {os.getloadavg()}")
    for label, p in cases:
        p = dict(p, n=a.n, rate=a.rate)
        r = run_case(p)
        out.append({"label": label, "params": p, **r})
        print(f"{label:42s} p50 {r['p50_us']!s:>7} p90 {r['p90_us']!s:>7} p99 {r['p99_us']!s:>8} min {r['min_us']!s:>6} us"
              f"  got {r['received']}/{r['n']}  <=200us {100 * r['within_200us']:.1f} %"
              f"  | hop1 {r['hop1_p50_us']} echo {r['echo_p50_us']} hop2 {r['hop2_p50_us']}", flush=True)
    print(f"load average {os.getloadavg()}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
