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
    from pfc_core import kalman
    from pfc_core.coefficients import WindLayer

    model = kalman.frozen_flow_model(N, np.full((N, N // 2 + 1), 100.0), 1.0, [WindLayer((0.25, 0.0), 1.0)])
    return kalman.design_pfc(model, 2, version=version, source="test")


def _pump(session, keys, stop: threading.Event, cs):
    from services import transport, wire

    pubs = {s: transport.declare_publisher(session, keys.telemetry(s), "telemetry") for s in ("residual", "pol", "timing")}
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
    from services.recorder_service import RecordRequest, encode_record_request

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
