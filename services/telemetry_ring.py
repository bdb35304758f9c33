"""A shared-memory ring of the fast loop's per-frame telemetry: one writer, one reader.

The fast loop must never wait for telemetry. It copies what a frame produced
(residual and POL modes, DM commands, timings, a few counters) into the next
slot of a preallocated ring in shared memory and moves on; a separate process
(:mod:`services.telemetry_publisher`) reads the ring, encodes the telemetry
messages and publishes them on Zenoh. That process has its own interpreter, so
encoding and publishing never hold the loop's GIL, and it runs at the lowest
CPU priority. This is the shape of CACAO's shared-memory streams, reduced to
what one reader needs.

Memory is an anonymous ``memfd`` mapping: nothing appears in the file system
and nothing leaks when the loop is killed. The writer hands the descriptor to
the reader at spawn (``pass_fds``); both sides compute the same layout from
``(capacity, n, n_woofer)``.

Ordering: the writer fills slot ``i % capacity`` and only then publishes
``i + 1`` as the write count (x86 and ARM64 stores of one aligned int64 are
atomic; numpy writes them in program order, and the reader checks the count
again after copying, so a slot overwritten while it was read is dropped and
counted, never published torn).
"""

from __future__ import annotations

import mmap
import os
from dataclasses import dataclass

import numpy as np

__all__ = ["RingLayout", "TelemetryRing", "INT_FIELDS", "FLOAT_FIELDS", "HEADER_FIELDS", "TILT_FIELDS"]

#: per-frame integers, in slot order
INT_FIELDS = (
    "frame",
    "controller",  # index into services.wire.CONTROLLER_KINDS
    "version",
    "t_slopes_ns",
    "t_commands_ns",
    "loop_closed",
    "frames_lost",
    "rejected_total",
    "epoch",  # of the slopes the frame came with (services.frame_trust)
)
#: per-frame floats, in slot order
FLOAT_FIELDS = ("step_us", "recv_to_publish_us", "gain", "leak")
#: ring header (int64): written by the writer (count) and by the reader (the rest)
HEADER_FIELDS = ("written", "read", "dropped", "published_messages", "reader_pid", "reader_ready", "thinned",
                 "slopes_wanted")
#: the per-frame tilt floats of :attr:`TelemetryRing.tilt`, in order (nm/subap)
TILT_FIELDS = ("residual_x", "residual_y", "state_x", "state_y")

_PAGE = mmap.PAGESIZE


@dataclass(frozen=True)
class RingLayout:
    """Byte layout of a ring of ``capacity`` frames for an ``n x n`` loop with ``n_woofer`` actuators."""

    capacity: int
    n: int
    n_woofer: int

    def __post_init__(self) -> None:
        if self.capacity < 2 or self.capacity & (self.capacity - 1):
            raise ValueError(f"ring capacity must be a power of two >= 2, got {self.capacity}")
        if self.n < 2 or self.n_woofer < 0:
            raise ValueError(f"invalid ring geometry n={self.n}, n_woofer={self.n_woofer}")

    def arrays(self) -> list[tuple[str, tuple[int, ...], np.dtype]]:
        c, n, m = self.capacity, self.n, self.n // 2 + 1
        return [
            ("header", (len(HEADER_FIELDS),), np.dtype(np.int64)),
            ("ints", (c, len(INT_FIELDS)), np.dtype(np.int64)),
            ("floats", (c, len(FLOAT_FIELDS)), np.dtype(np.float64)),
            ("residual", (c, n, m), np.dtype(np.complex128)),
            ("pol", (c, n, m), np.dtype(np.complex128)),
            ("woofer", (c, self.n_woofer), np.dtype(np.float64)),
            ("tweeter", (c, n, n), np.dtype(np.float64)),
            ("tip_tilt", (c, 2), np.dtype(np.float64)),
            # the measured slopes and the tilt loop, for the POL slopes the publisher rebuilds
            # (telemetry/pol_slopes); written only while the publisher asks (header slopes_wanted)
            ("slopes", (c, 2, n, n), np.dtype(np.float32)),
            ("tilt", (c, len(TILT_FIELDS)), np.dtype(np.float64)),
            ("slopes_frame", (c,), np.dtype(np.int64)),
        ]

    def offsets(self) -> tuple[dict[str, int], int]:
        """Offset of each array (64-byte aligned) and the total size rounded up to a page."""
        out, pos = {}, 0
        for name, shape, dt in self.arrays():
            out[name] = pos
            pos += int(np.prod(shape)) * dt.itemsize
            pos = (pos + 63) // 64 * 64
        return out, (pos + _PAGE - 1) // _PAGE * _PAGE

    @property
    def nbytes(self) -> int:
        return self.offsets()[1]


class TelemetryRing:
    """The ring's arrays over one shared mapping (see the module docstring).

    Use :meth:`create` in the writer and :meth:`attach` in the reader.

    Attributes
    ----------
    header : (len(HEADER_FIELDS),) int64
    ints : (capacity, len(INT_FIELDS)) int64
    floats : (capacity, len(FLOAT_FIELDS)) float64
    residual, pol : (capacity, N, N//2+1) complex128
        Residual and pseudo-open-loop modes (nm, unnormalised half plane).
    woofer : (capacity, n_woofer) float64
    tweeter : (capacity, N, N) float64
    tip_tilt : (capacity, 2) float64
        DM commands (nm; tip/tilt in nm/subap).
    slopes : (capacity, 2, N, N) float32
        The frame's measured slopes (nm/subap), written by :meth:`put_slopes` only while the
        reader sets the header's ``slopes_wanted``.
    tilt : (capacity, 4) float64
        :data:`TILT_FIELDS`: the mean slopes the FTR removed and the tilt loop's state (nm/subap).
    slopes_frame : (capacity,) int64
        The frame number ``slopes`` and ``tilt`` of a slot hold (-1: never written): a slot's slopes
        are the record's only when it equals the record's frame.
    """

    def __init__(self, layout: RingLayout, fd: int, owner: bool):
        self.layout = layout
        self.fd = fd
        self.owner = owner
        offsets, size = layout.offsets()
        self._map = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        for name, shape, dt in layout.arrays():
            setattr(self, name, np.ndarray(shape, dtype=dt, buffer=self._map, offset=offsets[name]))
        self.capacity = layout.capacity
        self._mask = layout.capacity - 1
        # the writer's per-slot views, made once (a view per frame would cost more than the copy)
        self._slots = [
            (self.ints[i], self.floats[i], self.residual[i], self.pol[i], self.woofer[i], self.tweeter[i],
             self.tip_tilt[i])
            for i in range(layout.capacity)
        ] if owner else []
        self._slope_slots = [(self.slopes[i, 0], self.slopes[i, 1], self.tilt[i]) for i in range(layout.capacity)
                             ] if owner else []
        self._wanted = self.header[HEADER_FIELDS.index("slopes_wanted"):HEADER_FIELDS.index("slopes_wanted") + 1]

    @classmethod
    def create(cls, layout: RingLayout, name: str = "pfc-telemetry") -> "TelemetryRing":
        """A new zeroed ring (the writer's side); its ``fd`` is inheritable for the reader."""
        fd = os.memfd_create(name, 0)  # no MFD_CLOEXEC: the reader inherits it through pass_fds
        os.ftruncate(fd, layout.nbytes)
        ring = cls(layout, fd, owner=True)
        # touch every page now: a first write to a page costs a page fault, which must not land on a frame
        np.frombuffer(ring._map, dtype=np.uint8).fill(0)
        ring.slopes_frame.fill(-1)
        return ring

    @classmethod
    def attach(cls, layout: RingLayout, fd: int) -> "TelemetryRing":
        """The reader's view of a ring made by :meth:`create` (``fd`` inherited)."""
        if os.fstat(fd).st_size < layout.nbytes:
            raise ValueError(f"telemetry ring fd {fd} is smaller than its layout ({layout.nbytes} bytes)")
        return cls(layout, fd, owner=False)

    # ------------------------------------------------------------------ writer
    @property
    def written(self) -> int:
        return int(self.header[0])

    def slot(self, index: int):
        """Views ``(ints, floats, residual, pol, woofer, tweeter, tip_tilt)`` of frame record ``index``."""
        return self._slots[index & self._mask]

    def put_slopes(self, index: int, frame: int, sx: np.ndarray, sy: np.ndarray, tilt_residual: np.ndarray,
                   tilt_state: np.ndarray) -> None:
        """Add the frame's measured slopes and tilt loop to record ``index`` (before :meth:`commit`), if wanted.

        Nothing is copied while no one reads them (the header's ``slopes_wanted``, set by the
        publisher while ``telemetry/pol_slopes`` has a subscriber): then the frame path pays one
        integer read. Otherwise two (N, N) copies narrowed to float32 and four floats, ~1-2 us at N = 36.
        """
        i = index & self._mask
        if not self._wanted[0]:
            self.slopes_frame[i] = -1  # a stale slot must never pass for this record's
            return
        x, y, t = self._slope_slots[i]
        np.copyto(x, sx, casting="same_kind")
        np.copyto(y, sy, casting="same_kind")
        t[0] = tilt_residual[0]
        t[1] = tilt_residual[1]
        t[2] = tilt_state[0]
        t[3] = tilt_state[1]
        self.slopes_frame[i] = frame

    def commit(self, index: int) -> None:
        """Publish record ``index`` (after its slot was filled): the reader may take it."""
        self.header[0] = index + 1

    # ------------------------------------------------------------------ reader
    def overwritten(self, index: int) -> bool:
        """Whether record ``index`` may have been overwritten by a newer one (call after copying it)."""
        # the writer may be filling record `written` right now: that is slot index + capacity when equal
        return int(self.header[0]) >= index + self.capacity

    def close(self) -> None:
        for name, _, _ in self.layout.arrays():
            setattr(self, name, None)
        self._slots = []
        self._slope_slots = []
        self._wanted = None
        try:
            self._map.close()
        except BufferError:  # a caller still holds a view; the mapping goes with the process
            pass
        try:
            os.close(self.fd)
        except OSError:
            pass
