"""One trust boundary for coefficient sets: validated where made and where received, nowhere else.

The count runs the real fast-loop service in this process (its session, control thread, main loop
and coefficient worker process), fed over real Zenoh by a client session, with
``CoefficientSet.validate`` wrapped by a counter here and in the worker process.
"""

from __future__ import annotations

import gc
import os
import sys
import threading
from pathlib import Path

import pytest

from conftest import free_port, small_config, wait_until, write_config

pytestmark = pytest.mark.timeout(180)

#: where the worker process's counter writes (its environment is this process's)
_COUNT_FILE_ENV = "PFC_TEST_VALIDATE_COUNT_FILE"


def _count_validate(record) -> None:
    """Wrap ``CoefficientSet.validate`` so that every call reports the function that made it."""
    from pfc_core.coefficients import CoefficientSet

    original = CoefficientSet.validate

    def counted(self, *args, **kwargs):
        record(sys._getframe(1).f_code.co_name)
        return original(self, *args, **kwargs)

    CoefficientSet.validate = counted


def counting_coefficient_worker(config_toml: str, conn) -> None:
    """The fast loop's coefficient worker with its validate() calls appended to a file, one caller a line."""
    from services import fastloop_service

    path = Path(os.environ[_COUNT_FILE_ENV])

    def record(caller: str) -> None:
        with path.open("a") as f:
            f.write(caller + "\n")

    _count_validate(record)
    fastloop_service._coefficient_worker(config_toml, conn)


def test_design_encode_decode_install_validates_once_where_designed_and_once_where_decoded(
        tmp_path, monkeypatch):
    from pfc_core.coefficients import CoefficientSet
    from services import assembly, fastloop_service, transport, wire
    from services.config import load_config

    cfg = load_config(write_config(tmp_path / "pfc.toml", small_config(free_port(), loop=f"trust{os.getpid()}")))
    keys = wire.Keys(cfg.zenoh.loop)
    worker_calls = tmp_path / "worker_validate_calls.txt"
    worker_calls.touch()
    monkeypatch.setenv(_COUNT_FILE_ENV, str(worker_calls))
    monkeypatch.setattr(fastloop_service, "_coefficient_worker", counting_coefficient_worker)
    monkeypatch.setattr(CoefficientSet, "validate", CoefficientSet.validate)  # restored at teardown
    here: list[tuple[str, str]] = []  # (thread, caller) of every validate() in this process
    _count_validate(lambda caller: here.append((threading.current_thread().name, caller)))

    cs = assembly.known_wind_coefficients(cfg, version=1)  # design
    assert here == [("MainThread", "design_pfc")]
    payload = wire.encode_coefficients(cs)  # encode
    assert len(here) == 1
    here.clear()

    svc = fastloop_service.FastLoopService(cfg)
    switch = sys.getswitchinterval()
    loop_thread = threading.Thread(target=svc.run, name="fastloop-main", daemon=True)
    try:
        with svc:
            loop_thread.start()
            # the worker designs the default pfc and dc-lqg sets first (validated by their design)
            wait_until(lambda: len(worker_calls.read_text().split()) >= 2, 120, what="the default sets")
            assert worker_calls.read_text().split() == ["design_pfc", "design_pfc"]
            with transport.open_session(cfg.zenoh, "pytest", hub=False) as client:
                acks = transport.ring_subscriber(client, keys.coefficients_ack, 8)
                transport.declare_publisher(client, keys.coefficients, "control").put(payload)  # over the wire
                ack = wire.decode_reply(wait_until(acks.try_recv, 60, what="the coefficient ack").payload)
            assert ack.applied and ack.version == 1 and ack.frame >= 0, ack  # installed by the main loop
            assert svc.version == 1 and svc.loop.controller.coefficients.version == 1
    finally:
        svc.stop.set()
        loop_thread.join(10)
        sys.setswitchinterval(switch)
        gc.unfreeze()
    # decoded (and validated) once, in the worker; nothing on the loop's interpreter
    assert worker_calls.read_text().split() == ["design_pfc", "design_pfc", "decode_coefficients"]
    assert here == [], here


def test_a_coefficient_file_is_checked_like_a_message_once_and_then_only_its_mark(tmp_path, monkeypatch):
    """A file is a crossing: load_coefficients validates (through decode_coefficients), once; building the
    controller from the loaded set then checks the mark, and an unstable file never loads."""
    from pfc_core.coefficients import CoefficientSet, is_validated
    from services import assembly, wire
    from services.config import load_config

    cfg = load_config(write_config(tmp_path / "pfc.toml", small_config(free_port())))
    cs = assembly.known_wind_coefficients(cfg, version=2)
    good = wire.save_coefficients(tmp_path / "good.msgpack", cs)
    bad = wire.save_coefficients(tmp_path / "bad.msgpack", CoefficientSet.from_dict({**cs.to_dict(), "gains": 50 * cs.gains}))
    calls: list[str] = []
    monkeypatch.setattr(CoefficientSet, "validate", CoefficientSet.validate)  # restored at teardown
    _count_validate(calls.append)
    loaded = wire.load_coefficients(good, n=cfg.system.grid_size, delay_frames=cfg.system.delay_frames)
    assert calls == ["decode_coefficients"] and is_validated(loaded)
    assert assembly.build_fast_loop(cfg, "pfc", loaded).controller.coefficients is loaded
    assert calls == ["decode_coefficients"]
    with pytest.raises(wire.WireError, match="unstable"):
        wire.load_coefficients(bad)
    raw = wire.load_coefficients(good, validate=False)
    assert not is_validated(raw)
    with pytest.raises(ValueError, match="never validated"):
        assembly.build_controller(cfg, "pfc", raw)
