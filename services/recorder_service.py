"""`pfc serve recorder`: telemetry to HDF5, off the fast path.

The recorder is its own process and a plain subscriber: the fast loop
publishes telemetry with ``CongestionControl.DROP`` and never waits for it.
The process runs at the lowest CPU priority (``SCHED_IDLE``, one BLAS thread:
:func:`idle_priority`). Telemetry samples land in large ``RingChannel`` handlers,
one per recorded stream (about eight seconds at 1 kHz each), that the main
thread drains, decodes and buffers; full chunks go to the writer thread
(:class:`services.recording.RecordingWriter` with ``threaded=True``), which
does every HDF5 call, so neither the Zenoh callbacks nor the drain ever wait
on the disk. A recorder more than that far behind loses its oldest samples
(gaps, counted): it never holds back the telemetry publisher, whose POL the
wind ID needs (at 2 kHz on two cores a full FIFO stalled the publisher and the
wind ID never had 2048 contiguous frames). Raw frame messages use
``FifoChannel`` handlers (their senders drop rather than wait).

Every frame a recorded stream misses is a *gap*: written to the file
(``/telemetry/<stream>/gaps``), counted in the status and in the file's
metadata. Frame numbers and versions from the wire are bounded before use: a
frame further than ``recorder.max_frame_jump`` from its stream's last one, or a
version outside ``[-1, 2**63 - 1]``, is rejected and counted
(``rejected_frames``), so one bad message can neither end nor truncate a
recording. Files are written in HDF5 SWMR mode: a recorder killed at any
moment leaves a file readable up to its last flush (``recorder.flush_interval_s``).

Raw frame messages can be recorded beside the telemetry: stream names
``wfs_slopes`` (``wfs/slopes``, ``(2, N, N)``) and ``dm_commands``
(``dm/commands``: ``dm_commands.woofer``, ``.tweeter``, ``.tip_tilt``).

Status fields for ``pfc up``'s summary (``status/recorder``):
``recording_frames_dropped``, ``recording_gaps``, ``recording_frames_rejected``
(totals over every recording of this process), ``recording_failures`` and
``recording_last_error``; ``recording`` / ``last_recording`` hold the per-stream
``dropped``, ``gaps``, ``rejected`` of the current / last recording.

Files are written through :mod:`services.recording` (the one format): each
telemetry stream becomes one or more recording streams aligned by bench frame
number, plus ``coefficient_version`` per frame, the configuration text, and
every coefficient set that was in force during the recording.

Two ways to record:

* ``pfc serve recorder --output FILE [--frames N]`` records from start-up
  (``pfc up --record FILE`` uses this); without ``--frames`` until stopped.
* ``pfc record --frames N FILE`` (the client, :mod:`services.cli_record`) sends a
  :class:`services.wire.RecordRequest` to the queryable ``control/record`` of a
  running recorder, then follows the job on ``status/recorder`` until the file
  is closed and prints a summary.

Mapping telemetry to recording streams: a telemetry stream with a single
array is stored under its own name (``residual``, ``pol``: the half-plane
modes); with several arrays each goes to ``<stream>.<array>``; numeric scalar
fields (timings, RMS values) go to ``<stream>.fields`` (float64, ``(T, k)``,
the ``layout`` attribute names the columns) — or to ``<stream>`` itself when
the stream carries no array (``timing``).
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from services import scheduling, wire
from services.config import PfcConfig, load_config
from services.recording import RecordingWriter, single_precision, software_version, write_failed_recording
from services.transport import Service

__all__ = ["RecorderService", "serve", "idle_priority"]

SERVICE = "recorder"
#: messages buffered per stream between the network and the drain (≈ 8 s at 1 kHz, ~45 MB of modes at N = 36)
FIFO_CAPACITY = 8192
#: the fast loop sends POL in blocks of 8 frames: the same seconds of buffer in fewer messages
FIFO_CAPACITY_BY_STREAM = {"pol": FIFO_CAPACITY // 8}
#: raw frame messages (one per frame, ~10 kB each at N = 36) buffered per raw stream (≈ 8 s at 1 kHz)
RAW_FIFO_CAPACITY = 8192
#: samples kept while a recording waits for all its streams
PENDING_MAX = 8192
#: how long a new recording waits for the other streams once the first one arrived
STREAM_WAIT_S = 3.0
#: at a stop, samples already received are still recorded for at most this long
DRAIN_ON_STOP_S = 2.0
#: samples taken from one stream's queue per pass of the main loop
DRAIN_LIMIT = 2048
#: seconds between returns of freed heap pages to the system (scheduling.trim_freed_memory), when caught up
TRIM_EVERY_S = 10.0
#: consecutive, mutually consistent out-of-window frames taken as a restarted frame counter
RESYNC_SAMPLES = 256
#: raw frame streams (not telemetry) the recorder can subscribe to
RAW_STREAMS = ("wfs_slopes", "dm_commands")
INT64_MAX = wire.MAX_WIRE_INT


def idle_priority(cfg: PfcConfig) -> str:
    """Put this process below the loop (``cfg.scheduling``) with one BLAS thread; returns what was done.

    Call at process start, before any thread or Zenoh session exists (threads
    inherit the policy): with a free-running bench ``SCHED_IDLE``, so the
    recorder runs only on CPU time no one else wants and never delays the bench
    or the fast loop.
    """
    mode = cfg.scheduling.resolved(cfg.bench.clock)
    scheduling.leave_loop_core(cfg.scheduling)
    ok = scheduling.background_priority(mode)
    scheduling.return_freed_memory()
    return ("SCHED_IDLE" if mode == "idle" else "nice 10") + ("" if ok else " (not available here)")


# --------------------------------------------------------------------------- per-stream bookkeeping
@dataclass
class _StreamStats:
    #: expected frame increment (telemetry decimation); 0 for streams that are not sent at a
    #: fixed frame step (the bench's latency batches, the wind ID's results): no gap is a drop
    step: int
    max_jump: int = 1_000_000
    received: int = 0
    dropped: int = 0
    rejected: int = 0
    resyncs: int = 0
    last_frame: int = -1
    lag_s: float = 0.0  # wall time from publication to the recorder, of the last sample
    epoch: int | None = None  # the stream's epoch (services/frame_trust.py), once seen
    _run: int = 0  # consecutive out-of-window (or other-epoch) samples that follow each other
    _run_last: int = -1
    _run_epoch: int | None = None

    def see(self, frame: int, epoch: int = 0) -> int | None:
        """Account for one sample; returns the frames missing before it, or None if it is rejected.

        A frame further than ``max_jump`` from the last one, or of another
        epoch than the stream's, is rejected (a corrupt or hostile frame number
        must not move the window), unless :data:`RESYNC_SAMPLES` such samples
        in a row follow each other (in the same epoch): then the sender really
        restarted and the stream is re-anchored there.
        """
        if self.epoch is None:
            self.epoch = epoch
        other = epoch != self.epoch
        if other or (self.last_frame >= 0 and abs(frame - self.last_frame) > self.max_jump):
            follows = (self._run_last >= 0 and self._run_epoch == epoch
                       and 0 < frame - self._run_last <= 4 * max(1, self.step))
            self._run = self._run + 1 if follows else 1
            self._run_last, self._run_epoch = frame, epoch
            if self._run < RESYNC_SAMPLES:
                self.rejected += 1
                return None
            self.resyncs += 1
            self.last_frame = -1
            self.epoch = epoch
        self._run, self._run_last, self._run_epoch = 0, -1, None
        missing = 0
        if self.step > 0 and self.last_frame >= 0 and frame > self.last_frame:
            missing = max(0, (frame - self.last_frame) // self.step - 1)
            self.dropped += missing
        self.received += 1
        self.last_frame = max(self.last_frame, frame)
        return missing

    def see_following(self, frames: np.ndarray, epoch: int) -> bool:
        """Account for ``frames`` that follow the last frame at the stream's step, in its epoch (a
        block's frames after its first): what :meth:`see` finds for each of them, none missing.
        False, with nothing counted, if they do not follow so."""
        if (self.step <= 0 or self.last_frame < 0 or epoch != self.epoch
                or not np.all(np.diff(frames, prepend=self.last_frame) == self.step)):
            return False
        self.received += int(frames.size)
        self.last_frame = int(frames[-1])
        return True


def _is_block(msg: wire.TelemetryMsg) -> bool:
    """A message of several frames (:func:`services.wire.encode_telemetry_block`)."""
    return msg.arrays.get("frames") is not None and "per_frame" in msg.fields


def _numeric_fields(fields: dict) -> list[str]:
    return sorted(
        k for k, v in fields.items() if isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
    )


def _layout(msg: wire.TelemetryMsg, precision: str = "double") -> dict[str, tuple[tuple[int, ...], np.dtype, dict]]:
    """Recording streams (name -> (shape, dtype, attrs)) that one telemetry sample maps to.

    ``precision="single"`` stores float/complex arrays in 32 bits; scalar
    fields (timings, RMS values) always stay float64.
    """
    out: dict[str, tuple[tuple[int, ...], np.dtype, dict]] = {}
    names = _numeric_fields(msg.fields)
    arrays = msg.arrays

    def dtype_of(a: np.ndarray) -> np.dtype:
        dt = a.dtype.newbyteorder("=")
        return single_precision(dt) if precision == "single" else dt

    if len(arrays) == 1:
        (aname, a), = arrays.items()
        out[msg.stream] = (a.shape, dtype_of(a), {"layout": aname})
    else:
        for aname, a in arrays.items():
            out[f"{msg.stream}.{aname}"] = (a.shape, dtype_of(a), {"layout": aname})
    if names:
        key = msg.stream if not arrays else f"{msg.stream}.fields"
        out[key] = ((len(names),), np.dtype(np.float64), {"layout": ",".join(names)})
    return out


def _rows(msg: wire.TelemetryMsg, layout: dict) -> dict[str, np.ndarray]:
    rows: dict[str, np.ndarray] = {}
    for name, (shape, dtype, attrs) in layout.items():
        if name == msg.stream and not msg.arrays or name.endswith(".fields"):
            cols = attrs["layout"].split(",")
            rows[name] = np.array([float(msg.fields.get(c, np.nan)) for c in cols])
        else:
            aname = attrs["layout"]
            a = msg.arrays.get(aname)
            if a is None or a.shape != shape:
                continue  # a sample whose layout changed mid-run is skipped, not written wrong
            rows[name] = a
    return rows


def _block_rows(block: wire.TelemetryMsg, first: wire.TelemetryMsg, layout: dict) -> dict[str, np.ndarray]:
    """:func:`_rows` of a block's frames after its ``first`` (split from it), ``(K-1, *shape)`` each:
    slices of the block's arrays, and the scalar fields with a per-frame field as a column."""
    per = set(block.fields["per_frame"])
    k = int(block.arrays["frames"].size) - 1
    rows: dict[str, np.ndarray] = {}
    for name, (shape, dtype, attrs) in layout.items():
        if name == block.stream and not first.arrays or name.endswith(".fields"):
            cols = attrs["layout"].split(",")
            r = np.empty((k, len(cols)))
            for j, c in enumerate(cols):
                r[:, j] = block.arrays[c][1:] if c in per else float(block.fields.get(c, np.nan))
            rows[name] = r
        else:
            a = block.arrays.get(attrs["layout"])
            if a is None or a.shape[1:] != shape:
                continue  # a sample whose layout changed mid-run is skipped, as _rows does
            rows[name] = a[1:]
    return rows


# --------------------------------------------------------------------------- one recording
@dataclass
class _Job:
    path: Path
    frames: int | None  # None: until the service stops
    streams: list[str]
    requested_unix: float = field(default_factory=time.time)
    first_seen_unix: float | None = None  # first sample of a requested stream
    state: str = "waiting"  # waiting -> recording -> done | failed
    start_frame: int | None = None
    writer: Any = None
    layout: dict[str, dict] = field(default_factory=dict)  # telemetry stream -> recording layout
    rows: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    versions: set[int] = field(default_factory=set)
    missing_versions: set[int] = field(default_factory=set)
    controllers: list[tuple[int, str]] = field(default_factory=list)
    lead: str = ""
    last_frame: int = -1
    error: str = ""
    finished_unix: float = 0.0
    pending: "deque[wire.TelemetryMsg]" = field(default_factory=lambda: deque(maxlen=PENDING_MAX))
    last_written: dict[str, int] = field(default_factory=dict)
    precision: str = "single"
    compression: str = "none"
    gaps: dict[str, int] = field(default_factory=dict)  # gap intervals per telemetry stream
    rejected: dict[str, int] = field(default_factory=dict)  # out-of-window frames / bad versions
    seen: set[str] = field(default_factory=set)  # streams with a sample while waiting

    @property
    def end_frame(self) -> int | None:
        if self.start_frame is None or self.frames is None:
            return None
        return self.start_frame + self.frames - 1

    def summary(self) -> dict:
        writer = self.writer  # read once: the main thread may close it while the status is built
        return {
            "path": str(self.path),
            "state": self.state,
            "frames": -1 if self.frames is None else self.frames,
            "streams": list(self.streams),
            "start_frame": -1 if self.start_frame is None else self.start_frame,
            "end_frame": -1 if self.end_frame is None else self.end_frame,
            "last_frame": self.last_frame,
            "rows": dict(self.rows),
            "rows_on_disk": dict(writer.rows_on_disk) if writer is not None else {},
            "dropped": dict(self.dropped),
            "gaps": dict(self.gaps),
            "rejected": dict(self.rejected),
            "precision": self.precision,
            "compression": self.compression,
            "coefficient_versions": sorted(self.versions),
            "missing_coefficient_versions": sorted(self.missing_versions),
            "error": self.error,
        }


# --------------------------------------------------------------------------- the service
class RecorderService(Service):
    """Subscribe to telemetry and write recordings; see the module docstring.

    Parameters
    ----------
    cfg : PfcConfig
    config_text : str
        TOML text of the configuration (stored in every file).
    output : path, optional
        Start recording into this file at once.
    frames : int, optional
        Frames for the start-up recording (default: until stopped).
    streams : list of str, optional
        Streams (default ``cfg.recorder.streams``).
    precision, compression : str, optional
        Override ``cfg.recorder.precision`` / ``compression`` for every recording.
    """

    def __init__(
        self,
        cfg: PfcConfig,
        config_text: str = "",
        *,
        output: str | Path | None = None,
        frames: int | None = None,
        streams: list[str] | None = None,
        precision: str | None = None,
        compression: str | None = None,
    ):
        super().__init__(cfg, SERVICE)
        self.config_text = config_text
        # found now (a git call), not when a recording starts and its first frames are waiting
        self.software_version = software_version()
        rc = cfg.recorder
        self.default_streams = list(streams or rc.streams)
        self.precision = precision or rc.precision
        self.compression = compression or rc.compression
        self._jobs: "queue.SimpleQueue[_Job]" = queue.SimpleQueue()
        self._job: _Job | None = None
        self._last_job: dict = {}
        self._completed = 0
        self._totals = {"dropped": 0, "gaps": 0, "rejected": 0, "failures": 0}
        self._last_error = ""
        self._stats: dict[str, _StreamStats] = {}
        self._specs: dict[str, wire.TelemetryMsg] = {}  # stream -> a recent sample (its layout)
        self._coefficients: dict[int, Any] = {}  # version -> CoefficientSet seen on control/coefficients
        self._applied_versions: deque[int] = deque(maxlen=1024)
        self._lock = threading.Lock()
        self._subs: list[tuple[str, Any]] = []  # (raw stream name or "" for telemetry, subscriber)
        self._subscribed: set[str] = set()
        self._n_woofer = int(cfg.bench.dm.woofer.actuators_across) ** 2
        if output is not None:
            self._jobs.put(self._new_job(Path(output).resolve(), frames, None))

    def _new_job(self, path: Path, frames: int | None, streams: list[str] | None,
                 precision: str | None = None, compression: str | None = None) -> _Job:
        return _Job(path, frames, list(streams or self.default_streams),
                    precision=precision or self.precision, compression=compression or self.compression)

    # ---------------------------------------------------------------- setup
    def setup(self) -> None:
        for stream in self.default_streams:
            self._subscribe(stream)
        # drained by the main loop before the telemetry (not on the control thread): a set published
        # before the frames that use it is then always in hand when they are written
        self._coefficient_sub = self.session.declare_subscriber(self.keys.coefficients,
                                                                zenoh.handlers.RingChannel(16))
        self.add_subscription(self.keys.coefficients_ack, self._on_ack, capacity=16)
        self.add_queryable(self.keys.control("record"), self._on_record)

    def _subscribe(self, stream: str) -> None:
        """Subscribe to one stream's key (only recorded streams are received and decoded)."""
        if stream in self._subscribed:
            return
        if stream in RAW_STREAMS:
            key = self.keys.slopes if stream == "wfs_slopes" else self.keys.commands
            handler = zenoh.handlers.FifoChannel(RAW_FIFO_CAPACITY)
        else:
            key = self.keys.telemetry(stream)
            handler = zenoh.handlers.RingChannel(FIFO_CAPACITY_BY_STREAM.get(stream, FIFO_CAPACITY))
        self._subs.append((stream if stream in RAW_STREAMS else "", self.session.declare_subscriber(key, handler)))
        self._subscribed.add(stream)
        self.log.info("subscribed to %s for stream %s", key, stream)

    def _on_coefficients(self, sample) -> None:
        cs = wire.decode_coefficients(
            sample.payload, n=self.cfg.system.grid_size, delay_frames=self.cfg.system.delay_frames
        )
        with self._lock:
            self._coefficients[int(cs.version)] = cs

    def _drain_coefficients(self) -> None:
        sub = getattr(self, "_coefficient_sub", None)
        while sub is not None and (sample := sub.try_recv()) is not None:
            try:
                self._on_coefficients(sample)
            except Exception as exc:  # noqa: BLE001 - a bad set is counted, it never stops the recorder
                self.reject("coefficients", exc)

    def _on_ack(self, sample) -> None:
        reply = wire.decode_reply(sample.payload)
        if reply.applied and reply.version >= 0:
            with self._lock:
                self._applied_versions.append(int(reply.version))

    def _on_record(self, query) -> bytes:
        try:
            req = wire.decode_request(query.payload, "record")
        except wire.WireError as exc:
            self.reject("record", exc)
            return wire.encode_reply(wire.ControlReply(request="record", applied=False, reason=str(exc)))
        path = Path(req.path).expanduser().resolve()
        reason = ""
        if not path.parent.is_dir():
            reason = f"directory {path.parent} does not exist on the recorder's host"
        elif self._job is not None and self._job.state in ("waiting", "recording"):
            reason = f"busy: already recording into {self._job.path}"
        if reason:
            return wire.encode_reply(wire.ControlReply(request="record", applied=False, reason=reason))
        job = self._new_job(path, req.frames, req.streams, req.precision, req.compression)
        self._jobs.put(job)
        return wire.encode_reply(
            wire.ControlReply(
                request="record", applied=True,
                reason=f"recording {req.frames} frames of {','.join(job.streams)} into {path} "
                       f"({job.precision} precision, compression {job.compression})",
            )
        )

    # ---------------------------------------------------------------- status
    def status(self) -> dict:
        s = super().status()
        job = self._job
        cur = job.summary() if job is not None else {}
        live = {"dropped": 0, "gaps": 0, "rejected": 0}
        if job is not None and job.state in ("waiting", "recording"):  # a finished job is in the totals
            live = {k: sum(dict(getattr(job, k)).values()) for k in live}
        s.update(
            {
                "streams": {
                    k: {"received": v.received, "dropped": v.dropped, "last_frame": v.last_frame,
                        "rejected": v.rejected, "resyncs": v.resyncs, "lag_s": round(v.lag_s, 3)}
                    for k, v in list(self._stats.items())  # copied at C level: the main thread adds streams
                },
                "recording": cur,
                "last_recording": dict(self._last_job),
                "recordings_completed": self._completed,
                "recording_frames_dropped": self._totals["dropped"] + live["dropped"],
                "recording_gaps": self._totals["gaps"] + live["gaps"],
                "recording_frames_rejected": self._totals["rejected"] + live["rejected"],
                "recording_failures": self._totals["failures"],
                "recording_last_error": self._last_error,
            }
        )
        return s

    # ---------------------------------------------------------------- main loop
    def _drain(self, limit: int = DRAIN_LIMIT) -> int:
        """Handle what arrived, at most ``limit`` samples per stream; returns how many were handled."""
        self._drain_coefficients()
        n = 0
        for raw, sub in list(self._subs):
            k = 0
            while k < limit:
                sample = sub.try_recv()
                if sample is None:
                    break
                k += 1
                self._handle(raw, sample)
            n += k
        return n

    def run(self) -> None:
        idle_s = 0.002  # sleeping between drains keeps the recorder off the fast loop's CPU
        next_trim = time.monotonic() + TRIM_EVERY_S
        while not self.stop.is_set():
            self._maybe_start_job()
            n = self._drain(DRAIN_LIMIT)
            if n < DRAIN_LIMIT and time.monotonic() >= next_trim:
                # every queue emptied (none reached the limit): the samples a backlog held are free
                # now, give their pages back (else the recorder keeps its high-water mark)
                scheduling.trim_freed_memory()
                next_trim = time.monotonic() + TRIM_EVERY_S
            self._maybe_finish_job()
            job = self._job
            if job is not None and job.writer is not None:
                try:
                    job.writer.tick()
                except Exception as exc:  # noqa: BLE001
                    self._finish_job("failed", f"write error: {type(exc).__name__}: {exc}")
            if n == 0:
                self.stop.wait(idle_s)
        # what already arrived before the stop belongs in the file: drain it, within part of
        # the shutdown budget
        deadline = time.monotonic() + DRAIN_ON_STOP_S
        while self._job is not None and self._job.state == "recording" and time.monotonic() < deadline:
            if not self._drain():
                break
            self._maybe_finish_job()
        if self._job is not None:
            self._finish_job("done" if self._job.frames is None else "failed",
                             "" if self._job.frames is None else "stopped before the last frame")

    def _stream_step(self, stream: str) -> int:
        t = self.cfg.telemetry
        if stream in RAW_STREAMS:
            return 1
        if stream not in wire.TELEMETRY_STREAMS:
            return 0  # not a per-frame stream of the fast loop
        return t.pol_decimation if stream == "pol" else t.decimation

    def _decode(self, raw: str, payload) -> list[wire.TelemetryMsg]:
        """Wire message -> per-frame samples (raw frame messages become samples of their stream)."""
        if raw == "wfs_slopes":
            m = wire.decode_slopes(payload, self.cfg.system.grid_size)
            return [wire.TelemetryMsg("wfs_slopes", m.frame, m.t_ns, "", -1,
                                      {"slopes": np.stack([m.sx, m.sy])}, {}, m.epoch)]
        if raw == "dm_commands":
            m = wire.decode_commands(payload, self.cfg.system.grid_size, self._n_woofer)
            return [wire.TelemetryMsg("dm_commands", m.frame, m.t_ns, m.controller, m.version,
                                      {"woofer": m.woofer, "tweeter": m.tweeter, "tip_tilt": m.tip_tilt},
                                      {"t_slopes_ns": m.t_slopes_ns}, m.epoch)]
        # blocks (the fast loop's POL): checked here, split (or taken whole) by _handle
        msg = wire.decode_telemetry(payload)
        if _is_block(msg):
            return [(msg, wire.split_telemetry_block(msg, count=1)[0])]
        return [msg]

    def _handle(self, raw: str, sample) -> None:
        try:
            msgs = self._decode(raw, sample.payload)
        except wire.WireError as exc:
            stream = raw or wire.Keys.last_segment(str(sample.key_expr))
            self.reject(stream, exc)
            job = self._job
            if job is not None and job.state == "recording" and stream in job.rejected:
                job.rejected[stream] += 1  # refused at the wire (e.g. a version beyond int64): in the file too
            return
        for msg in msgs:
            if isinstance(msg, tuple):
                self._handle_block(*msg)
            else:
                self._handle_one(msg)

    def _handle_block(self, block: wire.TelemetryMsg, first: wire.TelemetryMsg) -> None:
        """A block of frames (the POL, 32 a message): its ``first`` frame through :meth:`_handle_one`, the rest at once.

        What :meth:`_handle_one` then :meth:`_write` would do frame by frame, for the
        common cases only: the rest following the first at the stream's step, and either
        no recording that wants them (statistics only) or a recording in progress that
        wrote the first and ends after the last, each row a slice of the block's arrays.
        Anything else (a waiting recording, a hole, the recording's end) goes frame by
        frame. Less Python per frame for a recorder that runs at idle priority (at 2 kHz
        on two cores it still falls seconds behind: docs/BENCHMARKS.md).
        """
        self._handle_one(first)
        fnums = block.arrays["frames"][1:].astype(np.int64)
        if not fnums.size:
            return
        job, st = self._job, self._stats.get(block.stream)
        key = block.stream + "#"
        idle = job is None or job.state not in ("waiting", "recording") or block.stream not in job.streams
        written = (not idle and job.state == "recording" and job.last_written.get(key) == first.frame
                   and (job.end_frame is None or fnums[-1] <= job.end_frame))
        # the first frame was taken (it is the stream's last), and the others follow it at its step
        if not ((idle or written) and st is not None and st.last_frame == first.frame
                and st.see_following(fnums, block.epoch)):
            for m in wire.split_telemetry_block(block)[1:]:
                self._handle_one(m)
            return
        k = int(fnums.size)
        if block.stream not in RAW_STREAMS:
            self.log.frame = max(self.log.frame, st.last_frame)
        if idle:
            return
        try:
            for rname, rows in _block_rows(block, first, job.layout[block.stream]).items():
                job.writer.append_block(rname, fnums, rows)
                job.rows[rname] += k
            if block.stream == job.lead:
                job.writer.append_block("coefficient_version", fnums, np.full(k, block.version, np.int64))
                job.rows["coefficient_version"] += k
            job.last_written[key] = int(fnums[-1])
            job.last_frame = max(job.last_frame, int(fnums[-1]))
        except Exception as exc:  # noqa: BLE001
            self._finish_job("failed", f"write error: {type(exc).__name__}: {exc}")

    def _reject_sample(self, msg: wire.TelemetryMsg, reason: str, text: str) -> None:
        self.reject(msg.stream, wire.WireError(reason, text))
        job = self._job
        if job is not None and job.state == "recording" and msg.stream in job.rejected:
            job.rejected[msg.stream] += 1

    def _handle_one(self, msg: wire.TelemetryMsg) -> None:
        if not -1 <= msg.version <= INT64_MAX:
            self._reject_sample(msg, "version", f"{msg.stream} frame {msg.frame}: version {msg.version} "
                                                f"outside [-1, 2**63-1]")
            return
        st = self._stats.get(msg.stream)
        if st is None:
            st = self._stats[msg.stream] = _StreamStats(self._stream_step(msg.stream), self.cfg.recorder.max_frame_jump)
        resyncs = st.resyncs
        st.lag_s = time.time_ns() / 1e9 - msg.t_ns / 1e9
        if st.see(msg.frame, msg.epoch) is None:
            if msg.epoch != st.epoch:
                self._reject_sample(msg, "epoch", f"{msg.stream} frame {msg.frame} of epoch {msg.epoch}, "
                                                  f"the stream is in epoch {st.epoch}")
            else:
                self._reject_sample(msg, "frame", f"{msg.stream} frame {msg.frame} is more than "
                                                  f"{st.max_jump} frames from frame {st.last_frame}")
            return
        job = self._job
        if st.resyncs != resyncs:
            self.log.warning("%s: frame counter restarted at %d (epoch %d)", msg.stream, msg.frame, msg.epoch)
            if job is not None and job.state == "recording" and msg.stream in job.streams \
                    and msg.frame <= job.last_written.get(msg.stream + "#", -1):
                self._finish_job("failed", f"{msg.stream}: bench frame counter went back to {msg.frame}")
                return
        if msg.stream not in RAW_STREAMS:
            self.log.frame = max(self.log.frame, msg.frame)
        if job is None or job.state not in ("waiting", "recording") or msg.stream not in job.streams:
            return
        if job.state == "recording" and msg.frame >= job.start_frame:
            self._write(job, msg)
        elif job.state == "waiting":
            self._specs[msg.stream] = msg  # the layout comes from the stream's latest sample
            job.pending.append(msg)
            job.seen.add(msg.stream)

    # ---------------------------------------------------------------- jobs
    def _maybe_start_job(self) -> None:
        job = self._job
        if job is None or job.state in ("done", "failed"):
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                return
            self._job = job
            for stream in job.streams:
                self._subscribe(stream)
        if job.state != "waiting":
            return
        have = [s for s in job.streams if s in job.seen]
        now = time.time()
        waited = now - job.requested_unix
        if not have:
            if waited >= self.cfg.recorder.start_timeout_s:
                self._finish_job("failed", f"no telemetry on {job.streams} within {waited:.1f} s")
            return
        if job.first_seen_unix is None:
            job.first_seen_unix = now
        # The other streams get STREAM_WAIT_S from the first one's arrival, not from the
        # request: a system still starting up must not make a recording without streams
        # that were merely a little later.
        if len(have) < len(job.streams) and now - job.first_seen_unix < STREAM_WAIT_S:
            return
        self._open_writer(job, have)

    def _open_writer(self, job: _Job, streams: list[str]) -> None:
        rc = self.cfg.recorder
        decl: dict[str, tuple] = {}
        for s in streams:
            job.layout[s] = _layout(self._specs[s], job.precision)
            decl.update(job.layout[s])
        decl["coefficient_version"] = ((), np.dtype(np.int64), {"layout": "coefficient version in force"})
        # the coefficient version in force comes from a stream of the fast loop, not the raw slopes
        job.lead = next((s for s in streams if s not in RAW_STREAMS), None) or \
            ("dm_commands" if "dm_commands" in streams else streams[0])
        try:
            job.writer = RecordingWriter(
                job.path, self.config_text, self.software_version, decl,
                chunk_frames=rc.chunk_frames,
                metadata={"service": SERVICE, "requested_streams": job.streams,
                          "missing_streams": [s for s in job.streams if s not in streams],
                          "precision": job.precision, "compression": job.compression,
                          "frame_rate_hz": self.cfg.system.frame_rate_hz},
                compression=job.compression, compression_level=rc.compression_level,
                swmr=True, threaded=True, flush_interval_s=rc.flush_interval_s,
            )
        except Exception as exc:  # noqa: BLE001 - an unwritable file fails the job, not the service
            self._finish_job("failed", f"cannot create {job.path}: {type(exc).__name__}: {exc}")
            return
        job.streams = streams
        job.rows = {r: 0 for r in decl}
        job.dropped = {s: 0 for s in streams}
        job.gaps = {s: 0 for s in streams}
        job.rejected = {s: 0 for s in streams}
        # Start at the newest frame every stream can still provide, so all
        # streams begin on the same bench frame.
        firsts = {}
        for m in job.pending:
            firsts.setdefault(m.stream, m.frame)
        job.start_frame = max(firsts.get(s, self._stats[s].last_frame) for s in streams)
        job.state = "recording"
        self.log.info("recording %s frames of %s into %s from frame %d (%s, compression %s)",
                      "all" if job.frames is None else job.frames, ",".join(streams), job.path, job.start_frame,
                      job.precision, job.compression)
        pending, job.pending = list(job.pending), deque(maxlen=PENDING_MAX)
        for m in pending:
            if m.stream in streams and m.frame >= job.start_frame:
                self._write(job, m)

    def _note_gap(self, job: _Job, stream: str, first_missing: int, n_missing: int) -> None:
        job.dropped[stream] += n_missing
        job.gaps[stream] += 1
        for rname in job.layout[stream]:
            job.writer.add_gap(rname, first_missing, n_missing)
        if stream == job.lead:
            job.writer.add_gap("coefficient_version", first_missing, n_missing)

    def _write(self, job: _Job, msg: wire.TelemetryMsg) -> None:
        end = job.end_frame
        if end is not None and msg.frame > end:
            return
        key = msg.stream + "#"  # last frame written of this telemetry stream
        last = job.last_written.get(key, -1)
        if msg.frame <= last:
            return  # a late duplicate must not break frame order (it was counted in its gap)
        layout = job.layout[msg.stream]
        try:
            step = self._stats[msg.stream].step
            prev = last if last >= 0 else job.start_frame - max(step, 1)
            n_missing = (msg.frame - prev) // step - 1 if step > 0 else 0
            if n_missing > 0:
                self._note_gap(job, msg.stream, prev + step, n_missing)
            job.last_written[key] = msg.frame
            for rname, row in _rows(msg, layout).items():
                job.writer.append(rname, msg.frame, row)
                job.rows[rname] += 1
            if msg.stream == job.lead:
                job.writer.append("coefficient_version", msg.frame, np.int64(msg.version))
                job.rows["coefficient_version"] += 1
                if not job.controllers or job.controllers[-1][1] != msg.controller:
                    job.controllers.append((msg.frame, msg.controller))
            job.last_frame = max(job.last_frame, msg.frame)
            if msg.version >= 0 and msg.version not in job.versions:
                self._add_version(job, msg.version)
        except Exception as exc:  # noqa: BLE001
            self._finish_job("failed", f"write error: {type(exc).__name__}: {exc}")

    def _add_version(self, job: _Job, version: int) -> None:
        with self._lock:
            cs = self._coefficients.get(version)
        if cs is None:
            job.missing_versions.add(version)
            return
        job.writer.add_coefficients(cs)
        job.versions.add(version)
        job.missing_versions.discard(version)

    def _maybe_finish_job(self) -> None:
        job = self._job
        if job is None or job.state != "recording":
            return
        # a version that appeared before its coefficient set arrived gets a second chance
        if job.missing_versions:
            self._drain_coefficients()
        for v in list(job.missing_versions):
            self._add_version(job, v)
        end = job.end_frame
        if end is None:
            return
        lasts = [self._stats[s].last_frame for s in job.streams]
        if min(lasts) >= end:
            self._finish_job("done")

    def _finish_job(self, state: str, error: str = "") -> None:
        job = self._job
        if job is None:
            return
        job.state = state
        job.error = error
        job.finished_unix = time.time()
        if job.writer is not None:
            try:
                self._drain_coefficients()
                for v in list(job.missing_versions):
                    self._add_version(job, v)
                job.writer.update_metadata(
                    start_frame=job.start_frame, end_frame=job.last_frame, frames_requested=job.frames,
                    rows=job.rows, dropped=job.dropped, gaps=job.gaps, rejected=job.rejected,
                    controllers=job.controllers, coefficient_versions=sorted(job.versions),
                    missing_coefficient_versions=sorted(job.missing_versions),
                    applied_versions=list(self._applied_versions), state=state, error=error,
                )
                job.writer.close()
            except Exception as exc:  # noqa: BLE001
                job.state, job.error = "failed", f"close error: {type(exc).__name__}: {exc}"
            job.writer = None
        elif state == "failed":
            # a recording that never started still leaves a file that says why
            try:
                write_failed_recording(job.path, self.config_text, self.software_version, error,
                                       metadata={"service": SERVICE, "requested_streams": job.streams})
            except Exception as exc:  # noqa: BLE001
                # the same error as the one that failed the recording (a path that takes no file) is not repeated
                job.error += " (no file either)" if str(exc) in error else f" (and no file: {type(exc).__name__}: {exc})"
        for k in ("dropped", "gaps", "rejected"):
            self._totals[k] += sum(getattr(job, k).values())
        if job.state == "failed":
            self._totals["failures"] += 1
            self._last_error = f"{job.path}: {job.error}"
        self._last_job = job.summary()
        self._completed += 1
        log = self.log.info if job.state == "done" else self.log.error
        log("recording %s %s: %s", job.path, job.state, job.error or
            f"rows {job.rows}, dropped {job.dropped}, gaps {job.gaps}, rejected {job.rejected}")
        self._job = None


# --------------------------------------------------------------------------- entry point
def serve(cfg: PfcConfig, args: argparse.Namespace) -> int:
    """`pfc serve recorder` entry point (services/cli_serve.py table: ``--output``, ``--frames``, ...)."""
    how = idle_priority(cfg)  # first: before the session and the writer thread exist
    path = getattr(args, "config", None)
    svc = RecorderService(
        cfg, Path(path).read_text() if path else "", output=getattr(args, "output", None),
        frames=getattr(args, "frames", None), streams=getattr(args, "streams", None),
        precision=getattr(args, "precision", None), compression=getattr(args, "compression", None),
    )
    svc.log.info("lowest CPU priority: %s", how)
    return svc.main()


if __name__ == "__main__":  # `python -m services.recorder_service --config FILE` (same as `pfc serve recorder`)
    from services.cli_serve import SERVE_TARGETS

    _p = argparse.ArgumentParser(prog="python -m services.recorder_service")
    _p.add_argument("--config", default=None)
    for _flags, _kwargs in SERVE_TARGETS["recorder"].options:
        _p.add_argument(*_flags, **_kwargs)
    _a = _p.parse_args()
    sys.exit(serve(load_config(_a.config), _a))
