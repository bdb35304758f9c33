"""Frame-number trust: which frames a receiver of a per-frame stream acts on.

Frame numbers and epochs come from the wire, so they are bounded before
anything acts on them. A stream's *epoch* is its sender's run (the bench's
start time, carried by every slopes message and echoed in the commands and the
fast loop's telemetry); frame numbers count within one epoch. The rules
(``cfg.fastloop.frame_window``, ``resync_frames``):

* within the epoch, a frame not newer than the last one taken is *stale*;
* a frame at most ``window`` ahead of the last one is taken (the gap, if any,
  is frames lost on the way);
* a frame further ahead is rejected (*window*) unless it is the ``resync``-th
  of consecutive frames continuing the same jump: the jump is then real (the
  receiver fell behind) and taken;
* a frame of another epoch is rejected (*epoch*) unless it is the
  ``resync``-th of consecutive frames of that same epoch: the sender restarted,
  and the stream starts again there (:attr:`FrameGate.restarted`). The first
  epoch a receiver sees is taken at once.

So one bad message neither stalls a receiver (every later real frame would
look stale), nor halts it (a number near 2**63 would make every real frame
stale for ever), nor restarts its stream; a real restart costs ``resync - 1``
frames.
"""

from __future__ import annotations

__all__ = ["FrameGate"]


class FrameGate:
    """The rules above for one stream; :meth:`check` returns None (take it) or the rejection's reason and text."""

    def __init__(self, window: int, resync: int):
        if window < 1 or resync < 2:
            raise ValueError(f"frame window must be >= 1 and resync >= 2, got {window}, {resync}")
        self.window = int(window)
        self.resync = int(resync)
        self.epoch: int | None = None  # the stream's epoch, once seen
        #: True right after :meth:`check` took the first frame of a new epoch (the receiver restarts its stream)
        self.restarted = False
        self.epochs = 0  # epochs taken so far
        self._jump: tuple[int, int] | None = None  # (first frame, frames seen) of a jump beyond the window
        self._candidate: tuple[int, int, int] | None = None  # (epoch, first frame, frames seen) of another epoch
        self._resume = False  # the receiver stopped listening: the next frame may be any distance ahead

    def resume(self) -> None:
        """The receiver stopped listening for a while (it unsubscribed): its next frame of this epoch is
        taken however far ahead of the last one it is, once; an older one is still stale, and frames of
        another epoch follow the usual rule."""
        self._resume = True

    def check(self, frame: int, last: int, epoch: int = 0) -> tuple[str, str] | None:
        """Whether to take ``frame`` of ``epoch`` after ``last`` (the last frame taken, -1 for none)."""
        self.restarted = False
        if epoch != self.epoch:
            return self._other_epoch(frame, epoch)
        self._candidate = None
        if frame <= last:
            return "stale", f"frame {frame} after {last}"
        if self._resume:
            self._resume = False
            self._jump = None
            return None
        if last < 0 or frame <= last + self.window:
            self._jump = None
            return None
        start, seen = self._jump if self._jump is not None else (frame, 0)
        if frame == start + seen:
            seen += 1
            if seen >= self.resync:
                self._jump = None
                return None
            self._jump = (start, seen)
        else:
            self._jump = (frame, 1)
        return "window", f"frame {frame} is {frame - last} ahead of {last} (window {self.window})"

    def _other_epoch(self, frame: int, epoch: int) -> tuple[str, str] | None:
        if self.epoch is not None:
            c = self._candidate
            if c is not None and c[0] == epoch and frame == c[1] + c[2]:
                c = (epoch, c[1], c[2] + 1)
            else:
                c = (epoch, frame, 1)
            if c[2] < self.resync:
                self._candidate = c
                return "epoch", f"frame {frame} of epoch {epoch}, the stream is in epoch {self.epoch}"
        self.epoch, self._candidate, self._jump, self._resume = epoch, None, None, False
        self.restarted = True
        self.epochs += 1
        return None
