"""`pfc serve recorder` and `pfc record`: telemetry to HDF5, off the fast path.

The recorder is its own process and a plain subscriber: the fast loop
publishes telemetry with ``CongestionControl.DROP`` and never waits for it.
Samples land in a large ``RingChannel`` (about a second of telemetry at
2 kHz) that the recorder drains in its main thread; if it falls behind, the
ring overwrites the oldest samples and the gap shows up in the per-stream
``dropped`` counters (missing frame numbers) — counted, never hidden.

Files are written through :mod:`services.recording` (the one format): each
telemetry stream becomes one or more recording streams aligned by bench frame
number, plus ``coefficient_version`` per frame, the configuration text, and
every coefficient set that was in force during the recording.

Two ways to record:

* ``pfc serve recorder --output FILE [--frames N]`` records from start-up
  (``pfc up --record FILE`` uses this); without ``--frames`` until stopped.
* ``pfc record --frames N FILE`` sends a :class:`RecordRequest` to the
  queryable ``control/record`` of a running recorder, then follows the job on
  ``status/recorder`` until the file is closed and prints a summary.

Mapping telemetry to recording streams: a telemetry stream with a single
array is stored under its own name (``residual``, ``pol``: the half-plane
modes); with several arrays each goes to ``<stream>.<array>``; numeric scalar
fields (timings, RMS values) go to ``<stream>.fields`` (float64, ``(T, k)``,
the ``layout`` attribute names the columns) — or to ``<stream>`` itself when
the stream carries no array (``timing``).
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services import transport, wire
from services.config import PfcConfig, load_config
from services.transport import Service

__all__ = [
    "RecordRequest",
    "encode_record_request",
    "decode_record_request",
    "RecorderService",
    "request_recording",
    "main",
    "serve",
    "add_arguments",
]

SERVICE = "recorder"
#: telemetry samples buffered between the network and the writer (≈ 1.4 s of 3 streams at 2 kHz)
RING_CAPACITY = 8192
#: how long a new recording waits for a first sample of every requested stream
STREAM_WAIT_S = 3.0


# --------------------------------------------------------------------------- request message
class RecordRequest(BaseModel):
    """``control/record``: record ``frames`` bench frames of ``streams`` into ``path``.

    ``path`` is resolved by the recorder (relative to its working directory);
    ``streams`` defaults to the configuration's ``recorder.streams``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)
    type: Literal["record"] = "record"
    path: str = Field(min_length=1)
    frames: int = Field(ge=1, le=10_000_000)
    streams: list[str] | None = None


def encode_record_request(req: RecordRequest) -> bytes:
    """msgpack bytes of a record request (schema-versioned like every wire message)."""
    d = req.model_dump()
    d["schema"] = wire.SCHEMA_VERSION
    return wire.pack(d)


def decode_record_request(payload: Any) -> RecordRequest:
    """Decode and validate a record request; raises :class:`services.wire.WireError`."""
    m = wire.unpack(payload, "record")
    m.pop("schema", None)
    try:
        req = RecordRequest.model_validate(m)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise wire.WireError("field", f"record request {loc}: {first['msg']}") from None
    for s in req.streams or ():
        if not s or any(c in s for c in "/*$?#"):
            raise wire.WireError("field", f"record request: invalid stream name {s!r}")
    return req


# --------------------------------------------------------------------------- per-stream bookkeeping
@dataclass
class _StreamStats:
    #: expected frame increment (telemetry decimation); 0 for streams that are not sent at a
    #: fixed frame step (the bench's latency batches, the wind ID's results): no gap is a drop
    step: int
    received: int = 0
    dropped: int = 0
    last_frame: int = -1

    def see(self, frame: int) -> int:
        """Account for one sample; returns the number of frames missing before it."""
        missing = 0
        if self.step > 0 and self.last_frame >= 0 and frame > self.last_frame:
            missing = max(0, (frame - self.last_frame) // self.step - 1)
            self.dropped += missing
        self.received += 1
        self.last_frame = max(self.last_frame, frame)
        return missing


def _numeric_fields(fields: dict) -> list[str]:
    return sorted(
        k for k, v in fields.items() if isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
    )


def _layout(msg: wire.TelemetryMsg) -> dict[str, tuple[tuple[int, ...], np.dtype, dict]]:
    """Recording streams (name -> (shape, dtype, attrs)) that one telemetry sample maps to."""
    out: dict[str, tuple[tuple[int, ...], np.dtype, dict]] = {}
    names = _numeric_fields(msg.fields)
    arrays = msg.arrays
    if len(arrays) == 1:
        (aname, a), = arrays.items()
        out[msg.stream] = (a.shape, a.dtype.newbyteorder("="), {"layout": aname})
    else:
        for aname, a in arrays.items():
            out[f"{msg.stream}.{aname}"] = (a.shape, a.dtype.newbyteorder("="), {"layout": aname})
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
    pending: list[wire.TelemetryMsg] = field(default_factory=list)
    last_written: dict[str, int] = field(default_factory=dict)

    @property
    def end_frame(self) -> int | None:
        if self.start_frame is None or self.frames is None:
            return None
        return self.start_frame + self.frames - 1

    def summary(self) -> dict:
        return {
            "path": str(self.path),
            "state": self.state,
            "frames": -1 if self.frames is None else self.frames,
            "streams": list(self.streams),
            "start_frame": -1 if self.start_frame is None else self.start_frame,
            "end_frame": -1 if self.end_frame is None else self.end_frame,
            "last_frame": self.last_frame,
            "rows": dict(self.rows),
            "dropped": dict(self.dropped),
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
        Telemetry streams (default ``cfg.recorder.streams``).
    """

    def __init__(
        self,
        cfg: PfcConfig,
        config_text: str = "",
        *,
        output: str | Path | None = None,
        frames: int | None = None,
        streams: list[str] | None = None,
    ):
        super().__init__(cfg, SERVICE)
        self.config_text = config_text
        self.default_streams = list(streams or cfg.recorder.streams)
        self._jobs: "queue.SimpleQueue[_Job]" = queue.SimpleQueue()
        self._job: _Job | None = None
        self._last_job: dict = {}
        self._completed = 0
        self._stats: dict[str, _StreamStats] = {}
        self._specs: dict[str, dict] = {}  # telemetry stream -> recording layout from its last sample
        self._coefficients: dict[int, Any] = {}  # version -> CoefficientSet seen on control/coefficients
        self._applied_versions: list[int] = []
        self._lock = threading.Lock()
        if output is not None:
            self._jobs.put(_Job(Path(output).resolve(), frames, list(self.default_streams)))

    # ---------------------------------------------------------------- setup
    def setup(self) -> None:
        self._ring = self.session.declare_subscriber(
            self.keys.telemetry_all, zenoh.handlers.RingChannel(RING_CAPACITY)
        )
        self.add_subscription(self.keys.coefficients, self._on_coefficients, capacity=16)
        self.add_subscription(self.keys.coefficients_ack, self._on_ack, capacity=16)
        self.add_queryable(self.keys.control("record"), self._on_record)

    def _on_coefficients(self, sample) -> None:
        cs = wire.decode_coefficients(
            sample.payload, n=self.cfg.system.grid_size, delay_frames=self.cfg.system.delay_frames
        )
        with self._lock:
            self._coefficients[int(cs.version)] = cs

    def _on_ack(self, sample) -> None:
        reply = wire.decode_reply(sample.payload)
        if reply.applied and reply.version >= 0:
            with self._lock:
                self._applied_versions.append(int(reply.version))

    def _on_record(self, query) -> bytes:
        try:
            req = decode_record_request(query.payload)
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
        job = _Job(path, req.frames, list(req.streams or self.default_streams))
        self._jobs.put(job)
        return wire.encode_reply(
            wire.ControlReply(
                request="record", applied=True,
                reason=f"recording {req.frames} frames of {','.join(job.streams)} into {path}",
            )
        )

    # ---------------------------------------------------------------- status
    def status(self) -> dict:
        s = super().status()
        job = self._job
        s.update(
            {
                "streams": {
                    k: {"received": v.received, "dropped": v.dropped, "last_frame": v.last_frame}
                    for k, v in self._stats.items()
                },
                "recording": job.summary() if job is not None else {},
                "last_recording": dict(self._last_job),
                "recordings_completed": self._completed,
            }
        )
        return s

    # ---------------------------------------------------------------- main loop
    def run(self) -> None:
        idle_s = 0.002  # sleeping between drains keeps the recorder off the fast loop's CPU
        while not self.stop.is_set():
            self._maybe_start_job()
            n = 0
            while n < 4096:
                sample = self._ring.try_recv()
                if sample is None:
                    break
                n += 1
                self._handle(sample)
            self._maybe_finish_job()
            if n == 0:
                self.stop.wait(idle_s)
        if self._job is not None:
            self._finish_job("done" if self._job.frames is None else "failed",
                             "" if self._job.frames is None else "stopped before the last frame")

    def _stream_step(self, stream: str) -> int:
        t = self.cfg.telemetry
        if stream not in wire.TELEMETRY_STREAMS:
            return 0  # not a per-frame stream of the fast loop
        return t.pol_decimation if stream == "pol" else t.decimation

    def _handle(self, sample) -> None:
        try:
            # blocks (the fast loop's POL) are recorded frame by frame like any stream
            msgs = wire.split_telemetry_block(wire.decode_telemetry(sample.payload))
        except wire.WireError as exc:
            self.reject("telemetry", exc)
            return
        for msg in msgs:
            self._handle_one(msg)

    def _handle_one(self, msg: wire.TelemetryMsg) -> None:
        st = self._stats.get(msg.stream)
        if st is None:
            st = self._stats[msg.stream] = _StreamStats(self._stream_step(msg.stream))
        missing = st.see(msg.frame)
        self.log.frame = max(self.log.frame, msg.frame)
        self._specs[msg.stream] = _layout(msg)
        job = self._job
        if job is None or job.state not in ("waiting", "recording") or msg.stream not in job.streams:
            return
        if job.state == "recording" and msg.frame >= job.start_frame:
            if missing and msg.stream in job.dropped:
                job.dropped[msg.stream] += missing
            self._write(job, msg)
        elif job.state == "waiting":
            job.pending.append(msg)
            if len(job.pending) > 4 * len(job.streams) + RING_CAPACITY // 4:
                job.pending.pop(0)

    # ---------------------------------------------------------------- jobs
    def _maybe_start_job(self) -> None:
        job = self._job
        if job is None or job.state in ("done", "failed"):
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                return
            self._job = job
        if job.state != "waiting":
            return
        have = [s for s in job.streams if s in self._specs or any(m.stream == s for m in job.pending)]
        now = time.time()
        waited = now - job.requested_unix
        if not have:
            if waited >= STREAM_WAIT_S * 5:
                self._finish_job("failed", f"no telemetry on {job.streams} within {waited:.1f} s")
            return
        if job.first_seen_unix is None:
            job.first_seen_unix = now
        # The other streams get STREAM_WAIT_S from the first one's arrival, not from the
        # request: a system still starting up (or a recorder behind on its ring) must not
        # make a recording without streams that were merely a little later.
        if len(have) < len(job.streams) and now - job.first_seen_unix < STREAM_WAIT_S:
            return
        self._open_writer(job, have)

    def _open_writer(self, job: _Job, streams: list[str]) -> None:
        from services.recording import RecordingWriter

        for m in job.pending:
            self._specs[m.stream] = _layout(m)
        decl: dict[str, tuple] = {}
        for s in streams:
            job.layout[s] = self._specs[s]
            for rname, spec in job.layout[s].items():
                decl[rname] = spec
        decl["coefficient_version"] = ((), np.dtype(np.int32), {"layout": "coefficient version in force"})
        job.lead = streams[0]
        try:
            job.writer = RecordingWriter(
                job.path, self.config_text, _software_version(), decl,
                chunk_frames=self.cfg.recorder.chunk_frames,
                metadata={"service": SERVICE, "requested_streams": job.streams,
                          "missing_streams": [s for s in job.streams if s not in streams]},
            )
        except Exception as exc:  # noqa: BLE001 - an unwritable file fails the job, not the service
            self._finish_job("failed", f"cannot create {job.path}: {type(exc).__name__}: {exc}")
            return
        job.streams = streams
        job.rows = {r: 0 for r in decl}
        job.dropped = {s: 0 for s in streams}
        # Start at the newest frame every stream can still provide, so all
        # streams begin on the same bench frame.
        pend = [m for m in job.pending if m.stream in streams]
        job.start_frame = (pend[-1].frame if pend else max(self._stats[s].last_frame for s in streams) + 1)
        job.state = "recording"
        self.log.info("recording %s frames into %s from frame %d",
                      "all" if job.frames is None else job.frames, job.path, job.start_frame)
        pending, job.pending = job.pending, []
        for m in pending:
            if m.stream in streams and m.frame >= job.start_frame:
                self._write(job, m)

    def _write(self, job: _Job, msg: wire.TelemetryMsg) -> None:
        end = job.end_frame
        if end is not None and msg.frame > end:
            return
        layout = job.layout[msg.stream]
        try:
            for rname, row in _rows(msg, layout).items():
                if msg.frame <= job.last_written.get(rname, -1):
                    continue  # a late duplicate (ring replay) must not break frame order
                job.writer.append(rname, msg.frame, row)
                job.rows[rname] += 1
                job.last_written[rname] = msg.frame
            if msg.stream == job.lead and msg.frame > job.last_written.get("coefficient_version", -1):
                job.last_written["coefficient_version"] = msg.frame
                job.writer.append("coefficient_version", msg.frame, np.int32(msg.version))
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
                for v in list(job.missing_versions):
                    self._add_version(job, v)
                job.writer.update_metadata(
                    start_frame=job.start_frame, end_frame=job.last_frame, frames_requested=job.frames,
                    rows=job.rows, dropped=job.dropped, controllers=job.controllers,
                    coefficient_versions=sorted(job.versions),
                    missing_coefficient_versions=sorted(job.missing_versions),
                    applied_versions=list(self._applied_versions), state=state, error=error,
                )
                job.writer.close()
            except Exception as exc:  # noqa: BLE001
                job.state, job.error = "failed", f"close error: {type(exc).__name__}: {exc}"
            job.writer = None
        self._last_job = job.summary()
        self._completed += 1
        log = self.log.info if job.state == "done" else self.log.error
        log("recording %s %s: %s", job.path, job.state, job.error or f"rows {job.rows}")
        self._job = None


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return version("pfc-rtc")
    except Exception:  # noqa: BLE001
        return "unknown"


# --------------------------------------------------------------------------- process entry points
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``pfc serve recorder`` (besides ``--config``)."""
    p.add_argument("--output", metavar="FILE", default=None, help="start recording into FILE at once")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="frames to record with --output (default: until stopped)")
    p.add_argument("--streams", nargs="+", default=None, metavar="STREAM", help="telemetry streams (default: config's recorder.streams)")


def serve(cfg: PfcConfig, args: argparse.Namespace) -> int:
    """`pfc serve recorder` entry point (services/cli_serve.py table)."""
    transport.lower_priority()
    path = getattr(args, "config", None)
    text = Path(path).read_text() if path else ""
    svc = RecorderService(
        cfg, text, output=getattr(args, "output", None), frames=getattr(args, "frames", None),
        streams=getattr(args, "streams", None),
    )
    return svc.main()


def main(args: argparse.Namespace) -> int:
    """Run the recorder service (``args.config``, ``args.output``, ``args.frames``, ``args.streams``)."""
    path = getattr(args, "config", None)
    cfg = load_config(path)
    text = Path(path).read_text() if path else ""
    svc = RecorderService(
        cfg, text, output=getattr(args, "output", None), frames=getattr(args, "frames", None),
        streams=getattr(args, "streams", None),
    )
    return svc.main()


def request_recording(
    *, config_path: str | None, path: str, frames: int, streams: list[str] | None = None,
    timeout_s: float = 120.0, out=None,
) -> int:
    """`pfc record`: ask the running recorder for a recording and wait until the file is closed.

    Returns 0 when the recording completed, 1 when it was refused or failed,
    3 when no recorder answered.
    """
    out = sys.stdout if out is None else out
    cfg = load_config(config_path)
    keys = wire.Keys(cfg.zenoh.loop)
    req = RecordRequest(path=str(path), frames=int(frames), streams=streams)
    target = str(Path(path).expanduser().resolve()) if not os.path.isabs(path) else path
    with transport.open_session(cfg.zenoh, "record", hub=False) as session:
        replies = []
        deadline = time.monotonic() + min(timeout_s, 10.0)
        while not replies and time.monotonic() < deadline:
            replies = transport.query(session, keys.control("record"), encode_record_request(req), timeout_s=2.0)
        if not replies:
            print(f"pfc record: no recorder answered on {keys.control('record')}", file=sys.stderr)
            return 3
        _, payload, ok = replies[0]
        reply = wire.decode_reply(payload) if ok else None
        if reply is None or not reply.applied:
            why = reply.reason if reply is not None else payload.decode(errors="replace")
            print(f"pfc record: refused: {why}", file=sys.stderr)
            return 1
        print(reply.reason, file=out, flush=True)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = transport.get_status(session, keys, SERVICE, timeout_s=2.0).get(SERVICE, {})
            cur, last = st.get("recording") or {}, st.get("last_recording") or {}
            if cur and cur.get("path") == target:
                print(f"\r  frame {cur.get('last_frame')} rows {cur.get('rows', {}).get(cur['streams'][0], 0) if cur.get('streams') else 0}"
                      f"/{frames}", end="", file=out, flush=True)
            elif last and last.get("path") == target:
                print("", file=out)
                if last.get("state") != "done":
                    print(f"pfc record: recording failed: {last.get('error')}", file=sys.stderr)
                    return 1
                print(
                    f"recorded frames {last['start_frame']}..{last['end_frame']} into {last['path']}: "
                    f"rows {last['rows']}, dropped {last['dropped']}, "
                    f"coefficient sets {last['coefficient_versions']}",
                    file=out,
                )
                return 0
            time.sleep(0.2)
    print(f"\npfc record: timed out after {timeout_s} s", file=sys.stderr)
    return 1


if __name__ == "__main__":  # `python -m services.recorder_service --config FILE` (same as `pfc serve recorder`)
    _p = argparse.ArgumentParser(prog="python -m services.recorder_service")
    _p.add_argument("--config", default=None)
    add_arguments(_p)
    sys.exit(main(_p.parse_args()))
