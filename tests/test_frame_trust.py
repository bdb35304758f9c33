"""Frame-number trust rules (services.frame_trust), replayed on the sequences that hurt."""

from __future__ import annotations

import pytest

from services.frame_trust import FrameGate


def _replay(frames, window=256, resync=3):
    """Frames are ``f`` (epoch 1) or ``(f, epoch)``; a receiver's ``last`` restarts with a new epoch."""
    gate, last, taken, reasons = FrameGate(window, resync), -1, [], []
    for item in frames:
        f, epoch = item if isinstance(item, tuple) else (item, 1)
        r = gate.check(f, last, epoch)
        if r is None:
            if gate.restarted:
                last = -1
            taken.append(item)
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


def test_frame_zero_of_the_same_epoch_is_stale_not_a_restart():
    assert _replay([10, 11, 0, 1, 12]) == ([10, 11, 12], ["stale", "stale"])


def test_a_restarted_sender_is_taken_from_its_new_epoch_after_resync_frames():
    """A bench restarted announces a new epoch: its frames count from 0 again and the stream restarts
    there, the first ``resync - 1`` frames of it refused; an older epoch's straggler is refused too."""
    seq = [10, 11, (0, 2), (1, 2), (2, 2), (3, 2), (12, 1), (4, 2)]
    taken, reasons = _replay(seq)
    assert taken == [10, 11, (2, 2), (3, 2), (4, 2)] and reasons == ["epoch", "epoch", "epoch"]


def test_one_forged_epoch_neither_restarts_nor_stalls_the_stream():
    for forged in ((0, 99), (2**62, 2**62), (10**15, 7)):
        taken, reasons = _replay([10, 11, forged, 12, 13])
        assert taken == [10, 11, 12, 13] and reasons == ["epoch"]


def test_scattered_other_epochs_never_add_up_to_a_restart():
    taken, reasons = _replay([10, (0, 2), 11, (1, 3), 12, (2, 2), 13])
    assert taken == [10, 11, 12, 13] and reasons == ["epoch"] * 3


def test_the_first_epoch_is_taken_at_once():
    gate = FrameGate(256, 3)
    assert gate.check(500, -1, 42) is None and gate.restarted and gate.epoch == 42 and gate.epochs == 1
    assert gate.check(501, 500, 42) is None and not gate.restarted


def test_bad_parameters():
    with pytest.raises(ValueError):
        FrameGate(0, 3)
    with pytest.raises(ValueError):
        FrameGate(10, 1)


def test_after_a_resume_the_next_frame_is_taken_however_far_ahead_once():
    """A receiver that unsubscribed for a while (the wind ID between bursts) takes the first frame
    after the gap at once; the window applies again after it, stale frames stay stale, and another
    epoch still needs its resync frames."""
    gate = FrameGate(256, 3)
    assert gate.check(10, -1, 1) is None and gate.check(11, 10, 1) is None
    assert gate.check(5000, 11, 1)[0] == "window"  # without a resume: one frame far ahead is refused
    gate.resume()
    assert gate.check(9, 11, 1)[0] == "stale"  # a resume takes nothing older
    assert gate.check(5000, 11, 1) is None  # the first frame after the gap
    assert gate.check(9000, 5000, 1)[0] == "window"  # once: the window holds again
    gate.resume()
    assert gate.check(0, 5000, 2)[0] == "epoch"  # another epoch: the usual resync rule
    assert gate.check(1, 5000, 2)[0] == "epoch"
    assert gate.check(2, 5000, 2) is None and gate.restarted
    assert gate.check(100_000, 2, 2)[0] == "window"  # the restart took the pending resume with it
