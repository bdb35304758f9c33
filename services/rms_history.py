"""A run's per-frame RMS residual in bounded memory, for the medians of `pfc up`'s summary.

`pfc up` reports the median per-frame RMS before and after the first swap. Keeping every
frame's value (as a deque of tuples did) cost ~200 bytes a frame: 12 MB a minute at 1 kHz.
:class:`RmsHistory` keeps a systematic subsample instead, in two preallocated arrays: every
``stride``-th frame received, and when the arrays are full every other kept sample is
dropped and the stride doubles. A window of W frames then still holds at least
``W / stride`` samples, and ``stride`` stays below ``2 * frames / capacity``: with the default
capacity of 65 536 a 10-minute run at 1 kHz keeps every 16th frame, so a 10 000-frame window
has 625 samples, plenty for a median (the summary prints 0.1 nm).
"""

from __future__ import annotations

import numpy as np

__all__ = ["RmsHistory"]


class RmsHistory:
    """Per-frame ``(frame, rms_nm)`` pairs arriving in increasing frame order, subsampled to fit.

    Parameters
    ----------
    capacity : int
        Samples kept at most (even, >= 2); memory is ``16 * capacity`` bytes, taken at construction.
    """

    def __init__(self, capacity: int = 1 << 16) -> None:
        if capacity < 2 or capacity % 2:
            raise ValueError(f"capacity must be an even number >= 2, got {capacity}")
        # filled, not just allocated, so the memory is resident from the start and the run does not grow
        self._frames = np.full(capacity, -1, np.int64)
        self._rms = np.full(capacity, np.nan)
        self._n = 0
        self._stride = 1
        self._received = 0
        self.first_frame: int | None = None
        self.last_rms_nm: float | None = None

    def __len__(self) -> int:
        return self._n

    @property
    def stride(self) -> int:
        """One frame in ``stride`` is kept."""
        return self._stride

    def append(self, frame: int, rms_nm: float) -> None:
        """Add one frame's RMS (nm); frames must come in increasing order."""
        if self.first_frame is None:
            self.first_frame = int(frame)
        self.last_rms_nm = float(rms_nm)
        keep = self._received % self._stride == 0
        self._received += 1
        if not keep:
            return
        if self._n == self._frames.size:
            # full: keep the samples received at multiples of twice the stride (the even-indexed ones)
            half = self._n // 2
            self._frames[:half] = self._frames[: self._n : 2]
            self._rms[:half] = self._rms[: self._n : 2]
            self._n = half
            self._stride *= 2
            if (self._received - 1) % self._stride:
                return  # this frame is not on the new grid
        self._frames[self._n] = frame
        self._rms[self._n] = rms_nm
        self._n += 1

    def median(self, lo: int, hi: int | None = None) -> float | None:
        """Median RMS (nm) of the kept frames in ``[lo, hi)`` (``hi`` None: to the end); None if none."""
        frames = self._frames[: self._n]
        a = int(np.searchsorted(frames, lo, side="left"))
        b = self._n if hi is None else int(np.searchsorted(frames, hi, side="left"))
        return float(np.median(self._rms[a:b])) if b > a else None
