"""services.rms_history: the launcher's per-frame RMS in bounded memory."""

from __future__ import annotations

import numpy as np
import pytest

from services.rms_history import RmsHistory


def test_below_capacity_every_frame_is_kept_and_the_medians_are_exact():
    rng = np.random.default_rng(1)
    frames = np.cumsum(rng.integers(1, 3, 500))  # increasing, with gaps
    rms = rng.gamma(4.0, 5.0, 500)
    h = RmsHistory(capacity=512)
    for f, r in zip(frames, rms):
        h.append(int(f), float(r))
    assert len(h) == 500 and h.stride == 1
    assert h.first_frame == frames[0] and h.last_rms_nm == rms[-1]
    lo, hi = int(frames[100]), int(frames[300])
    assert h.median(lo, hi) == pytest.approx(np.median(rms[(frames >= lo) & (frames < hi)]), rel=0, abs=0)
    assert h.median(lo) == np.median(rms[frames >= lo])
    assert h.median(int(frames[-1]) + 1) is None and h.median(0, int(frames[0])) is None


def test_past_capacity_it_keeps_every_stride_th_frame_in_the_same_memory():
    capacity, n = 64, 1000
    h = RmsHistory(capacity=capacity)
    before = h._frames.nbytes + h._rms.nbytes
    values = np.sin(np.arange(n) * 0.37) + 20.0
    for i in range(n):
        h.append(10_000 + i, float(values[i]))
    assert h._frames.nbytes + h._rms.nbytes == before  # no growth
    stride = h.stride
    assert stride == 16  # 1000 frames into 64 samples: 1 -> 2 -> 4 -> 8 -> 16 (63 kept)
    kept = np.arange(0, n, stride)
    assert len(h) == kept.size <= capacity
    # the subsample is exactly the frames received at multiples of the stride
    np.testing.assert_array_equal(h._frames[: len(h)], 10_000 + kept)
    lo, hi = 10_200, 10_800
    sel = kept[(10_000 + kept >= lo) & (10_000 + kept < hi)]
    assert h.median(lo, hi) == np.median(values[sel])


def test_a_subsampled_median_is_close_to_the_full_one_at_the_launchers_sizes():
    """10 minutes at 1 kHz into the default capacity: a 10 000-frame window keeps 625 frames."""
    rng = np.random.default_rng(7)
    n = 600_000
    values = rng.gamma(9.0, 1.2, n)  # per-frame RMS, nm (median ~10.4)
    values[::997] = 160.0  # reset spikes, periodic: the median ignores them
    h = RmsHistory()
    for i in range(n):
        h.append(i, float(values[i]))
    assert h.stride == 16
    sigma = values[values < 100].std()
    for lo, hi in ((12_000, 22_000), (22_000, None)):
        full = np.median(values[lo:hi])
        # the median's standard error with k samples is ~1.25 sigma / sqrt(k); allow 4 of them
        k = ((hi or n) - lo) // h.stride
        assert abs(h.median(lo, hi) - full) < 4 * 1.25 * sigma / np.sqrt(k)


@pytest.mark.parametrize("capacity", [0, 1, 3])
def test_capacity_must_be_even_and_at_least_two(capacity):
    with pytest.raises(ValueError, match="capacity"):
        RmsHistory(capacity=capacity)
