"""The swap statistics of benchmarks/loop_latency.py: what decides whether a swap is called hitless."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from loop_latency import swap_frames, swap_statistics  # noqa: E402


def test_a_single_swap_is_at_mid_run_and_a_train_spreads_over_the_last_70_percent():
    assert swap_frames(60000, 0) == []
    assert swap_frames(60000, 1) == [30000]
    train = swap_frames(60000, 40)
    assert len(train) == 40 and 18000 <= train[0] and train[-1] <= 57000
    gaps = np.diff(train)
    assert np.all(gaps > 100)  # windows of +-50 frames do not overlap
    assert gaps.std() > 100  # not a fixed period that something else in the system could share
    assert train == swap_frames(60000, 40)  # the same train in every run


def test_background_hit_probability_is_the_share_of_three_frame_windows_holding_a_late_frame():
    n = 10000
    late = np.zeros(n, dtype=bool)
    late[1000::100] = True  # one late frame every 100: 3 of every 100 start frames see it
    st = swap_statistics(late, [], skip=1000)
    assert st["background_hit_probability"] == pytest.approx(0.03, abs=1e-3)
    assert st["background_late_per_frame"] == pytest.approx(0.01, abs=1e-4)
    assert st["installs"] == 0 and st["p_value"] is None


def test_installs_that_make_their_own_frame_late_are_flagged_and_harmless_ones_are_not():
    n = 60000
    rng = np.random.default_rng(3)
    late = rng.random(n) < 0.005  # the machine's background
    installs = list(range(5000, 55000, 1250))  # 40 installs
    clean = late.copy()
    for f in installs:
        clean[f: f + 3] = False
    quiet = swap_statistics(clean, installs, skip=1000)
    assert quiet["hits_at_offsets_0_to_2"] == 0 and quiet["p_value"] == 1.0
    assert quiet["expected_hits"] == pytest.approx(40 * 0.015, abs=0.3)
    # the bound on an install's own cost shrinks with the number of installs: 0 of 40 -> < 9 %
    assert 0.05 < quiet["excess_hit_probability_upper_95"] < 0.09

    costly = clean.copy()
    for f in installs[::2]:  # every other install makes its own frame late
        costly[f] = True
    bad = swap_statistics(costly, installs, skip=1000)
    assert bad["hits_at_offsets_0_to_2"] == 20
    assert bad["p_value"] < 1e-6
    assert bad["late_by_offset"][50] == 20  # offset 0 is index half_width
    assert sum(bad["late_by_offset"]) - sum(quiet["late_by_offset"]) == 20


def test_late_frames_next_to_an_install_but_not_at_its_offsets_are_background_not_cost():
    n = 20000
    late = np.zeros(n, dtype=bool)
    installs = [5000, 10000, 15000]
    for f in installs:
        late[f - 10: f - 6] = True  # a stall just before each install
    st = swap_statistics(late, installs, skip=0)
    assert st["hits_at_offsets_0_to_2"] == 0
    # the windows around the installs are not part of the background
    assert st["background_hit_probability"] == 0.0


def test_the_viewer_comparison_pairs_runs_of_one_repeat_and_bounds_the_mean_difference():
    from loop_latency import view_comparison

    def run(rep, view, p50, in_time=0.99, p99=900.0):
        return {"rate_hz": 1000.0, "repeat": rep, "view": view, "latency_us_p50": p50,
                "latency_us_p99": p99, "in_time_fraction": in_time}

    # the machine drifts between repeats; within a pair the viewer adds 10, 12, 8, 10 us
    runs = [run(0, False, 400), run(0, True, 410), run(1, True, 462), run(1, False, 450),
            run(2, False, 380), run(2, True, 388), run(3, True, 430), run(3, False, 420),
            run(4, False, 500)]  # a run without its partner is not a pair
    c = view_comparison(runs)["1000"]
    assert c["pairs"] == 4
    d = c["differences"]["p50_us"]
    assert d["values"] == [10, 12, 8, 10] and d["mean"] == 10
    # t(0.975, 3) = 3.182, sd = 1.633: 10 +- 2.60
    assert d["ci95"] == pytest.approx([7.40, 12.60], abs=0.01)
    assert c["differences"]["in_time_points"]["mean"] == 0


def test_a_cost_before_the_install_shows_in_the_window_test_though_not_at_the_install():
    n = 60000
    rng = np.random.default_rng(5)
    late = np.zeros(n, dtype=bool)
    for start in rng.integers(1000, n - 10, size=60):  # the machine's stalls: 4 late frames in a row
        late[start: start + 4] = True
    installs = list(range(5000, 55000, 1250))
    for f in installs:
        late[f: f + 3] = False
    quiet = swap_statistics(late, installs, skip=1000)
    assert quiet["window_p_value"] > 0.01
    costly = late.copy()
    for f in installs:
        costly[f - 30: f - 27] = True  # the request's handling delays frames before its install
    bad = swap_statistics(costly, installs, skip=1000)
    assert bad["hits_at_offsets_0_to_2"] == 0
    assert bad["window_late_frames"] >= 120 > bad["window_late_frames_expected"]
    assert bad["window_p_value"] < 1e-3


def test_the_benchmark_measures_pfcs_loop_on_the_main_jobs_bench_unless_told_otherwise():
    """configs/paper.toml runs the judging wind ID (the main job picks the slope predictor); the
    latency benchmark keeps the conditions of its criteria (PFC swapped in), and an override
    measures the judge; every process of its system gets an endpoint of its own."""
    from loop_latency import _config

    from services.config import load_config, load_config_text

    paper = Path(__file__).resolve().parents[1] / "configs" / "paper.toml"
    assert load_config(paper).windid.judge
    plain = load_config_text(_config(paper, 1000.0, 7447, "lat"))
    assert not plain.windid.judge and plain.bench.clock == "free" and plain.windid.interval_s == 5.0
    assert set(plain.zenoh.service_listen) == {"fastloop-telemetry", "bench", "windid", "recorder"}
    judged = load_config_text(_config(paper, 1000.0, 7447, "lat", overrides=["windid.judge=true"]))
    assert judged.windid.judge


def test_a_set_item_that_is_no_toml_value_stops_with_the_quoted_form_to_type():
    """A bare string (``zenoh.refusals=all``) used to end the first run with a TOML traceback."""
    from loop_latency import parse_overrides

    assert parse_overrides(['zenoh.refusals="all"', "windid.judge=true"]) == [
        ("zenoh", "refusals", "all"), ("windid", "judge", True)]
    with pytest.raises(SystemExit, match="not a TOML value.*--set 'zenoh.refusals=\"all\"'"):
        parse_overrides(["zenoh.refusals=all"])
    with pytest.raises(SystemExit, match="expected section.key=value"):
        parse_overrides(["judge=true"])
