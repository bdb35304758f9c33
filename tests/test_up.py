"""`pfc up` end to end: real processes, real Zenoh peer network on loopback."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from conftest import REPO, free_port, small_config, write_config


def _children_of(pid: int) -> list[int]:
    """Live descendants of ``pid`` (from /proc), to prove nothing is left behind."""
    kids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            kids.append(int(d))
    return kids


@pytest.mark.timeout(180)
def test_pfc_up_runs_the_story_prints_a_summary_exits_0_and_leaves_nothing(tmp_path):
    cfg = small_config(free_port(), loop=f"up{time.monotonic_ns() % 10**8}",
                       windid={"frames": 512, "segment_length": 128, "interval_s": 0.5})
    path = write_config(tmp_path / "up.toml", cfg)
    out = tmp_path / "up.h5"
    p = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--config", str(path), "--duration", "20", "--record", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    pids: set[int] = set()
    deadline = time.monotonic() + 150
    while p.poll() is None and time.monotonic() < deadline:
        pids.update(_children_of(p.pid))
        time.sleep(0.5)
    if p.poll() is None:
        p.kill()
        pytest.fail("pfc up did not finish")
    text = p.stdout.read()
    assert p.returncode == 0, text
    assert len(pids) >= 4, f"expected bench, fast loop, wind ID and recorder processes, saw {pids}"
    # every child (and the wind ID's worker) is gone
    left = [q for q in pids if os.path.exists(f"/proc/{q}") and open(f"/proc/{q}/stat").read().split()[2] != "Z"]
    assert not left, f"processes left behind: {left}\n{text}"
    # the summary
    assert "RMS residual" in text and "before swap" in text
    assert "identified wind: v = (+0.2" in text, text
    assert "swaps applied: 1" in text or "swaps applied: 2" in text, text
    assert "frames lost: 0" in text, text
    assert "CRASHED" not in text
    # the recording closed cleanly at shutdown
    from services.recording import open_recording

    rec = open_recording(out)
    assert len(rec.frames["residual"]) > 500
    assert rec.coefficients, "the coefficient set that came into force is in the recording"


def test_pfc_up_reports_a_bad_config_without_starting_anything(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[system]\ngrid_size = 15\n")
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--config", str(bad), "--duration", "1"],
                       cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "grid_size" in r.stderr


def test_bench_wait_for_names_an_unknown_service_and_starts_nothing():
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "serve", "bench", "--wait-for", "fastloop,recordr"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 2
    assert "unknown service(s) recordr" in r.stderr and "recorder" in r.stderr
