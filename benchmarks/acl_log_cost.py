"""What logging Zenoh's access-control decisions costs an *allowed* frame-path message.

eclipse-zenoh 1.10 logs every ACL decision, allowed or denied, at ``trace`` level
under one target (``zenoh::net::routing::interceptor::access_control``), and its
Python binding writes Zenoh's log to the process's stdout (fd 1) — nothing reaches
Python's ``logging``. So the only Zenoh-side switch that shows a denied put also
formats and writes a line for every allowed one. This measures what that costs on
the path the loop uses: a *bench* process (identity ``bench``, listening) puts
10 400-byte slopes on ``wfs/slopes`` at a fixed rate, an *echo* process (identity
``fastloop``) puts each one back on ``dm/commands``; both sessions are secured as
`pfc up`'s are (mutual TLS, user/password, the system's ACL).

Cases, interleaved (A B C A B C ...) so that a machine's load drifts through all of them:

``off``      no Zenoh log (what the services run with)
``link``     only the link-refusal targets services/refusals.py enables (warn/debug, no
             per-message line), fd 1 through the counting pipe: must equal ``off``
``acl-null`` the ACL target at trace, stdout to ``/dev/null`` (the formatting alone)
``acl-pipe`` the ACL target at trace, stdout to a pipe drained by a thread of the
             same process that parses it as a service does (services/refusals.py)

Reported per case: round trip p50/p99 (µs), CPU time per round trip of each process
(µs, from ``getrusage``: less sensitive to a loaded machine than latency), and Zenoh
log lines per round trip.

``--micro``: both sessions in one process, ``--n`` puts of 1 KB as fast as they go, process CPU
per put (every Zenoh thread included): the quietest figure on a loaded machine.

Usage::

    nice -n 19 python benchmarks/acl_log_cost.py --micro --n 20000   # 3 rounds x 4 cases, ~1 min
    nice -n 19 python benchmarks/acl_log_cost.py                      # the round trip, ~3 min
    python benchmarks/acl_log_cost.py --rounds 1 --n 1000

Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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

from services.refusals import directives  # noqa: E402 - after the path

CASES = {
    "off": None,
    "link": directives("links"),
    "acl-null": directives("all"),
    "acl-pipe": directives("all"),
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class _PipeCounter:
    """fd 1 -> a pipe; a thread feeds what Zenoh writes there to the services' own
    :class:`~services.refusals.RefusalCounter` (the parsing a service does) and counts the lines."""

    def __init__(self) -> None:
        from services.refusals import RefusalCounter

        r, w = os.pipe()
        os.dup2(w, 1)
        os.close(w)
        self.fd = r
        self.lines = 0
        self.counter = RefusalCounter()
        threading.Thread(target=self._drain, daemon=True).start()

    @property
    def denied(self) -> int:
        return self.counter.total()

    def _drain(self) -> None:
        while chunk := os.read(self.fd, 1 << 16):
            self.lines += chunk.count(b"\n")
            self.counter.feed(chunk)


def _session(role: str, port: int, creds: str):
    from services import transport
    from services.config import ZenohConfig

    ep = f"tcp/127.0.0.1:{port}"
    z = ZenohConfig(loop="aclcost", hub="bench", hub_listen=[ep], connect=[ep], credentials_dir=creds,
                    multicast_scouting=False)
    return transport.open_session(z, role)


def _log_setup(case: str):
    import zenoh

    counter = None
    if case in ("acl-pipe", "link"):  # as a service counts: fd 1 through a pipe
        counter = _PipeCounter()
    elif case == "acl-null":
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, 1)
    if CASES[case]:
        zenoh.init_log_from_env_or(CASES[case])
    return counter


def echo_main(case: str, port: int, creds: str, n: int) -> None:
    """The fast loop's stand-in: every slopes message goes straight back as a command."""
    from services import transport

    out = os.fdopen(os.dup(1), "w")  # the result line, whatever fd 1 becomes
    counter = _log_setup(case)
    s = _session("fastloop", port, creds)
    sub = transport.ring_subscriber(s, "pfc/aclcost/wfs/slopes", capacity=4)
    pub = transport.declare_publisher(s, "pfc/aclcost/dm/commands")
    got = 0
    cpu0 = None
    # a short sleep between polls, not a spin: the CPU time is then mostly the work per message
    # (the polling adds the same small amount to every case); the echo stops once the bench has
    # been silent for 3 s, so a message dropped on the way cannot hang the run
    last = time.monotonic()
    while time.monotonic() - last < 3.0:
        smp = sub.try_recv()
        if smp is None:
            time.sleep(0.0002)
            continue
        last = time.monotonic()
        got += 1
        if got == 200:  # after the warm-up
            cpu0 = _cpu_s()
        pub.put(smp.payload)
    timed = max(1, got - 200)
    cpu = _cpu_s() - cpu0 if cpu0 is not None else float("nan")
    res = {"echo_cpu_us": cpu / timed * 1e6, "echo_got": got}
    if counter is not None:
        time.sleep(0.2)
        res.update(echo_lines=counter.lines / timed, echo_denied=counter.denied)
    out.write(json.dumps(res) + "\n")
    out.flush()
    s.close()


def bench_main(case: str, port: int, creds: str, n: int, rate: float) -> dict:
    """Put slopes on an absolute schedule; stamp each command's arrival in a callback."""
    from services import transport

    counter = _log_setup(case)
    s = _session("bench", port, creds)
    arrivals: dict[int, float] = {}

    def on_cmd(smp) -> None:
        arrivals[int.from_bytes(smp.payload.to_bytes()[:8], "little")] = time.perf_counter()

    s.declare_subscriber("pfc/aclcost/dm/commands", on_cmd)
    pub = transport.declare_publisher(s, "pfc/aclcost/wfs/slopes")
    echo = subprocess.Popen([sys.executable, __file__, "--role", "echo", "--case", case, "--port", str(port),
                             "--creds", creds, "--n", str(n)], stdout=subprocess.PIPE, text=True)
    body = bytes(10_400 - 8)
    sent: dict[int, float] = {}
    # wait for the echo: first replies
    i = 0
    deadline = time.monotonic() + 60
    while not arrivals and time.monotonic() < deadline:
        pub.put(i.to_bytes(8, "little") + body)
        i += 1
        time.sleep(0.01)
    period = 1.0 / rate
    t_next = time.perf_counter()
    cpu0 = None
    first_timed = i + 200 - len(arrivals)
    while echo.poll() is None and i < first_timed + n:
        if i == first_timed:
            cpu0 = _cpu_s()
        t_next += period
        while (d := t_next - time.perf_counter()) > 0:
            time.sleep(d)
        sent[i] = time.perf_counter()
        pub.put(i.to_bytes(8, "little") + body)
        i += 1
    cpu_us = (_cpu_s() - cpu0) / n * 1e6 if cpu0 is not None else float("nan")
    time.sleep(0.3)
    line = echo.stdout.readline()  # the echo stops 3 s after the last slopes
    echo.wait(30)
    rtt = np.array([(arrivals[k] - sent[k]) * 1e6 for k in sent if k in arrivals and k >= first_timed])
    res = {"case": case, "n": len(rtt), "p50_us": float(np.percentile(rtt, 50)) if len(rtt) else None,
           "p99_us": float(np.percentile(rtt, 99)) if len(rtt) else None, "bench_cpu_us": cpu_us,
           "lost": sum(1 for k in sent if k >= first_timed and k not in arrivals)}
    res.update(json.loads(line) if line else {"echo": "no result"})
    if counter is not None:
        res.update(bench_lines=counter.lines)
    s.close()
    return res


def micro_main(case: str, port: int, creds: str, n: int) -> dict:
    """Both sessions in this process, ``n`` puts of 1 KB: process CPU per put (every Zenoh thread
    included), the sender's egress and the receiver's ingress decision each logged when on."""
    import zenoh

    counter = _log_setup(case)
    bench = _session("bench", port, creds)
    from services import transport
    from services.config import ZenohConfig

    ep = f"tcp/127.0.0.1:{port}"
    fl = transport.open_session(ZenohConfig(loop="aclcost", hub="bench", hub_listen=[ep], connect=[ep],
                                            peer_listen=[], credentials_dir=creds, multicast_scouting=False),
                                "fastloop")
    sub = bench.declare_subscriber("pfc/aclcost/dm/commands", zenoh.handlers.RingChannel(1))
    time.sleep(1.5)
    pub = fl.declare_publisher("pfc/aclcost/dm/commands")  # default QoS: blocks, drops nothing
    payload = bytes(1024)
    for _ in range(500):
        pub.put(payload)
    time.sleep(0.3)
    lines0 = counter.lines if counter is not None else 0
    c0 = time.process_time()
    for _ in range(n):
        pub.put(payload)
    time.sleep(0.5)  # the receiving side finishes; its idle time costs no CPU
    cpu_us = (time.process_time() - c0) / n * 1e6
    res = {"case": case, "cpu_us_per_put": cpu_us,
           "lines_per_put": (counter.lines - lines0) / n if counter is not None else None}
    del sub
    fl.close()
    bench.close()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", default="driver", choices=("driver", "bench", "echo"))
    ap.add_argument("--case", default="off", choices=tuple(CASES))
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--creds", default="")
    ap.add_argument("--n", type=int, default=2000, help="timed round trips per case")
    ap.add_argument("--rate", type=float, default=1000.0, help="slopes per second")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--micro", action="store_true",
                    help="both sessions in one process, CPU per put (quieter on a loaded machine)")
    a = ap.parse_args()
    if a.role == "echo":
        echo_main(a.case, a.port, a.creds, a.n)
        return
    if a.role == "bench":
        res = (micro_main(a.case, a.port, a.creds, a.n) if a.micro
               else bench_main(a.case, a.port, a.creds, a.n, a.rate))
        os.write(2, (json.dumps(res) + "\n").encode())  # fd 1 may be Zenoh's log
        return
    from services.security import write_credentials

    creds = write_credentials(Path(tempfile.mkdtemp(prefix="aclcost-")) / "creds")
    rows: dict[str, list[dict]] = {c: [] for c in CASES}
    for r in range(a.rounds):
        for case in CASES:
            p = subprocess.run([sys.executable, __file__, "--role", "bench", "--case", case, "--port",
                                str(_free_port()), "--creds", str(creds), "--n", str(a.n), "--rate", str(a.rate)]
                               + (["--micro"] if a.micro else []), capture_output=True, text=True, timeout=300)
            last = [ln for ln in p.stderr.splitlines() if ln.startswith("{")]
            res = json.loads(last[-1]) if last else {"case": case, "error": p.stderr[-500:]}
            rows[case].append(res)
            print(f"round {r}: {json.dumps(res)}", flush=True)
    if a.micro:
        print(f"\n{'case':9s} {'CPU us/put':>11s} {'lines/put':>10s}")
        for case, rs in rows.items():
            ok = [x for x in rs if "cpu_us_per_put" in x]
            if not ok:
                print(f"{case:9s} failed: {rs}")
                continue
            cpu = [x["cpu_us_per_put"] for x in ok]
            lpp = [x["lines_per_put"] for x in ok if x.get("lines_per_put") is not None]
            print(f"{case:9s} {np.median(cpu):11.1f} {(f'{np.median(lpp):10.2f}' if lpp else f'{chr(45):>10s}')}"
                  f"   (rounds: {', '.join(f'{v:.1f}' for v in cpu)})")
        return
    print(f"\n{'case':9s} {'p50 us':>8s} {'p99 us':>8s} {'bench cpu us':>13s} {'echo cpu us':>12s} {'lines/rt':>9s}")
    for case, rs in rows.items():
        ok = [x for x in rs if x.get("p50_us") is not None]
        if not ok:
            print(f"{case:9s} failed: {rs}")
            continue
        med = {k: float(np.median([x[k] for x in ok if k in x])) for k in ("p50_us", "p99_us", "bench_cpu_us",
                                                                            "echo_cpu_us")}
        lines = [x["echo_lines"] for x in ok if "echo_lines" in x]
        lpr = f"{np.median(lines):9.2f}" if lines else f"{'-':>9s}"
        print(f"{case:9s} {med['p50_us']:8.0f} {med['p99_us']:8.0f} {med['bench_cpu_us']:13.1f} "
              f"{med['echo_cpu_us']:12.1f} {lpr}")


if __name__ == "__main__":
    main()
