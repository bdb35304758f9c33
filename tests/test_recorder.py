"""The recorder service: a real process, real Zenoh, a real HDF5 file.

The test process is the hub and plays the fast loop: it publishes telemetry
whose content is a known function of the frame number (so alignment can be
checked value by value) and a coefficient set that comes into force at a
known frame; `pfc record --frames N FILE` then asks the running recorder for
a recording and must print its summary and exit 0.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import REPO, free_port, small_config, wait_until, write_config

N = 8
SWITCH = 300  # first frame with the coefficient set in force


@pytest.fixture
def hub(tmp_path):
    from services import transport, wire
    from services.config import load_config

    cfg = small_config(free_port(), loop=f"rec{time.monotonic_ns() % 10**8}",
                       system={"grid_size": N, "pupil_diameter_subap": float(N)})
    cfg["zenoh"]["hub"] = "pytest"
    path = write_config(tmp_path / "rec.toml", cfg)
    c = load_config(path)
    session = transport.open_session(c.zenoh, "pytest")  # this process listens
    yield path, c, session, wire.Keys(c.zenoh.loop)
    session.close()


def _coefficients(version: int):
    from helpers import pfc_set

    return pfc_set(N, version=version)


def _pump(session, keys, stop: threading.Event, cs):
    from services import transport, wire

    pubs = _publishers(session, keys)
    pub_cs = transport.declare_publisher(session, keys.coefficients, "control")
    f = 0
    while not stop.is_set():
        version = cs.version if f >= SWITCH else -1
        kind = "pfc" if f >= SWITCH else "integrator"
        if f == SWITCH - 50:
            pub_cs.put(wire.encode_coefficients(cs))
        modes = np.full((N, N // 2 + 1), f, dtype=np.complex64) + 1j
        pubs["residual"].put(wire.encode_telemetry("residual", f, controller=kind, version=version,
                                                   arrays={"modes": modes}, rms_nm=float(f)))
        pubs["pol"].put(wire.encode_telemetry("pol", f, controller=kind, version=version, arrays={"modes": 2 * modes}))
        pubs["timing"].put(wire.encode_telemetry("timing", f, controller=kind, version=version,
                                                 step_us=10.0 + f, recv_to_publish_us=0.5 * f))
        f += 1
        time.sleep(0.001)


def test_recording_requested_over_zenoh_is_aligned_by_frame_with_the_coefficients(hub, procs, tmp_path):
    from services import transport
    from services.recording import open_recording

    path, cfg, session, keys = hub
    procs.start("serve", "recorder", "--config", str(path), name="recorder")
    assert transport.wait_for_alive(session, keys, ["recorder"], timeout_s=20)
    cs = _coefficients(version=7)
    stop = threading.Event()
    th = threading.Thread(target=_pump, args=(session, keys, stop, cs), daemon=True)
    th.start()
    try:
        out = tmp_path / "run.h5"
        frames = 600
        r = subprocess.run(
            [sys.executable, "-m", "services.cli", "record", "--frames", str(frames), "--config", str(path), str(out)],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )
        assert r.returncode == 0, r.stdout + r.stderr
        assert "recorded frames" in r.stdout
        st = transport.get_status(session, keys, "recorder")["recorder"]
    finally:
        stop.set()
        th.join(5)
    rec = open_recording(out)
    f_res, res = rec.stream("residual")
    assert len(f_res) == frames
    # every stream holds the same contiguous frames, row by row
    for name in ("pol", "timing", "residual.fields", "coefficient_version"):
        np.testing.assert_array_equal(rec.frames[name], f_res)
    np.testing.assert_array_equal(np.diff(f_res), 1)
    # content belongs to its frame (an off-by-one or mixed-up stream would show here)
    np.testing.assert_allclose(res.real[:, 0, 0], f_res)
    np.testing.assert_allclose(rec.data["pol"].real[:, 3, 2], 2 * f_res)
    cols = rec.stream_attrs["timing"]["layout"].split(",")
    np.testing.assert_allclose(rec.data["timing"][:, cols.index("step_us")], 10.0 + f_res)
    np.testing.assert_allclose(rec.data["residual.fields"][:, 0], f_res)
    # the version in force per frame, and the set itself, stored
    v = rec.data["coefficient_version"]
    np.testing.assert_array_equal(v, np.where(f_res >= SWITCH, 7, -1))
    if f_res[-1] >= SWITCH:
        assert set(rec.coefficients) == {7}
        stored = rec.coefficients[7]
        np.testing.assert_allclose(stored.gains, cs.gains)
        np.testing.assert_allclose(stored.alphas, cs.alphas)
    assert rec.config().zenoh.loop == cfg.zenoh.loop  # the configuration text travels with the data
    assert rec.metadata["dropped"] == {"residual": 0, "pol": 0, "timing": 0}
    assert st["last_recording"]["state"] == "done"
    assert st["streams"]["residual"]["received"] >= frames


def test_bad_record_requests_are_refused_and_the_recorder_keeps_serving(hub, procs, tmp_path):
    from services import transport, wire
    from services.wire import RecordRequest, encode_request as encode_record_request

    path, cfg, session, keys = hub
    procs.start("serve", "recorder", "--config", str(path), name="recorder")
    assert transport.wait_for_alive(session, keys, ["recorder"], timeout_s=20)
    key = keys.control("record")

    def ask(payload):
        replies = transport.query(session, key, payload, timeout_s=3.0)
        assert replies, "no reply from the recorder"
        return wire.decode_reply(replies[0][1])

    for garbage in (b"\x00garbage", wire.pack({"schema": 99, "type": "record"}),
                    wire.pack({"schema": wire.SCHEMA_VERSION, "type": "record", "path": "x.h5", "frames": -3})):
        r = ask(garbage)
        assert not r.applied and r.reason
    r = ask(encode_record_request(RecordRequest(path=str(tmp_path / "no" / "such" / "dir.h5"), frames=10)))
    assert not r.applied and "does not exist" in r.reason
    st = transport.get_status(session, keys, "recorder")["recorder"]
    assert st["state"] == "running" and st["rejected_total"] >= 3
    wait_until(lambda: "recorder" in transport.alive_services(session, keys, 0.5), timeout_s=5, what="recorder alive")


def test_drops_are_frame_gaps_of_the_per_frame_streams_only():
    from services.recorder_service import _StreamStats

    per_frame = _StreamStats(step=10)  # e.g. residual at decimation 10
    for frame in (0, 10, 40, 50):
        per_frame.see(frame)
    assert per_frame.dropped == 2 and per_frame.received == 4
    batched = _StreamStats(step=0)  # the bench's latency batches, the wind ID's results
    for frame in (63, 127, 4000):
        batched.see(frame)
    assert batched.dropped == 0 and batched.received == 3 and batched.last_frame == 4000


def test_a_stream_restarts_only_on_consecutive_frames_of_a_new_epoch():
    """One sample of another epoch (a forged or stray one) is refused and moves nothing; consecutive
    samples of a new epoch (a restarted bench) re-anchor the stream there, counted as a resync."""
    from services.recorder_service import RESYNC_SAMPLES, _StreamStats

    st = _StreamStats(step=10)
    for frame in (100, 110, 120):
        assert st.see(frame, 7) == 0
    assert st.see(0, 99) is None and st.rejected == 1 and st.last_frame == 120 and st.epoch == 7
    assert st.see(130, 7) == 0  # the real stream goes on
    got = [st.see(frame, 8) for frame in range(0, 10 * RESYNC_SAMPLES + 10, 10)]
    assert got[: RESYNC_SAMPLES - 1] == [None] * (RESYNC_SAMPLES - 1) and got[RESYNC_SAMPLES - 1:] == [0, 0]
    assert st.epoch == 8 and st.resyncs == 1 and st.dropped == 0
    assert st.see(140, 7) is None  # the old run's stragglers are refused now


# --------------------------------------------------------------------------- robustness
def _put_frame(pubs, wire, f, *, version=-1, skip=()):
    modes = np.full((N, N // 2 + 1), f, dtype=np.complex128) + 1j
    if "residual" not in skip:
        pubs["residual"].put(wire.encode_telemetry("residual", f, controller="integrator", version=version,
                                                   arrays={"modes": modes}, rms_nm=float(f)))
    if "pol" not in skip:
        pubs["pol"].put(wire.encode_telemetry("pol", f, controller="integrator", version=version,
                                              arrays={"modes": 2 * modes}))
    if "timing" not in skip:
        pubs["timing"].put(wire.encode_telemetry("timing", f, controller="integrator", version=version, step_us=1.0 * f))


def _recorder_status(session, keys) -> dict:
    from services import transport

    return transport.get_status(session, keys, "recorder").get("recorder", {})


def _finished(st: dict) -> bool:
    """Whether the recorder's status says its last recording ended (done or failed)."""
    return st.get("last_recording", {}).get("state") in ("done", "failed")


def _publishers(session, keys):
    """Publishers that block instead of dropping: every frame put reaches the recorder, so each
    gap the recorder reports is one the test made (a loaded machine cannot add any)."""
    import zenoh

    return {s: session.declare_publisher(keys.telemetry(s), congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE)
            for s in ("residual", "pol", "timing")}


def test_bad_frame_numbers_and_versions_are_rejected_and_gaps_reported(hub, procs, tmp_path):
    """Real puts from this session: a frame 10**15, a version beyond int64 and a 5-frame hole in pol."""
    from services import transport, wire
    from services.recording import open_recording

    path, cfg, session, keys = hub
    out = tmp_path / "bad.h5"
    frames = 400
    procs.start("serve", "recorder", "--config", str(path), "--output", str(out), "--frames", str(frames),
                "--precision", "double", name="recorder")
    assert transport.wait_for_alive(session, keys, ["recorder"], timeout_s=20)
    pubs = _publishers(session, keys)
    big = 2**31  # did not fit the old int32 version dataset: a legal version, recorded as is
    f = 0
    st = {}
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        _put_frame(pubs, wire, f, version=big if f == 150 else -1, skip=("pol",) if 200 <= f < 205 else ())
        if f == 120:  # far outside the window: must neither end nor truncate the recording
            pubs["pol"].put(wire.encode_telemetry("pol", 10**15, arrays={"modes": np.zeros((N, N // 2 + 1), np.complex64)}))
            pubs["residual"].put(wire.encode_telemetry("residual", 10**15, arrays={"modes": np.zeros((N, N // 2 + 1), np.complex64)}))
        if f == 130:  # a version outside int64 (msgpack carries it as uint64)
            pubs["timing"].put(wire.encode_telemetry("timing", f, version=2**63 + 5, step_us=0.0))
        f += 1
        time.sleep(0.001)
        if f % 50 == 0:
            st = _recorder_status(session, keys)
            if _finished(st):
                break
    assert st["last_recording"]["state"] == "done", st
    rec = open_recording(out)
    assert rec.closed
    f_res, res = rec.stream("residual")
    f_pol, pol = rec.stream("pol")
    assert len(f_res) == frames and np.all(np.diff(f_res) == 1)
    assert f_res[-1] < 10**6 and f_pol[-1] < 10**6
    assert res.dtype == np.complex128  # --precision double
    np.testing.assert_allclose(pol.real[:, 0, 0], 2 * f_pol)
    hole = np.arange(200, 205)
    assert not np.isin(hole, f_pol).any()
    assert len(f_pol) == frames - hole.size
    np.testing.assert_array_equal(rec.gaps["pol"], [[200, 5]])
    assert rec.gaps["residual"].shape == (0, 2)
    v = rec.data["coefficient_version"]
    np.testing.assert_array_equal(v, np.where(f_res == 150, big, -1))
    assert rec.metadata["dropped"] == {"residual": 0, "pol": 5, "timing": 0}
    assert rec.metadata["gaps"]["pol"] == 1
    assert rec.metadata["rejected"]["pol"] == 1 and rec.metadata["rejected"]["residual"] == 1
    assert rec.metadata["rejected"]["timing"] == 1
    assert st["recording_frames_dropped"] == 5 and st["recording_gaps"] == 1
    assert st["recording_frames_rejected"] == 3 and st["recording_failures"] == 0
    assert st["streams"]["pol"]["rejected"] == 1


def test_kill_9_leaves_a_file_readable_up_to_the_last_flush(hub, procs, tmp_path):
    """A real recorder process, SIGKILLed mid-recording: the file opens and holds every flushed frame."""
    from services import transport, wire
    from services.recording import open_recording

    path, cfg, session, keys = hub
    text = path.read_text() + "\n[recorder]\nflush_interval_s = 0.2\nchunk_frames = 64\ncompression = \"gzip\"\n"
    path.write_text(text)
    out = tmp_path / "killed.h5"
    p = procs.start("serve", "recorder", "--config", str(path), "--output", str(out), name="recorder")
    assert transport.wait_for_alive(session, keys, ["recorder"], timeout_s=20)
    pubs = _publishers(session, keys)
    f, on_disk = 0, {}
    while min(on_disk.values(), default=0) < 1500 and f < 120000:
        _put_frame(pubs, wire, f)
        f += 1
        time.sleep(0.001)
        if f % 100 == 0:
            st = transport.get_status(session, keys, "recorder").get("recorder", {})
            on_disk = st.get("recording", {}).get("rows_on_disk", {})
    assert min(on_disk.values()) >= 1500, on_disk
    for _ in range(100):  # the recorder is mid-stream (buffering, writing) when it dies
        _put_frame(pubs, wire, f)
        f += 1
        time.sleep(0.001)
    p.kill()  # SIGKILL: no handler, no close
    p.wait(10)
    rec = open_recording(out)
    assert not rec.closed
    for name in ("residual", "pol", "timing", "coefficient_version"):
        fr = rec.frames[name]
        assert len(fr) >= on_disk[name], (name, len(fr), on_disk)  # everything reported flushed is there
        assert fr[0] <= 50 and len(fr) <= f  # from the start of the stream, nothing invented
        np.testing.assert_array_equal(np.diff(fr), 1)
    f_pol, pol = rec.stream("pol")
    np.testing.assert_allclose(pol.real[:, 1, 1], 2 * f_pol)
    f_res, res = rec.stream("residual")
    np.testing.assert_allclose(res.real[:, 0, 0], f_res)
    assert res.dtype == np.complex64  # the default single precision


def test_a_recording_that_never_starts_is_reported_in_file_and_status(hub, procs, tmp_path):
    from services import transport
    from services.recording import open_recording

    path, cfg, session, keys = hub
    path.write_text(path.read_text() + "\n[recorder]\nstart_timeout_s = 1.0\n")
    out = tmp_path / "never.h5"
    procs.start("serve", "recorder", "--config", str(path), "--output", str(out), "--frames", "100", name="recorder")
    assert transport.wait_for_alive(session, keys, ["recorder"], timeout_s=20)
    st = wait_until(lambda: (s := transport.get_status(session, keys, "recorder").get("recorder", {}))
                    .get("recording_failures") and s, timeout_s=20, what="the failure in the status")
    assert st["recording_failures"] == 1 and "no telemetry" in st["recording_last_error"]
    assert st["last_recording"]["state"] == "failed"
    rec = open_recording(out)
    assert rec.metadata["state"] == "failed" and "no telemetry" in rec.metadata["error"]
    assert rec.streams == []


def test_pol_blocks_are_recorded_frame_for_frame_as_single_frames_are(hub, procs, tmp_path):
    """POL in blocks of 8 frames (as the telemetry publisher sends it): every frame's modes and per-frame
    field land in its own row, the scalar fields beside them, a block with a hole inside and a block
    that never came are gaps, the version changes at a block's start, and the recording ends mid-block."""
    import zenoh

    from services import transport, wire
    from services.recording import open_recording

    path, cfg, session, keys = hub
    out = tmp_path / "blocks.h5"
    frames = 397  # not a multiple of 8: the last block crosses the recording's end
    procs.start("serve", "recorder", "--config", str(path), "--output", str(out), "--frames", str(frames),
                "--streams", "pol", "timing", "--precision", "double", name="recorder")
    assert transport.wait_for_alive(session, keys, ["recorder"], timeout_s=20)
    pubs = {s: session.declare_publisher(keys.telemetry(s), congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE) for s in ("pol", "timing")}
    switch, hole, lost = 304, 203, range(240, 248)

    def modes_of(f):
        return np.full((N, N // 2 + 1), 2 * f, dtype=np.complex128) + 1j

    st, b = {}, 0
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        block = [f for f in range(8 * b, 8 * b + 8) if f != hole and f not in lost]
        version = 7 if block and block[0] >= switch else -1
        if block:
            pubs["pol"].put(wire.encode_telemetry_block(
                "pol", np.array(block), controller="pfc" if version >= 0 else "integrator", version=version,
                arrays={"modes": np.stack([modes_of(f) for f in block])},
                per_frame_fields={"rms_nm": 0.5 * np.array(block, float)}, gain=0.25))
        for f in range(8 * b, 8 * b + 8):
            pubs["timing"].put(wire.encode_telemetry("timing", f, version=version, step_us=1.0 * f))
        b += 1
        time.sleep(0.008)
        if b % 8 == 0:
            st = _recorder_status(session, keys)
            if _finished(st):
                break
    assert st["last_recording"]["state"] == "done", st
    rec = open_recording(out)
    f_tim, _ = rec.stream("timing")
    f_pol, pol = rec.stream("pol")
    f_fields, fields = rec.stream("pol.fields")
    first = int(f_tim[0])
    assert f_tim.size == frames and f_tim[-1] == first + frames - 1
    expected = np.array([f for f in range(first, first + frames) if f != hole and f not in lost])
    np.testing.assert_array_equal(f_pol, expected)
    np.testing.assert_array_equal(f_fields, expected)
    np.testing.assert_allclose(pol[:, 0, 0], 2 * expected + 1j)
    cols = rec.stream_attrs["pol.fields"]["layout"].split(",")
    np.testing.assert_allclose(fields[:, cols.index("rms_nm")], 0.5 * expected)
    np.testing.assert_allclose(fields[:, cols.index("gain")], 0.25)
    gaps = [g for g in rec.gaps["pol"].tolist() if g[0] >= first]
    assert gaps == [[hole, 1], [lost.start, len(lost)]], rec.gaps["pol"]
    assert rec.metadata["dropped"]["pol"] == 1 + len(lost)
    v = rec.data["coefficient_version"]
    f_lead = rec.frames["coefficient_version"]
    np.testing.assert_array_equal(v, np.where(f_lead >= switch, 7, -1))
    # no recording any more: blocks still count in the stream's statistics, frame for frame
    def pol_stats_at(last):
        return wait_until(lambda: (x := transport.get_status(session, keys, "recorder")["recorder"]["streams"]["pol"])
                          ["last_frame"] == last and x, 20, what=f"frame {last} in the recorder's statistics")

    before = pol_stats_at(8 * b - 1)
    for _ in range(5):
        block = np.arange(8 * b, 8 * b + 8)
        pubs["pol"].put(wire.encode_telemetry_block(
            "pol", block, controller="pfc", version=7, arrays={"modes": np.stack([modes_of(f) for f in block])},
            per_frame_fields={"rms_nm": 0.5 * block.astype(float)}, gain=0.25))
        b += 1
    after = pol_stats_at(8 * b - 1)
    assert after["received"] - before["received"] == 40 and after["dropped"] == before["dropped"], (before, after)
