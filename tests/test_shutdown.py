"""A service's way out: bounded by its own watchdog, and inspectable while it runs (SIGUSR1)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from conftest import REPO, wait_until

from services import transport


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
