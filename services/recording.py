"""The recording format: one HDF5 file per run, written and read only here.

The offline runner, the recorder service and ``pfc windid`` all go through
this module, so a recording made by any of them can be analysed by the others.

Layout (format ``pfc-recording``, version 1)
--------------------------------------------
``/`` attributes
    ``format`` = ``"pfc-recording"``, ``format_version`` = 1,
    ``software_version``, ``created_unix`` (s), ``metadata_json`` (free JSON
    object: scenario name, controller, summary, ...).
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
``coefficient_version`` (int32, ``(T,)``), ``timing`` (float64, ``(T, k)`` s).
"""

from __future__ import annotations

import json
import time
from functools import lru_cache
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "RecordingError",
    "RecordingWriter",
    "Recording",
    "open_recording",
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
class _StreamBuffer:
    """Frames of one stream held in memory until a chunk is full (h5py resizes are costly)."""

    def __init__(self, dataset, frames_ds, shape: tuple[int, ...], dtype: np.dtype, chunk: int):
        self.dataset = dataset
        self.frames_ds = frames_ds
        self.shape = shape
        self.dtype = dtype
        self.buf = np.empty((chunk, *shape), dtype=dtype)
        self.fbuf = np.empty(chunk, dtype=np.int64)
        self.used = 0
        self.last_frame: int | None = None

    def flush(self) -> None:
        if not self.used:
            return
        n0 = self.dataset.shape[0]
        n1 = n0 + self.used
        self.dataset.resize(n1, axis=0)
        self.frames_ds.resize(n1, axis=0)
        self.dataset[n0:n1] = self.buf[: self.used]
        self.frames_ds[n0:n1] = self.fbuf[: self.used]
        self.used = 0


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
    ) -> None:
        import h5py

        if int(chunk_frames) < 1:
            raise RecordingError(f"chunk_frames must be >= 1, got {chunk_frames}")
        if not streams:
            raise RecordingError("a recording needs at least one stream")
        self.path = Path(path)
        self._chunk = int(chunk_frames)
        self._metadata: dict[str, Any] = dict(metadata or {})
        self._file = h5py.File(self.path, "w")
        f = self._file
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["software_version"] = str(software_version)
        f.attrs["created_unix"] = time.time()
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
                "data", shape=(0, *shape), maxshape=(None, *shape), dtype=dtype, chunks=(self._chunk, *shape)
            )
            frames = g.create_dataset("frame", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(self._chunk,))
            self._streams[name] = _StreamBuffer(data, frames, shape, dtype, self._chunk)
        self._versions: set[int] = set()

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
            s.flush()

    def append_block(self, stream: str, frames: Iterable[int], arrays) -> None:
        """Append many frames at once (``arrays`` of shape ``(T, *shape)``)."""
        frames = np.asarray(list(frames) if not isinstance(frames, np.ndarray) else frames, dtype=np.int64)
        arrays = np.asarray(arrays)
        if arrays.shape[:1] != frames.shape:
            raise RecordingError(f"stream {stream!r}: {frames.size} frame numbers for {arrays.shape[0]} frames")
        for fr, a in zip(frames, arrays):
            self.append(stream, int(fr), a)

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
        arrays: dict[str, np.ndarray] = {}
        fields = _split_arrays(d, arrays, "")
        g = self._file["coefficients"].create_group(str(version))
        for name, a in arrays.items():
            g.create_dataset(name, data=a)
        g.attrs["fields_json"] = json.dumps(fields)
        self._versions.add(version)
        return version

    def update_metadata(self, **values: Any) -> None:
        """Merge JSON-able values into the root ``metadata_json`` (written at close)."""
        self._metadata.update(values)

    def close(self) -> None:
        """Flush buffered frames and close the file (idempotent)."""
        if self._file is None:
            return
        try:
            for s in self._streams.values():
                s.flush()
            self._file.attrs["metadata_json"] = json.dumps(self._metadata, default=_json_default)
        finally:
            self._file.close()
            self._file = None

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


def open_recording(path: str | Path, streams: Iterable[str] | None = None) -> Recording:
    """Read a recording written by :class:`RecordingWriter`.

    Parameters
    ----------
    path : str or Path
    streams : iterable of str, optional
        Load only these streams (default: all).

    Raises
    ------
    RecordingError
        If the file is not a pfc recording, has a newer format, or lacks a
        requested stream.
    """
    import h5py

    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording not found: {p}")
    with h5py.File(p, "r") as f:
        if f.attrs.get("format") != FORMAT_NAME:
            raise RecordingError(f"{p} is not a {FORMAT_NAME} file (format={f.attrs.get('format')!r})")
        version = int(f.attrs.get("format_version", 0))
        if version > FORMAT_VERSION:
            raise RecordingError(f"{p} has format version {version}; this software reads up to {FORMAT_VERSION}")
        cfg = f["config"][()]
        rec = Recording(
            path=p,
            config_toml=cfg.decode("utf-8") if isinstance(cfg, bytes) else str(cfg),
            software_version=str(f.attrs.get("software_version", "")),
            created_unix=float(f.attrs.get("created_unix", 0.0)),
            metadata=json.loads(f.attrs.get("metadata_json", "{}")),
        )
        tele = f["telemetry"]
        wanted = list(tele) if streams is None else list(streams)
        for name in wanted:
            if name not in tele:
                raise RecordingError(f"{p}: no stream {name!r}; present: {sorted(tele)}")
            g = tele[name]
            rec.data[name] = g["data"][()]
            rec.frames[name] = g["frame"][()]
            rec.stream_attrs[name] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
        for vname, g in f["coefficients"].items():
            d = _join_arrays(json.loads(g.attrs["fields_json"]), g)
            rec.coefficients[int(vname)] = _coefficient_set(d)
    return rec


def _coefficient_set(d: dict):
    try:
        from pfc_core.coefficients import CoefficientSet
    except ImportError:
        return d
    return CoefficientSet.from_dict(d)
