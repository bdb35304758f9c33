"""The recording format: one HDF5 file per run, written and read only here.

The offline runner, the recorder service and ``pfc windid`` all go through
this module, so a recording made by any of them can be analysed by the others.

Layout (format ``pfc-recording``, version 1)
--------------------------------------------
``/`` attributes
    ``format`` = ``"pfc-recording"``, ``format_version`` = 1,
    ``software_version``, ``created_unix`` (s), ``compression``,
    ``writer_state`` (``"writing"`` until :meth:`RecordingWriter.close`, then
    ``"closed"``: a killed writer's file says so), ``metadata_json`` (free JSON
    object: scenario name, controller, summary, ...).

Written in HDF5 SWMR mode on request (the recorder does), a file is readable
up to its last flush even if the writer is killed; see docs/RECORDING.md.
``/config``
    Scalar UTF-8 string dataset: the full TOML text of the configuration in
    force (so a recording can be re-run and re-analysed without its source file).
``/telemetry/<stream>/data``
    Chunked, resizable dataset ``(T, *shape)`` of the stream's dtype; chunks
    hold ``chunk_frames`` frames.
``/telemetry/<stream>/frame``
    ``(T,)`` int64 bench frame numbers, strictly increasing, aligned row by row
    with ``data``. Streams may be decimated differently; align them by frame
    number, never by row.
``/telemetry/<stream>/gaps``
    ``(K, 2)`` int64 ``(first_missing_frame, n_missing)``: frames the writer
    was told never arrived (:meth:`RecordingWriter.add_gap`).
``/telemetry/<stream>`` attributes
    ``units`` and ``layout`` (free text) when the writer gave them.
``/coefficients/<version>``
    Every coefficient set in force during the run, from
    ``CoefficientSet.to_dict()``: arrays as datasets, everything else in the
    group attribute ``fields_json`` with ``{"__array__": name}`` placeholders.

Stream conventions
------------------
``residual`` and ``pol`` are stored as Fourier modes on the half plane of the
grid (``pfc_core.fourier``: unnormalised ``rfft2``, layout ``[l, k]``), complex64,
shape ``(T, N, N//2+1)``, in nm (times the unnormalised-FFT factor). Use
:func:`pfc_core.fourier.from_modes` to get phase maps back. Other streams the
project writes: ``slopes`` (float32, ``(T, 2, N, N)`` nm/subap), ``woofer``
(``(T, n_act)`` nm), ``tweeter`` (``(T, N, N)`` nm), ``rms`` (float32, ``(T, k)``
per-frame RMS values in nm, columns named in the ``layout`` attribute),
``coefficient_version`` (int32 or int64, ``(T,)``), ``timing`` (float64, ``(T, k)`` s),
``wfs_slopes`` (``(T, 2, N, N)``) and ``dm_commands.<woofer|tweeter|tip_tilt>``
(the recorder's raw frame streams).
"""

from __future__ import annotations

import json
import time
import zlib
from functools import lru_cache
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "RecordingError",
    "RecordingWriter",
    "Recording",
    "open_recording",
    "iter_stream",
    "stream_info",
    "StreamInfo",
    "RecordingCompleteness",
    "recording_completeness",
    "write_failed_recording",
    "single_precision",
    "COMPRESSIONS",
    "software_version",
]

FORMAT_NAME = "pfc-recording"
FORMAT_VERSION = 1


@lru_cache(maxsize=1)
def software_version() -> str:
    """``pfc-rtc <version>`` plus the git commit (``+dirty``) when run from a checkout.

    Every output of the project records it, so a result can be traced to code.
    """
    import subprocess
    from importlib import metadata

    try:
        version = metadata.version("pfc-rtc")
    except metadata.PackageNotFoundError:
        version = "unknown"
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        return f"pfc-rtc {version} (git {rev}{'+dirty' if dirty else ''})"
    except (OSError, subprocess.SubprocessError):
        return f"pfc-rtc {version}"


class RecordingError(ValueError):
    """A recording that cannot be written or read as asked; the message says why."""


# --------------------------------------------------------------------------- coefficient dicts
def _split_arrays(value: Any, arrays: dict[str, np.ndarray], prefix: str) -> Any:
    """JSON-able copy of ``value`` with arrays moved into ``arrays`` (by generated name)."""
    if isinstance(value, np.ndarray):
        name = prefix or "array"
        arrays[name] = value
        return {"__array__": name}
    if isinstance(value, Mapping):
        return {str(k): _split_arrays(v, arrays, f"{prefix}.{k}" if prefix else str(k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_split_arrays(v, arrays, f"{prefix}.{i}") for i, v in enumerate(value)]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, complex):
        return {"__complex__": [value.real, value.imag]}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise RecordingError(f"cannot record coefficient field {prefix!r} of type {type(value).__name__}")


def _join_arrays(value: Any, group) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__array__"}:
            return np.asarray(group[value["__array__"]][()])
        if set(value) == {"__complex__"}:
            re, im = value["__complex__"]
            return complex(re, im)
        return {k: _join_arrays(v, group) for k, v in value.items()}
    if isinstance(value, list):
        return [_join_arrays(v, group) for v in value]
    return value


# --------------------------------------------------------------------------- writer
#: ``compression`` values of :class:`RecordingWriter` (HDF5 filters shipped with h5py)
COMPRESSIONS = ("none", "lzf", "gzip")


def single_precision(dtype) -> np.dtype:
    """The 32-bit counterpart of a float/complex dtype (other dtypes unchanged)."""
    dt = np.dtype(dtype)
    if dt.kind == "c":
        return np.dtype(np.complex64)
    if dt.kind == "f":
        return np.dtype(np.float32)
    return dt


class _StreamBuffer:
    """Frames of one stream held in memory until a chunk is full (h5py calls are per chunk, never per frame).

    Row ``i`` of ``buf`` goes to row ``base + i`` of the file. With ``direct``
    chunk writes, ``base`` stays on a chunk boundary: a partial flush writes
    the chunk so far and keeps it, and the full chunk later replaces it whole.
    """

    def __init__(self, name: str, dataset, frames_ds, gaps_ds, shape: tuple[int, ...], dtype: np.dtype, chunk: int,
                 direct: str | None = None, compression_level: int = 1):
        self.name = name
        self.dataset = dataset
        self.frames_ds = frames_ds
        self.gaps_ds = gaps_ds
        self.shape = shape
        self.dtype = dtype
        self.chunk = chunk
        self.direct = direct  # None (h5py's write path), "none" or "gzip": how whole chunks are written
        self.compression_level = int(compression_level)
        self.buf = np.empty((chunk, *shape), dtype=dtype)
        self.fbuf = np.empty(chunk, dtype=np.int64)
        self.used = 0
        self.submitted = 0  # rows of buf already handed to the file
        self.last_frame: int | None = None
        self.base = 0

    @property
    def rows(self) -> int:
        """Rows handed to the file or buffered."""
        return self.base + self.used

    def take(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(first file row, rows, frame numbers) not yet handed to the file (copies), or None.

        With direct chunk writes the rows returned start at the chunk's first
        row: a chunk is always written whole.
        """
        if self.used == self.submitted:
            return None
        start = self.base if self.direct is not None else self.base + self.submitted
        first = 0 if self.direct is not None else self.submitted
        out = start, self.buf[first: self.used].copy(), self.fbuf[first: self.used].copy()
        if self.used == self.chunk or self.direct is None:
            self.base += self.used
            self.used = self.submitted = 0
        else:
            self.submitted = self.used
        return out

    def chunk_bytes(self, rows: np.ndarray, fill) -> bytes:
        """One whole chunk from its first ``len(rows)`` rows (the rest ``fill``), filtered like the dataset."""
        if rows.shape[0] < self.chunk:
            image = np.full((self.chunk, *rows.shape[1:]), fill, dtype=rows.dtype)
            image[: rows.shape[0]] = rows
            rows = image
        raw = np.ascontiguousarray(rows).tobytes()
        return zlib.compress(raw, self.compression_level) if self.direct == "gzip" else raw


def _write_rows(s: _StreamBuffer, start: int, data: np.ndarray, frames: np.ndarray) -> None:
    # frames after data: a reader of a killed file trusts a row only once its frame number is there
    n1 = start + data.shape[0]
    for ds, rows, fill in ((s.dataset, data, 0), (s.frames_ds, frames, -1)):
        if ds.shape[0] < n1:
            ds.resize(n1, axis=0)
        if s.direct is None:
            ds[start:n1] = rows
        else:
            # h5py's general write path leaks a few kB of native memory per call (HDF5 2.0, h5py 3.16:
            # ~10 MB per 100 000 frames of a recording); writing whole chunks as bytes does not
            ds.id.write_direct_chunk((start,) + (0,) * (rows.ndim - 1), s.chunk_bytes(rows, fill))


class RecordingWriter:
    """Write one run's telemetry, configuration and coefficient sets to HDF5.

    Parameters
    ----------
    path : str or Path
        Output file (overwritten).
    config_toml : str
        Full TOML text of the configuration in force.
    software_version : str
        Version string of the software that produced the data.
    streams : dict
        ``name -> (shape, dtype)`` of one frame of each stream, e.g.
        ``{"residual": ((36, 19), np.complex64)}``; a third tuple element, if
        given, is a dict of attributes (``units``, ``layout``).
    chunk_frames : int
        Frames per HDF5 chunk (and per in-memory buffer flush).
    metadata : dict, optional
        JSON-able values stored in the root attribute ``metadata_json``.
    compression : {"none", "lzf", "gzip"}
        HDF5 filter of every telemetry dataset.
    compression_level : int
        gzip level 1..9.
    swmr : bool
        Write in HDF5 single-writer/multiple-reader mode: the file on disk is
        consistent after every :meth:`flush`, so a writer killed at any moment
        leaves a file readable up to its last flush (see docs/RECORDING.md).
        Coefficient sets and the final metadata are then written at
        :meth:`close` (SWMR forbids new objects while writing).
    threaded : bool
        Do all HDF5 calls in a writer thread (full chunks are queued to it), so
        the caller never waits on the disk or the compressor.
    flush_interval_s : float
        With ``swmr`` or ``threaded``, partial chunks are also written and
        flushed at least this often.

    Notes
    -----
    Frames are buffered and written a chunk at a time; call :meth:`close` (or
    use the writer as a context manager) so the last partial chunk is written.
    """

    def __init__(
        self,
        path: str | Path,
        config_toml: str,
        software_version: str,
        streams: Mapping[str, tuple],
        chunk_frames: int = 256,
        metadata: Mapping[str, Any] | None = None,
        *,
        compression: str = "none",
        compression_level: int = 1,
        swmr: bool = False,
        threaded: bool = False,
        flush_interval_s: float = 1.0,
    ) -> None:
        import h5py

        if int(chunk_frames) < 1:
            raise RecordingError(f"chunk_frames must be >= 1, got {chunk_frames}")
        if not streams:
            raise RecordingError("a recording needs at least one stream")
        if compression not in COMPRESSIONS:
            raise RecordingError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        self.path = Path(path)
        self._chunk = int(chunk_frames)
        self._metadata: dict[str, Any] = dict(metadata or {})
        self._swmr = bool(swmr)
        self._flush_interval_s = float(flush_interval_s)
        self._last_flush = time.monotonic()
        filt: dict[str, Any] = {}
        if compression == "gzip":
            filt = {"compression": "gzip", "compression_opts": int(compression_level)}
        elif compression == "lzf":
            filt = {"compression": "lzf"}
        self._file = h5py.File(self.path, "w", libver="latest") if self._swmr else h5py.File(self.path, "w")
        f = self._file
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["software_version"] = str(software_version)
        f.attrs["created_unix"] = time.time()
        f.attrs["compression"] = compression
        # a file whose writer never reached close() keeps this state: readers report it as interrupted
        f.attrs["writer_state"] = "writing"
        f.attrs["metadata_json"] = json.dumps(self._metadata, default=_json_default)
        f.create_dataset("config", data=str(config_toml), dtype=h5py.string_dtype("utf-8"))
        tele = f.create_group("telemetry")
        f.create_group("coefficients")
        self._streams: dict[str, _StreamBuffer] = {}
        for name, spec in streams.items():
            if "/" in name or not name:
                raise RecordingError(f"invalid stream name {name!r}")
            if len(spec) not in (2, 3):
                raise RecordingError(f"stream {name!r}: expected (shape, dtype[, attrs]), got {spec!r}")
            shape = tuple(int(s) for s in spec[0])
            dtype = np.dtype(spec[1])
            g = tele.create_group(name)
            if len(spec) == 3:
                for k, v in dict(spec[2]).items():
                    g.attrs[k] = v
            data = g.create_dataset(
                "data", shape=(0, *shape), maxshape=(None, *shape), dtype=dtype, chunks=(self._chunk, *shape), **filt
            )
            frames = g.create_dataset("frame", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(self._chunk,),
                                      fillvalue=-1, **filt)
            gaps = g.create_dataset("gaps", shape=(0, 2), maxshape=(None, 2), dtype=np.int64, chunks=(64, 2))
            gaps.attrs["layout"] = "first_missing_frame,n_missing"
            self._streams[name] = _StreamBuffer(name, data, frames, gaps, shape, dtype, self._chunk,
                                                direct=compression if compression in ("none", "gzip") else None,
                                                compression_level=compression_level)
        self._versions: set[int] = set()
        self._pending_coefficients: list[dict] = []
        #: rows per stream on disk as of the last completed flush
        self.rows_on_disk: dict[str, int] = {k: 0 for k in self._streams}
        if self._swmr:
            f.swmr_mode = True
        self._error: BaseException | None = None
        self._queue = None
        self._thread = None
        if threaded:
            import queue
            import threading

            # bounded: a disk slower than the telemetry blocks the caller (counted upstream), never grows memory
            self._queue = queue.Queue(maxsize=64)
            self._thread = threading.Thread(target=self._writer_loop, name="recording-writer", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ file operations (writer thread or inline)
    def _submit(self, op: str, *args) -> None:
        if self._error is not None:
            raise RecordingError(f"recording {self.path}: writer failed: {self._error}") from self._error
        if self._queue is None:
            self._do(op, *args)
        else:
            self._queue.put((op, args))

    def _do(self, op: str, *args) -> None:
        if op == "rows":
            _write_rows(*args)
        elif op == "gap":
            s, first, count = args
            n0 = s.gaps_ds.shape[0]
            s.gaps_ds.resize(n0 + 1, axis=0)
            s.gaps_ds[n0] = (first, count)
        elif op == "flush":
            self._file.flush()
            # rows a reader of the file is now guaranteed to see, even if this process dies
            self.rows_on_disk = {k: int(s.frames_ds.shape[0]) for k, s in self._streams.items()}
        elif op == "coefficients":
            self._write_coefficients(*args)

    def _writer_loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is not None:
                continue  # drain after a failure so producers never block on a dead writer
            try:
                self._do(item[0], *item[1])
            except BaseException as exc:  # noqa: BLE001 - reported to the producer on its next call
                self._error = exc

    # ------------------------------------------------------------------ writing
    def append(self, stream: str, frame: int, array) -> None:
        """Append one frame of ``stream`` (copied); frame numbers must increase."""
        s = self._get(stream)
        frame = int(frame)
        if s.last_frame is not None and frame <= s.last_frame:
            raise RecordingError(f"stream {stream!r}: frame {frame} is not after frame {s.last_frame}")
        a = np.asarray(array)
        if a.shape != s.shape:
            raise RecordingError(f"stream {stream!r}: frame shape {a.shape} != declared {s.shape}")
        s.buf[s.used] = a
        s.fbuf[s.used] = frame
        s.used += 1
        s.last_frame = frame
        if s.used == self._chunk:
            self._submit("rows", s, *s.take())
            self._maybe_flush()

    def append_block(self, stream: str, frames: Iterable[int], arrays) -> None:
        """Append many frames at once (``arrays`` of shape ``(T, *shape)``)."""
        frames = np.asarray(list(frames) if not isinstance(frames, np.ndarray) else frames, dtype=np.int64)
        arrays = np.asarray(arrays)
        if arrays.shape[:1] != frames.shape:
            raise RecordingError(f"stream {stream!r}: {frames.size} frame numbers for {arrays.shape[0]} frames")
        s = self._get(stream)
        if arrays.shape[1:] != s.shape:
            raise RecordingError(f"stream {stream!r}: frame shape {arrays.shape[1:]} != declared {s.shape}")
        if frames.size and ((s.last_frame is not None and frames[0] <= s.last_frame)
                            or (frames.size > 1 and np.any(np.diff(frames) <= 0))):
            raise RecordingError(f"stream {stream!r}: frame numbers must increase after {s.last_frame}")
        i = 0
        while i < frames.size:
            # slices of the block up to each chunk's end: one copy per chunk, not per frame
            take = min(frames.size - i, self._chunk - s.used)
            s.buf[s.used: s.used + take] = arrays[i: i + take]
            s.fbuf[s.used: s.used + take] = frames[i: i + take]
            s.used += take
            i += take
            s.last_frame = int(frames[i - 1])
            if s.used == self._chunk:
                self._submit("rows", s, *s.take())
                self._maybe_flush()

    def add_gap(self, stream: str, first_missing_frame: int, n_missing: int) -> None:
        """Record that ``n_missing`` frames of ``stream`` from ``first_missing_frame`` on never arrived."""
        s = self._get(stream)
        self._submit("gap", s, int(first_missing_frame), int(n_missing))

    def flush(self) -> None:
        """Write every buffered row and make the file on disk consistent up to here."""
        for s in self._streams.values():
            rows = s.take()
            if rows is not None:
                self._submit("rows", s, *rows)
        self._submit("flush")
        self._last_flush = time.monotonic()

    def _maybe_flush(self) -> None:
        if (self._swmr or self._queue is not None) and time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def tick(self) -> None:
        """Call now and then while idle: flushes partial chunks every ``flush_interval_s``."""
        if self._file is not None:
            self._maybe_flush()

    def add_coefficients(self, cs) -> int:
        """Store a coefficient set (a ``CoefficientSet`` or its ``to_dict()``) under its version.

        Returns the version. Adding the same version twice keeps the first.
        """
        d = cs.to_dict() if hasattr(cs, "to_dict") else dict(cs)
        if "version" not in d:
            raise RecordingError("coefficient set has no 'version' field")
        version = int(d["version"])
        if version in self._versions:
            return version
        self._versions.add(version)
        if self._swmr:
            self._pending_coefficients.append(d)
        else:
            self._submit("coefficients", d)
        return version

    def _write_coefficients(self, d: dict) -> None:
        arrays: dict[str, np.ndarray] = {}
        fields = _split_arrays(d, arrays, "")
        g = self._file["coefficients"].create_group(str(int(d["version"])))
        for name, a in arrays.items():
            g.create_dataset(name, data=a)
        g.attrs["fields_json"] = json.dumps(fields)

    def update_metadata(self, **values: Any) -> None:
        """Merge JSON-able values into the root ``metadata_json`` (written at close)."""
        self._metadata.update(values)

    @property
    def rows(self) -> dict[str, int]:
        """Rows per stream handed to the file so far (buffered ones included)."""
        return {k: s.rows for k, s in self._streams.items()}

    def close(self) -> None:
        """Flush buffered frames, write coefficient sets and metadata, close the file (idempotent)."""
        import h5py

        if self._file is None:
            return
        err: BaseException | None = None
        try:
            self.flush()
        except RecordingError as exc:
            err = exc
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        err = err or self._error
        try:
            if self._swmr:
                # SWMR forbids new objects: close, then reopen plainly to add the sets and the metadata
                self._file.close()
                self._file = h5py.File(self.path, "a")
                for d in self._pending_coefficients:
                    self._write_coefficients(d)
                self._pending_coefficients = []
            self._file.attrs["metadata_json"] = json.dumps(self._metadata, default=_json_default)
            self._file.attrs["writer_state"] = "closed"
        finally:
            self._file.close()
            self._file = None
        if err is not None:
            raise RecordingError(f"recording {self.path}: write failed: {err}") from err

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _get(self, stream: str) -> _StreamBuffer:
        if self._file is None:
            raise RecordingError(f"recording {self.path} is closed")
        try:
            return self._streams[stream]
        except KeyError:
            raise RecordingError(f"unknown stream {stream!r}; declared: {sorted(self._streams)}") from None


def write_failed_recording(path: str | Path, config_toml: str, software_version: str, error: str,
                           metadata: Mapping[str, Any] | None = None) -> Path:
    """A recording file with no telemetry that says why none was recorded (``state = "failed"``)."""
    import h5py

    p = Path(path)
    with h5py.File(p, "w") as f:
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["software_version"] = str(software_version)
        f.attrs["created_unix"] = time.time()
        f.attrs["writer_state"] = "closed"
        f.attrs["metadata_json"] = json.dumps(dict(metadata or {}, state="failed", error=str(error)),
                                              default=_json_default)
        f.create_dataset("config", data=str(config_toml), dtype=h5py.string_dtype("utf-8"))
        f.create_group("telemetry")
        f.create_group("coefficients")
    return p


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


# --------------------------------------------------------------------------- reader
@dataclass
class Recording:
    """A recording loaded in memory.

    Attributes
    ----------
    path : Path
    config_toml : str
        The configuration text in force during the run.
    software_version : str
    created_unix : float
    metadata : dict
    data : dict[str, np.ndarray]
        Stream name -> ``(T, *shape)`` array.
    frames : dict[str, np.ndarray]
        Stream name -> ``(T,)`` int64 bench frame numbers.
    stream_attrs : dict[str, dict]
    gaps : dict[str, np.ndarray]
        Stream name -> ``(K, 2)`` int64 ``(first_missing_frame, n_missing)``:
        frames the recorder never received.
    coefficients : dict[int, object]
        Version -> ``CoefficientSet`` (or the plain dict if ``pfc_core`` cannot
        rebuild it).
    """

    path: Path
    config_toml: str
    software_version: str
    created_unix: float
    metadata: dict = field(default_factory=dict)
    data: dict[str, np.ndarray] = field(default_factory=dict)
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    stream_attrs: dict[str, dict] = field(default_factory=dict)
    coefficients: dict[int, Any] = field(default_factory=dict)
    gaps: dict[str, np.ndarray] = field(default_factory=dict)

    #: False when the writer never closed the file (killed): the data end at its last flush
    closed: bool = True

    @property
    def streams(self) -> list[str]:
        return sorted(self.data)

    def stream(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(frames, data)`` of one stream."""
        if name not in self.data:
            raise RecordingError(f"{self.path}: no stream {name!r}; present: {self.streams}")
        return self.frames[name], self.data[name]

    def config(self):
        """The configuration as a validated ``PfcConfig``."""
        from services.config import load_config_text

        return load_config_text(self.config_toml, f"{self.path}:/config")


def _open_h5(p: Path):
    """Open for reading; a file left by a killed SWMR writer is opened in SWMR-read mode."""
    import h5py

    try:
        return h5py.File(p, "r")
    except OSError as exc:
        try:
            return h5py.File(p, "r", swmr=True)
        except OSError:
            raise RecordingError(f"{p}: not readable as HDF5: {exc}") from None


def _check_format(f, p: Path) -> None:
    if f.attrs.get("format") != FORMAT_NAME:
        raise RecordingError(f"{p} is not a {FORMAT_NAME} file (format={f.attrs.get('format')!r})")
    version = int(f.attrs.get("format_version", 0))
    if version > FORMAT_VERSION:
        raise RecordingError(f"{p} has format version {version}; this software reads up to {FORMAT_VERSION}")


def _valid_rows(g) -> int:
    """Rows of a stream that are completely on disk (a killed writer may leave a partly written tail)."""
    n = min(g["data"].shape[0], g["frame"].shape[0])
    if n == 0:
        return 0
    fr = g["frame"][max(0, n - 4 * g["frame"].chunks[0]) : n] if g["frame"].chunks else g["frame"][:n]
    bad = np.flatnonzero(fr < 0)
    return n if bad.size == 0 else n - fr.size + int(bad[0])


def _attrs(g) -> dict:
    return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}


def open_recording(path: str | Path, streams: Iterable[str] | None = None) -> Recording:
    """Read a recording written by :class:`RecordingWriter`.

    Parameters
    ----------
    path : str or Path
    streams : iterable of str, optional
        Load only these streams (default: all).

    Notes
    -----
    A file whose writer was killed is read up to its last flush; it then has
    ``closed = False`` and no coefficient sets or final metadata.

    Raises
    ------
    RecordingError
        If the file is not a pfc recording, has a newer format, or lacks a
        requested stream.
    """
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording not found: {p}")
    with _open_h5(p) as f:
        _check_format(f, p)
        cfg = f["config"][()]
        rec = Recording(
            path=p,
            config_toml=cfg.decode("utf-8") if isinstance(cfg, bytes) else str(cfg),
            software_version=str(f.attrs.get("software_version", "")),
            created_unix=float(f.attrs.get("created_unix", 0.0)),
            metadata=json.loads(f.attrs.get("metadata_json", "{}")),
            closed=f.attrs.get("writer_state", "closed") == "closed",
        )
        tele = f["telemetry"]
        wanted = list(tele) if streams is None else list(streams)
        for name in wanted:
            if name not in tele:
                raise RecordingError(f"{p}: no stream {name!r}; present: {sorted(tele)}")
            g = tele[name]
            n = _valid_rows(g)
            rec.data[name] = g["data"][:n]
            rec.frames[name] = g["frame"][:n]
            rec.stream_attrs[name] = _attrs(g)
            rec.gaps[name] = g["gaps"][()] if "gaps" in g else np.zeros((0, 2), dtype=np.int64)
        for vname, g in f["coefficients"].items():
            d = _join_arrays(json.loads(g.attrs["fields_json"]), g)
            rec.coefficients[int(vname)] = _coefficient_set(d)
    return rec


@dataclass(frozen=True)
class StreamInfo:
    """Shape, dtype and row count of one stream, read without loading its data."""

    name: str
    n_frames: int
    shape: tuple[int, ...]
    dtype: np.dtype
    attrs: dict


@dataclass(frozen=True)
class RecordingCompleteness:
    """What a recording holds and lacks, read from its metadata and gap tables (no data loaded).

    Attributes
    ----------
    path : Path
    state : str
        The recorder's final word (``"done"``, ``"failed"``), ``"unclosed"`` when the writer
        never closed the file (killed: the data end at its last flush), ``""`` if none was written.
    error : str
        Why it failed (``""`` otherwise).
    rows : dict[str, int]
        Complete rows per stream.
    frames_missing : dict[str, int]
        Frames of each stream the recorder never received (in the stream's own frame step).
    gaps : dict[str, int]
        How many runs of missing frames those are, per stream.
    """

    path: Path
    state: str
    error: str
    rows: dict[str, int]
    frames_missing: dict[str, int]
    gaps: dict[str, int]

    @property
    def complete(self) -> bool:
        """Closed as done, with no frame missing from any stream."""
        return self.state == "done" and not any(self.frames_missing.values())


def recording_completeness(path: str | Path) -> RecordingCompleteness:
    """:class:`RecordingCompleteness` of a recording (raises :class:`RecordingError` if unreadable)."""
    p = _existing(path)
    with _open_h5(p) as f:
        _check_format(f, p)
        meta = json.loads(f.attrs.get("metadata_json", "{}"))
        closed = f.attrs.get("writer_state", "closed") == "closed"
        rows, missing, runs = {}, {}, {}
        for name, g in f["telemetry"].items():
            rows[name] = _valid_rows(g)
            gaps = g["gaps"][()] if "gaps" in g else np.zeros((0, 2), np.int64)
            missing[name] = int(gaps[:, 1].sum()) if gaps.shape[0] else 0
            runs[name] = int(gaps.shape[0])
    state = str(meta.get("state", "")) if closed else "unclosed"
    return RecordingCompleteness(p, state, str(meta.get("error", "") or ""), rows, missing, runs)


def _existing(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording not found: {p}")
    return p


def _stream_group(f, p: Path, name: str):
    """The HDF5 group of stream ``name`` in an open recording (format checked)."""
    _check_format(f, p)
    tele = f["telemetry"]
    if name not in tele:
        raise RecordingError(f"{p}: no stream {name!r}; present: {sorted(tele)}")
    return tele[name]


def stream_info(path: str | Path, name: str) -> StreamInfo:
    """:class:`StreamInfo` of stream ``name`` of a recording."""
    p = _existing(path)
    with _open_h5(p) as f:
        g = _stream_group(f, p, name)
        return StreamInfo(name, _valid_rows(g), tuple(g["data"].shape[1:]), g["data"].dtype, _attrs(g))


def iter_stream(
    path: str | Path, name: str, *, block_frames: int = 4096, start: int = 0, stop: int | None = None, dtype=None,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield ``(frames, data)`` blocks of at most ``block_frames`` rows of one stream.

    Only one block is in memory at a time, so a recording of any length can be
    processed (e.g. ``pfc windid``); ``start``/``stop`` select rows like a
    slice, ``dtype`` converts each block on reading.
    """
    if int(block_frames) < 1:
        raise RecordingError(f"block_frames must be >= 1, got {block_frames}")
    p = _existing(path)
    with _open_h5(p) as f:
        g = _stream_group(f, p, name)
        n = _valid_rows(g)
        lo, hi, _ = slice(start, stop).indices(n)
        for i in range(lo, hi, int(block_frames)):
            j = min(hi, i + int(block_frames))
            block = g["data"][i:j]
            yield g["frame"][i:j], (block if dtype is None else block.astype(dtype, copy=False))


def _coefficient_set(d: dict):
    try:
        from pfc_core.coefficients import CoefficientSet
    except ImportError:
        return d
    return CoefficientSet.from_dict(d)
