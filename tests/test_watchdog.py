"""The divergence watchdog (pfc_core.watchdog) on synthetic residual-power sequences."""

from __future__ import annotations

import math

import numpy as np

import pytest

from pfc_core.watchdog import DivergenceWatchdog


def _feed(w, powers):
    return [i for i, p in enumerate(powers) if w.observe(p)]


def test_a_run_away_after_a_swap_trips_after_the_configured_frames():
    w = DivergenceWatchdog(factor=3.0, frames=5, baseline_frames=16, watch_frames=100)
    assert _feed(w, [1.0] * 200) == []
    assert w.baseline == pytest.approx(1.0)
    w.arm()
    # 9x the power = 3x the RMS: not above the threshold; 9.5x is
    assert _feed(w, [9.0] * 20) == []
    tripped = _feed(w, [9.5] * 20)
    assert tripped == [4]  # the fifth consecutive frame above
    assert not w.watching


def test_isolated_spikes_do_not_trip_and_the_watch_ends():
    w = DivergenceWatchdog(factor=2.0, frames=3, baseline_frames=8, watch_frames=50)
    _feed(w, [1.0] * 50)
    w.arm()
    assert _feed(w, [100.0, 100.0, 1.0] * 16 + [1.0, 1.0]) == []
    assert not w.watching
    # not watching any more: a high level is the new normal, the baseline follows it
    _feed(w, [100.0] * 200)
    assert w.baseline == pytest.approx(100.0, rel=1e-3)


def test_non_finite_power_trips_at_once_and_never_enters_the_baseline():
    w = DivergenceWatchdog(frames=10)
    _feed(w, [2.0] * 10)
    assert _feed(w, [math.nan]) == []  # not watching: ignored
    assert w.baseline == pytest.approx(2.0)
    w.arm()
    assert _feed(w, [2.0, math.inf]) == [1]


def test_arming_before_any_baseline_watches_nothing():
    w = DivergenceWatchdog()
    w.arm()
    assert not w.watching and _feed(w, [1e9] * 20) == []


def test_bad_parameters():
    with pytest.raises(ValueError):
        DivergenceWatchdog(factor=1.0)
    with pytest.raises(ValueError):
        DivergenceWatchdog(frames=10, watch_frames=5)


def test_lost_frames_restart_the_count_after_a_hold():
    w = DivergenceWatchdog(factor=2.0, frames=5, baseline_frames=8, watch_frames=100)
    _feed(w, [1.0] * 50)
    w.arm()
    assert _feed(w, [10.0] * 4) == []
    w.interrupt(1)  # a frame was lost: the four high frames so far count for nothing
    assert _feed(w, [10.0] * 5) == []  # held for `frames` frames
    assert _feed(w, [10.0] * 4) == []  # then counted again from zero
    assert _feed(w, [10.0]) == [0]


def test_the_catch_up_after_a_long_hole_is_not_a_divergence_but_a_divergence_after_it_is():
    # The soak's case: 38 frames lost in a stall of the machine, then ~40 frames of high residual
    # while the loop catches up, with the controller that was running all along.
    w = DivergenceWatchdog(factor=3.0, frames=20, baseline_frames=256, watch_frames=4096)
    _feed(w, [1.0] * 500)
    w.arm()
    _feed(w, [1.0] * 100)
    w.interrupt(38)
    catch_up = list(np.geomspace(400.0, 1.0, 60))
    assert _feed(w, catch_up + [1.0] * 16) == []  # the hold: 2 x 38 frames
    assert w.watching
    # a real runaway once the hold is over is still caught, `frames` frames in
    assert _feed(w, [50.0] * 20) == [19]
