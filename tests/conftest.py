"""Fixtures for tests that run the real services as processes over real Zenoh on loopback.

* :func:`free_port` / :func:`write_config` give each test its own endpoints,
  so tests can run in parallel (pytest-xdist) without hearing each other.
* :class:`Procs` (fixture ``procs``) starts ``python -m services.cli serve ...``
  subprocesses and, at teardown, sends SIGTERM, waits, SIGKILLs stragglers by
  pid and asserts that none is left.
* ``zclient`` opens a Zenoh peer session on a test config (closed at teardown).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from services.config import dump_config_toml

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def small_config(port: int, loop: str = "test", **overrides) -> dict:
    """A tiny lockstep system (N=16) on its own port; ``overrides`` replace whole sections' keys."""
    cfg = {
        "system": {"grid_size": 16, "pupil_diameter_subap": 16.0, "delay_frames": 2, "frame_rate_hz": 500.0},
        "bench": {
            "clock": "lockstep",
            "atmosphere": {"plate_length_subap": 64, "total_rms_nm": 100.0},
            "wfs": {"oversampling": 2, "noise_rms_nm": 5.0},
        },
        "zenoh": {
            "loop": loop,
            "hub_listen": [f"tcp/127.0.0.1:{port}"],
            "connect": [f"tcp/127.0.0.1:{port}"],
            # lockstep: a frame counts as missing only after the loop was silent this long. A live
            # loop on a loaded 2-core machine (CI runs two test workers) can be descheduled for
            # longer than half a second; "missing == 0" must mean the loop kept up, not luck.
            "command_timeout_s": 5.0,
            # the loop's behaviour is tested unsecured on loopback; tests/test_security.py runs the real
            # `pfc up` with the default (auth on) and checks what the credentials and the ACL allow
            "auth": "off",
        },
    }
    for section, values in overrides.items():
        cfg.setdefault(section, {}).update(values)
    return cfg


def write_config(path: Path, cfg: dict) -> Path:
    path.write_text(dump_config_toml(cfg))
    return path


class Procs:
    """Service subprocesses of one test, all killed by pid at teardown."""

    def __init__(self, tmp_path: Path):
        self.tmp = tmp_path
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, *cli_args: str, name: str | None = None) -> subprocess.Popen:
        name = name or "_".join(cli_args[:2])
        log = open(self.tmp / f"{name}.log", "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *cli_args],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,  # a Ctrl-C in the terminal must not reach them twice
        )
        log.close()
        self.procs.append((name, p))
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def terminate(self, p: subprocess.Popen, timeout_s: float = 8.0) -> int | None:
        """SIGTERM, wait, then SIGKILL; returns the exit status of a clean stop (None if killed).

        A service gets ``SHUTDOWN_BUDGET_S`` to exit by itself; before a kill it is
        asked (SIGUSR1) to print its threads' stacks into its log, for the report.
        """
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                return p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGUSR1)
                time.sleep(0.5)
                p.kill()
                p.wait(5)
                return None
        return p.returncode

    def stop_all(self) -> dict[str, int | None]:
        """Stop in reverse start order: clients before the router or hub they depend on."""
        return {name: self.terminate(p) for name, p in reversed(self.procs)}

    def log_tail(self, name: str, lines: int = 40) -> str:
        try:
            return "\n".join(self.log(name).splitlines()[-lines:])
        except FileNotFoundError:
            return "(no log)"


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    check_stopped(ps, ps.stop_all())


def check_stopped(ps: Procs, codes: dict[str, int | None]) -> None:
    """Teardown assertions: nothing left, nothing needed SIGKILL."""
    left = [name for name, p in ps.procs if p.poll() is None]
    assert not left, f"processes left running: {left}"
    killed = [name for name, code in codes.items() if code is None]
    tails = "".join(f"\n--- {name}.log (end) ---\n{ps.log_tail(name)}" for name in killed)
    assert not killed, f"processes needed SIGKILL: {killed}; logs in {ps.tmp}{tails}"
    # A shutdown that overran its budget was ended by the service's own watchdog (bounded, so
    # not a hang), with every thread's stack in its log: shown, so the cause can be fixed.
    overran = [name for name, _ in ps.procs if "Timeout (" in ps.log_tail(name, 400)]
    if overran:
        warnings.warn(
            "shutdown watchdog fired for " + ", ".join(overran)
            + "".join(f"\n--- {name}.log (end) ---\n{ps.log_tail(name)}" for name in overran),
            stacklevel=2,
        )


@pytest.fixture
def system_config(tmp_path):
    """(path, PfcConfig) of a fresh tiny lockstep system on free ports."""
    from services.config import load_config

    path = write_config(tmp_path / "pfc.toml", small_config(free_port(), loop=f"t{os.getpid()}"))
    return path, load_config(path)


@pytest.fixture
def zclient(system_config):
    """A Zenoh peer session (not the hub) on ``system_config``; closed at teardown."""
    from services import transport

    _, cfg = system_config
    session = transport.open_session(cfg.zenoh, "pytest", hub=False)
    yield session
    session.close()


def dial_only_session(zcfg, name: str = "pytest"):
    """A Zenoh peer session that links only to the endpoints it dials: gossip off, no listener.

    What such a session reaches is what the system's configured dials reach; a link that only
    gossip would have opened is not made.
    """
    import json

    import zenoh

    from services import transport

    conf = transport.zenoh_config(zcfg.model_copy(update={"peer_listen": []}), name, hub=False)
    conf.insert_json5("scouting/gossip/enabled", json.dumps(False))
    return zenoh.open(conf)


def wait_until(pred, timeout_s: float = 20.0, period_s: float = 0.05, what="condition"):
    """Poll ``pred()`` until truthy; returns its value or fails the test."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what() if callable(what) else what}")
