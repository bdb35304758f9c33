"""The helpers of benchmarks/up_soak.py: which process is which, and what counts as growth."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from _procinfo import descendants, rss_growth  # noqa: E402
from up_soak import process_name, soak_config  # noqa: E402

from services.config import load_config_text  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def test_each_process_of_the_launchers_tree_gets_its_service_name():
    py = sys.executable
    assert process_name([py, "-m", "services.cli", "serve", "fastloop", "--config", "x.toml"]) == "fastloop"
    assert process_name([py, "-m", "services.cli", "serve", "windid"]) == "windid"
    assert process_name([py, "-m", "services.telemetry_publisher", "--fd", "5"]) == "telemetry"
    assert process_name([py, "-c", "from multiprocessing.spawn import spawn_main; spawn_main()"]) == "worker"
    assert process_name(["up"]) == "up"


def test_the_soak_config_free_runs_the_bench_at_the_rate_and_keeps_the_rest():
    base = REPO / "configs" / "paper.toml"
    cfg = load_config_text(soak_config(base, 1000.0))
    assert cfg.bench.clock == "free" and cfg.system.frame_rate_hz == 1000.0
    assert cfg.windid.judge  # the main job's judging wind ID, as pfc up runs it


def test_growth_is_measured_after_start_up_only():
    samples = {"a": [(0.0, 10.0), (30.0, 90.0), (60.0, 100.0), (600.0, 103.0)], "b": [(0.0, 5.0), (70.0, 6.0)]}
    assert rss_growth(samples, 60.0) == {"a": 3.0}  # b has one settled sample: left out


def test_descendants_finds_grandchildren_with_their_command_lines():
    code = ("import subprocess, sys, time; "
            "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)', 'grandchild']); "
            "time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 20
        found = {}
        while time.monotonic() < deadline:
            found = descendants(parent.pid)
            if any("grandchild" in c for c in found.values()):
                break
            time.sleep(0.1)
        assert any("grandchild" in c for c in found.values()), found
        assert parent.pid not in found
        assert descendants(2**22 + 7) == {}  # no such process: empty
    finally:
        for pid in descendants(parent.pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        parent.kill()
        parent.wait()


@pytest.mark.parametrize("duration", ["0", "-5"])
def test_a_soak_of_no_duration_is_refused_before_anything_starts(duration, capsys):
    from up_soak import main

    with pytest.raises(SystemExit, match="--duration"):
        main(["--duration", duration, "--out", "/nonexistent/never-made"])


def test_the_trend_sees_a_leak_and_not_a_swing():
    from _procinfo import rss_trend

    t = [60.0 + 5 * i for i in range(109)]
    leak = [(x, 90.0 + 0.2 * x) for x in t]  # 0.2 MB/s: 120 MB per 10 min
    swing = [(x, 250.0 + (300.0 if (i // 7) % 2 else 0.0)) for i, x in enumerate(t)]  # up and down, no trend
    out = rss_trend({"leak": leak, "swing": swing, "short": leak[:2]}, 60.0)
    assert out["leak"] == pytest.approx(120.0, abs=0.1)
    assert abs(out["swing"]) < 60.0 and "short" not in out


def test_a_launchers_own_cpu_leaves_out_the_children_it_reaped():
    from _procinfo import cpu_s

    burn = "import time; t = time.process_time() + 0.4\nwhile time.process_time() < t: pass"
    code = (f"import subprocess, sys, time; subprocess.run([sys.executable, '-c', {burn!r}]); "
            "print('reaped', flush=True); time.sleep(30)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout.readline().strip() == "reaped"
        own, total = cpu_s(parent.pid, children=False), cpu_s(parent.pid)
        assert total - own >= 0.3  # the child's 0.4 s, counted only with children=True
    finally:
        parent.kill()
        parent.wait()


def test_the_lowest_level_rises_with_a_leak_and_not_with_a_swing():
    from _procinfo import rss_floor_rise

    t = [60.0 + 5 * i for i in range(109)]
    leak = [(x, 90.0 + 0.2 * x) for x in t]
    swing = [(x, 250.0 + (300.0 if i % 5 == 0 else 0.0)) for i, x in enumerate(t)]  # spikes on a flat floor
    out = rss_floor_rise({"leak": leak, "swing": swing, "short": leak[:5]}, 60.0)
    third = 109 // 3
    assert out["leak"] == pytest.approx(0.2 * (t[-third] - t[0]), abs=0.01)
    assert out["swing"] == 0.0 and "short" not in out


def test_the_two_criteria_ignore_transient_peaks_and_see_a_leak_or_a_kept_step():
    from _procinfo import rss_floor_rise, rss_robust_trend, rss_trend

    t = [60.0 + 5.0 * i for i in range(109)]  # the soak's samples after start-up, 10 minutes
    peaks = {95: 360.0, 96: 240.0, 104: 330.0}  # two late identifications' (or a backlog's) working sets
    flat = [(x, peaks.get(i, 120.0)) for i, x in enumerate(t)]
    leak = [(x, peaks.get(i, 120.0 + 10.0 * (x - 60.0) / 600.0)) for i, x in enumerate(t)]
    step = [(x, 120.0 if i < 60 else 137.0) for i, x in enumerate(t)]  # a high-water mark kept
    robust = rss_robust_trend({"flat": flat, "leak": leak, "step": step}, 60.0)
    ls = rss_trend({"flat": flat}, 60.0)
    assert abs(ls["flat"]) > 5.0  # least squares: the late peak alone reads as growth
    assert abs(robust["flat"]) < 0.5
    assert robust["leak"] == pytest.approx(10.0, abs=0.5)
    # a step kept from mid-run: the median slope is that of the pairs on one level (0), so the lowest
    # level's rise is the criterion that sees it; neither moves for the peaks
    lowest = rss_floor_rise({"flat": flat, "leak": leak, "step": step}, 60.0)
    assert lowest["step"] == pytest.approx(17.0) and abs(lowest["flat"]) < 0.5
    assert lowest["leak"] > 5.0
