"""docs/PROTOCOL.md documents every field the services actually send.

A small real system (bench, fast loop, wind ID, recorder as processes over
Zenoh on loopback) runs; one message of every key expression and every
telemetry stream is captured, plus every service's status reply, the replies
to the control queries and a running recording's summary. Each top-level
field must appear in the PROTOCOL.md table for that message (tables headed
``#### fields: <id>``). The parser is checked on its own first, so a test
that finds "everything documented" is not one that reads nothing.
"""

from __future__ import annotations

import os
import re
import time

import msgpack
import pytest

from conftest import REPO, free_port, small_config, wait_until, write_config

DOC = REPO / "docs" / "PROTOCOL.md"


def documented_fields(text: str) -> dict[str, set[str]]:
    """``id -> field names`` from every ``#### fields: <id>`` heading and the table under it.

    The field names are the backticked names in the first column of the table;
    a cell may list several (``a``, ``b``).
    """
    out: dict[str, set[str]] = {}
    current = None
    for line in text.splitlines():
        m = re.match(r"^#{2,5}\s+fields:\s+`?([^`\s]+)`?\s*$", line)
        if m:
            current = m.group(1)
            out.setdefault(current, set())
            continue
        if current is None:
            continue
        if line.startswith("#"):
            current = None
            continue
        if line.startswith("|"):
            first = line.strip("|").split("|")[0]
            out[current].update(re.findall(r"`([^`]+)`", first))
    return out


def test_the_parser_reads_tables_under_field_headings():
    text = "#### fields: x\n\n| field | t |\n|---|---|\n| `a`, `b` | int |\n| `c` | str |\n\n## other\n| `d` | |\n"
    assert documented_fields(text) == {"x": {"a", "b", "c"}}
    doc = documented_fields(DOC.read_text())
    for key in ("slopes", "commands", "telemetry", "telemetry/residual", "telemetry/windid", "status",
                "status/fastloop", "status/windid", "status/recorder", "reply", "record", "coefficients",
                "request/calibrate", "calibration", "calibration.arrays"):
        assert doc.get(key), f"PROTOCOL.md has no field table for {key}"


def _undocumented(doc: dict[str, set[str]], ids: tuple[str, ...], fields) -> set[str]:
    known = set().union(*(doc.get(i, set()) for i in ids))
    return set(fields) - known


@pytest.mark.slow  # a whole system until the wind ID publishes: ~15 s
@pytest.mark.timeout(120)
def test_every_field_the_services_send_is_documented(tmp_path, procs):
    from services import transport, wire
    from services.config import load_config
    from services.wire import RecordRequest, encode_request as encode_record_request

    port = free_port()
    cfg_d = small_config(port, loop=f"doc{os.getpid()}",
                         windid={"frames": 128, "segment_length": 32, "interval_s": 0.2})
    path = write_config(tmp_path / "doc.toml", cfg_d)
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    for name in ("fastloop", "bench", "windid", "recorder"):
        procs.start("serve", name, "--config", str(path), name=name)
    session = transport.open_session(cfg.zenoh, "pytest", hub=False)
    captured: dict[str, dict] = {}

    def on_sample(sample):
        key = str(sample.key_expr)[len(keys.prefix) + 1:]
        if key not in captured:
            payload = sample.payload.to_bytes()
            try:
                layout = wire.FRAME_LAYOUTS.get(payload[:4])
                if layout is not None:  # a frame message: its header fields and its arrays
                    captured[key] = {**wire.frame_header(payload), **dict.fromkeys(layout.arrays)}
                else:
                    captured[key] = msgpack.unpackb(payload, raw=False)
            except Exception:  # noqa: BLE001 - a foreign payload is not ours to document
                pass

    sub = session.declare_subscriber(f"{keys.prefix}/**", on_sample)
    try:
        assert transport.wait_for_alive(session, keys, ["bench", "fastloop", "windid", "recorder"], 60)
        wanted = {"wfs/slopes", "dm/commands", "control/coefficients", "control/coefficients/ack",
                  *(f"telemetry/{s}" for s in (*wire.TELEMETRY_STREAMS, wire.POL_SLOPES_STREAM, "bench", "windid"))}
        wait_until(lambda: wanted <= set(captured), timeout_s=60,
                   what=lambda: f"messages on {sorted(wanted - set(captured))}")
        # a calibration's reply, its progress, then its data (the shortest plan: 2 modes' worth of code)
        calibrate = {}
        for action in ("start", "result"):
            got = transport.query(session, keys.control("calibrate"), wire.encode_request(
                wire.CalibrateRequest(action=action, code_spread=2)), timeout_s=5.0)
            assert got and got[0][2], "control/calibrate did not answer"
            calibrate[action] = msgpack.unpackb(got[0][1], raw=False)

        def calibration_done():
            got = transport.query(session, keys.control("calibrate"), wire.encode_request(
                wire.CalibrateRequest(action="result")), timeout_s=5.0)
            m = msgpack.unpackb(got[0][1], raw=False) if got else {}
            return m if m.get("state") == "done" else None

        calibrate["done"] = wait_until(calibration_done, timeout_s=60, what="a finished calibration")
        replies = {}
        for name, req in (("controller", wire.encode_request(wire.ControllerRequest(controller="integrator"))),
                          ("identify", None),
                          ("record", encode_record_request(RecordRequest(path=str(tmp_path / "r.h5"), frames=50)))):
            got = transport.query(session, keys.control(name), req, timeout_s=5.0)
            assert got and got[0][2], f"control/{name} did not answer"
            replies[name] = msgpack.unpackb(got[0][1], raw=False)
        time.sleep(0.2)
        status = {}
        for name in ("bench", "fastloop", "windid", "recorder"):
            got = transport.query(session, keys.status(name), None, timeout_s=5.0)
            status[name] = msgpack.unpackb(got[0][1], raw=False)
    finally:
        sub.undeclare()
        session.close()

    doc = documented_fields(DOC.read_text())
    missing: dict[str, set[str]] = {}

    def check(what: str, ids: tuple[str, ...], fields) -> None:
        left = _undocumented(doc, ids, fields)
        if left:
            missing[what] = left

    check("wfs/slopes", ("slopes",), captured["wfs/slopes"])
    check("dm/commands", ("commands",), captured["dm/commands"])
    for key, m in captured.items():
        if key.startswith("telemetry/"):
            check(key, ("telemetry", key), m)
            for name in m.get("arrays", {}):
                check(f"{key} arrays", (f"{key}.arrays",), [name])
    check("control/coefficients", ("coefficients",), captured["control/coefficients"])
    check("control/coefficients set", ("coefficients.set",), captured["control/coefficients"]["set"])
    check("control/coefficients/ack", ("reply",), captured["control/coefficients/ack"])
    for name, r in replies.items():
        check(f"control/{name} reply", ("reply",), r)
    check("control/record request", ("record",), msgpack.unpackb(
        encode_record_request(RecordRequest(path="x.h5", frames=1, streams=["pol"])), raw=False))
    check("control/calibrate start reply", ("reply",), calibrate["start"])
    check("control/calibrate result", ("calibration",), calibrate["result"])
    check("control/calibrate done", ("calibration",), calibrate["done"])
    check("control/calibrate arrays", ("calibration.arrays",), calibrate["done"]["arrays"])
    for req in (wire.ControllerRequest(controller="pfc"), wire.ValueRequest(type="gain", value=0.2),
                wire.LoopRequest(state="open"), wire.CalibrateRequest()):
        check(f"control/{req.type} request", (f"request/{req.type}",), msgpack.unpackb(wire.encode_request(req)))
    for name, st in status.items():
        check(f"status/{name}", ("status", f"status/{name}"), st)
    rec = status["recorder"].get("recording") or status["recorder"].get("last_recording")
    assert rec, "the recorder reported no recording after control/record"
    check("status/recorder recording", ("status/recorder.recording",), rec)
    assert not missing, "fields sent but not in docs/PROTOCOL.md: " + "; ".join(
        f"{k}: {sorted(v)}" for k, v in sorted(missing.items()))
