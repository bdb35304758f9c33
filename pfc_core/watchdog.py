"""Divergence watchdog: has the controller just installed made the residual run away?

After a swap, the residual power (sum of |r|^2 over the half plane, any
consistent measure) is compared with its level before the swap. If it stays
above ``factor**2`` times that level for ``frames`` consecutive frames within
``watch_frames`` of the swap, or is not finite at all, the new controller has
diverged and the caller returns to the previous one. Before any swap, and once
a swap has been watched long enough, the pre-swap level follows the residual
with an exponential average over ``baseline_frames``.

Pure numerics: one float in per frame, one decision out.
"""

from __future__ import annotations

import math

__all__ = ["DivergenceWatchdog"]


class DivergenceWatchdog:
    """See the module docstring. ``observe`` once per frame; ``arm`` at every swap."""

    def __init__(self, factor: float = 3.0, frames: int = 10, baseline_frames: int = 256, watch_frames: int = 4096):
        if not (factor > 1 and frames >= 1 and baseline_frames >= 1 and watch_frames >= frames):
            raise ValueError(f"invalid watchdog parameters: factor {factor}, frames {frames}, "
                             f"baseline {baseline_frames}, watch {watch_frames}")
        self.threshold = float(factor) ** 2  # on power
        self.frames = int(frames)
        self.alpha = 1.0 / float(baseline_frames)
        self.watch_frames = int(watch_frames)
        self.baseline = math.nan  # pre-swap residual power
        self._watching = 0  # frames left to watch after a swap
        self._over = 0  # consecutive frames above the threshold
        self._hold = 0  # frames left unjudged after lost frames (interrupt)

    @property
    def watching(self) -> bool:
        return self._watching > 0

    def arm(self) -> None:
        """A controller was just installed: watch it against the level before the swap."""
        self._watching = self.watch_frames if math.isfinite(self.baseline) else 0
        self._over = 0

    def interrupt(self, frames_lost: int = 1) -> None:
        """``frames_lost`` frames were lost before this one: start the count again, after a hold.

        The residual after a hole is the loop catching up on the turbulence of the frames it
        did not see (and a predictor on a history with a hole): high for a while whatever the
        controller. The next ``max(frames, 2 * frames_lost)`` frames are not judged (seen: a
        110 ms stall of the machine, 38 frames lost, and a revert 57 frames later).
        """
        self._over = 0
        self._hold = max(self._hold, self.frames, 2 * int(frames_lost))

    def disarm(self) -> None:
        """Stop watching (an operator's change of the loop itself, e.g. opening it, is not a divergence)."""
        self._watching = 0
        self._over = 0
        self._hold = 0

    def observe(self, power: float) -> bool:
        """Feed one frame's residual power; True when the controller installed last has diverged."""
        if self._hold:
            self._hold -= 1
            if self._watching:
                self._watching -= 1
            return False  # neither judged nor taken into the pre-swap level
        if self._watching:
            self._watching -= 1
            if not math.isfinite(power) or power > self.threshold * self.baseline:
                self._over += 1
                if self._over >= self.frames or not math.isfinite(power):
                    self._watching = 0
                    self._over = 0
                    return True
            else:
                self._over = 0
            return False
        if math.isfinite(power):
            b = self.baseline
            self.baseline = power if not math.isfinite(b) else b + self.alpha * (power - b)
        return False
