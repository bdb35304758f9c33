"""The one wire format of the system: key expressions, messages, encode/decode.

``docs/PROTOCOL.md`` is the reference for clients; this module is the
implementation and the two must agree. Two kinds of message:

* **Frame messages** (``wfs/slopes``, ``dm/commands``) run every frame, so
  they have a fixed binary layout (:data:`SLOPES_LAYOUT`,
  :data:`COMMANDS_LAYOUT`): a little-endian header of fixed size that starts
  with a 4-byte magic and the schema, then the arrays' raw bytes. They are
  built into preallocated buffers and checked without pydantic or msgpack: a
  fixed list of checks (size, magic, schema, dtype, grid, non-negative frame
  numbers, finite values).
* **Everything else** (telemetry, requests, replies, coefficient sets,
  status) is a msgpack map with two fixed fields, ``schema`` (the integer
  :data:`SCHEMA_VERSION`) and ``type`` (what the map is). Arrays travel as a
  nested map ``{"dtype": "<f8", "shape": [36, 36], "data": <bin>}`` whose
  ``data`` is the C-order, little-endian raw buffer (numpy dtype strings, so
  any language can rebuild it). Control messages have pydantic headers.

Every decoder raises :class:`WireError` (a ``ValueError``) with a short
machine-readable ``reason`` (``"garbage"``, ``"schema"``, ``"type"``,
``"field"``, ``"dtype"``, ``"shape"``, ``"nonfinite"``, ``"invalid"``) that
services count in their status, and a human-readable message.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pfc_core.kinds import COEFFICIENT_KINDS, CONTROLLER_KINDS, SWAPPABLE_KINDS

__all__ = [
    "SCHEMA_VERSION",
    "MAX_WIRE_INT",
    "TELEMETRY_STREAMS",
    "POL_SLOPES_STREAM",
    "CONTROLLER_KINDS",
    "WireError",
    "Keys",
    "encode_array",
    "decode_array",
    "pack",
    "unpack",
    "FrameLayout",
    "FRAME_LAYOUTS",
    "SLOPES_LAYOUT",
    "COMMANDS_LAYOUT",
    "frame_header",
    "SlopesMsg",
    "CommandsMsg",
    "CommandsEncoder",
    "TelemetryMsg",
    "encode_slopes",
    "restamp_slopes",
    "decode_slopes",
    "encode_commands",
    "decode_commands",
    "encode_telemetry",
    "decode_telemetry",
    "encode_telemetry_block",
    "telemetry_block_arrays",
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
SCHEMA_VERSION = 2

#: Streams the fast loop publishes under ``telemetry/<stream>``.
TELEMETRY_STREAMS = ("residual", "pol", "commands", "timing", "state")
#: The fast loop's POL slopes (measured slopes + the interaction model's slopes of the commands in
#: force) and tilt POL, in blocks like ``pol``: published only while someone subscribes (the wind ID
#: with ``windid.judge``), so not among the streams every recording takes.
POL_SLOPES_STREAM = "pol_slopes"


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
# Slopes and commands run every frame, at up to kHz rates: they have a fixed binary layout (a
# little-endian header of fixed size, then the arrays' raw bytes), decoded with one struct unpack
# and one frombuffer and checked field by field (size, magic, schema, dtype, grid, frame order,
# finite values). The msgpack walk it replaces took twice as long back to back (8 against 4 us at
# N = 36) and 70 against 55 us paced in the fast loop (docs/BENCHMARKS.md), and a bench written in
# C reads a fixed header more easily than a map.
@dataclass(frozen=True)
class FrameLayout:
    """The fixed header of a frame message (docs/PROTOCOL.md, "Frame messages").

    ``header`` is the :class:`struct.Struct` of the whole header (padding
    included); ``fields`` names its values in order; ``magic`` is its first
    four bytes, which say what the message is; ``arrays`` names the arrays
    that follow the header, in order.
    """

    type: str
    magic: bytes
    header: struct.Struct
    fields: tuple[str, ...]
    arrays: tuple[str, ...]

    @property
    def size(self) -> int:
        """Header bytes; the arrays start here (a multiple of 8)."""
        return self.header.size


#: ``wfs/slopes``: magic, schema, dtype (item size 4 or 8), pad, N, pad, epoch, frame, t_ns; then
#: the (2, N, N) slopes. ``t_ns`` is last so a prepared message can be re-stamped in place.
SLOPES_LAYOUT = FrameLayout("slopes", b"PFCs", struct.Struct("<4sHBxI4xqqq"),
                            ("magic", "schema", "dtype", "n", "epoch", "frame", "t_ns"), ("slopes",))
#: ``dm/commands``: magic, schema, dtype, pad, N, n_act, version, epoch, frame, t_ns, t_slopes_ns,
#: controller (16 bytes of ASCII, NUL-padded); then woofer (n_act,), tweeter (N, N), tip_tilt (2,).
COMMANDS_LAYOUT = FrameLayout("commands", b"PFCc", struct.Struct("<4sHBxIIqqqqq16s"),
                              ("magic", "schema", "dtype", "n", "n_act", "version", "epoch", "frame", "t_ns",
                               "t_slopes_ns", "controller"), ("woofer", "tweeter", "tip_tilt"))
#: the frame layouts by their magic
FRAME_LAYOUTS = {layout.magic: layout for layout in (SLOPES_LAYOUT, COMMANDS_LAYOUT)}
#: the header's dtype byte is the item size of the little-endian float type of every array
_FRAME_DTYPES = {4: np.dtype("<f4"), 8: np.dtype("<f8")}
_SLOPES_T_NS = slice(SLOPES_LAYOUT.size - 8, SLOPES_LAYOUT.size)
_CONTROLLER_BYTES = 16


def _printable(name: bytes) -> bool:
    """Whether a controller name is printable ASCII without spaces (the one rule, for encoder and decoder)."""
    return all(32 < c < 127 for c in name)


@dataclass(frozen=True, slots=True)
class SlopesMsg:
    """One WFS frame. ``sx``, ``sy``: (N, N) nm of phase difference per subaperture.

    On the wire they are one array of shape (2, N, N): ``[0]`` = x, ``[1]`` = y.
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


def _frame_dtype(*arrays: np.ndarray) -> np.dtype:
    dt = np.result_type(*arrays)
    return _FRAME_DTYPES[4] if dt == np.float32 else _FRAME_DTYPES[8]


def encode_slopes(frame: int, sx: np.ndarray, sy: np.ndarray, t_ns: int | None = None, *,
                  epoch: int = 0) -> bytearray:
    """Slopes message of WFS frame ``frame`` (``t_ns``: wall clock, ns since epoch).

    float32 slopes travel as float32, anything else as float64. ``epoch``: the
    sender's run (the bench's start time, ns): frame numbers count within one
    epoch, and a restarted sender announces a new one
    (:mod:`services.frame_trust`). A message prepared ahead of time is
    re-stamped at publication with :func:`restamp_slopes`.
    """
    sx, sy = np.asarray(sx), np.asarray(sy)
    if sx.ndim != 2 or sx.shape[0] != sx.shape[1] or sy.shape != sx.shape:
        raise ValueError(f"slopes must be two (N, N) arrays, got {sx.shape} and {sy.shape}")
    n = sx.shape[0]
    dtype = _frame_dtype(sx, sy)
    buf = bytearray(SLOPES_LAYOUT.size + 2 * n * n * dtype.itemsize)
    SLOPES_LAYOUT.header.pack_into(buf, 0, SLOPES_LAYOUT.magic, SCHEMA_VERSION, dtype.itemsize, n, int(epoch),
                                   int(frame), time.time_ns() if t_ns is None else int(t_ns))
    pair = np.frombuffer(buf, dtype, offset=SLOPES_LAYOUT.size).reshape(2, n, n)
    pair[0] = sx
    pair[1] = sy
    return buf


def restamp_slopes(payload: bytearray, t_ns: int | None = None) -> bytearray:
    """Overwrite, in place, the ``t_ns`` of a slopes message made by :func:`encode_slopes`.

    A free-running bench encodes frame ``n + 1`` while it waits, then stamps
    it just before the put (no re-encoding on the frame's path).
    """
    if len(payload) < SLOPES_LAYOUT.size or bytes(payload[:4]) != SLOPES_LAYOUT.magic:
        raise ValueError("not a slopes message (encode it with wire.encode_slopes)")
    t = time.time_ns() if t_ns is None else int(t_ns)
    payload[_SLOPES_T_NS] = t.to_bytes(8, "little", signed=True)
    return payload


def _frame_bytes(payload: Any) -> bytes | bytearray | memoryview:
    if hasattr(payload, "to_bytes"):
        payload = payload.to_bytes()
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("garbage", f"payload must be bytes, got {type(payload).__name__}")
    return payload


def frame_header(payload: Any) -> dict[str, Any]:
    """The header fields of any frame message (slopes or commands) by name, unchecked beyond the magic.

    For tools and tests that look at a message without knowing its grid;
    receivers use :func:`decode_slopes` / :func:`decode_commands`.
    """
    b = _frame_bytes(payload)
    layout = FRAME_LAYOUTS.get(bytes(b[:4]))
    if layout is None:
        raise WireError("garbage", "not a frame message (unknown magic)")
    if len(b) < layout.size:
        raise WireError("shape", f"{layout.type} message of {len(b)} bytes, its header alone is {layout.size}")
    values = dict(zip(layout.fields, layout.header.unpack_from(b), strict=True))
    values["magic"] = values["magic"].decode("latin-1")
    if layout is COMMANDS_LAYOUT:
        values["controller"] = values["controller"].rstrip(b"\0").decode("latin-1")
    return values


def _frame_start(b, layout: FrameLayout) -> tuple:
    """Header values of a frame message of ``layout``, after the checks every frame message gets."""
    magic = bytes(b[:4])
    if magic != layout.magic:
        other = FRAME_LAYOUTS.get(magic)
        if other is not None:
            raise WireError("type", f"a {other.type} message, expected {layout.type}")
        raise WireError("garbage", f"not a {layout.type} message (magic {magic!r})")
    if len(b) < layout.size:
        raise WireError("shape", f"{layout.type} message of {len(b)} bytes, its header alone is {layout.size}")
    values = layout.header.unpack_from(b)
    if values[1] != SCHEMA_VERSION:
        raise WireError("schema", f"schema version {values[1]}, this build speaks {SCHEMA_VERSION}")
    if values[2] not in _FRAME_DTYPES:
        raise WireError("dtype", f"{layout.type} dtype byte {values[2]}, expected 4 (<f4) or 8 (<f8)")
    return values


def _check_values(a: np.ndarray, name: str, max_abs: float | None) -> None:
    # max and min: two passes without a temporary (NaN propagates into both, inf shows in one)
    peak = max(float(a.max()), -float(a.min())) if a.size else 0.0
    if not math.isfinite(peak):
        raise WireError("nonfinite", f"{name} contains NaN or infinite values")
    if max_abs is not None and peak > max_abs:
        raise WireError("range", f"{name} reach {peak:.3g} nm/subap, beyond the physical range {max_abs:g}")


def decode_slopes(payload: Any, n: int, *, max_abs: float | None = None) -> SlopesMsg:
    """Decode and validate a slopes message for an ``n x n`` grid (float32/64, finite).

    ``max_abs`` (nm/subap): also reject (reason ``"range"``) slopes whose magnitude
    exceeds what the WFS can measure; finite but absurd values would otherwise
    overflow the reconstructor's sums or saturate the mirrors. The arrays are
    read-only views of the payload.
    """
    b = _frame_bytes(payload)
    _, _, itemsize, grid, epoch, frame, t_ns = _frame_start(b, SLOPES_LAYOUT)
    if grid != n:
        raise WireError("shape", f"slopes of a {grid} x {grid} grid, this loop has {n} x {n}")
    if len(b) != SLOPES_LAYOUT.size + 2 * n * n * itemsize:
        raise WireError("shape", f"slopes message of {len(b)} bytes, a {n} x {n} grid of <f{itemsize} needs "
                                 f"{SLOPES_LAYOUT.size + 2 * n * n * itemsize}")
    if epoch < 0 or frame < 0 or t_ns < 0:
        raise WireError("field", f"epoch, frame and t_ns must be integers in [0, 2**63 - 1], got {epoch}, "
                                 f"{frame} and {t_ns}")
    pair = np.frombuffer(b, _FRAME_DTYPES[itemsize], offset=SLOPES_LAYOUT.size).reshape(2, n, n)
    _check_values(pair, "slopes", max_abs)
    return SlopesMsg(frame, t_ns, pair[0], pair[1], epoch)


class CommandsEncoder:
    """Commands messages of one loop, written into one buffer allocated once.

    The fast loop's per-frame encoder: :meth:`encode` packs the header and
    copies the three arrays into place, nothing else (Zenoh copies the buffer
    when it is put, so it can be reused at once).

    Parameters
    ----------
    n : int
        Grid size (the tweeter is ``n x n``).
    n_act : int
        Woofer actuators.
    dtype : numpy dtype
        float32 or float64 on the wire.
    """

    def __init__(self, n: int, n_act: int, dtype: Any = np.float64) -> None:
        dt = np.dtype(dtype)
        if dt not in (np.float32, np.float64):
            raise ValueError(f"commands travel as float32 or float64, not {dt}")
        self.dtype = _FRAME_DTYPES[dt.itemsize]
        self.n, self.n_act = int(n), int(n_act)
        count = self.n_act + self.n * self.n + 2
        self.buffer = bytearray(COMMANDS_LAYOUT.size + count * self.dtype.itemsize)
        flat = np.frombuffer(self.buffer, self.dtype, offset=COMMANDS_LAYOUT.size)
        self.woofer = flat[:self.n_act]
        self.tweeter = flat[self.n_act:self.n_act + self.n * self.n].reshape(self.n, self.n)
        self.tip_tilt = flat[self.n_act + self.n * self.n:]
        self._names: dict[str, bytes] = {}

    def _name(self, controller: str) -> bytes:
        b = self._names.get(controller)
        if b is None:
            b = controller.encode("ascii")
            if len(b) > _CONTROLLER_BYTES or not _printable(b):
                raise ValueError(f"controller name must be at most {_CONTROLLER_BYTES} printable ASCII "
                                 f"characters, got {controller!r}")
            self._names[controller] = b
        return b

    def encode(self, frame: int, woofer: np.ndarray, tweeter: np.ndarray, tip_tilt: np.ndarray, *,
               t_slopes_ns: int = 0, controller: str = "", version: int = -1, t_ns: int | None = None,
               epoch: int = 0) -> bytearray:
        """The commands of ``frame`` in :attr:`buffer` (overwritten by the next call)."""
        COMMANDS_LAYOUT.header.pack_into(
            self.buffer, 0, COMMANDS_LAYOUT.magic, SCHEMA_VERSION, self.dtype.itemsize, self.n, self.n_act,
            version, epoch, frame, time.time_ns() if t_ns is None else t_ns, t_slopes_ns, self._name(controller))
        np.copyto(self.woofer, woofer, casting="same_kind")
        np.copyto(self.tweeter, tweeter, casting="same_kind")
        np.copyto(self.tip_tilt, tip_tilt, casting="same_kind")
        return self.buffer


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
) -> bytearray:
    """Commands message for the DMs, computed from WFS frame ``frame`` of ``epoch``.

    ``woofer`` (n_act,) nm, ``tweeter`` (N, N) nm, ``tip_tilt`` (2,) nm/subap;
    float32 if all three are float32, float64 otherwise. A new buffer per call
    (:class:`CommandsEncoder` reuses one).
    """
    woofer, tweeter, tip_tilt = np.asarray(woofer), np.asarray(tweeter), np.asarray(tip_tilt)
    if woofer.ndim != 1 or tweeter.ndim != 2 or tweeter.shape[0] != tweeter.shape[1] or tip_tilt.shape != (2,):
        raise ValueError(f"commands must be woofer (n_act,), tweeter (N, N) and tip_tilt (2,), got "
                         f"{woofer.shape}, {tweeter.shape} and {tip_tilt.shape}")
    enc = CommandsEncoder(tweeter.shape[0], woofer.shape[0], _frame_dtype(woofer, tweeter, tip_tilt))
    return enc.encode(int(frame), woofer, tweeter, tip_tilt, t_slopes_ns=int(t_slopes_ns), controller=controller,
                      version=int(version), t_ns=None if t_ns is None else int(t_ns), epoch=int(epoch))


def decode_commands(payload: Any, n: int, n_woofer: int) -> CommandsMsg:
    """Decode and validate a commands message: woofer (n_woofer,), tweeter (n, n), tip_tilt (2,), finite."""
    b = _frame_bytes(payload)
    values = _frame_start(b, COMMANDS_LAYOUT)
    _, _, itemsize, grid, n_act, version, epoch, frame, t_ns, t_slopes_ns, name = values
    if grid != n or n_act != n_woofer:
        raise WireError("shape", f"commands for a {grid} x {grid} tweeter and {n_act} woofer actuators, this "
                                 f"loop has {n} x {n} and {n_woofer}")
    count = n_woofer + n * n + 2
    if len(b) != COMMANDS_LAYOUT.size + count * itemsize:
        raise WireError("shape", f"commands message of {len(b)} bytes, this loop's needs "
                                 f"{COMMANDS_LAYOUT.size + count * itemsize}")
    if epoch < 0 or frame < 0 or t_ns < 0 or t_slopes_ns < 0:
        raise WireError("field", f"epoch, frame, t_ns and t_slopes_ns must be integers in [0, 2**63 - 1], got "
                                 f"{epoch}, {frame}, {t_ns} and {t_slopes_ns}")
    if version < -1:
        raise WireError("field", f"version must be an integer in [-1, 2**63 - 1], got {version}")
    controller = name.rstrip(b"\0")
    if not _printable(controller):
        raise WireError("field", f"controller must be printable ASCII padded with NUL bytes, got {name!r}")
    flat = np.frombuffer(b, _FRAME_DTYPES[itemsize], offset=COMMANDS_LAYOUT.size)
    _check_values(flat, "commands", None)
    return CommandsMsg(
        frame=frame, t_ns=t_ns, t_slopes_ns=t_slopes_ns,
        woofer=flat[:n_woofer], tweeter=flat[n_woofer:n_woofer + n * n].reshape(n, n), tip_tilt=flat[n_woofer + n * n:],
        controller=controller.decode("ascii"), version=version, epoch=epoch,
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


def telemetry_block_arrays(msg: TelemetryMsg) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(frames, arrays)`` of a block made by :func:`encode_telemetry_block`, checked, without splitting it.

    ``frames`` is (K,) increasing; every array of ``arrays`` (the block's body and its
    per-frame fields) has a leading axis of K. A plain message is a block of one frame.
    For a reader of a full-rate stream: one message, one set of array operations, where
    :func:`split_telemetry_block` makes K messages. Raises :class:`WireError`
    (``shape``/``field``) for an inconsistent block.
    """
    frames = msg.arrays.get("frames")
    if frames is None or "per_frame" not in msg.fields:
        return np.array([msg.frame], dtype=np.int64), {n: a[np.newaxis] for n, a in msg.arrays.items()}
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
    return frames, {n: a for n, a in msg.arrays.items() if n != "frames"}


def split_telemetry_block(msg: TelemetryMsg, count: int | None = None) -> list[TelemetryMsg]:
    """Per-frame messages of a block made by :func:`encode_telemetry_block`; ``[msg]`` for a plain one.

    ``count``: only the first ``count`` frames' messages (the block is checked whole all the same).
    Raises :class:`WireError` (``shape``/``field``) for an inconsistent block.
    """
    if msg.arrays.get("frames") is None or "per_frame" not in msg.fields:
        return [msg]
    frames, _ = telemetry_block_arrays(msg)
    per = msg.fields["per_frame"]
    fields = {key: v for key, v in msg.fields.items() if key != "per_frame"}
    body = [n for n in msg.arrays if n != "frames" and n not in per]
    out = []
    for i, f in enumerate(frames.tolist()[:count]):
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
    """``control/controller``: select the running controller (``lmmse``: the set the loop holds)."""

    type: Literal["controller"] = "controller"
    controller: Literal[SWAPPABLE_KINDS]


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
