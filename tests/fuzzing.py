"""Malformed variants of the project's wire messages, for the fuzz tests (tests/test_fuzz.py).

:func:`mutants` turns one valid message into a deterministic list of broken
ones: raw-byte damage (empty, garbage, truncated, trailing junk, flipped
bytes), every top-level field deleted or replaced by a value of the wrong type
or an out-of-range number, every array map given a wrong dtype, shape or
length, nested maps broken the same way one level down, and unknown fields
added. Frame messages (slopes, commands: a fixed binary header and raw arrays,
``services.wire.FrameLayout``) get every header field set to boundary and
wrong values, a wrong length, and non-finite or absurd array values. Nothing
here knows what a field means: the generator works from the message's own
structure (the msgpack map, or the layout's field list), so a field added to
the protocol is fuzzed without touching this file.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Iterator

import msgpack
import numpy as np

from services import wire

#: values that are wrong for most fields: wrong types, absurd or out-of-range numbers
BAD_VALUES: tuple = (
    None, True, False, "x", "", -1, 0, 2**63 - 1, -(2**63), 2**64 - 1, 1e308, -1e308,
    float("nan"), float("inf"), [], [1, 2], {}, {"a": 1}, b"\x00\x01",
)

#: wrong contents for an array map ``{"dtype", "shape", "data"}``
BAD_ARRAY_FIELDS: dict[str, tuple] = {
    "dtype": ("<U4", "|O", "<c32", "float64", "", 7, None),
    "shape": ([-1], [10**9, 10**9], [2, "a"], [], "36", None, [2**63 - 1]),
    "data": (b"", b"\x00" * 7, "text", None, 12),
}


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _is_array_map(v) -> bool:
    return isinstance(v, dict) and {"dtype", "shape", "data"} <= set(v)


def _raw_damage(payload: bytes, rng: random.Random) -> Iterator[bytes]:
    yield b""
    yield b"\xc1"  # a byte msgpack never uses
    yield bytes(rng.getrandbits(8) for _ in range(64))
    yield payload[: len(payload) // 2]  # truncated
    yield payload[:-1]
    yield payload + b"\x00junk"  # trailing data
    yield _pack([1, 2, 3])  # not a map
    yield _pack("a string")
    for _ in range(4):  # a few flipped bytes inside the header (where the field names are)
        b = bytearray(payload)
        i = rng.randrange(min(len(b), 96))
        b[i] ^= 1 << rng.randrange(8)
        yield bytes(b)


def _map_mutants(m: dict, depth: int) -> Iterator[dict]:
    for key in list(m):
        rest = {k: v for k, v in m.items() if k != key}
        yield rest  # field missing
        for bad in BAD_VALUES:
            yield {**m, key: bad}
        v = m[key]
        if _is_array_map(v):
            for field, bads in BAD_ARRAY_FIELDS.items():
                for bad in bads:
                    yield {**m, key: {**v, field: bad}}
            yield {**m, key: {k: x for k, x in v.items() if k != "data"}}
        elif isinstance(v, dict) and depth > 0:
            for inner in _map_mutants(v, depth - 1):
                yield {**m, key: inner}
        elif isinstance(v, list) and v and depth > 0:
            yield {**m, key: v * 50}  # too many
            if isinstance(v[0], dict):
                for inner in _map_mutants(v[0], depth - 1):
                    yield {**m, key: [inner, *v[1:]]}
    yield {**m, "unexpected_field": 1}
    yield {**m, 1: "an integer key"}


#: values for an integer header field of a frame message (each is tried where its struct code holds it)
BAD_HEADER_INTS: tuple = (0, 1, -1, 2, 3, 7, 255, 2**15, 2**16 - 1, 2**31, 2**32 - 1, 2**63 - 1, -(2**63))
#: values written into a frame message's arrays
BAD_ARRAY_VALUES: tuple = (float("nan"), float("inf"), -float("inf"), 1e30, 3.0e38, 1.797e308)


def _frame_mutants(payload: bytes, layout: wire.FrameLayout, rng: random.Random) -> Iterator[bytes]:
    values = dict(zip(layout.fields, layout.header.unpack_from(payload)))
    codes = [c for c in layout.header.format.lstrip("<") if c != "x"]
    for field, code in zip(layout.fields, codes):
        candidates = ([b"PFCx", b"\0\0\0\0", wire.COMMANDS_LAYOUT.magic, wire.SLOPES_LAYOUT.magic]
                      if field == "magic" else
                      [b"\xff" * 16, b"p\x00fc", b"", b"a" * 16] if code.endswith("s") else BAD_HEADER_INTS)
        for bad in candidates:
            try:
                head = layout.header.pack(*(bad if f == field else values[f] for f in layout.fields))
            except struct.error:
                continue  # does not fit the field: nobody can send it
            yield head + payload[layout.size:]
    for cut in (layout.size - 1, layout.size, len(payload) - 8, len(payload) - 1):
        yield payload[:cut]
    yield payload + b"\0" * 8
    dtype = np.dtype("<f4") if values["dtype"] == 4 else np.dtype("<f8")
    count = (len(payload) - layout.size) // dtype.itemsize
    for bad in BAD_ARRAY_VALUES:
        arr = np.frombuffer(payload, dtype, count, offset=layout.size).copy()
        with np.errstate(over="ignore"):
            arr[rng.randrange(count)] = bad
        yield payload[:layout.size] + arr.tobytes()


def mutants(payload: bytes, *, seed: int = 0, depth: int = 2, limit: int | None = None) -> list[bytes]:
    """Broken variants of the valid msgpack message ``payload`` (deterministic for a ``seed``).

    Parameters
    ----------
    payload : bytes
        A valid message (what a service really sends).
    seed : int
        Seed of the random parts (garbage bytes, which bytes are flipped).
    depth : int
        How many levels of nested maps and lists are broken too.
    limit : int, optional
        Keep at most this many (a deterministic sample).
    """
    rng = random.Random(seed)
    out = list(_raw_damage(payload, rng))
    layout = wire.FRAME_LAYOUTS.get(bytes(payload[:4]))
    if layout is not None:
        out.extend(_frame_mutants(payload, layout, rng))
        return rng.sample(out, limit) if limit is not None and len(out) > limit else out
    m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    if isinstance(m, dict):
        for variant in _map_mutants(m, depth):
            try:
                out.append(_pack(variant))
            except (OverflowError, TypeError, ValueError):
                continue  # not expressible in msgpack: nobody can send it
    if limit is not None and len(out) > limit:
        out = rng.sample(out, limit)
    return out
