"""An lmmse coefficient set sent to the running fast-loop service (real processes, real Zenoh on loopback)."""

from __future__ import annotations

import os

import pytest

from conftest import free_port, small_config, wait_until, write_config

pytest.importorskip("services.assembly")

from services import transport, wire  # noqa: E402

pytestmark = pytest.mark.timeout(240)


def test_the_fast_loop_service_installs_an_lmmse_set_and_refuses_an_unstable_one(procs, tmp_path):
    from services.offline.runner import run_closed_loop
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

        # the operator cannot swap to the learned kind before the loop holds a set of it (the
        # configuration alone makes none); the reply says where one comes from
        r = transport.request(s, keys, wire.ControllerRequest(controller="lmmse"), 30.0)
        assert not r.applied and "no lmmse coefficient set" in r.reason and r.controller == "integrator", r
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
        # away to PFC and back: the set the loop holds goes in again, by the operator's hand
        r = transport.request(s, keys, wire.ControllerRequest(controller="pfc"), 60.0)
        assert r.applied and r.controller == "pfc", r
        r = transport.request(s, keys, wire.ControllerRequest(controller="lmmse"), 30.0)
        assert r.applied and r.controller == "lmmse" and r.version == 5 and r.frame > 0, r
        st = transport.get_status(s, keys, "fastloop")["fastloop"]
        assert st["controller"] == "lmmse" and st["version"] == 5 and st["auto"] is False
        assert st["frames_lost"] == 0


#: POL frames the judge's wind ID keeps: on this N = 16 system 768 (576 to train on, the predictor's
#: p = 9) left the predictor at 26.8 nm against PFC's 25.1 in the replay; 1536 give 13.3 against 22.0
JUDGE_FRAMES = 1536


def _judge_config(tmp_path, port: int, loop: str):
    """The tiny lockstep system with one frozen-flow layer at 0.25 subap/frame and the judge on."""
    cfg_d = small_config(port, loop=loop,
                         windid={"frames": JUDGE_FRAMES, "segment_length": 128, "interval_s": 0.5, "auto_swap": True,
                                 "judge": True, "judge_margin": 0.05})
    cfg_d["bench"]["atmosphere"].update({"total_rms_nm": 150.0, "plate_length_subap": 96})
    cfg_d["bench"]["atmosphere"]["layers"] = {}
    path = write_config(tmp_path / "judge.toml", cfg_d)
    text = path.read_text().replace("\n[bench.atmosphere.layers]\n", "\n")
    text += "\n[[bench.atmosphere.layers]]\nvelocity_subap_per_frame = [0.25, 0.0]\npower_fraction = 1.0\n"
    path.write_text(text)
    return path


def test_the_wind_ids_judge_trains_the_full_predictor_on_the_pol_slopes_it_received(tmp_path):
    """What the wind ID does with ``telemetry/pol_slopes``: blocks through the wire into its SlopeStore,
    looked up by the POL buffer's frame numbers, trained (measured slopes, tilt predicted) and judged.
    The set it proposes must be the one ``lmmse_coefficients`` (``pfc design lmmse``) makes from the
    same frames: a slip of one frame between the two streams would change its weights."""
    import numpy as np

    from services.assembly import lmmse_coefficients
    from services.config import load_config
    from services.offline.runner import run_closed_loop
    from services.windid_service import PolBuffer, SlopeStore, identify_job

    cfg = load_config(_judge_config(tmp_path, free_port(), "unit"))
    n = cfg.system.grid_size
    F, total = JUDGE_FRAMES, JUDGE_FRAMES + 132
    t = run_closed_loop(cfg, "integrator", frames=total, keep_pol_slopes=True, progress=False).telemetry
    first = total - F - 40  # frames numbered from here; the buffer keeps the last F
    buf, store = PolBuffer(F, (n, n // 2 + 1)), SlopeStore(F + 128, n)
    for f in range(first, total):
        assert buf.push(f, t["pol"][f]) is None
    for s0 in range(first, total, 32):  # the publisher's blocks, through the wire
        fr = np.arange(s0, min(s0 + 32, total))
        blk = wire.decode_telemetry(wire.encode_telemetry_block(
            wire.POL_SLOPES_STREAM, fr, arrays={"slopes": t["pol_slopes"][fr].astype(np.float32),
                                                "tilt": t["tilt_pol_wfs"][fr]}), wire.POL_SLOPES_STREAM)
        store.push(blk.arrays["frames"], blk.arrays["slopes"], blk.arrays["tilt"])
    frames = buf.last_frame - buf.count + 1 + np.arange(buf.count)
    sl, tilt, present = store.lookup(frames)
    assert present.all() and frames[0] == total - F
    res = identify_job(cfg.model_dump_json(), buf.snapshot(), buf.last_frame, 3, None,
                       pol_slopes=sl, tilt_pol=tilt, slopes_present=present)
    assert res["slope_source"] == "measured", res.get("message")
    c = res["candidates"]
    assert c["lmmse"] < 0.8 * c["pfc"] < c["integrator"], c
    lm = res["coefficients_lmmse"]
    assert lm.slope_source == "measured" and lm.training["tilt"]
    held = res["judged_frames"]
    ref = lmmse_coefficients(cfg, t["pol"][total - F:total - held], t["tilt_pol_wfs"][total - F:total - held],
                             lm.velocity_subap_per_frame, history_frames=lm.shifts.shape[0],
                             pol_slopes=t["pol_slopes"][total - F:total - held])
    np.testing.assert_allclose(lm.weights, ref.weights, rtol=1e-4, atol=1e-6 * float(np.abs(ref.weights).max()))
    # the judged set in force and the wind unchanged: nothing to train or replay (the set would not go in)
    wind = [(L["vx"], L["vy"]) for L in res["layers"]]
    skipped = identify_job(cfg.model_dump_json(), buf.snapshot(), buf.last_frame, 4, None,
                           pol_slopes=sl, tilt_pol=tilt, slopes_present=present, unchanged_wind=wind)
    assert skipped["judge_skipped"] and "candidates" not in skipped and "coefficients_lmmse" not in skipped
    assert [(L["vx"], L["vy"]) for L in skipped["layers"]] == wind and skipped["coefficients"] is not None
    # another wind in force and no POL slopes (a burst that did not listen to them): deferred, nothing trained
    deferred = identify_job(cfg.model_dump_json(), buf.snapshot(), buf.last_frame, 5, None, unchanged_wind=[(0.0, 0.25)])
    assert deferred["judge_deferred"] and "candidates" not in deferred and "coefficients_lmmse" not in deferred
    assert not deferred.get("judge_skipped") and deferred["coefficients"] is not None
    # a lost slope block: the judge keeps to the frames that have both, or falls back to the modes; the
    # set in force was for another wind, so this identification judges
    present[-100:-90] = False
    res = identify_job(cfg.model_dump_json(), buf.snapshot(), buf.last_frame, 3, None,
                       pol_slopes=sl, tilt_pol=tilt, slopes_present=present, unchanged_wind=[(0.0, 0.25)])
    assert res.get("slope_source") == "modal" and res["candidates"]  # 90 frames after the hole are too few for slopes
    assert not res.get("judge_skipped")


@pytest.mark.slow  # ~30-100 s on the loaded 2-core host: 1536 frames of POL, then the judged identification
def test_the_wind_id_judges_by_replay_and_swaps_in_the_predictor_by_itself(procs, tmp_path):
    """windid.judge: the wind ID trains the predictor beside PFC on the loop's POL slopes
    (telemetry/pol_slopes), replays integrator, PFC and it on held-out POL, reports each one's
    predicted residual and publishes the best; the loop runs it."""
    import numpy as np

    from services.config import load_config

    path = _judge_config(tmp_path, free_port(), f"jd{os.getpid()}")
    cfg = load_config(path)
    keys = wire.Keys(cfg.zenoh.loop)
    for name in ("bench", "fastloop", "windid"):
        procs.start("serve", name, "--config", str(path), name=name)
    with transport.open_session(cfg.zenoh, "pytest", hub=False) as s:
        assert transport.wait_for_alive(s, keys, ["bench", "fastloop", "windid"], timeout_s=60)
        wind = transport.ring_subscriber(s, keys.telemetry("windid"), capacity=16)
        msgs = []

        def judged():
            while (m := wind.try_recv()) is not None:
                msgs.append(wire.decode_telemetry(m.payload, "windid"))
            return any(m.fields.get("candidates") for m in msgs)

        wait_until(judged, 120, what="a judged identification on telemetry/windid")
        c = next(m for m in msgs if m.fields.get("candidates")).fields["candidates"]
        assert set(c) == {"integrator", "pfc", "lmmse"} and all(np.isfinite(v) and v > 0 for v in c.values())
        assert c["lmmse"] < c["pfc"] < c["integrator"], c
        st = wait_until(lambda: (lambda f: f if f.get("controller") == "lmmse" else None)(
            transport.get_status(s, keys, "fastloop")["fastloop"]), 60, what="the predictor in force")
        assert st["frames_lost"] == 0
        status = transport.get_status(s, keys, "windid")["windid"]
        assert "lmmse" in str(status)
        # what it judged on: the loop's POL slopes from telemetry/pol_slopes (the full predictor, with the tilt)
        assert status["slopes_frames"] > 0 and status["last_judge"]["slope_source"] == "measured", status
        assert set(status["last_judge"]["candidates"]) == {"integrator", "pfc", "lmmse"}
