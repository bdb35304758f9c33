"""What waking a sleeping process costs on this VM, without Zenoh.

Two processes ping-pong a small message over a pipe pair (or a loopback TCP
socket). Each side either *blocks* in ``read`` (the kernel puts the thread to
sleep; if its vCPU has nothing else to run it halts) or *spins* on a
non-blocking read (never sleeps). The round-trip difference between the
modes is the price of a wake-up; a hypervisor that must take a halted vCPU
out of the guest's idle loop makes it large.

Also: the cost of one cheap system call (``os.getppid``), of an empty
non-blocking read, of ``time.sleep(0)`` (on Linux a real ~100 us sleep, not a
yield) and ``os.sched_yield()``, the overshoot of a 500 us sleep, and an
in-process thread wake-up (``threading.Event``). ``--gaps``: the blocking pipe
ping-pong with 0-2000 us of sleep between round trips, without and with
SCHED_IDLE busy loops keeping the vCPUs from halting.

Usage (under the bench lock; each case takes ~1-2 s)::

    flock /tmp/pfc_bench.lock python benchmarks/vm_wakeup.py
    flock /tmp/pfc_bench.lock python benchmarks/vm_wakeup.py --n 20000 --json /tmp/vm_wakeup.json

Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np

MSG = b"x" * 64


def _read_exact(fd: int, n: int, spin: bool) -> bytes:
    buf = b""
    while len(buf) < n:
        try:
            chunk = os.read(fd, n - len(buf))
        except BlockingIOError:
            if spin:
                continue
            raise
        buf += chunk
    return buf


def _echo_pipe(rfd: int, wfd: int, spin: bool, n: int) -> None:
    os.set_blocking(rfd, not spin)
    for _ in range(n):
        os.write(wfd, _read_exact(rfd, len(MSG), spin))


def _ping_pipe(n: int, echo_spin: bool, ping_spin: bool, gap_us: float = 0.0) -> np.ndarray:
    a_r, a_w = os.pipe()  # ping -> echo
    b_r, b_w = os.pipe()  # echo -> ping
    child = subprocess.Popen(
        [sys.executable, __file__, "--_echo", str(a_r), str(b_w), str(int(echo_spin)), str(n)],
        pass_fds=(a_r, b_w),
    )
    os.close(a_r)
    os.close(b_w)
    os.set_blocking(b_r, not ping_spin)
    rtt = np.empty(n)
    perf = time.perf_counter_ns
    time.sleep(0.3)
    for i in range(n):
        if gap_us:
            time.sleep(gap_us / 1e6)
        t0 = perf()
        os.write(a_w, MSG)
        _read_exact(b_r, len(MSG), ping_spin)
        rtt[i] = (perf() - t0) / 1e3
    child.wait(10)
    os.close(a_w)
    os.close(b_r)
    return rtt


def _echo_tcp(port: int, spin: bool, n: int) -> None:
    with socket.create_connection(("127.0.0.1", port)) as c:
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c.setblocking(not spin)
        fd = c.fileno()
        for _ in range(n):
            os.write(fd, _read_exact(fd, len(MSG), spin))


def _ping_tcp(n: int, echo_spin: bool, ping_spin: bool) -> np.ndarray:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    child = subprocess.Popen([sys.executable, __file__, "--_echo_tcp", str(port), str(int(echo_spin)), str(n)])
    c, _ = srv.accept()
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    c.setblocking(not ping_spin)
    fd = c.fileno()
    rtt = np.empty(n)
    perf = time.perf_counter_ns
    time.sleep(0.3)
    for i in range(n):
        t0 = perf()
        os.write(fd, MSG)
        _read_exact(fd, len(MSG), ping_spin)
        rtt[i] = (perf() - t0) / 1e3
    child.wait(10)
    c.close()
    srv.close()
    return rtt


def _thread_event(n: int) -> np.ndarray:
    """Main thread sets an Event a sleeping thread waits on; that thread sets another back."""
    go, back = threading.Event(), threading.Event()

    def worker():
        for _ in range(n):
            go.wait()
            go.clear()
            back.set()

    t = threading.Thread(target=worker)
    t.start()
    rtt = np.empty(n)
    perf = time.perf_counter_ns
    for i in range(n):
        t0 = perf()
        go.set()
        back.wait()
        back.clear()
        rtt[i] = (perf() - t0) / 1e3
    t.join()
    return rtt


def _syscall_ns(n: int = 200_000) -> dict:
    perf = time.perf_counter_ns
    f = os.getppid
    t0 = perf()
    for _ in range(n):
        f()
    t_sys = (perf() - t0) / n
    h = abs  # a builtin that does no system call: the call overhead to subtract
    t0 = perf()
    for _ in range(n):
        h(1)
    t_call = (perf() - t0) / n
    r, w = os.pipe()
    os.set_blocking(r, False)
    t0 = perf()
    for _ in range(n // 4):
        try:
            os.read(r, 64)
        except BlockingIOError:
            pass
    t_read = (perf() - t0) / (n // 4)
    os.close(r)
    os.close(w)
    t0 = perf()
    for _ in range(n // 4):
        time.sleep(0)
    t_sleep0 = (perf() - t0) / (n // 4)
    t0 = perf()
    for _ in range(n // 4):
        os.sched_yield()
    t_yield = (perf() - t0) / (n // 4)
    return {"getppid_ns": round(t_sys - t_call), "empty_nonblocking_read_ns": round(t_read),
            "sleep0_ns": round(t_sleep0), "sched_yield_ns": round(t_yield), "python_call_ns": round(t_call)}


def _sleep_overshoot(n: int = 2000, want_us: float = 500.0) -> np.ndarray:
    perf = time.perf_counter_ns
    out = np.empty(n)
    for i in range(n):
        t0 = perf()
        time.sleep(want_us / 1e6)
        out[i] = (perf() - t0) / 1e3 - want_us
    return out


def idle_spinners(count: int = 0) -> list[subprocess.Popen]:
    """Busy loops at SCHED_IDLE, one per CPU: the vCPUs never halt, and any runnable normal
    task preempts them at once (they only get CPU nobody else wants). Kill them by pid."""
    count = count or os.cpu_count() or 1
    code = "import os; os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\nwhile True: pass"
    return [subprocess.Popen([sys.executable, "-c", code], start_new_session=True) for _ in range(count)]


def _summary(x: np.ndarray) -> dict:
    return {"p50_us": round(float(np.percentile(x, 50)), 1), "p99_us": round(float(np.percentile(x, 99)), 1),
            "min_us": round(float(x.min()), 1)}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--_echo"]:
        _echo_pipe(int(argv[1]), int(argv[2]), bool(int(argv[3])), int(argv[4]))
        return 0
    if argv[:1] == ["--_echo_tcp"]:
        _echo_tcp(int(argv[1]), bool(int(argv[2])), int(argv[3]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5000, help="round trips per case")
    ap.add_argument("--json", default=None)
    ap.add_argument("--gaps", action="store_true",
                    help="only: blocking pipe ping-pong with the ping sleeping 0..2000 us between round trips, "
                         "without and with SCHED_IDLE spinners on every CPU")
    a = ap.parse_args(argv)
    if a.gaps:
        res = {}
        for spin in (False, True):
            sp = idle_spinners() if spin else []
            try:
                time.sleep(0.3)
                for gap in (0, 20, 50, 100, 200, 500, 1000, 2000):
                    key = f"pipe block/block, gap {gap} us, {'SCHED_IDLE spinners' if spin else 'idle CPUs'}"
                    res[key] = _summary(_ping_pipe(min(a.n, int(2e6 / max(gap, 200))), False, False, gap))
                    print(f"{key:60s} round trip {res[key]}", flush=True)
            finally:
                for p in sp:
                    p.kill()
                    p.wait()
        res["load_avg"] = os.getloadavg()
        if a.json:
            with open(a.json, "w") as f:
                json.dump(res, f, indent=1)
        return 0
    res: dict = {"syscalls": _syscall_ns()}
    print("system calls:", res["syscalls"])
    x = _sleep_overshoot()
    res["sleep_500us_overshoot"] = _summary(x)
    print("time.sleep(500 us) overshoot:", res["sleep_500us_overshoot"])
    for name, fn in (("pipe", _ping_pipe), ("tcp", _ping_tcp)):
        for echo_spin, ping_spin in ((False, False), (True, False), (False, True), (True, True)):
            key = f"{name} echo {'spin' if echo_spin else 'block'} / ping {'spin' if ping_spin else 'block'}"
            res[key] = _summary(fn(a.n, echo_spin, ping_spin))
            print(f"{key:40s} round trip {res[key]}")
    res["thread Event ping-pong"] = _summary(_thread_event(a.n))
    print(f"{'thread Event ping-pong':40s} round trip {res['thread Event ping-pong']}")
    res["load_avg"] = os.getloadavg()
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
