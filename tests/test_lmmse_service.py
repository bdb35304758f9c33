"""An lmmse coefficient set sent to the running fast-loop service (real processes, real Zenoh on loopback)."""

from __future__ import annotations

import os

import pytest

from conftest import free_port, small_config, wait_until, write_config

pytest.importorskip("services.assembly")

from services import transport, wire  # noqa: E402

pytestmark = pytest.mark.timeout(240)


def test_the_fast_loop_service_installs_an_lmmse_set_and_refuses_an_unstable_one(procs, tmp_path):
    from bench_sim.runner import run_closed_loop
    from pfc_core.lmmse import LmmseCoefficients
    from services.assembly import lmmse_coefficients
    from services.config import load_config

    path = write_config(tmp_path / "pfc.toml", small_config(free_port(), loop=f"lm{os.getpid()}"))
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    # trained offline on another screen, on the loop's measured POL slopes
    tr = run_closed_loop(cfg, "integrator", frames=600, atmosphere_seed=11, keep_pol_slopes=True, progress=False)
    cs = lmmse_coefficients(cfg, tr.telemetry["pol"], tr.telemetry["tilt_pol_wfs"], (0.25, 0.0), history_frames=8,
                            pol_slopes=tr.telemetry["pol_slopes"], version=5, source="test")
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    procs.start("serve", "bench", "--config", str(path), name="bench")
    with transport.open_session(cfg.zenoh, "pytest", hub=False) as s:
        assert transport.wait_for_alive(s, keys, ["fastloop", "bench"], timeout_s=120), procs.log("fastloop")
        wait_until(lambda: transport.get_status(s, keys, "fastloop").get("fastloop", {}).get("frames", 0) > 5,
                   120, what="frames through the fast loop")
        acks = transport.ring_subscriber(s, keys.coefficients_ack, 16)
        pub = transport.declare_publisher(s, keys.coefficients, "control")

        def put(c):
            pub.put(wire.encode_coefficients(c))
            return wire.decode_reply(wait_until(acks.try_recv, 60, what="coefficient ack").payload)

        ack = put(cs)
        assert ack.applied and ack.version == 5, ack
        st = wait_until(lambda: (lambda f: f if f.get("controller") == "lmmse" else None)(
            transport.get_status(s, keys, "fastloop")["fastloop"]), 30, what="lmmse in force")
        frames = st["frames"]
        wait_until(lambda: transport.get_status(s, keys, "fastloop")["fastloop"]["frames"] > frames + 50, 60,
                   what="frames under lmmse")
        hot = LmmseCoefficients.from_dict({**cs.to_dict(), "weights": cs.weights * 10.0, "version": 6})
        ack = put(hot)
        assert not ack.applied and "unstable" in ack.reason, ack
        st = transport.get_status(s, keys, "fastloop")["fastloop"]
        assert st["controller"] == "lmmse" and st["version"] == 5
        assert st["frames_lost"] == 0
