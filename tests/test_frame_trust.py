"""Frame-number trust rules (services.frame_trust), replayed on the sequences that hurt."""

from __future__ import annotations

import pytest

from services.frame_trust import FrameGate


def _replay(frames, window=256, resync=3):
    gate, last, taken, reasons = FrameGate(window, resync), -1, [], []
    for f in frames:
        r = gate.check(f, last)
        if r is None:
            taken.append(f)
            last = f
        else:
            reasons.append(r[0])
    return taken, reasons


def test_in_order_frames_and_small_gaps_are_taken():
    assert _replay([0, 1, 2, 5, 6, 200]) == ([0, 1, 2, 5, 6, 200], [])


def test_one_frame_far_ahead_neither_stalls_nor_halts():
    for bad in (1000 + 10, 2**63 - 1):
        taken, reasons = _replay([10, 11, bad, 12, 13, 14])
        assert taken == [10, 11, 12, 13, 14] and reasons == ["window"]


def test_stale_and_duplicate_frames_are_refused():
    assert _replay([10, 11, 11, 9, 12]) == ([10, 11, 12], ["stale", "stale"])


def test_a_real_jump_is_taken_after_resync_consecutive_frames():
    taken, reasons = _replay([10, 11, 5000, 5001, 5002, 5003])
    assert taken == [10, 11, 5002, 5003] and reasons == ["window", "window"]


def test_scattered_far_frames_never_add_up_to_a_jump():
    taken, reasons = _replay([10, 5000, 11, 7000, 12, 9000, 13])
    assert taken == [10, 11, 12, 13] and reasons == ["window"] * 3


def test_frame_zero_is_a_restart():
    assert _replay([10, 11, 0, 1]) == ([10, 11, 0, 1], [])


def test_bad_parameters():
    with pytest.raises(ValueError):
        FrameGate(0, 3)
    with pytest.raises(ValueError):
        FrameGate(10, 1)
