"""A service's way out: bounded by its own watchdog, and inspectable while it runs (SIGUSR1)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from conftest import REPO, wait_until

from services import transport


def test_a_stop_signal_that_lands_while_the_main_thread_holds_the_stop_events_lock_still_stops():
    # The signal handler runs in the main thread between two bytecodes, here inside a block that holds
    # the stop event's own lock, as stop.wait() does. A handler that set the event itself would wait
    # for that lock forever (a wind ID once hung so at SIGTERM); the process must exit 0 instead.
    code = (
        "import os, signal, threading, time; from services import transport\n"
        "stop = threading.Event()\n"
        "transport.install_stop_signals(stop)\n"
        "with stop._cond:\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    for _ in range(1000):\n"
        "        pass\n"  # the handler has run by now, in here
        "print('handler returned', flush=True)\n"
        "assert stop.wait(5.0), 'the stop event was never set'\n"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert "handler returned" in p.stdout, p.stderr
    assert p.returncode == 0, p.stderr


def test_the_shutdown_watchdog_ends_a_stuck_exit_and_names_where_it_was_stuck():
    # A process whose "close" never returns: the watchdog must end it with every thread's stack.
    code = (
        "import time; from services import transport\n"
        "transport.arm_shutdown_watchdog(0.5)\n"
        "def stuck_in_close():\n"
        "    time.sleep(30)\n"
        "stuck_in_close()\n"
    )
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=20)
    elapsed_s = time.monotonic() - t0
    assert p.returncode == transport.EXIT_SHUTDOWN_TIMEOUT
    assert elapsed_s < 15.0  # 0.5 s budget plus interpreter start-up, far from the 30 s sleep
    assert "Timeout (" in p.stderr and "stuck_in_close" in p.stderr


def test_sigusr1_prints_the_stacks_and_the_service_keeps_running(procs, system_config):
    path, cfg = system_config
    p = procs.start("serve", "windid", "--config", str(path), name="windid")
    wait_until(lambda: "alive on" in procs.log("windid"), timeout_s=30, what="the wind ID's liveliness")
    p.send_signal(signal.SIGUSR1)
    wait_until(lambda: "Current thread" in procs.log("windid"), timeout_s=10, what="a stack dump")
    log = procs.log("windid")
    assert "windid_service.py" in log  # the main loop's frame is in the dump
    time.sleep(0.5)
    assert p.poll() is None, "SIGUSR1 must not stop the service"
    assert procs.terminate(p) == 0
