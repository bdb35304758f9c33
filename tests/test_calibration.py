"""``pfc calibrate``: the poke plan, the fit of the interaction model, its file, the loop that loads it.

(a) pure: a synthetic plant with a known interaction (random woofer slopes, a random tweeter
kernel, random tip/tilt maps, a delay) is poked through :class:`PokeSession`; the fit recovers it
exactly without disturbance and within the stated bound with one. (b) the bench twin: the POL
slopes the loop makes with the measured model are the bench's own open-loop measurement to the
stated tolerance, no worse than with the built-in model, and much better when the bench's woofer
is not the loop's model. (c) a file for another system is refused, naming what differs.
(d) over the wire: the real fast loop and bench, `pfc calibrate --out`.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, free_port, small_config, wait_until, write_config
from pfc_core.calibration import (CalibrationError, InteractionModel, PokePlan, PokeSession, fit_interaction,
                                  fried_kernel)
from pfc_core.lmmse import MirrorSlopeModel

N = 16


def _synthetic(rng, n_act=9, radius=2, tip_tilt=True):
    """A known interaction: (woofer (n_act, 2, N, N), kernel (2, K, K), tip/tilt (2, 2, N, N))."""
    w = rng.standard_normal((n_act, 2, N, N)) * 0.05
    k = rng.standard_normal((2, 2 * radius + 1, 2 * radius + 1)) * 0.3
    # a tip/tilt mirror is a plane: its slopes per command a 2 x 2 matrix (gain and cross-talk)
    tt = (np.eye(2) + 0.1 * rng.standard_normal((2, 2)))[:, :, None, None] * np.ones((N, N)) if tip_tilt else None
    return w, k, tt


def _run_plant(plan, w, k, tt, disturbance, delay):
    """Poke a synthetic plant: slopes[i] = disturbance(i) - mirrors(command of frame i - D)."""
    model = MirrorSlopeModel(w[:, 0], w[:, 1], tweeter_kernel=k, tip_tilt_slopes=tt)
    s = PokeSession(plan, tip_tilt=tt is not None)
    in_flight = [(np.zeros(plan.n_act), np.zeros((N, N)), np.zeros(2))] * delay
    out = np.zeros((2, N, N))
    while not s.done:
        wc, tc, ttc = in_flight.pop(0)
        model.slopes_into(wc, tc, ttc, out)
        m = disturbance(s.frame) - out
        s.observe(m[0], m[1])
        s.command()
        in_flight.append((s.woofer_command.copy(), s.tweeter_command.copy(), s.tip_tilt_command.copy()))
    return s


def _rel(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - b) ** 2)) / np.sqrt(np.mean(np.asarray(b) ** 2)))


# --------------------------------------------------------------------------- (a) pure
@pytest.mark.parametrize("delay", [1, 2, 3])
def test_the_fit_recovers_a_known_interaction_exactly_without_disturbance(delay):
    rng = np.random.default_rng(delay)
    w, k, tt = _synthetic(rng)
    plan = PokePlan(N, w.shape[0], delay, settle_frames=delay, code_spread=2)
    const = rng.standard_normal((2, N, N)) * 30  # a frozen disturbance: the pairs cancel it exactly
    s = _run_plant(plan, w, k, tt, lambda i: const, delay)
    r, spare = s.responses()
    m = fit_interaction(plan, r, np.ones((N, N), bool), spare_responses=spare)
    np.testing.assert_allclose(np.stack([m.woofer_sx, m.woofer_sy], 1), w, rtol=0, atol=1e-10)
    np.testing.assert_allclose(m.tweeter_kernel, k, rtol=0, atol=1e-10)
    np.testing.assert_allclose(m.tip_tilt_slopes, tt, rtol=0, atol=1e-10)
    assert m.noise["woofer_rms"] < 1e-10  # nothing but the pokes: the spare rows decode to zero


def test_the_fit_with_a_drifting_noisy_disturbance_is_within_its_bound():
    """White noise sigma per slope plus a linear drift: the responses are within 1.2 sigma / (a sqrt(2L)) RMS."""
    rng = np.random.default_rng(3)
    w, k, tt = _synthetic(rng)
    plan = PokePlan(N, w.shape[0], 2, code_spread=4)
    sigma = 20.0
    drift = rng.standard_normal((2, N, N))
    s = _run_plant(plan, w, k, tt, lambda i: sigma * rng.standard_normal((2, N, N)) + 0.5 * i * drift, 2)
    r, spare = s.responses()
    m = fit_interaction(plan, r, np.ones((N, N), bool), spare_responses=spare, woofer_support_sigma=0)
    blocks = 2 * plan.code_order()
    bound_w = sigma / (plan.woofer_amplitude_nm * np.sqrt(blocks))  # per element, one frame per block
    err_w = np.stack([m.woofer_sx, m.woofer_sy], 1) - w
    assert np.sqrt(np.mean(err_w ** 2)) < 1.2 * bound_w
    assert np.abs(err_w).max() < 5 * bound_w
    # the drift cancels (each row sums to zero): without it the error would be ~drift * frames / a
    # the kernel averages every poked pixel's window: far better than one response
    err_k = np.sqrt(np.mean((m.tweeter_kernel - k) ** 2))
    assert err_k < sigma / (plan.tweeter_amplitude_nm * np.sqrt(blocks))
    # the plane averages the N^2 subapertures
    assert np.sqrt(np.mean((m.tip_tilt_slopes - tt) ** 2)) < 1.5 * sigma / (plan.tip_tilt_amplitude_nm
                                                                           * np.sqrt(blocks * N * N))
    # the error estimate from the spare rows is the real error within 25 %
    assert m.noise["woofer_rms"] == pytest.approx(np.sqrt(np.mean(err_w ** 2)), rel=0.25)


def test_the_woofer_support_keeps_an_actuators_reach_and_drops_the_turbulence_beyond():
    """Local responses (a few subapertures each) in noise: zero beyond the reach is closer to the truth."""
    rng = np.random.default_rng(4)
    _, k, tt = _synthetic(rng)
    yy, xx = np.mgrid[0:N, 0:N]
    centres = [(4, 4), (4, 11), (11, 4), (11, 11)]
    w = np.stack([np.stack([np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 4.0) * s for s in (0.3, -0.2)])
                  for cy, cx in centres])
    plan = PokePlan(N, len(centres), 2, code_spread=4)
    s = _run_plant(plan, w, k, tt, lambda i: 20.0 * rng.standard_normal((2, N, N)), 2)
    r, spare = s.responses()
    kept = fit_interaction(plan, r, np.ones((N, N), bool), spare_responses=spare, woofer_support_sigma=0)
    cut = fit_interaction(plan, r, np.ones((N, N), bool), spare_responses=spare)
    err = {name: _rel(np.stack([m.woofer_sx, m.woofer_sy], 1), w) for name, m in (("kept", kept), ("cut", cut))}
    assert err["cut"] < 0.6 * err["kept"], err
    assert not cut.woofer_sx[0, 12:, 12:].any()  # far from actuator 0: zero


def test_the_code_is_orthogonal_and_its_pairs_cancel_a_constant():
    plan = PokePlan(N, 16, 2)
    code, spare = plan.code()
    allrows = np.concatenate([code, spare])
    gram = allrows @ allrows.T
    np.testing.assert_array_equal(gram, np.eye(len(allrows)) * allrows.shape[1])
    np.testing.assert_array_equal(allrows.sum(axis=1), 0)  # a constant disturbance decodes to 0
    np.testing.assert_array_equal(allrows @ np.arange(allrows.shape[1]), 0)  # and a linear drift
    assert code.shape[0] == len(plan.modes())
    # every actuator and pixel carries one mode: the commands never exceed the amplitudes
    s = PokeSession(plan)
    for i in range(0, s.total_frames, plan.block_frames):
        s.command(i)
        assert np.abs(s.tweeter_command).max() <= plan.tweeter_amplitude_nm
        assert np.abs(s.woofer_command).max() <= plan.woofer_amplitude_nm
    s.command(s.total_frames - 1)
    assert not s.woofer_command.any() and not s.tweeter_command.any()  # flat mirrors at the end


def test_the_measured_model_of_the_fried_kernel_and_a_plane_is_the_built_in_model():
    rng = np.random.default_rng(0)
    wx, wy = rng.standard_normal((2, 5, N, N))
    ap = np.ones((N, N), bool)
    ap[:2] = False
    built_in = MirrorSlopeModel(wx, wy, ap)
    measured = MirrorSlopeModel(wx, wy, ap, tweeter_kernel=fried_kernel(2), tip_tilt_slopes=None)
    assert measured.measured and not built_in.measured
    w, t, tt = rng.standard_normal(5), rng.standard_normal((N, N)) * 30, np.array([0.7, -0.2])
    a = built_in.slopes_into(w, t, tt, np.zeros((2, N, N)))
    b = measured.slopes_into(w, t, tt, np.zeros((2, N, N)))
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-10 * np.abs(a).max())


def test_plans_that_would_mix_pokes_are_refused():
    with pytest.raises(CalibrationError, match="settle_frames"):
        PokePlan(N, 16, 3, settle_frames=2)
    with pytest.raises(CalibrationError, match="overlap"):
        PokePlan(N, 16, 2, tweeter_radius=2, tweeter_spacing=4)


# --------------------------------------------------------------------------- (b) the bench twin
def _pol_slope_error(cfg, bench, loop, frames=500, skip=100) -> tuple[float, float]:
    """RMS and worst-frame relative error of the loop's POL slopes against the bench's open-loop measurement."""
    loop.record_pol_slopes = True
    err, ref = [], []
    for i in range(frames):
        sx, sy = bench.measure()
        truth = np.stack(bench.open_loop_measurement(bench.frame))
        out = loop.step(sx, sy)
        if i >= skip:
            err.append(np.mean((loop.pol_slopes - truth) ** 2))
            ref.append(np.mean(truth ** 2))
        bench.apply(out.woofer_command, out.tweeter_command, out.tip_tilt_command)
        bench.advance()
    err, ref = np.array(err), np.array(ref)
    return float(np.sqrt(err.mean() / ref.mean())), float(np.sqrt(np.max(err / ref)))


@pytest.fixture(scope="module")
def tiny_cfg():
    from services.config import PfcConfig

    return PfcConfig(**small_config(free_port()))


@pytest.fixture(scope="module")
def measured(tiny_cfg):
    from services.offline.calibrate import calibrate_offline

    return calibrate_offline(tiny_cfg)


def test_offline_calibration_takes_over_a_running_loop_and_gives_it_back(measured, tiny_cfg):
    model, info = measured
    assert info["loop_closed_after"]
    assert info["frames"] == PokePlan(**model.plan).total_frames()
    assert model.noise["woofer_relative"] < 0.015  # documented: ~0.9 % at code_spread 16 on this bench
    assert model.fingerprint and model.identity["grid_size"] == N


def test_measured_pol_slopes_are_the_open_loop_measurement(measured, tiny_cfg, tmp_path):
    """With the measured model, POL slopes = the bench's open-loop slopes to 0.5 %, no worse than built in."""
    from services.assembly import build_bench, build_fast_loop
    from services.calibration_file import save_interaction_model

    path = save_interaction_model(tmp_path / "cal.npz", measured[0])
    with_file = tiny_cfg.model_copy(update={"fastloop": tiny_cfg.fastloop.model_copy(
        update={"calibration": str(path)})})
    mine = _pol_slope_error(with_file, build_bench(with_file, camera=False), build_fast_loop(with_file))
    built_in = _pol_slope_error(tiny_cfg, build_bench(tiny_cfg, camera=False), build_fast_loop(tiny_cfg))
    assert build_fast_loop(with_file)._mirror_model.measured
    assert mine[0] < 0.005 and mine[1] < 0.01, mine
    assert mine[0] <= built_in[0], (mine, built_in)


def test_a_woofer_that_is_not_the_loops_model_is_measured(tiny_cfg):
    """The bench's woofer couples 30 % where the loop's model says 15 %: only the measured model sees it."""
    from bench_sim.bench import Bench
    from pfc_core.dm import WooferModel
    from services.assembly import build_aperture, build_fast_loop, build_reconstructor
    from services.offline.calibrate import calibrate_offline

    def bench():
        return Bench(tiny_cfg, aperture=build_aperture(tiny_cfg), reconstructor=build_reconstructor(tiny_cfg),
                     woofer_model=WooferModel(N, 4, float(N), coupling=0.30), camera=False)

    model, _ = calibrate_offline(tiny_cfg, bench=bench())
    built_in = _pol_slope_error(tiny_cfg, bench(), build_fast_loop(tiny_cfg))
    loop = build_fast_loop(tiny_cfg)
    loop._mirror_model = model.mirror_slope_model()  # what fastloop.calibration installs
    mine = _pol_slope_error(tiny_cfg, bench(), loop)
    assert built_in[0] > 0.03, built_in  # the built-in model is wrong here ...
    assert mine[0] < 0.006 and mine[0] < built_in[0] / 5, (mine, built_in)  # ... the measured one is not


# --------------------------------------------------------------------------- (c) files
def test_a_file_for_another_system_is_refused_naming_the_difference(measured, tiny_cfg, tmp_path):
    from services.assembly import build_fast_loop, load_interaction_model
    from services.calibration_file import read_interaction_model, save_interaction_model
    from services.config import PfcConfig

    path = save_interaction_model(tmp_path / "cal", measured[0])
    assert path.suffix == ".npz"
    back = read_interaction_model(path)
    np.testing.assert_array_equal(back.woofer_sx, measured[0].woofer_sx)
    assert back.fingerprint == measured[0].fingerprint and back.noise == measured[0].noise

    d32 = small_config(free_port())
    d32["system"].update(grid_size=32, pupil_diameter_subap=32.0)
    d32["fastloop"] = {"calibration": str(path)}
    with pytest.raises(CalibrationError, match=r"made for another system: grid N = 16, the loop's is 32"):
        build_fast_loop(PfcConfig(**d32))
    # same grid, another WFS sampling: the fingerprint differs and the field is named
    other = small_config(free_port())
    other["bench"]["wfs"]["oversampling"] = 4
    with pytest.raises(CalibrationError, match=r"wfs_oversampling: file 2, config 4"):
        load_interaction_model(PfcConfig(**other), path)
    load_interaction_model(tiny_cfg, path)  # its own system takes it
    (tmp_path / "junk.npz").write_bytes(b"not a file")
    with pytest.raises(CalibrationError, match="is not an interaction model"):
        read_interaction_model(tmp_path / "junk.npz")
    with pytest.raises(CalibrationError, match="does not exist"):
        read_interaction_model(tmp_path / "none.npz")


def test_a_bad_model_is_refused_by_the_loop(tiny_cfg):
    from pfc_core.loop import LoopError
    from services.assembly import build_fast_loop

    loop = build_fast_loop(tiny_cfg)
    wrong = MirrorSlopeModel(np.zeros((3, N, N)), np.zeros((3, N, N)))
    with pytest.raises(LoopError, match="3 woofer actuators"):
        type(loop)(loop.reconstructor, loop.controller, loop.dm_chain, 2, mirror_model=wrong)
    bad = InteractionModel(n=N, n_act=16, delay_frames=2, woofer_sx=np.zeros((16, N, N)),
                           woofer_sy=np.zeros((16, N, N)), tweeter_kernel=np.zeros((2, 4, 4)), tip_tilt_slopes=None,
                           aperture=np.ones((N, N), bool))
    with pytest.raises(CalibrationError, match="tweeter_kernel has shape"):
        bad.validate()


# --------------------------------------------------------------------------- (d) over the wire
def _pfc(path, *args, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args, "--config", str(path)],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.mark.timeout(240)
def test_pfc_calibrate_over_the_running_system(procs, tmp_path):
    from services import transport, wire
    from services.assembly import build_bench, load_interaction_model
    from services.config import load_config

    path = write_config(tmp_path / "pfc.toml", small_config(free_port(), loop=f"cal{time.time_ns() % 10**9}"))
    cfg = load_config(path)
    # no system yet: a clear error, not a hang
    r = _pfc(path, "calibrate", "--out", str(tmp_path / "none.npz"), "--timeout", "1")
    assert r.returncode == 1 and "no fast loop alive" in r.stderr, r.stderr
    procs.start("serve", "fastloop", "--config", str(path), name="fastloop")
    procs.start("serve", "bench", "--config", str(path), name="bench")
    keys = wire.Keys(cfg.zenoh.loop)
    session = transport.open_session(cfg.zenoh, "pytest", hub=False)
    try:
        assert transport.wait_for_alive(session, keys, ["fastloop", "bench"], timeout_s=60), procs.log("fastloop")
        out = tmp_path / "cal.npz"
        r = _pfc(path, "calibrate", "--out", str(out), "--code-spread", "4", "--timeout", "30", timeout=200)
        assert r.returncode == 0, r.stdout + r.stderr + procs.log("fastloop")
        assert "frames" in r.stderr and "wrote" in r.stdout
        model = load_interaction_model(cfg, out)
        bench = build_bench(cfg, camera=False)
        truth = np.array([np.stack(bench.woofer.slopes(e)) for e in np.eye(bench.woofer.n_actuators)])
        assert _rel(np.stack([model.woofer_sx, model.woofer_sy], 1), truth) < 0.05
        np.testing.assert_allclose(model.tweeter_kernel, fried_kernel(2), rtol=0, atol=0.01)
        # the loop is closed again and runs: a status reply says so, and another calibration may start
        st = transport.get_status(session, keys, "fastloop")["fastloop"]
        assert st.get("loop_closed", True), st
        res = wire.decode_calibration(transport.query(session, keys.control("calibrate"), wire.encode_request(
            wire.CalibrateRequest(action="result")), 5.0)[0][1])
        assert res.state == "done" and res.responses.shape[0] == len(PokePlan(**res.plan).modes(res.tip_tilt))

        # a long plan: while it runs the loop is the calibration's, and a cancel gives the loop back
        def ask(action, spread=None):
            got = transport.query(session, keys.control("calibrate"), wire.encode_request(
                wire.CalibrateRequest(action=action, code_spread=spread)), 10.0)
            return got[0][1]

        assert wire.decode_reply(ask("start", 64)).applied
        busy = transport.request(session, keys, wire.LoopRequest(state="open"), 10.0)
        assert not busy.applied and "calibration has the mirrors" in busy.reason, busy
        again = wire.decode_reply(ask("start"))
        assert not again.applied and "already running" in again.reason, again
        assert wire.decode_calibration(ask("result")).state == "running"
        assert wire.decode_reply(ask("cancel")).applied
        res = wire.decode_calibration(ask("result"))
        assert res.state == "failed" and "cancelled" in res.reason and res.responses is None

        def closed_and_stepping():
            st = transport.get_status(session, keys, "fastloop")["fastloop"]
            return st.get("loop_closed") and st
        first = wait_until(closed_and_stepping, 20, what="the loop closed again")
        wait_until(lambda: transport.get_status(session, keys, "fastloop")["fastloop"]["frames"] > first["frames"],
                   20, what="frames after the cancel")
    finally:
        session.close()
