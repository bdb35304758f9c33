"""Frame-number trust: which frame numbers a receiver of a per-frame stream acts on.

A frame number comes from the wire, so it is bounded before anything acts on
it. The rules (``cfg.fastloop.frame_window``, ``resync_frames``):

* a frame not newer than the last one taken is *stale*, except frame 0, which
  is a sender that restarted;
* a frame at most ``window`` ahead of the last one is taken (the gap, if any, is
  frames lost on the way);
* a frame further ahead is rejected (*window*) unless it is the
  ``resync``-th of consecutive frames continuing the same jump: then the jump
  is real (the receiver fell behind) and taken.

So one bad number neither stalls a receiver (every later real frame would look
stale) nor halts it (a number near 2**63 would make every real frame stale for
ever).
"""

from __future__ import annotations

__all__ = ["FrameGate"]


class FrameGate:
    """The rules above for one stream; ``check`` returns None (take it) or the rejection's reason and text."""

    def __init__(self, window: int, resync: int):
        if window < 1 or resync < 2:
            raise ValueError(f"frame window must be >= 1 and resync >= 2, got {window}, {resync}")
        self.window = int(window)
        self.resync = int(resync)
        self._jump: tuple[int, int] | None = None  # (first frame, frames seen) of a jump beyond the window

    def check(self, frame: int, last: int) -> tuple[str, str] | None:
        if frame <= last and frame != 0:
            return "stale", f"frame {frame} after {last}"
        if last < 0 or frame == 0 or frame <= last + self.window:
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
