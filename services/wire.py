"""The one wire format of the system: key expressions, messages, encode/decode.

Every message is a msgpack map with two fixed fields, ``schema`` (the integer
:data:`SCHEMA_VERSION`) and ``type`` (what the map is). Arrays travel as a
nested map ``{"dtype": "<f8", "shape": [36, 36], "data": <bin>}`` whose
``data`` is the C-order, little-endian raw buffer (numpy dtype strings, so
any language can rebuild it). ``docs/PROTOCOL.md`` is the reference for
clients; this module is the implementation and the two must agree.

Two paths:

* **Frame messages** (slopes, DM commands) run every frame, so they are
  built and checked without pydantic: a plain dict for msgpack and a fixed
  list of checks (type, schema, frame, dtype, shape, finite values).
  Encoding and decoding a 36x36 frame costs a few microseconds.
* **Control messages** (requests, replies, coefficient sets, status) are rare
  and have pydantic headers.

Every decoder raises :class:`WireError` (a ``ValueError``) with a short
machine-readable ``reason`` (``"garbage"``, ``"schema"``, ``"type"``,
``"field"``, ``"dtype"``, ``"shape"``, ``"nonfinite"``, ``"invalid"``) that
services count in their status, and a human-readable message.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pfc_core.kinds import COEFFICIENT_KINDS, CONTROLLER_KINDS, SELECTABLE_KINDS

__all__ = [
    "SCHEMA_VERSION",
    "MAX_WIRE_INT",
    "TELEMETRY_STREAMS",
    "CONTROLLER_KINDS",
    "WireError",
    "Keys",
    "encode_array",
    "decode_array",
    "pack",
    "unpack",
    "SlopesMsg",
    "CommandsMsg",
    "TelemetryMsg",
    "encode_slopes",
    "restamp_slopes",
    "decode_slopes",
    "encode_commands",
    "decode_commands",
    "encode_telemetry",
    "decode_telemetry",
    "encode_telemetry_block",
    "split_telemetry_block",
    "WINDID_MAP_MAX_SIDE",
    "WINDID_MAP_ARRAYS",
    "ControllerRequest",
    "ValueRequest",
    "LoopRequest",
    "AutoRequest",
    "IdentifyRequest",
    "RecordRequest",
    "CalibrateRequest",
    "CalibrationMsg",
    "encode_calibration",
    "decode_calibration",
    "ControlReply",
    "encode_request",
    "decode_request",
    "encode_reply",
    "decode_reply",
    "encode_status",
    "decode_status",
    "encode_coefficients",
    "decode_coefficients",
    "save_coefficients",
    "load_coefficients",
]

#: Bumped whenever a field changes meaning or layout; decoders reject any other value.
SCHEMA_VERSION = 1

#: Streams the fast loop publishes under ``telemetry/<stream>``.
TELEMETRY_STREAMS = ("residual", "pol", "commands", "timing", "state")


# dtypes a decoder accepts; anything else (big-endian, objects, strings) is refused.
_ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<c8", "<c16", "|b1", "|u1", "<i4", "<i8", "<u4", "<u8"})
_FLOAT_DTYPES = ("<f4", "<f8")
# A cap on array sizes protects a service from a hostile shape like [1e9, 1e9].
_MAX_ELEMENTS = 64 * 1024 * 1024


class WireError(ValueError):
    """A message that cannot be accepted.

    Attributes
    ----------
    reason : str
        Short category for counters: ``garbage``, ``schema``, ``type``,
        ``field``, ``dtype``, ``shape``, ``nonfinite``, ``stale``, ``invalid``.
    """

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.detail = message


# --------------------------------------------------------------------------- key expressions
class Keys:
    """Key expressions of one loop, all under ``pfc/<loop>/``.

    Parameters
    ----------
    loop : str
        Loop name (``cfg.zenoh.loop``): letters, digits, ``_`` and ``-``.
    """

    def __init__(self, loop: str):
        if not loop or any(c in loop for c in "/*$?#") or loop.strip() != loop:
            raise ValueError(f"invalid loop name for a key expression: {loop!r}")
        self.loop = loop
        self.prefix = f"pfc/{loop}"
        #: bench -> fast loop, one message per frame.
        self.slopes = f"{self.prefix}/wfs/slopes"
        #: fast loop -> bench, one message per frame carrying both DMs' commands.
        self.commands = f"{self.prefix}/dm/commands"
        #: wind ID (or anyone) -> fast loop: a complete coefficient set (put).
        self.coefficients = f"{self.prefix}/control/coefficients"
        #: fast loop -> anyone: acknowledgement of each received coefficient set.
        self.coefficients_ack = f"{self.prefix}/control/coefficients/ack"
        self.telemetry_all = f"{self.prefix}/telemetry/**"
        self.status_all = f"{self.prefix}/status/*"
        self.alive_all = f"{self.prefix}/alive/*"

    def telemetry(self, stream: str) -> str:
        """``telemetry/<stream>``; streams of the fast loop are :data:`TELEMETRY_STREAMS`."""
        self._check_segment(stream)
        return f"{self.prefix}/telemetry/{stream}"

    def control(self, name: str) -> str:
        """Queryable ``control/<name>`` (``controller``, ``gain``, ``leak``, ``loop``, ...)."""
        self._check_segment(name)
        return f"{self.prefix}/control/{name}"

    def status(self, service: str) -> str:
        """Queryable ``status/<service>`` answering the service's status map."""
        self._check_segment(service)
        return f"{self.prefix}/status/{service}"

    def alive(self, service: str) -> str:
        """Liveliness token ``alive/<service>``."""
        self._check_segment(service)
        return f"{self.prefix}/alive/{service}"

    @staticmethod
    def last_segment(key: str) -> str:
        """The last chunk of a key expression (service or stream name)."""
        return str(key).rsplit("/", 1)[-1]

    @staticmethod
    def _check_segment(s: str) -> None:
        if not s or any(c in s for c in "/*$?#"):
            raise ValueError(f"invalid key-expression segment: {s!r}")


# --------------------------------------------------------------------------- arrays
def encode_array(a: np.ndarray) -> dict:
    """``{"dtype", "shape", "data"}`` map of an array (little-endian, C order)."""
    a = np.asarray(a)
    if a.dtype.byteorder == ">" or (a.dtype.byteorder == "=" and not _LITTLE):
        a = a.astype(a.dtype.newbyteorder("<"))
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


_LITTLE = np.little_endian


def decode_array(
    m: Any,
    name: str,
    *,
    shape: tuple[int, ...] | None = None,
    dtypes: tuple[str, ...] | None = None,
    finite: bool = False,
) -> np.ndarray:
    """Rebuild and check an array map; the result is a read-only view of the payload.

    Parameters
    ----------
    m : object
        The decoded msgpack value that should be an array map.
    name : str
        Field name, used in error messages.
    shape : tuple, optional
        Required shape.
    dtypes : tuple of str, optional
        Accepted dtype strings (default: any of the supported numeric ones).
    finite : bool
        Reject NaN and infinite values.
    """
    if not isinstance(m, dict):
        raise WireError("field", f"{name} must be an array map, got {type(m).__name__}")
    try:
        dt, shp, data = m["dtype"], m["shape"], m["data"]
    except KeyError as exc:
        raise WireError("field", f"{name} is missing {exc.args[0]!r}") from None
    if not isinstance(dt, str) or dt not in _ALLOWED_DTYPES or (dtypes is not None and dt not in dtypes):
        allowed = dtypes if dtypes is not None else sorted(_ALLOWED_DTYPES)
        raise WireError("dtype", f"{name} has dtype {dt!r}, expected one of {list(allowed)}")
    if not isinstance(shp, (list, tuple)) or not all(isinstance(s, int) and s >= 0 for s in shp):
        raise WireError("shape", f"{name} has an invalid shape {shp!r}")
    shp = tuple(shp)
    if shape is not None and shp != shape:
        raise WireError("shape", f"{name} has shape {shp}, expected {shape} for this loop")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("field", f"{name}.data must be binary, got {type(data).__name__}")
    count = math.prod(shp)
    if count > _MAX_ELEMENTS:
        raise WireError("shape", f"{name} has {count} elements, more than the limit {_MAX_ELEMENTS}")
    dtype = np.dtype(dt)
    if len(data) != count * dtype.itemsize:
        raise WireError(
            "shape", f"{name} carries {len(data)} bytes, shape {shp} of {dt} needs {count * dtype.itemsize}"
        )
    a = np.frombuffer(data, dtype=dtype).reshape(shp)
    if finite and dtype.kind in "fc" and not np.isfinite(a).all():
        raise WireError("nonfinite", f"{name} contains NaN or infinite values")
    return a


# --------------------------------------------------------------------------- maps
def pack(obj: dict) -> bytes:
    """msgpack bytes of a message map (binary type for bytes, str for text)."""
    return msgpack.packb(obj, use_bin_type=True)


def unpack(payload: Any, expected_type: str | None = None) -> dict:
    """Decode msgpack bytes into a message map and check ``schema`` and ``type``.

    Accepts ``bytes``, ``bytearray``, ``memoryview`` or anything with a
    ``to_bytes()`` method (a ``zenoh.ZBytes``).
    """
    if hasattr(payload, "to_bytes"):
        payload = payload.to_bytes()
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("garbage", f"payload must be bytes, got {type(payload).__name__}")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise WireError("garbage", f"not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(m, dict):
        raise WireError("garbage", f"message must be a msgpack map, got {type(m).__name__}")
    schema = m.get("schema")
    if schema != SCHEMA_VERSION or isinstance(schema, bool):
        raise WireError("schema", f"schema version {schema!r}, this build speaks {SCHEMA_VERSION}")
    if expected_type is not None and m.get("type") != expected_type:
        raise WireError("type", f"message type {m.get('type')!r}, expected {expected_type!r}")
    return m


def _int_field(m: dict, name: str, minimum: int = 0) -> int:
    v = m.get(name)
    if not isinstance(v, int) or isinstance(v, bool) or not minimum <= v <= MAX_WIRE_INT:
        raise WireError("field", f"{name} must be an integer in [{minimum}, 2**63 - 1], got {v!r}")
    return v


# --------------------------------------------------------------------------- frame messages
@dataclass(frozen=True, slots=True)
class SlopesMsg:
    """One WFS frame. ``sx``, ``sy``: (N, N) nm of phase difference per subaperture.

    On the wire they are one array ``slopes`` of shape (2, N, N): ``[0]`` = x, ``[1]`` = y.
    """

    frame: int
    t_ns: int
    sx: np.ndarray
    sy: np.ndarray
    epoch: int = 0


@dataclass(frozen=True, slots=True)
class CommandsMsg:
    """The DM commands computed from WFS frame ``frame``.

    ``woofer``: (n_act,) nm; ``tweeter``: (N, N) nm; ``tip_tilt``: (2,)
    ``(tx, ty)`` nm/subap for the tip/tilt mirror (zeros when the loop puts the
    tilt on the woofer); ``t_slopes_ns`` echoes the slopes message's
    timestamp; ``controller`` and ``version`` are what produced them
    (``version`` = -1 when no coefficient set is in force); ``epoch`` echoes
    the slopes' epoch.
    """

    frame: int
    t_ns: int
    t_slopes_ns: int
    woofer: np.ndarray
    tweeter: np.ndarray
    tip_tilt: np.ndarray
    controller: str
    version: int
    epoch: int = 0


def encode_slopes(frame: int, sx: np.ndarray, sy: np.ndarray, t_ns: int | None = None, *, epoch: int = 0) -> bytes:
    """Slopes message of WFS frame ``frame`` (``t_ns``: wall clock, ns since epoch).

    ``epoch``: the sender's run (the bench's start time, ns): frame numbers count
    within one epoch, and a restarted sender announces a new one
    (:mod:`services.frame_trust`). ``t_ns`` is the map's last entry, so a
    message prepared ahead of time can be re-stamped at publication with
    :func:`restamp_slopes`.
    """
    return pack(
        {
            "schema": SCHEMA_VERSION,
            "type": "slopes",
            "epoch": int(epoch),
            "frame": int(frame),
            "slopes": _encode_pair(sx, sy),
            "t_ns": time.time_ns() if t_ns is None else int(t_ns),
        }
    )


def restamp_slopes(payload: bytearray, t_ns: int | None = None) -> bytearray:
    """Overwrite, in place, the ``t_ns`` of a slopes message made by :func:`encode_slopes`.

    A free-running bench encodes frame ``n + 1`` while it waits, then stamps
    it just before the put (no re-encoding on the frame's path). Works for any
    wall-clock ``t_ns`` (>= 2**32 ns, packed as a msgpack uint64: the last 9
    bytes of the message).
    """
    t = time.time_ns() if t_ns is None else int(t_ns)
    if len(payload) < 9 or payload[-9] != 0xCF or not (2**32 <= t < 2**64):
        raise ValueError("not a slopes message with a uint64 t_ns at its end (encode it with a wall-clock t_ns)")
    payload[-8:] = t.to_bytes(8, "big")
    return payload


def _encode_pair(sx: np.ndarray, sy: np.ndarray) -> dict:
    # One (2, N, N) buffer instead of two arrays: one frombuffer and one finite
    # check per frame on the decoding side.
    sx = np.asarray(sx)
    dt = np.result_type(sx, sy)
    if dt not in (np.float32, np.float64):
        dt = np.float64
    pair = np.empty((2,) + sx.shape, dtype=np.dtype(dt).newbyteorder("<"))
    pair[0] = sx
    pair[1] = sy
    return {"dtype": pair.dtype.str, "shape": list(pair.shape), "data": pair.tobytes()}


def decode_slopes(payload: Any, n: int, *, max_abs: float | None = None) -> SlopesMsg:
    """Decode and validate a slopes message for an ``n x n`` grid (float32/64, finite).

    ``max_abs`` (nm/subap): also reject (reason ``"range"``) slopes whose magnitude
    exceeds what the WFS can measure; finite but absurd values would otherwise
    overflow the reconstructor's sums or saturate the mirrors.
    """
    m = unpack(payload, "slopes")
    pair = decode_array(m.get("slopes"), "slopes", shape=(2, n, n), dtypes=_FLOAT_DTYPES, finite=max_abs is None)
    if max_abs is not None:
        # max and min: two passes without a temporary (NaN propagates into both, inf shows in one)
        peak = max(float(pair.max()), -float(pair.min())) if pair.size else 0.0
        if not math.isfinite(peak):
            raise WireError("nonfinite", "slopes contains NaN or infinite values")
        if peak > max_abs:
            raise WireError("range", f"slopes reach {peak:.3g} nm/subap, beyond the physical range {max_abs:g}")
    return SlopesMsg(_int_field(m, "frame"), _int_field(m, "t_ns"), pair[0], pair[1], _int_field(m, "epoch"))


def encode_commands(
    frame: int,
    woofer: np.ndarray,
    tweeter: np.ndarray,
    tip_tilt: np.ndarray,
    *,
    t_slopes_ns: int = 0,
    controller: str = "",
    version: int = -1,
    t_ns: int | None = None,
    epoch: int = 0,
) -> bytes:
    """Commands message for the DMs, computed from WFS frame ``frame`` of ``epoch``.

    ``woofer`` (n_act,) nm, ``tweeter`` (N, N) nm, ``tip_tilt`` (2,) nm/subap.
    """
    return pack(
        {
            "schema": SCHEMA_VERSION,
            "type": "commands",
            "epoch": int(epoch),
            "frame": int(frame),
            "t_ns": time.time_ns() if t_ns is None else int(t_ns),
            "t_slopes_ns": int(t_slopes_ns),
            "controller": controller,
            "version": int(version),
            "woofer": encode_array(woofer),
            "tweeter": encode_array(tweeter),
            "tip_tilt": encode_array(tip_tilt),
        }
    )


def decode_commands(payload: Any, n: int, n_woofer: int) -> CommandsMsg:
    """Decode and validate a commands message: woofer (n_woofer,), tweeter (n, n), tip_tilt (2,), finite."""
    m = unpack(payload, "commands")
    controller = m.get("controller")
    if not isinstance(controller, str):
        raise WireError("field", f"controller must be a string, got {controller!r}")
    version = m.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not -1 <= version <= MAX_WIRE_INT:
        raise WireError("field", f"version must be an integer in [-1, 2**63 - 1], got {version!r}")
    return CommandsMsg(
        frame=_int_field(m, "frame"),
        t_ns=_int_field(m, "t_ns"),
        t_slopes_ns=_int_field(m, "t_slopes_ns"),
        woofer=decode_array(m.get("woofer"), "woofer", shape=(n_woofer,), dtypes=_FLOAT_DTYPES, finite=True),
        tweeter=decode_array(m.get("tweeter"), "tweeter", shape=(n, n), dtypes=_FLOAT_DTYPES, finite=True),
        tip_tilt=decode_array(m.get("tip_tilt"), "tip_tilt", shape=(2,), dtypes=_FLOAT_DTYPES, finite=True),
        controller=controller,
        version=version,
        epoch=_int_field(m, "epoch"),
    )


# --------------------------------------------------------------------------- telemetry
@dataclass(frozen=True, slots=True)
class TelemetryMsg:
    """One telemetry sample of ``stream`` for WFS frame ``frame``.

    ``arrays`` holds the stream's arrays (e.g. ``modes`` for residual/POL),
    ``fields`` its scalar fields (e.g. ``rms_nm``, ``step_us``); ``epoch`` is
    the epoch of the slopes the frame numbers count in (0: not a per-frame stream).
    """

    stream: str
    frame: int
    t_ns: int
    controller: str
    version: int
    arrays: dict[str, np.ndarray]
    fields: dict[str, Any]
    epoch: int = 0


_TELEMETRY_RESERVED = frozenset({"schema", "type", "stream", "frame", "t_ns", "controller", "version", "arrays",
                                 "epoch"})


def encode_telemetry(
    stream: str,
    frame: int,
    *,
    controller: str = "",
    version: int = -1,
    arrays: dict[str, np.ndarray] | None = None,
    t_ns: int | None = None,
    epoch: int = 0,
    **fields: Any,
) -> bytes:
    """Telemetry message: common header, named arrays, and plain scalar ``fields``."""
    clash = _TELEMETRY_RESERVED.intersection(fields)
    if clash:
        raise ValueError(f"telemetry fields {sorted(clash)} are reserved header names")
    m = {
        "schema": SCHEMA_VERSION,
        "type": "telemetry",
        "stream": stream,
        "frame": int(frame),
        "t_ns": time.time_ns() if t_ns is None else int(t_ns),
        "controller": controller,
        "version": int(version),
        "epoch": int(epoch),
        "arrays": {k: encode_array(v) for k, v in (arrays or {}).items()},
    }
    m.update(fields)
    return pack(m)


#: versions and frame numbers on the wire fit a signed 64-bit integer (every store and array the
#: receivers keep them in); anything larger is refused at the door
MAX_WIRE_INT = 2**63 - 1


class _Fields(BaseModel):
    # a stream's own fields: strict types, nothing unknown, every number finite
    model_config = ConfigDict(extra="forbid", strict=True)


_FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
_Count = Annotated[int, Field(ge=0, le=MAX_WIRE_INT)]


class WindLayerFields(_Fields):
    """One layer of ``telemetry/windid``."""

    vx: Annotated[float, Field(allow_inf_nan=False, ge=-1e3, le=1e3)]
    vy: Annotated[float, Field(allow_inf_nan=False, ge=-1e3, le=1e3)]
    metric: _FiniteFloat = 0.0
    alpha_magnitude: _FiniteFloat = 0.0
    power_fraction: _FiniteFloat = 0.0
    n_matched: _Count = 0
    n_possible: _Count = 0


class VibrationFields(_Fields):
    """One vibration line of ``telemetry/windid``: ``target`` is ``tip``, ``tilt`` or ``[k, l]``."""

    frequency_cycles_per_frame: Annotated[float, Field(allow_inf_nan=False, ge=-0.5, le=0.5)]
    target: Literal["tip", "tilt"] | Annotated[list[int], Field(min_length=2, max_length=2)]
    rms_nm: _FiniteFloat
    alpha_magnitude: _FiniteFloat = 0.0
    line: _Count = 0


class WindIdFields(_Fields):
    """The fields of ``telemetry/windid`` (docs/PROTOCOL.md)."""

    layers: Annotated[list[WindLayerFields], Field(max_length=16)] = []
    n_layers: _Count = 0
    vibrations: Annotated[list[VibrationFields], Field(max_length=64)] = []
    alias_counts: Annotated[list[_Count], Field(max_length=16)] = []
    metric: _FiniteFloat = 0.0
    message: str = ""
    decision: str = ""
    published: bool = False
    identify_s: _FiniteFloat = 0.0
    design_s: _FiniteFloat = 0.0
    wall_s: _FiniteFloat = 0.0
    frames_used: _Count = 0
    candidates: Annotated[dict[Literal["integrator", "pfc", "lmmse"], _FiniteFloat], Field(max_length=8)] = {}


class WatchdogFields(_Fields):
    """The fields of ``telemetry/watchdog``."""

    reverted_from_controller: str
    reverted_from_version: Annotated[int, Field(ge=-1, le=MAX_WIRE_INT)]


#: streams whose fields have a structure every receiver relies on: checked in :func:`decode_telemetry`
STREAM_FIELDS: dict[str, type[_Fields]] = {"windid": WindIdFields, "watchdog": WatchdogFields}


def decode_telemetry(payload: Any, stream: str | None = None) -> TelemetryMsg:
    """Decode a telemetry message (optionally requiring a given stream)."""
    m = unpack(payload, "telemetry")
    st = m.get("stream")
    if not isinstance(st, str) or (stream is not None and st != stream):
        raise WireError("field", f"stream {st!r}, expected {stream!r}")
    arrays_m = m.get("arrays", {})
    if not isinstance(arrays_m, dict):
        raise WireError("field", "arrays must be a map")
    arrays = {str(k): decode_array(v, f"arrays.{k}") for k, v in arrays_m.items()}
    version = m.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not -1 <= version <= MAX_WIRE_INT:
        raise WireError("field", f"version must be an integer in [-1, 2**63 - 1], got {version!r}")
    controller = m.get("controller")
    if not isinstance(controller, str):
        raise WireError("field", f"controller must be a string, got {controller!r}")
    fields = {k: v for k, v in m.items() if k not in _TELEMETRY_RESERVED}
    model = STREAM_FIELDS.get(st)
    if model is not None:
        try:
            fields = model.model_validate(fields).model_dump()
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(p) for p in first["loc"]) or "(root)"
            raise WireError("field", f"telemetry/{st} {loc}: {first['msg']}") from None
    check = _STREAM_ARRAY_CHECKS.get(st)
    if check is not None:
        check(arrays)
    return TelemetryMsg(
        stream=st,
        frame=_int_field(m, "frame"),
        t_ns=_int_field(m, "t_ns"),
        controller=controller,
        version=version,
        arrays=arrays,
        fields=fields,
        epoch=_int_field(m, "epoch") if "epoch" in m else 0,
    )


# --------------------------------------------------------------------------- telemetry/windid
#: The metric map on ``telemetry/windid`` is at most this many velocities on a side (the service
#: block-maximum-downsamples a finer one): a display needs no more, and a receiver never has to
#: accept a big array from this stream.
WINDID_MAP_MAX_SIDE = 64
#: Velocity axes of the map: ``metric_vx_subap_per_frame`` (columns), ``metric_vy_subap_per_frame`` (rows).
WINDID_MAP_ARRAYS = ("metric_map", "metric_vx_subap_per_frame", "metric_vy_subap_per_frame")


def _check_windid_arrays(arrays: dict[str, np.ndarray]) -> None:
    """The metric map of a ``telemetry/windid`` message (docs/PROTOCOL.md), or :class:`WireError`.

    Its fields are checked by :class:`WindIdFields`; the map's three arrays come together or
    not at all (a failed identification sends none), and a receiver indexes the map by its axes.
    """
    have = [k for k in WINDID_MAP_ARRAYS if k in arrays]
    if not have:
        return
    if len(have) != len(WINDID_MAP_ARRAYS):
        raise WireError("field", f"the metric map needs all of {list(WINDID_MAP_ARRAYS)}, got {have}")
    mp, vx, vy = (arrays[k] for k in WINDID_MAP_ARRAYS)
    for name, a, nd in (("metric_map", mp, 2), (WINDID_MAP_ARRAYS[1], vx, 1), (WINDID_MAP_ARRAYS[2], vy, 1)):
        if a.dtype.str not in _FLOAT_DTYPES or a.ndim != nd:
            raise WireError("dtype" if a.dtype.str not in _FLOAT_DTYPES else "shape",
                            f"{name} must be a {nd}-D float array, got {a.dtype.str} {a.shape}")
    if not (1 <= mp.shape[0] <= WINDID_MAP_MAX_SIDE and 1 <= mp.shape[1] <= WINDID_MAP_MAX_SIDE):
        raise WireError("shape", f"metric_map has shape {mp.shape}, at most {WINDID_MAP_MAX_SIDE} a side")
    if vx.shape != (mp.shape[1],) or vy.shape != (mp.shape[0],):
        raise WireError("shape", f"metric axes {vx.shape}, {vy.shape} do not match metric_map {mp.shape} (rows vy, columns vx)")
    for name, a in ((WINDID_MAP_ARRAYS[1], vx), (WINDID_MAP_ARRAYS[2], vy)):
        if not np.isfinite(a).all() or np.any(np.diff(a) <= 0):
            raise WireError("invalid", f"{name} must be finite and increasing")
    # NaN marks velocities where too few modes could tell; any other value is a fraction
    if np.isinf(mp).any() or np.any((mp < 0) | (mp > 1)):
        raise WireError("invalid", "metric_map values must be in [0, 1] (NaN where not evaluated)")


#: streams whose arrays have a structure receivers rely on: checked in :func:`decode_telemetry`
_STREAM_ARRAY_CHECKS = {"windid": _check_windid_arrays}


def encode_telemetry_block(
    stream: str,
    frames: np.ndarray,
    *,
    controller: str = "",
    version: int = -1,
    arrays: dict[str, np.ndarray] | None = None,
    per_frame_fields: dict[str, np.ndarray] | None = None,
    t_ns: int | None = None,
    epoch: int = 0,
    **fields: Any,
) -> bytes:
    """Several frames of one stream in one telemetry message (fewer messages for full-rate streams).

    ``frames`` (K,) increasing frame numbers; every array in ``arrays`` has a
    leading axis of K; ``per_frame_fields`` are per-frame scalars, (K,) each.
    On the wire: array ``frames`` (``<i8``), the arrays, the per-frame fields
    as arrays, and the scalar field ``per_frame`` naming those; the header
    ``frame`` is ``frames[0]``. :func:`split_telemetry_block` undoes it.
    """
    frames = np.asarray(frames, dtype=np.int64)
    if frames.ndim != 1 or frames.size == 0:
        raise ValueError(f"frames must be a non-empty 1-D array, got shape {frames.shape}")
    k = frames.size
    per = dict(per_frame_fields or {})
    all_arrays = {"frames": frames}
    for name, a in list((arrays or {}).items()) + list(per.items()):
        a = np.asarray(a)
        if name in all_arrays:
            raise ValueError(f"array {name!r} given twice")
        if a.ndim == 0 or a.shape[0] != k:
            raise ValueError(f"{name} must have a leading axis of {k} frames, got shape {a.shape}")
        all_arrays[name] = a
    return encode_telemetry(
        stream, int(frames[0]), controller=controller, version=version, arrays=all_arrays, t_ns=t_ns,
        epoch=epoch, per_frame=sorted(per), **fields,
    )


def split_telemetry_block(msg: TelemetryMsg) -> list[TelemetryMsg]:
    """Per-frame messages of a block made by :func:`encode_telemetry_block`; ``[msg]`` for a plain one.

    Raises :class:`WireError` (``shape``/``field``) for an inconsistent block.
    """
    frames = msg.arrays.get("frames")
    if frames is None or "per_frame" not in msg.fields:
        return [msg]
    per = msg.fields["per_frame"]
    if not isinstance(per, list) or not all(isinstance(x, str) and x in msg.arrays for x in per):
        raise WireError("field", f"per_frame must list arrays of the block, got {per!r}")
    if frames.ndim != 1 or frames.dtype.kind not in "iu" or frames.size == 0:
        raise WireError("shape", f"block frames must be a non-empty 1-D integer array, got {frames.dtype} {frames.shape}")
    k = frames.size
    for name, a in msg.arrays.items():
        if a.ndim == 0 or a.shape[0] != k:
            raise WireError("shape", f"block array {name} has shape {a.shape}, expected a leading axis of {k}")
    if np.any(frames < 0) or np.any(np.diff(frames) <= 0):
        raise WireError("field", "block frames must be increasing and >= 0")
    fields = {key: v for key, v in msg.fields.items() if key != "per_frame"}
    body = [n for n in msg.arrays if n != "frames" and n not in per]
    out = []
    for i, f in enumerate(frames.tolist()):
        fi = dict(fields)
        fi.update({name: msg.arrays[name][i].item() for name in per})
        out.append(
            TelemetryMsg(msg.stream, f, msg.t_ns, msg.controller, msg.version, {n: msg.arrays[n][i] for n in body}, fi,
                         msg.epoch)
        )
    return out


# --------------------------------------------------------------------------- control messages
class _Msg(BaseModel):
    # strict: a number is a number ("0.3" and true are not gains), fields are never coerced
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class ControllerRequest(_Msg):
    """``control/controller``: select the running controller."""

    type: Literal["controller"] = "controller"
    controller: Literal[SELECTABLE_KINDS]


class ValueRequest(_Msg):
    """``control/gain`` or ``control/leak``: set an integrator parameter."""

    type: Literal["gain", "leak"]
    value: float = Field(allow_inf_nan=False)


class LoopRequest(_Msg):
    """``control/loop``: open or close the loop."""

    type: Literal["loop"] = "loop"
    state: Literal["open", "close"]


class AutoRequest(_Msg):
    """``control/auto``: ``on`` lets the wind ID's coefficient sets take over the loop; ``off`` pins it.

    A manual controller selection pins the controller as well; while pinned, sets
    from the wind ID are checked and kept (for ``pfc swap``) but not installed.
    """

    type: Literal["auto"] = "auto"
    state: Literal["on", "off"]


class IdentifyRequest(_Msg):
    """``control/identify``: identify the wind now (the query may also carry no payload at all)."""

    type: Literal["identify"] = "identify"


class RecordRequest(_Msg):
    """``control/record``: record ``frames`` bench frames of ``streams`` into ``path``.

    ``path`` is resolved by the recorder (relative to its working directory);
    ``streams``, ``precision`` and ``compression`` default to the recorder's
    configuration (``recorder.*``).
    """

    type: Literal["record"] = "record"
    path: str = Field(min_length=1)
    frames: int = Field(ge=1, le=10_000_000)
    streams: list[str] | None = None
    precision: Literal["single", "double"] | None = None
    compression: Literal["none", "lzf", "gzip"] | None = None

    @field_validator("streams")
    @classmethod
    def _stream_names(cls, v: list[str] | None) -> list[str] | None:
        for s in v or ():
            if not s or any(c in s for c in "/*$?#"):
                raise ValueError(f"invalid stream name {s!r}")
        return v


class CalibrateRequest(_Msg):
    """``control/calibrate``: the fast loop's poke plan (``pfc calibrate``, docs/CALIBRATION.md).

    ``start`` runs the plan of the fast loop's ``[calibration]`` (``code_spread`` may override its
    length) from the next frame; ``result`` asks for its progress, then its decoded responses
    (a ``calibration`` message); ``cancel`` stops it and restores the loop's state.
    """

    type: Literal["calibrate"] = "calibrate"
    action: Literal["start", "result", "cancel"] = "start"
    code_spread: int | None = Field(default=None, ge=2, le=1024)


_REQUESTS: dict[str, type[_Msg]] = {
    "calibrate": CalibrateRequest,
    "record": RecordRequest,
    "controller": ControllerRequest,
    "gain": ValueRequest,
    "leak": ValueRequest,
    "loop": LoopRequest,
    "auto": AutoRequest,
    "identify": IdentifyRequest,
}


class ControlReply(_Msg):
    """Answer to any control request or coefficient set.

    ``frame`` is the first WFS frame computed with the change (-1 if not applied);
    ``version`` is the coefficient version in force after the request.
    """

    type: Literal["reply"] = "reply"
    request: str
    applied: bool
    reason: str = ""
    frame: int = Field(default=-1, ge=-2, le=MAX_WIRE_INT)
    controller: str = ""
    version: int = Field(default=-1, ge=-1, le=MAX_WIRE_INT)


@dataclass(frozen=True)
class CalibrationMsg:
    """Reply to ``control/calibrate`` ``result``: the state of the fast loop's calibration and, once done, its data.

    ``responses`` (M, 2, N, N) float32: slopes per unit command of each mode of the plan
    (:meth:`pfc_core.calibration.PokePlan.modes` order); ``spares`` (M, 2, N, N): the spare rows
    of the code decoded the same way (the disturbance alone, for the error estimate); ``aperture``
    (N, N) bool. Arrays only when ``state == "done"``.
    """

    state: str  # idle | running | done | failed
    frames_done: int
    frames_total: int
    reason: str
    plan: dict
    tip_tilt: bool
    first_frame: int
    responses: np.ndarray | None = None
    spares: np.ndarray | None = None
    aperture: np.ndarray | None = None


_CALIBRATION_STATES = ("idle", "running", "done", "failed")


def encode_calibration(state: str, *, frames_done: int = 0, frames_total: int = 0, reason: str = "",
                       plan: dict | None = None, tip_tilt: bool = False, first_frame: int = -1,
                       responses: np.ndarray | None = None, spares: np.ndarray | None = None,
                       aperture: np.ndarray | None = None) -> bytes:
    """msgpack bytes of a ``calibration`` message (float32 responses: 4 bytes of an estimate good to ~1e-3)."""
    if state not in _CALIBRATION_STATES:
        raise WireError("field", f"calibration state {state!r} is not one of {_CALIBRATION_STATES}")
    m = {"schema": SCHEMA_VERSION, "type": "calibration", "t_ns": time.time_ns(), "state": state,
         "frames_done": int(frames_done), "frames_total": int(frames_total), "reason": str(reason),
         "plan": _plain(plan or {}), "tip_tilt": bool(tip_tilt), "first_frame": int(first_frame)}
    if state == "done":
        m["arrays"] = {"responses": encode_array(np.asarray(responses, np.float32)),
                       "spares": encode_array(np.asarray(spares, np.float32)),
                       "aperture": encode_array(np.asarray(aperture, bool))}
    return pack(m)


def decode_calibration(payload: Any) -> CalibrationMsg:
    """Decode and check a ``calibration`` message (arrays' shapes against each other, finite values)."""
    m = unpack(payload, "calibration")
    state = m.get("state")
    if state not in _CALIBRATION_STATES:
        raise WireError("field", f"calibration state {state!r} is not one of {_CALIBRATION_STATES}")
    for name in ("frames_done", "frames_total", "first_frame"):
        if not isinstance(m.get(name), int) or isinstance(m.get(name), bool):
            raise WireError("field", f"calibration {name} must be an integer, got {m.get(name)!r}")
    if not isinstance(m.get("plan"), dict) or not isinstance(m.get("tip_tilt"), bool):
        raise WireError("field", "calibration plan must be a map and tip_tilt a boolean")
    arrays: dict[str, np.ndarray | None] = {"responses": None, "spares": None, "aperture": None}
    if state == "done":
        a = m.get("arrays")
        if not isinstance(a, dict):
            raise WireError("field", "a finished calibration carries its arrays")
        r = decode_array(a.get("responses"), "responses", dtypes=("<f4", "<f8"), finite=True)
        z = decode_array(a.get("spares"), "spares", dtypes=("<f4", "<f8"), finite=True)
        if r.ndim != 4 or r.shape[1] != 2 or r.shape[2] != r.shape[3] or z.ndim != 4 or z.shape[1:] != r.shape[1:]:
            raise WireError("field", f"calibration responses {r.shape} / spares {z.shape} are not (M, 2, N, N)")
        ap = decode_array(a.get("aperture"), "aperture", shape=r.shape[2:], dtypes=("|b1",))
        arrays = {"responses": r, "spares": z, "aperture": ap}
    return CalibrationMsg(state=state, frames_done=m["frames_done"], frames_total=m["frames_total"],
                          reason=str(m.get("reason", "")), plan=m["plan"], tip_tilt=m["tip_tilt"],
                          first_frame=m["first_frame"], **arrays)


def _model_to_msg(model: _Msg) -> bytes:
    d = model.model_dump()
    d["schema"] = SCHEMA_VERSION
    return pack(d)


def _msg_to_model(payload: Any, cls: type[_Msg], type_: str | None = None) -> _Msg:
    m = unpack(payload, type_)
    m.pop("schema", None)
    try:
        return cls.model_validate(m)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise WireError("field", f"{cls.__name__}.{loc}: {first['msg']}") from None


def encode_request(req: ControllerRequest | ValueRequest | LoopRequest) -> bytes:
    """msgpack bytes of a control request (payload of a query on ``control/<type>``)."""
    return _model_to_msg(req)


def decode_request(payload: Any, name: str | None = None) -> ControllerRequest | ValueRequest | LoopRequest:
    """Decode a control request; ``name`` (the queryable's last key segment) must match its type."""
    m = unpack(payload)
    t = m.get("type")
    if t not in _REQUESTS:
        raise WireError("type", f"unknown request type {t!r}, expected one of {sorted(_REQUESTS)}")
    if name is not None and t != name:
        raise WireError("type", f"request type {t!r} sent to control/{name}")
    m.pop("schema", None)
    try:
        return _REQUESTS[t].model_validate(m)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise WireError("field", f"{t} request {loc}: {first['msg']}") from None


def encode_reply(reply: ControlReply) -> bytes:
    """msgpack bytes of a reply."""
    return _model_to_msg(reply)


def decode_reply(payload: Any) -> ControlReply:
    """Decode a reply."""
    return _msg_to_model(payload, ControlReply, "reply")  # type: ignore[return-value]


def encode_status(service: str, status: dict) -> bytes:
    """A service's status map (plain msgpack values) with the common header."""
    m = {"schema": SCHEMA_VERSION, "type": "status", "service": service, "t_ns": time.time_ns()}
    m.update(_plain(status))
    return pack(m)


def decode_status(payload: Any) -> dict:
    """Decode a status map (header fields kept)."""
    m = unpack(payload, "status")
    if not isinstance(m.get("service"), str):
        raise WireError("field", "status message without a service name")
    return m


def _plain(v: Any) -> Any:
    """numpy scalars/arrays and tuples -> msgpack-friendly values (arrays as array maps)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return encode_array(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


# --------------------------------------------------------------------------- coefficient sets
class CoefficientHeader(_Msg):
    """Scalar part of a coefficient set on the wire (arrays are checked by CoefficientSet.validate)."""

    model_config = ConfigDict(extra="allow", frozen=True, strict=True)
    version: int = Field(ge=0, le=MAX_WIRE_INT)
    kind: Literal[COEFFICIENT_KINDS]
    n: int = Field(ge=4, le=4096)
    delay_frames: int = Field(ge=1, le=3)


def _is_array_map(v: Any) -> bool:
    return isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}


def _restore(v: Any, name: str) -> Any:
    if _is_array_map(v):
        return decode_array(v, name).copy()  # writable, independent of the payload buffer
    if isinstance(v, dict):
        return {k: _restore(x, f"{name}.{k}") for k, x in v.items()}
    if isinstance(v, list):
        return [_restore(x, f"{name}[{i}]") for i, x in enumerate(v)]
    return v


def encode_coefficients(cs: Any) -> bytes:
    """msgpack bytes of a :class:`pfc_core.coefficients.CoefficientSet`.

    The map is ``{"schema", "type": "coefficients", "set": cs.to_dict()}`` with
    every numpy array as an array map.
    """
    return pack({"schema": SCHEMA_VERSION, "type": "coefficients", "set": _plain(cs.to_dict())})


def decode_coefficients(
    payload: Any, *, n: int | None = None, delay_frames: int | None = None, validate: bool = True
):
    """Decode a coefficient set; with ``validate`` run ``CoefficientSet.validate(n, delay_frames)``.

    The trust boundary of a set entering a process, from a message or from a file
    (:func:`load_coefficients`): besides its designer, the only place a set is
    validated. Without ``validate`` the set is a plain value that no controller
    accepts (:func:`pfc_core.coefficients.require_validated`).

    Every failure (bad bytes, header, arrays, an unstable or mismatched set)
    is a :class:`WireError`; reason ``invalid`` carries the CoefficientError text.
    """
    from pfc_core.coefficients import CoefficientSet  # numerics import kept out of the frame path

    m = unpack(payload, "coefficients")
    d = m.get("set")
    if not isinstance(d, dict):
        raise WireError("field", "coefficients message without a 'set' map")
    scalars = {k: v for k, v in d.items() if not _is_array_map(v)}
    try:
        header = CoefficientHeader.model_validate(scalars)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise WireError("field", f"coefficient set {loc}: {first['msg']}") from None
    if n is not None and header.n != n:
        raise WireError("invalid", f"coefficient set is for a {header.n}x{header.n} grid, this loop is {n}x{n}")
    if delay_frames is not None and header.delay_frames != delay_frames:
        raise WireError(
            "invalid", f"coefficient set is for delay {header.delay_frames} frames, this loop has {delay_frames}"
        )
    restored = _restore(d, "set")
    if header.kind == "lmmse":
        from pfc_core.lmmse import LmmseCoefficients as CoefficientSet  # noqa: N814 - same role, other kind
    try:
        cs = CoefficientSet.from_dict(restored)
    except WireError:
        raise
    except Exception as exc:  # from_dict on hostile input can fail in many ways
        raise WireError("field", f"coefficient set cannot be rebuilt: {type(exc).__name__}: {exc}") from None
    if validate:
        try:
            cs.validate(n=n, delay_frames=delay_frames)
        except ValueError as exc:
            raise WireError("invalid", f"coefficient set rejected: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - a hostile set must not crash the caller
            raise WireError("invalid", f"coefficient set rejected: {type(exc).__name__}: {exc}") from None
    return cs


def save_coefficients(path: str | Path, cs: Any) -> Path:
    """Write a coefficient set to ``path`` as the same msgpack message sent on the wire."""
    p = Path(path)
    p.write_bytes(encode_coefficients(cs))
    return p


def load_coefficients(path: str | Path, *, n: int | None = None, delay_frames: int | None = None, validate: bool = True):
    """Read a coefficient set written by :func:`save_coefficients`, validated like one from the wire."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"coefficient file not found: {p}")
    return decode_coefficients(p.read_bytes(), n=n, delay_frames=delay_frames, validate=validate)
