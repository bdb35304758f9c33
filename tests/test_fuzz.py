"""Fuzzing every key a running system listens on: no single message stops a service or corrupts the loop.

A whole ``pfc up`` system (bench, fast loop, wind ID, recorder, and ``pfc up``'s
own summary subscriber) runs while a client sends malformed variants
(tests/fuzzing.py) of a real message on every key somebody subscribes to or
answers: slopes, commands, coefficient sets and their acknowledgements, every
telemetry stream, every control query. Afterwards every process is still
there, each rejection was counted, the loop still computes finite commands,
and the run ends with exit status 0 and a readable recording.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, free_port, small_config, wait_until, write_config
from fuzzing import mutants
from services import transport, wire

pytestmark = pytest.mark.timeout(300)

#: telemetry streams a service receives (wind ID: pol; recorder: the recorded ones; pfc up: residual, windid)
_STREAMS = ("residual", "pol", "timing", "state", "commands", "bench", "windid", "watchdog")


def _one(session, key: str, seconds: float = 30.0) -> bytes:
    sub = transport.ring_subscriber(session, key, 4)
    try:
        return wait_until(sub.try_recv, seconds, what=f"a message on {key}").payload.to_bytes()
    finally:
        sub.undeclare()


@pytest.mark.slow  # ~50 s inside the parallel run: run by .ci/run after the default suite
def test_no_malformed_message_on_any_key_stops_a_service_or_reaches_the_mirrors(tmp_path):
    loop = f"fuzz{time.monotonic_ns() % 10**8}"
    port = free_port()
    cfg_d = small_config(port, loop=loop, windid={"frames": 512, "segment_length": 128, "interval_s": 1.0})
    path = write_config(tmp_path / "fuzz.toml", cfg_d)
    out = tmp_path / "fuzz.h5"
    up = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--config", str(path), "--duration", "45", "--record", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        from services.assembly import known_wind_coefficients
        from services.config import load_config

        cfg = load_config(path)
        keys = wire.Keys(loop)
        services = ["fastloop", "bench", "windid", "recorder"]
        with transport.open_session(cfg.zenoh, "fuzzer", hub=False) as s:
            assert transport.wait_for_alive(s, keys, services, timeout_s=90), "the system did not come up"
            before = transport.get_status(s, keys)
            pids = {name: before[name]["pid"] for name in services}
            gain = before["fastloop"]["gain"]
            # seeds: real messages where the system sends them, hand-made where it does not yet
            seeds = {keys.slopes: _one(s, keys.slopes), keys.commands: _one(s, keys.commands)}
            for stream in ("residual", "pol", "timing", "state", "bench"):
                seeds[keys.telemetry(stream)] = _one(s, keys.telemetry(stream))
            seeds[keys.telemetry("commands")] = seeds[keys.telemetry("residual")]
            seeds[keys.telemetry("windid")] = wire.encode_telemetry(
                "windid", 10, controller="integrator", version=-1,
                layers=[{"vx": 0.25, "vy": 0.0, "weight": 1.0}], n_layers=1,
                vibrations=[{"frequency_cycles_per_frame": 0.07, "target": "tip", "rms_nm": 5.0}],
                alias_counts=[], metric=0.9, message="", decision="", published=False,
                identify_s=0.1, design_s=0.01, wall_s=0.2, frames_used=512)
            seeds[keys.telemetry("watchdog")] = wire.encode_telemetry(
                "watchdog", 10, controller="integrator", version=-1,
                reverted_from_controller="pfc", reverted_from_version=3)
            # a set that would be harmless if a variant were accepted (the known wind, a far version)
            seeds[keys.coefficients] = wire.encode_coefficients(known_wind_coefficients(cfg).with_version(10**6))
            seeds[keys.coefficients_ack] = wire.encode_reply(wire.ControlReply(
                request="coefficients", applied=False, reason="fuzz", frame=-1, controller="", version=-1))
            # control queries, seeded with requests that change nothing if a variant is taken
            queries = {
                keys.control("controller"): wire.encode_request(wire.ControllerRequest(controller="integrator")),
                keys.control("gain"): wire.encode_request(wire.ValueRequest(type="gain", value=gain)),
                keys.control("leak"): wire.encode_request(wire.ValueRequest(type="leak", value=before["fastloop"]["leak"])),
                keys.control("loop"): wire.encode_request(wire.LoopRequest(state="close")),
                keys.control("auto"): wire.encode_request(wire.AutoRequest(state="on")),
                keys.control("identify"): wire.encode_request(wire.IdentifyRequest()),
                keys.control("record"): wire.pack({"schema": wire.SCHEMA_VERSION, "type": "record",
                                                   "path": str(tmp_path / "other.h5"), "frames": 10}),
            }
            sent = 0
            for i, (key, seed) in enumerate(seeds.items()):
                pub = transport.declare_publisher(s, key, "control")
                for m in mutants(seed, seed=i, limit=80):
                    pub.put(m)
                    sent += 1
                    time.sleep(0.002)
                pub.undeclare()
            for i, (key, seed) in enumerate(queries.items()):
                for m in mutants(seed, seed=100 + i, limit=25):
                    for _ in s.get(key, payload=m, timeout=3.0):
                        pass
                    sent += 1
            assert sent > 1000

            # every service is still there and answers, with the same pid: nobody died and was restarted
            after = transport.get_status(s, keys, timeout_s=5.0)
            assert {name: after[name]["pid"] for name in services} == pids, after.keys()
            assert up.poll() is None
            fl = after["fastloop"]
            for source in ("slopes", "coefficients", "controller", "gain", "leak", "loop", "auto"):
                assert any(k.startswith(source + ":") for k in fl["rejected"]), (source, fl["rejected"])
            assert any(k.startswith("commands:") for k in after["bench"]["rejected"]), after["bench"]["rejected"]
            assert after["windid"]["rejected_total"] > 0 and after["recorder"]["rejected_total"] > 0
            # the loop goes on computing finite commands from the bench's frames, in lockstep with it
            f0 = fl["frames"]
            wait_until(lambda: transport.get_status(s, keys, "fastloop")["fastloop"]["frames"] > f0 + 100, 30,
                       what="the loop advancing after the fuzzing")
            res = wire.decode_telemetry(_one(s, keys.telemetry("residual")), "residual")
            modes = next(iter(res.arrays.values()))
            assert np.all(np.isfinite(modes)) and float(np.sqrt(np.mean(np.abs(modes) ** 2))) < 1e3
            assert after["fastloop"]["controller"] in ("integrator", "pfc", "dc-lqg")
        text, _ = up.communicate(timeout=120)
    finally:
        if up.poll() is None:
            # SIGTERM: pfc up stops its children (each leads its own process group); SIGKILL would orphan them
            up.terminate()
            try:
                up.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                up.kill()
                up.wait(10)
    assert up.returncode == 0, text
    assert "CRASHED" not in text and "RESTARTED" not in text, text
    assert re.search(r"RMS residual", text), text
    from services.recording import open_recording

    rec = open_recording(out)
    assert len(rec.frames["residual"]) > 100
