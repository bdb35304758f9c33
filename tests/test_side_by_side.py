"""Two `pfc up` systems on one machine never mix, and a crashed system keeps its logs.

Real processes, real Zenoh on loopback. Each system takes its own free port
and loop name (the configs set neither), so each summary counts only its own
frames and swaps: one system has the wind ID's auto-swap off (0 swaps), the
other on (>= 1).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, small_config, write_config


def _config(tmp_path: Path, name: str, auto_swap: bool) -> Path:
    cfg = small_config(0, windid={"frames": 256, "segment_length": 64, "interval_s": 0.5, "auto_swap": auto_swap})
    del cfg["zenoh"]  # no port, no loop name: pfc up picks its own
    return write_config(tmp_path / f"{name}.toml", cfg)


def _up(config: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--config", str(config), *extra],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _summary_int(text: str, pattern: str) -> int:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in:\n{text}"
    return int(m.group(1))


def _kill_once_frames_flow(p: subprocess.Popen, service: str) -> tuple[int | None, str]:
    """Read `pfc up`'s output until frames flow, then SIGKILL ``service`` (its pid from the launch line).

    Returns the killed pid (None if frames never came) and everything `pfc up` printed, to its end.
    """
    lines: list[str] = []
    pid = None
    # a fresh checkout compiles its kernels at the first start, in every service, beside the other tests
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(rf"{service}\[(\d+)\]", line)
            if m:
                pid = int(m.group(1))
            if pid and re.search(r"\| frame \d+", line):
                os.kill(pid, signal.SIGKILL)
                rest, _ = p.communicate(timeout=120)
                return pid, "".join(lines) + rest
        return None, "".join(lines)
    finally:
        if p.poll() is None:
            p.terminate()  # pfc up stops its services; a SIGKILL would leave them running
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_two_pfc_up_side_by_side_count_only_their_own_frames_and_swaps(tmp_path):
    a = _up(_config(tmp_path, "a", auto_swap=False), "--duration", "20")
    b = _up(_config(tmp_path, "b", auto_swap=True), "--duration", "20")
    try:
        out_a, _ = a.communicate(timeout=200)
        out_b, _ = b.communicate(timeout=200)
    finally:
        for p in (a, b):
            if p.poll() is None:
                p.kill()
    assert a.returncode == 0, out_a
    assert b.returncode == 0, out_b
    ends = []
    for out in (out_a, out_b):
        m = re.search(r"--connect ((?:tcp|tls)/\S+) .*--loop (\S+)", out)
        assert m, out
        ends.append(m.groups())
        assert "FOREIGN" not in out and "CRASHED" not in out, out
        # two real-time systems on two cores can lose a frame in a stall of the machine (seen: 1 in
        # 13 772, the bench's "missing 1"); the other system's frames counted in would be thousands
        frames = _summary_int(out, r"pfc up: (\d+) frames")
        assert _summary_int(out, r"frames lost: (\d+)") <= max(2, frames // 1000), out
        # the fast loop's frames and the bench's counts are the same system's (the two status
        # replies are a fraction of a second apart while the loop runs; a second system's
        # frames counted in would double one of them)
        bench = sum(_summary_int(out, rf"{k} (\d+)") for k in ("in_time", "late", "missing"))
        assert abs(frames - bench) <= 0.2 * frames, out
        logs = re.search(r"service logs: (\S+)", out).group(1)
        assert Path(logs, "fastloop.log").is_file()
    assert ends[0][0] != ends[1][0] and ends[0][1] != ends[1][1], ends
    assert "swaps applied: 0" in out_a, out_a
    assert _summary_int(out_b, r"swaps applied: (\d+)") >= 1, out_b


def test_a_fixed_port_in_use_stops_pfc_up_before_anything_starts(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--config", str(_config(tmp_path, "c", False)),
                            "--port", str(port), "--duration", "1"], cwd=REPO, capture_output=True, text=True,
                           timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"port {port}" in r.stderr and "in use" in r.stderr and "nothing was started" in r.stderr
    assert "bench[" not in r.stdout


@pytest.mark.timeout(360)
def test_a_crashed_fast_loop_ends_the_run_and_its_logs_stay(tmp_path):
    p = _up(_config(tmp_path, "d", auto_swap=False), "--duration", "60", "--logs", str(tmp_path / "logs"))
    pid, out = _kill_once_frames_flow(p, "fastloop")  # the crash
    assert pid, out
    assert p.returncode == 1, out
    assert "CRASHED: fastloop" in out, out
    logs = Path(re.search(r"service logs: (\S+)", out).group(1))
    assert logs == (tmp_path / "logs").resolve()
    assert (logs / "fastloop.log").is_file() and (logs / "bench.log").is_file() and (logs / "config.toml").is_file()


@pytest.mark.slow  # ~40 s of backoff and restart: run by .ci/run after the default suite
@pytest.mark.timeout(360)
def test_a_dead_wind_id_is_restarted_with_backoff_and_the_run_goes_on(tmp_path):
    """Slow services are supervised: kill -9 of the wind ID mid-run, pfc up starts it again (after
    RESTART_BACKOFF_S), says so in the summary, and the run goes on and exits 0."""
    # 30 s: the restarted wind ID must come up (imports, session) well before the run ends
    p = _up(_config(tmp_path, "r", auto_swap=False), "--duration", "30", "--logs", str(tmp_path / "logs"))
    killed, out = _kill_once_frames_flow(p, "windid")
    assert killed, out
    assert p.returncode == 0, out
    m = re.search(r"windid restarted \[pid (\d+)\] \(restart 1 of", out)
    assert m and int(m.group(1)) != killed, out
    assert "RESTARTED: windid (exit -9), restart 1" in out and "CRASHED" not in out, out
    log = (tmp_path / "logs" / "windid.log").read_text()
    after = log.split("--- pfc up: restart 1 of windid ---", 1)
    assert len(after) == 2 and "alive on" in after[1], log[-2000:]
    # the loop went on through the restart (lockstep with pfc up's default 1 s command timeout: on a
    # loaded CI machine the restart's start-up can cost a frame or two, which the summary counts)
    at_kill = int(re.search(r"\| frame (\d+)", out).group(1))
    assert _summary_int(out, r"pfc up: (\d+) frames in") > at_kill + 200, out
