"""CPU scheduling of the frame path: the arrival pacer, real-time threads, and what happens without permission."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from conftest import REPO, free_port, small_config, write_config
from services import scheduling
from services.config import SchedulingConfig
from services.scheduling import ArrivalPacer

PERIOD = 1_000_000  # 1 kHz, ns
MARGIN = 300_000


def test_pacer_naps_until_the_first_frame_then_sleeps_to_the_margin_before_the_next():
    p = ArrivalPacer(PERIOD, MARGIN, idle_nap_ns=200_000)
    assert p.sleep_ns(0) == 200_000  # nothing seen yet: short naps, never a spin
    p.arrived(10_000_000)
    assert p.due_ns == 11_000_000
    # right after the frame: asleep until 300 us before the next one is due
    assert p.sleep_ns(10_250_000) == 11_000_000 - MARGIN - 10_250_000
    # inside the window, and past the due time: poll
    assert p.sleep_ns(10_700_001) == 0
    assert p.sleep_ns(11_000_000 + 3 * PERIOD) == 0
    # four periods late: the stream stopped, back to naps
    assert p.sleep_ns(11_000_000 + 4 * PERIOD + 1) == 200_000


def test_pacer_follows_an_earlier_phase_at_once_and_a_later_one_slowly():
    p = ArrivalPacer(PERIOD, MARGIN)
    p.arrived(0)
    p.arrived(PERIOD - 50_000)  # 50 us early: the schedule moves with it
    assert p.due_ns == 2 * PERIOD - 50_000
    p.arrived(2 * PERIOD - 50_000 + 160_000)  # 160 us late: jitter, 1/16 of it is kept
    assert p.due_ns == 3 * PERIOD - 50_000 + 10_000
    # a gap of more than a period (lost frames, a restarted bench): re-anchored on the arrival
    p.arrived(10 * PERIOD)
    assert p.due_ns == 11 * PERIOD


def test_pacer_keeps_the_phase_of_a_jittery_stream_to_within_its_earliest_arrivals():
    """Arrivals on a 1 ms grid with 0-200 us of delay: the loop is always awake before each arrival."""
    import numpy as np

    rng = np.random.default_rng(3)
    p = ArrivalPacer(PERIOD, MARGIN)
    late_wakes = 0
    for n in range(5000):
        arrival = n * PERIOD + int(rng.uniform(0, 200_000))
        if p.due_ns is not None and p.due_ns - MARGIN > arrival:
            late_wakes += 1  # the pacer would still be asleep when the frame arrives
            arrival = p.due_ns - MARGIN
        p.arrived(arrival)
    assert late_wakes == 0


def test_pacer_refuses_a_meaningless_period():
    with pytest.raises(ValueError, match="period_ns"):
        ArrivalPacer(0, MARGIN)


def test_the_loop_thread_must_run_below_zenohs_threads():
    with pytest.raises(ValueError, match="loop_rt_priority .* must be below io_rt_priority"):
        SchedulingConfig(io_rt_priority=10, loop_rt_priority=10)
    sc = SchedulingConfig()
    assert sc.loop_rt_priority < sc.io_rt_priority
    assert sc.wants_realtime("free") and not sc.wants_realtime("lockstep")
    assert SchedulingConfig(realtime="on").wants_realtime("lockstep")
    assert not SchedulingConfig(realtime="off").wants_realtime("free")


def test_the_fast_loop_and_the_bench_each_keep_a_core_of_their_own():
    assert scheduling.frame_path_cpu("fastloop", [0, 1]) == 1
    assert scheduling.frame_path_cpu("bench", [0, 1]) == 0
    assert scheduling.frame_path_cpu("fastloop", [2, 5, 7]) == 7 and scheduling.frame_path_cpu("bench", [2, 5, 7]) == 2
    # one core: nothing to keep apart
    assert scheduling.frame_path_cpu("fastloop", [3]) is None and scheduling.frame_path_cpu("bench", []) is None
    assert scheduling.frame_path_cpu("bench", [0, 1, 2], requested=2) == 2
    with pytest.raises(ValueError, match="CPU 4 is not usable"):
        scheduling.frame_path_cpu("fastloop", [0, 1], requested=4)
    with pytest.raises(ValueError, match="only the fast loop and the bench"):
        scheduling.frame_path_cpu("windid", [0, 1])


def test_the_configuration_refuses_a_core_shared_by_loop_and_bench():
    with pytest.raises(ValueError, match="must not share a core"):
        SchedulingConfig(fastloop_cpu=1, bench_cpu=1)
    with pytest.raises(ValueError):
        SchedulingConfig(fastloop_cpu=-1)
    assert SchedulingConfig(fastloop_cpu=1, bench_cpu=0).cpus == "auto"


def test_pin_threads_keeps_every_thread_on_the_core_and_threads_started_later_inherit_it():
    cpu = scheduling.usable_cpus()[0]
    code = (
        "import os, threading, json\n"
        "from services import scheduling\n"
        "ev = threading.Event()\n"
        "t = threading.Thread(target=ev.wait, daemon=True); t.start()\n"
        f"n = scheduling.pin_threads({cpu})\n"
        f"again = scheduling.pin_threads({cpu})\n"
        "seen = {}\n"
        "u = threading.Thread(target=lambda: seen.update(m=sorted(os.sched_getaffinity(0)))); u.start(); u.join()\n"
        "def mask(tid):\n"
        "    try:\n"
        "        return sorted(os.sched_getaffinity(int(tid)))\n"
        "    except ProcessLookupError:\n"
        "        return None  # a thread that just ended (u) can linger in /proc for a moment\n"
        "masks = [m for m in map(mask, os.listdir('/proc/self/task')) if m is not None]\n"
        "print(json.dumps({'n': n, 'again': again, 'masks': masks, 'later': seen['m']}))\n"
    )
    r = _child_json(code)
    many = len(scheduling.usable_cpus()) > 1
    assert r["again"] == 0 and (r["n"] >= 2 if many else True)
    assert r["masks"] and all(m == [cpu] for m in r["masks"]) and r["later"] == [cpu]


@pytest.mark.skipif(len(scheduling.usable_cpus()) < 2, reason="needs two usable CPUs")
@pytest.mark.parametrize("placement", ["not_loop", "all"])
def test_slow_services_can_keep_off_the_loops_core_and_threads_started_later_stay_off(placement):
    usable = scheduling.usable_cpus()
    code = (
        "import os, threading, json\n"
        "from services import scheduling\n"
        "from services.config import SchedulingConfig\n"
        "ev = threading.Event()\n"
        "t = threading.Thread(target=ev.wait, daemon=True); t.start()\n"
        f"avoided = scheduling.leave_loop_core(SchedulingConfig(slow_services_cpus={placement!r}))\n"
        "seen = {}\n"
        "u = threading.Thread(target=lambda: seen.update(m=sorted(os.sched_getaffinity(0)))); u.start(); u.join()\n"
        "masks = [sorted(os.sched_getaffinity(int(tid))) for tid in (os.getpid(), t.native_id)]\n"
        "print(json.dumps({'avoided': avoided, 'masks': masks, 'later': seen['m']}))\n"
    )
    r = _child_json(code)
    if placement == "all":
        assert r["avoided"] is None and all(m == usable for m in r["masks"]) and r["later"] == usable
    else:
        assert r["avoided"] == usable[-1]  # the fast loop's default core
        rest = [c for c in usable if c != usable[-1]]
        assert all(m == rest for m in r["masks"]) and r["later"] == rest
    # cpus = "off" leaves every thread where the kernel puts it
    assert scheduling.leave_loop_core(SchedulingConfig(cpus="off", slow_services_cpus="not_loop")) is None


def test_a_slow_services_zenoh_threads_leave_sched_idle_and_its_python_threads_stay():
    code = (
        "import os, threading, json\n"
        "from services import scheduling\n"
        "ev = threading.Event()\n"
        "io = threading.Thread(target=ev.wait, daemon=True); io.start()\n"
        "py = threading.Thread(target=ev.wait, daemon=True); py.start()\n"
        "open(f'/proc/self/task/{io.native_id}/comm', 'w').write('rx-7')  # named like a Zenoh thread\n"
        "scheduling.background_priority('idle')\n"
        "done = set()\n"
        "try:\n"
        "    moved = scheduling.lift_idle_io_threads(done=done)\n"
        "except PermissionError:\n"
        "    moved = None\n"
        "again = scheduling.lift_idle_io_threads(done=done) if moved is not None else None\n"
        "pol = {k: os.sched_getscheduler(t) for k, t in (('io', io.native_id), ('py', py.native_id), "
        "('main', os.getpid()))}\n"
        "print(json.dumps({'moved': moved, 'again': again, 'pol': pol, 'idle': os.SCHED_IDLE, "
        "'other': os.SCHED_OTHER}))\n"
    )
    r = _child_json(code)
    if r["moved"] is None:
        pytest.skip("leaving SCHED_IDLE is not permitted here")
    assert r["moved"] == 1 and r["again"] == 0
    assert r["pol"] == {"io": r["other"], "py": r["idle"], "main": r["idle"]}


def test_the_cpu_wakeup_latency_request_is_written_as_linux_reads_it_and_refused_quietly(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    fd = scheduling.hold_cpu_wakeup_latency(7, device=str(dev))
    assert fd is not None
    os.close(fd)
    assert dev.read_bytes() == (7).to_bytes(4, "little")  # a native int32, what the PM QoS device takes
    assert scheduling.hold_cpu_wakeup_latency(0, device=str(tmp_path / "missing" / "dev")) is None


def _child_json(code: str) -> dict:
    """Run ``code`` in a fresh interpreter (its scheduling is its own) and parse the JSON it prints last."""
    import json

    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


needs_fifo = pytest.mark.skipif(scheduling.realtime_available() != "", reason="SCHED_FIFO not permitted here")


@needs_fifo
def test_promote_realtime_moves_zenoh_threads_above_the_other_threads_and_leaves_the_main_one():
    """Run in a child: Zenoh's threads (named rx-/tx-/...) to the I/O priority, other threads to the
    second priority, the main thread untouched; a second call changes nothing."""
    code = (
        "import os, threading, json\n"
        "from services import scheduling\n"
        "ev = threading.Event()\n"
        "t = threading.Thread(target=ev.wait, daemon=True); t.start()\n"
        "import zenoh\n"
        "c = zenoh.Config(); c.insert_json5('scouting/multicast/enabled', 'false')\n"
        "c.insert_json5('listen/endpoints', '[\"tcp/127.0.0.1:0\"]')\n"
        "s = zenoh.open(c)\n"
        "import time; time.sleep(0.5)\n"  # Zenoh's threads name themselves once running
        "done = {}\n"
        "n = scheduling.promote_realtime(20, 10, done=done)\n"
        "again = scheduling.promote_realtime(20, 10, done=done)\n"
        "pol = {}\n"
        "for tid in os.listdir('/proc/self/task'):\n"
        "    name = open(f'/proc/self/task/{tid}/comm').read().strip()\n"
        "    pol[tid] = (name, scheduling.thread_policy(int(tid)))\n"
        "print(json.dumps({'n': n, 'again': again, 'main': pol.pop(str(os.getpid())), 'native': t.native_id,"
        " 'threads': pol}))\n"
        "s.close()\n"
    )
    r = _child_json(code)
    assert r["main"][1] == "normal" and r["again"] == 0 and r["n"] == len(r["threads"])
    zenoh_threads = {tid: pol for tid, (name, pol) in r["threads"].items() if name.startswith(("rx-", "tx-", "acc-", "net-", "app-"))}
    assert zenoh_threads and set(zenoh_threads.values()) == {"fifo:20"}
    assert r["threads"][str(r["native"])][1] == "fifo:10"


@needs_fifo
def test_realtime_section_restores_the_previous_policy_and_threads_started_inside_inherit():
    code = (
        "import threading, json\n"
        "from services import scheduling\n"
        "seen = {}\n"
        "with scheduling.realtime_section(7):\n"
        "    inside = scheduling.thread_policy()\n"
        "    t = threading.Thread(target=lambda: seen.update(p=scheduling.thread_policy())); t.start(); t.join()\n"
        "print(json.dumps({'inside': inside, 'child': seen['p'], 'after': scheduling.thread_policy()}))\n"
    )
    assert _child_json(code) == {"inside": "fifo:7", "child": "fifo:7", "after": "normal"}


setpriv = shutil.which("setpriv")


@pytest.mark.skipif(setpriv is None, reason="needs util-linux setpriv to drop CAP_SYS_NICE")
@pytest.mark.parametrize("realtime", ["auto", "on"])
def test_without_permission_auto_runs_normal_and_says_why_while_on_refuses_to_start(tmp_path, realtime):
    """A free-running fast loop without CAP_SYS_NICE: "auto" reports why in its log (and status) and
    runs; "on" stops at start-up with the reason, before it serves anything."""
    d = small_config(free_port(), loop=f"nortp{os.getpid()}{realtime}")
    d["bench"]["clock"] = "free"
    d.setdefault("scheduling", {})["realtime"] = realtime
    path = write_config(tmp_path / "pfc.toml", d)
    cmd = [setpriv, "--inh-caps", "-sys_nice", "--bounding-set", "-sys_nice",
           sys.executable, "-m", "services.cli", "serve", "fastloop", "--config", str(path)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        if realtime == "on":
            out, _ = proc.communicate(timeout=120)
            assert proc.returncode == 1, out
            assert 'scheduling.realtime = "on" but SCHED_FIFO is not permitted' in out
            assert "CAP_SYS_NICE" in out
        else:
            lines = []
            for line in proc.stdout:
                lines.append(line)
                if "fast loop ready" in line:
                    break
            text = "".join(lines)
            assert "running without real-time priority: SCHED_FIFO is not permitted" in text, text
            assert "scheduling unavailable: not permitted" in text, text
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def test_pfc_status_says_whether_the_frame_path_is_real_time():
    from services.cli_serve import format_status_table

    def row(realtime):
        return format_status_table({"fastloop"}, {"fastloop": {"state": "running", "realtime": realtime}})[1]

    assert "SCHED_FIFO" in row("fifo")
    pinned = format_status_table({"fastloop"}, {"fastloop": {"state": "running", "realtime": "fifo", "cpu": 1}})[1]
    assert "SCHED_FIFO on CPU 1" in pinned
    assert "NOT real-time (unavailable: not permitted" in row("unavailable: not permitted (needs CAP_SYS_NICE)")
    assert "SCHED_FIFO" not in row("off") and "real-time" not in row("off")


_FRAGMENTED_HEAP = r"""
import json
from services import scheduling
scheduling.return_freed_memory()  # as the slow services start: large blocks mapped apart


def rss_mb():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 1e6


# a backlog of 11 kB frames with small survivors between them, as a recorder's after a stall
backlog = [bytes(11_000) for _ in range(15_000)]
survivors = [bytes(100) for _ in range(15_000)]
full = rss_mb()
del backlog
freed = rss_mb()
took = scheduling.trim_freed_memory()
print(json.dumps({"full": full, "freed": freed, "trimmed": rss_mb(), "took": took}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_trim_gives_back_the_pages_a_freed_backlog_of_small_blocks_keeps_resident():
    import json

    out = subprocess.run([sys.executable, "-c", _FRAGMENTED_HEAP], capture_output=True, text=True, cwd=REPO,
                         timeout=60, check=True)
    m = json.loads(out.stdout.strip().splitlines()[-1])
    # 165 MB of blocks under the mmap threshold stay resident after they are freed ...
    assert m["freed"] > m["full"] - 20, m
    # ... until the trim, which returns nearly all of them
    assert m["took"] is True
    assert m["freed"] - m["trimmed"] > 140, m
