"""The wire format: round trips, and every kind of bad message is a WireError with a reason."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest

from services import wire
from services.wire import WireError

N = 16


def _rng():
    return np.random.default_rng(7)


# ----------------------------------------------------------------------------- keys
def test_keys_are_under_the_loop_prefix():
    k = wire.Keys("lab-1")
    assert k.slopes == "pfc/lab-1/wfs/slopes"
    assert k.commands == "pfc/lab-1/dm/commands"
    assert k.telemetry("pol") == "pfc/lab-1/telemetry/pol"
    assert k.control("gain") == "pfc/lab-1/control/gain"
    assert k.status("fastloop") == "pfc/lab-1/status/fastloop"
    assert k.alive("bench") == "pfc/lab-1/alive/bench"
    assert k.coefficients == "pfc/lab-1/control/coefficients"
    assert wire.Keys.last_segment(k.alive("windid")) == "windid"
    for bad in ("", "a/b", "x*", "$y"):
        with pytest.raises(ValueError):
            wire.Keys(bad)
    with pytest.raises(ValueError):
        k.telemetry("a/b")


# ----------------------------------------------------------------------------- arrays
@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.complex128, np.bool_, np.int64])
def test_array_round_trip_is_exact(dtype):
    a = (_rng().normal(size=(3, 5)) * 10).astype(dtype)
    m = wire.encode_array(a)
    assert m["dtype"] == np.dtype(dtype).newbyteorder("<").str or m["dtype"].startswith("|")
    b = wire.decode_array(msgpack.unpackb(msgpack.packb(m)), "a")
    assert b.dtype == a.dtype and b.shape == a.shape
    np.testing.assert_array_equal(a, b)


def test_big_endian_input_goes_out_little_endian():
    a = np.arange(6, dtype=">f8").reshape(2, 3)
    m = wire.encode_array(a)
    assert m["dtype"] == "<f8"
    assert m["data"] == np.arange(6, dtype="<f8").tobytes()
    # a non-contiguous view is sent in C order
    t = np.arange(12.0).reshape(3, 4).T
    np.testing.assert_array_equal(wire.decode_array(wire.encode_array(t), "t"), t)


def test_array_checks():
    good = wire.encode_array(np.zeros((2, 2)))
    cases = [
        ({**good, "dtype": ">f8"}, "dtype"),
        ({**good, "dtype": "O"}, "dtype"),
        ({**good, "shape": [2, 3]}, "shape"),
        ({**good, "shape": [-1, 4]}, "shape"),
        ({**good, "shape": [100000, 100000]}, "shape"),
        ({**good, "data": b"\x00" * 31}, "shape"),
        ({"dtype": "<f8", "shape": [2, 2]}, "field"),
        ({**good, "data": "text"}, "field"),
        ([1, 2], "field"),
    ]
    for m, reason in cases:
        with pytest.raises(WireError) as ei:
            wire.decode_array(m, "x")
        assert ei.value.reason == reason, (m, ei.value)
    with pytest.raises(WireError, match="shape"):
        wire.decode_array(good, "x", shape=(4,))
    nan = wire.encode_array(np.array([1.0, np.nan]))
    with pytest.raises(WireError) as ei:
        wire.decode_array(nan, "x", finite=True)
    assert ei.value.reason == "nonfinite"


# ----------------------------------------------------------------------------- frames
def _patched(payload, layout, **changes) -> bytes:
    """``payload`` with some header fields re-packed (the rest, arrays included, unchanged)."""
    b = bytearray(payload)
    values = dict(zip(layout.fields, layout.header.unpack_from(b)))
    values.update(changes)
    layout.header.pack_into(b, 0, *(values[f] for f in layout.fields))
    return bytes(b)


def test_slopes_round_trip():
    sx, sy = _rng().normal(size=(2, N, N))
    msg = wire.decode_slopes(wire.encode_slopes(42, sx, sy, t_ns=123, epoch=77), N)
    assert (msg.frame, msg.t_ns, msg.epoch) == (42, 123, 77)
    np.testing.assert_array_equal(msg.sx, sx)
    np.testing.assert_array_equal(msg.sy, sy)
    # float32 travels as float32 (half the bytes) and is accepted
    p32 = wire.encode_slopes(1, sx.astype(np.float32), sy.astype(np.float32))
    m32 = wire.decode_slopes(p32, N)
    assert m32.sx.dtype == np.float32 and len(p32) == wire.SLOPES_LAYOUT.size + 2 * N * N * 4
    np.testing.assert_allclose(m32.sy, sy, rtol=1e-6)


def test_slopes_layout_is_the_documented_one():
    """Byte for byte what docs/PROTOCOL.md says, read back with struct and numpy alone."""
    sx = np.arange(N * N, dtype=float).reshape(N, N)
    sy = -sx
    b = bytes(wire.encode_slopes(3, sx, sy, t_ns=2**40 + 5, epoch=11))
    assert struct.unpack_from("<4sHBxI4xqqq", b) == (b"PFCs", wire.SCHEMA_VERSION, 8, N, 11, 3, 2**40 + 5)
    assert wire.SLOPES_LAYOUT.size == 40 and len(b) == 40 + 2 * N * N * 8
    raw = np.frombuffer(b, "<f8", offset=40).reshape(2, N, N)
    np.testing.assert_array_equal(raw[0], sx)
    np.testing.assert_array_equal(raw[1], sy)
    assert wire.frame_header(b) == {"magic": "PFCs", "schema": wire.SCHEMA_VERSION, "dtype": 8, "n": N,
                                    "epoch": 11, "frame": 3, "t_ns": 2**40 + 5}


def test_commands_round_trip_and_layout():
    w = _rng().normal(size=12)
    t = _rng().normal(size=(N, N))
    tt = np.array([1.25, -0.5])
    payload = bytes(wire.encode_commands(9, w, t, tt, t_slopes_ns=5, controller="pfc", version=3, t_ns=8, epoch=2))
    msg = wire.decode_commands(payload, N, 12)
    assert (msg.frame, msg.t_ns, msg.t_slopes_ns, msg.controller, msg.version, msg.epoch) == (9, 8, 5, "pfc", 3, 2)
    np.testing.assert_array_equal(msg.woofer, w)
    np.testing.assert_array_equal(msg.tweeter, t)
    np.testing.assert_array_equal(msg.tip_tilt, tt)
    # the documented layout, read with struct and numpy alone
    head = struct.unpack_from("<4sHBxIIqqqqq16s", payload)
    assert head == (b"PFCc", wire.SCHEMA_VERSION, 8, N, 12, 3, 2, 9, 8, 5, b"pfc" + b"\0" * 13)
    assert wire.COMMANDS_LAYOUT.size == 72 and len(payload) == 72 + (12 + N * N + 2) * 8
    flat = np.frombuffer(payload, "<f8", offset=72)
    assert flat[-2:].tolist() == [1.25, -0.5]  # tip_tilt (tx, ty) last
    np.testing.assert_array_equal(flat[12:12 + N * N].reshape(N, N), t)
    # no coefficient set in force: version -1
    assert wire.decode_commands(wire.encode_commands(1, w, t, tt), N, 12).version == -1


def test_the_fast_loops_encoder_reuses_one_buffer_and_matches_the_plain_one():
    enc = wire.CommandsEncoder(N, 12)
    w, t, tt = _rng().normal(size=12), _rng().normal(size=(N, N)), np.array([0.5, 2.0])
    first = enc.encode(4, w, t, tt, t_slopes_ns=3, controller="lmmse", version=7, t_ns=11, epoch=5)
    assert bytes(first) == bytes(wire.encode_commands(4, w, t, tt, t_slopes_ns=3, controller="lmmse", version=7,
                                                      t_ns=11, epoch=5))
    second = enc.encode(5, 2 * w, t, tt, controller="pfc", t_ns=12, epoch=5)
    assert second is first  # one buffer
    msg = wire.decode_commands(bytes(second), N, 12)
    assert (msg.frame, msg.controller, msg.version) == (5, "pfc", -1)
    np.testing.assert_array_equal(msg.woofer, 2 * w)
    with pytest.raises(ValueError, match="ASCII"):
        enc.encode(6, w, t, tt, controller="a-name-longer-than-16")
    with pytest.raises(ValueError, match="float32 or float64"):
        wire.CommandsEncoder(N, 12, np.int32)


def _bad_slopes_messages():
    sx = np.zeros((N, N))
    good = bytes(wire.encode_slopes(1, sx, sx, epoch=3))
    lay = wire.SLOPES_LAYOUT
    nan = sx.copy()
    nan[3, 4] = np.nan
    inf = sx.copy()
    inf[0, 0] = -np.inf
    yield b"", "garbage"
    yield b"\xc1\xc1\xc1", "garbage"
    yield bytes(range(256)), "garbage"
    yield msgpack.packb({"schema": wire.SCHEMA_VERSION, "type": "slopes"}), "garbage"  # the old map layout
    yield good[:30], "shape"  # a header cut short
    yield good[:-1], "shape"
    yield good + b"\0" * 8, "shape"  # trailing bytes
    yield _patched(good, lay, schema=1), "schema"
    yield _patched(good, lay, schema=3), "schema"
    yield bytes(wire.encode_commands(1, np.zeros(12), sx, np.zeros(2))), "type"
    yield _patched(good, lay, frame=-1), "field"
    yield _patched(good, lay, epoch=-(2**63)), "field"
    yield _patched(good, lay, t_ns=-5), "field"
    yield bytes(wire.encode_slopes(1, np.zeros((N + 2, N + 2)), np.zeros((N + 2, N + 2)))), "shape"
    yield _patched(good, lay, n=N + 2), "shape"  # a header that lies about the grid
    yield _patched(good, lay, dtype=4), "shape"  # float32 announced, float64 bytes
    yield _patched(good, lay, dtype=2), "dtype"
    yield _patched(good, lay, dtype=0), "dtype"
    yield bytes(wire.encode_slopes(1, nan, sx)), "nonfinite"
    yield bytes(wire.encode_slopes(1, sx, inf)), "nonfinite"


_BAD_SLOPES = list(_bad_slopes_messages())


# Ids must not come from the payloads: they hold a timestamp, and pytest-xdist
# workers must collect identical test ids.
@pytest.mark.parametrize(
    "payload,reason", _BAD_SLOPES, ids=[f"{i}-{r}" for i, (_, r) in enumerate(_BAD_SLOPES)]
)
def test_bad_slopes_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(WireError) as ei:
        wire.decode_slopes(payload, N)
    assert ei.value.reason == reason
    assert isinstance(ei.value, ValueError)


def _bad_commands_messages():
    t = np.zeros((N, N))
    good = bytes(wire.encode_commands(1, np.zeros(12), t, np.zeros(2), controller="pfc", version=2))
    lay = wire.COMMANDS_LAYOUT
    w = np.zeros(12)
    w[0] = np.inf
    yield bytes(wire.encode_commands(1, np.zeros(5), t, np.zeros(2))), "shape"  # woofer
    yield bytes(wire.encode_commands(1, np.zeros(12), np.zeros((N + 2, N + 2)), np.zeros(2))), "shape"  # tweeter
    yield good[:-16], "shape"  # tip_tilt missing: never read as a flat mirror
    yield good + b"\0" * 8, "shape"
    yield _patched(good, lay, n_act=11), "shape"
    yield bytes(wire.encode_commands(1, w, t, np.zeros(2))), "nonfinite"
    yield bytes(wire.encode_commands(1, np.zeros(12), t, np.array([0.0, np.nan]))), "nonfinite"
    yield bytes(wire.encode_slopes(1, t, t)), "type"
    yield _patched(good, lay, version=-2), "field"
    yield _patched(good, lay, frame=-1), "field"
    yield _patched(good, lay, t_slopes_ns=-1), "field"
    yield _patched(good, lay, controller=b"p\x01c"), "field"
    yield _patched(good, lay, controller=b"\xffpfc"), "field"
    yield _patched(good, lay, schema=9), "schema"
    yield _patched(good, lay, dtype=16), "dtype"


_BAD_COMMANDS = list(_bad_commands_messages())


@pytest.mark.parametrize(
    "payload,reason", _BAD_COMMANDS, ids=[f"{i}-{r}" for i, (_, r) in enumerate(_BAD_COMMANDS)]
)
def test_bad_commands_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(WireError) as ei:
        wire.decode_commands(payload, N, 12)
    assert ei.value.reason == reason


# ----------------------------------------------------------------------------- telemetry
def test_telemetry_round_trip():
    modes = np.fft.rfft2(_rng().normal(size=(N, N)))
    p = wire.encode_telemetry("residual", 17, controller="pfc", version=4, arrays={"modes": modes}, rms_nm=12.5)
    msg = wire.decode_telemetry(p, "residual")
    assert (msg.stream, msg.frame, msg.controller, msg.version) == ("residual", 17, "pfc", 4)
    assert msg.fields == {"rms_nm": 12.5}
    np.testing.assert_array_equal(msg.arrays["modes"], modes)
    assert msg.arrays["modes"].dtype == np.complex128
    with pytest.raises(WireError):
        wire.decode_telemetry(p, "pol")
    with pytest.raises(ValueError, match="reserved"):
        wire.encode_telemetry("timing", 1, schema=2)


# ----------------------------------------------------------------------------- control
def test_requests_and_replies():
    for req in (
        wire.ControllerRequest(controller="pfc"),
        wire.ValueRequest(type="gain", value=0.3),
        wire.ValueRequest(type="leak", value=0.99),
        wire.LoopRequest(state="open"),
    ):
        assert wire.decode_request(wire.encode_request(req), req.type) == req
    with pytest.raises(WireError) as ei:
        wire.decode_request(wire.encode_request(wire.ValueRequest(type="gain", value=0.3)), "leak")
    assert ei.value.reason == "type"
    for bad in (
        {"schema": wire.SCHEMA_VERSION, "type": "controller", "controller": "magic"},
        {"schema": wire.SCHEMA_VERSION, "type": "gain", "value": float("nan")},
        {"schema": wire.SCHEMA_VERSION, "type": "gain", "value": "high"},
        {"schema": wire.SCHEMA_VERSION, "type": "loop", "state": "open", "extra": 1},
    ):
        with pytest.raises(WireError) as ei:
            wire.decode_request(msgpack.packb(bad), bad["type"])
        assert ei.value.reason == "field"
    with pytest.raises(WireError) as ei:
        wire.decode_request(msgpack.packb({"schema": wire.SCHEMA_VERSION, "type": "reboot"}))
    assert ei.value.reason == "type"
    r = wire.ControlReply(request="controller", applied=True, frame=12, controller="pfc", version=2)
    assert wire.decode_reply(wire.encode_reply(r)) == r


def test_status_round_trip_with_numpy_values():
    s = wire.decode_status(wire.encode_status("bench", {"frame": np.int64(5), "rate": np.float32(2.0), "t": (1, 2)}))
    assert s["service"] == "bench" and s["frame"] == 5 and s["rate"] == 2.0 and s["t"] == [1, 2]


# ----------------------------------------------------------------------------- coefficients
def _coefficient_set(gain: float = 0.3, n: int = 8, version: int = 1):
    from helpers import dc_lqg_by_hand

    return dc_lqg_by_hand(n, gain, version)


def test_coefficients_round_trip_and_file(tmp_path):
    cs = _coefficient_set()
    back = wire.decode_coefficients(wire.encode_coefficients(cs), n=8, delay_frames=2)
    assert (back.version, back.kind, back.n, back.delay_frames, back.source) == (1, "dc-lqg", 8, 2, "test")
    np.testing.assert_array_equal(back.gains, cs.gains)
    np.testing.assert_array_equal(back.controlled, cs.controlled)
    # an accepted set is an immutable value (accepting it again needs no new check) ...
    with pytest.raises(ValueError, match="read-only"):
        back.gains[0, 1, 1] = 0.0
    # ... and its arrays are copies, not views of the payload
    raw = wire.decode_coefficients(wire.encode_coefficients(cs), validate=False)
    raw.gains[0, 1, 1] = 0.0
    path = wire.save_coefficients(tmp_path / "c.msgpack", cs)
    assert path.read_bytes() == wire.encode_coefficients(cs)
    loaded = wire.load_coefficients(path)
    np.testing.assert_array_equal(loaded.alphas, cs.alphas)
    with pytest.raises(FileNotFoundError):
        wire.load_coefficients(tmp_path / "missing")


def test_bad_coefficient_sets_are_rejected():
    cs = _coefficient_set()
    with pytest.raises(WireError, match="grid"):
        wire.decode_coefficients(wire.encode_coefficients(cs), n=16)
    with pytest.raises(WireError, match="delay"):
        wire.decode_coefficients(wire.encode_coefficients(cs), delay_frames=3)
    with pytest.raises(WireError, match="unstable") as ei:
        wire.decode_coefficients(wire.encode_coefficients(_coefficient_set(gain=5.0)), n=8, delay_frames=2)
    assert ei.value.reason == "invalid"
    m = msgpack.unpackb(wire.encode_coefficients(cs))
    bad = dict(m["set"])
    a = cs.gains.copy()
    a[0, 2, 2] = np.nan
    bad["gains"] = wire.encode_array(a)
    with pytest.raises(WireError, match="non-finite"):
        wire.decode_coefficients(msgpack.packb({**m, "set": bad}))
    bad = {k: v for k, v in m["set"].items() if k != "alphas"}
    with pytest.raises(WireError):
        wire.decode_coefficients(msgpack.packb({**m, "set": bad}))
    bad = {**m["set"], "kind": "magic"}
    with pytest.raises(WireError, match="kind"):
        wire.decode_coefficients(msgpack.packb({**m, "set": bad}))
    with pytest.raises(WireError) as ei:
        wire.decode_coefficients(b"\x00garbage")
    assert ei.value.reason == "garbage"


def test_slopes_restamped_in_place_keep_everything_else():
    sx, sy = _rng().normal(size=(2, N, N)).astype(np.float32)
    buf = bytearray(wire.encode_slopes(4, sx, sy, t_ns=1_700_000_000_000_000_000))
    wire.restamp_slopes(buf, 1_800_000_000_123_456_789)
    msg = wire.decode_slopes(bytes(buf), N)
    assert (msg.frame, msg.t_ns) == (4, 1_800_000_000_123_456_789)
    assert msg.sx.dtype == np.float32
    np.testing.assert_array_equal(msg.sx, sx)
    np.testing.assert_array_equal(msg.sy, sy)
    # anything but a slopes message is refused rather than corrupted
    with pytest.raises(ValueError, match="not a slopes message"):
        wire.restamp_slopes(wire.encode_commands(4, np.zeros(2), sx, np.zeros(2)))


def test_telemetry_blocks_split_back_into_frames():
    modes = _rng().normal(size=(3, N, N // 2 + 1)) + 1j * _rng().normal(size=(3, N, N // 2 + 1))
    payload = wire.encode_telemetry_block(
        "pol", [7, 8, 9], controller="pfc", version=4, arrays={"modes": modes},
        per_frame_fields={"rms_nm": np.array([1.0, 2.0, 3.0])},
    )
    parts = wire.split_telemetry_block(wire.decode_telemetry(payload, "pol"))
    assert [(m.frame, m.controller, m.version, m.fields["rms_nm"]) for m in parts] == [
        (7, "pfc", 4, 1.0), (8, "pfc", 4, 2.0), (9, "pfc", 4, 3.0)]
    for m, ref in zip(parts, modes):
        np.testing.assert_array_equal(m.arrays["modes"], ref)
        assert set(m.arrays) == {"modes"}
    # a plain message is its own single part
    one = wire.decode_telemetry(wire.encode_telemetry("pol", 3, arrays={"modes": modes[0]}, rms_nm=1.0))
    assert wire.split_telemetry_block(one) == [one]
    # inconsistent blocks are refused with a reason
    m = msgpack.unpackb(payload)
    m["arrays"]["modes"] = wire.encode_array(modes[:2])
    with pytest.raises(WireError) as ei:
        wire.split_telemetry_block(wire.decode_telemetry(msgpack.packb(m)))
    assert ei.value.reason == "shape"
    m = msgpack.unpackb(payload)
    m["arrays"]["frames"] = wire.encode_array(np.array([7, 7, 9]))
    with pytest.raises(WireError, match="increasing"):
        wire.split_telemetry_block(wire.decode_telemetry(msgpack.packb(m)))
    with pytest.raises(ValueError, match="leading axis"):
        wire.encode_telemetry_block("pol", [1, 2], arrays={"modes": modes})


@pytest.mark.parametrize("value", ["0.3", True, None, [0.3]])
def test_requests_take_numbers_only(value):
    payload = msgpack.packb({"schema": wire.SCHEMA_VERSION, "type": "gain", "value": value})
    with pytest.raises(wire.WireError):
        wire.decode_request(payload, "gain")
    ok = msgpack.packb({"schema": wire.SCHEMA_VERSION, "type": "gain", "value": 1})
    assert wire.decode_request(ok, "gain").value == 1.0


@pytest.mark.parametrize("version", [2**63, 2**64 - 1])
def test_versions_and_frames_beyond_int64_are_refused(version):
    tel = msgpack.unpackb(wire.encode_telemetry("residual", 3))
    tel["version"] = version
    with pytest.raises(wire.WireError, match="version"):
        wire.decode_telemetry(msgpack.packb(tel))
    tel["version"], tel["frame"] = 1, version
    with pytest.raises(wire.WireError, match="frame"):
        wire.decode_telemetry(msgpack.packb(tel))
    cs = msgpack.unpackb(wire.encode_coefficients(_coefficient_set()))
    cs["set"]["version"] = version
    with pytest.raises(wire.WireError, match="version"):
        wire.decode_coefficients(msgpack.packb(cs))


def test_slopes_beyond_the_physical_range_are_refused_with_their_own_reason():
    z = np.zeros((4, 4))
    big = np.full((4, 4), 1.797e308)
    with pytest.raises(wire.WireError) as e:
        wire.decode_slopes(wire.encode_slopes(1, big, z), 4, max_abs=1e4)
    assert e.value.reason == "range"
    nan = z.copy()
    nan[0, 0] = np.nan
    with pytest.raises(wire.WireError) as e:
        wire.decode_slopes(wire.encode_slopes(1, z, nan), 4, max_abs=1e4)
    assert e.value.reason == "nonfinite"
    ok = wire.decode_slopes(wire.encode_slopes(1, z + 9999.0, z), 4, max_abs=1e4)
    assert ok.sx[0, 0] == 9999.0
    assert wire.decode_slopes(wire.encode_slopes(1, big, z), 4).sx[0, 0] == 1.797e308  # no bound asked


def test_windid_and_watchdog_fields_are_checked_for_every_receiver():
    """telemetry/windid's layers and lines are what pfc up's summary and the dashboard index: a layer
    that is not a map, a missing or non-finite velocity, an unknown target, a string for a number are
    all refused at decode (``layers=[1, 2]`` once crashed `pfc up`)."""
    good = dict(layers=[{"vx": 0.25, "vy": -0.1, "metric": 0.9}],
                vibrations=[{"frequency_cycles_per_frame": 0.07, "target": "tip", "rms_nm": 5.0},
                            {"frequency_cycles_per_frame": -0.2, "target": [3, 2], "rms_nm": 1.0}],
                n_layers=1, message="one layer")
    m = wire.decode_telemetry(wire.encode_telemetry("windid", 5, **good), "windid")
    assert m.fields["layers"][0]["vy"] == -0.1 and m.fields["vibrations"][1]["target"] == [3, 2]
    assert m.fields["published"] is False  # absent fields take their documented defaults
    bad = [dict(layers=[1, 2]), dict(layers=[{"vx": 0.1}]), dict(layers=[{"vx": float("nan"), "vy": 0.0}]),
           dict(layers=[{"vx": 0.1, "vy": 0.0}] * 17), dict(metric="0.9"), dict(published=1),
           dict(vibrations=[{"frequency_cycles_per_frame": 0.07, "target": "focus", "rms_nm": 1.0}]),
           dict(vibrations=[{"frequency_cycles_per_frame": 0.7, "target": "tip", "rms_nm": 1.0}]),
           dict(unknown_field=3)]
    for fields in bad:
        with pytest.raises(wire.WireError) as e:
            wire.decode_telemetry(wire.encode_telemetry("windid", 5, **fields), "windid")
        assert e.value.reason == "field" and "telemetry/windid" in str(e.value), fields
    with pytest.raises(wire.WireError, match="reverted_from_version"):
        wire.decode_telemetry(wire.encode_telemetry("watchdog", 5, reverted_from_controller="pfc",
                                                    reverted_from_version="3"), "watchdog")


# --------------------------------------------------------------------------- telemetry/windid
def _windid(arrays=None, **over):
    fields = dict(layers=[{"vx": 0.25, "vy": 0.0, "metric": 1.0, "alpha_magnitude": 0.999,
                           "power_fraction": 1.0, "n_matched": 560, "n_possible": 560}],
                  n_layers=1, metric=1.0, message="found 1 layer", decision="published version 3", published=True,
                  identify_s=0.3, design_s=0.05, wall_s=0.4, frames_used=4096, alias_counts=[448],
                  vibrations=[{"frequency_cycles_per_frame": 0.23, "target": [6, 4], "rms_nm": 5.0,
                               "alpha_magnitude": 0.997, "line": 0},
                              {"frequency_cycles_per_frame": 0.07, "target": "tip", "rms_nm": 4.6}])
    fields.update(over)
    if arrays is None:
        v = np.linspace(-1, 1, 51)
        m = np.full((51, 51), 0.1, np.float32)
        m[25, 31] = 1.0
        m[0, 0] = np.nan  # not evaluated there
        arrays = {"metric_map": m, "metric_vx_subap_per_frame": v, "metric_vy_subap_per_frame": v}
    return wire.encode_telemetry("windid", 4095, controller="pfc", version=3, arrays=arrays, **fields)


def test_windid_telemetry_with_its_metric_map_round_trips():
    msg = wire.decode_telemetry(_windid(), "windid")
    m = msg.arrays["metric_map"]
    assert m.dtype == np.float32 and m.shape == (51, 51) and m[25, 31] == 1.0 and np.isnan(m[0, 0])
    assert msg.arrays["metric_vx_subap_per_frame"][31] == pytest.approx(0.24)
    assert msg.fields["vibrations"][0]["target"] == [6, 4] and msg.fields["alias_counts"] == [448]
    plain = wire.decode_telemetry(_windid(arrays={}), "windid")  # a result without a map (a failed fit)
    assert plain.arrays == {}


_V = np.linspace(-1, 1, 51)


@pytest.mark.parametrize("arrays, over, reason, text", [
    ({"metric_map": np.zeros((51, 51), np.float32)}, {}, "field", "needs all of"),
    ({"metric_map": np.zeros((65, 65), np.float32), "metric_vx_subap_per_frame": np.arange(65.0),
      "metric_vy_subap_per_frame": np.arange(65.0)}, {}, "shape", "at most 64"),
    ({"metric_map": np.zeros((51, 50), np.float32), "metric_vx_subap_per_frame": _V,
      "metric_vy_subap_per_frame": _V}, {}, "shape", "do not match"),
    ({"metric_map": np.full((51, 51), 1.5, np.float32), "metric_vx_subap_per_frame": _V,
      "metric_vy_subap_per_frame": _V}, {}, "invalid", r"\[0, 1\]"),
    ({"metric_map": np.full((51, 51), np.inf, np.float32), "metric_vx_subap_per_frame": _V,
      "metric_vy_subap_per_frame": _V}, {}, "invalid", r"\[0, 1\]"),
    ({"metric_map": np.zeros((51, 51), np.float32), "metric_vx_subap_per_frame": _V[::-1].copy(),
      "metric_vy_subap_per_frame": _V}, {}, "invalid", "increasing"),
    ({"metric_map": np.zeros((51, 51), np.int32), "metric_vx_subap_per_frame": _V,
      "metric_vy_subap_per_frame": _V}, {}, "dtype", "float"),
])
def test_a_bad_windid_metric_map_is_refused_naming_the_array(arrays, over, reason, text):
    with pytest.raises(wire.WireError, match=text) as info:
        wire.decode_telemetry(_windid(arrays=arrays, **over), "windid")
    assert info.value.reason == reason
