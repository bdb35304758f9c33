"""The flow-following slope predictor (pfc_core.lmmse): training invariants, the coefficient file, the
closed loop on a small bench, and the fast loop's hooks (tilt, hot swap)."""

from __future__ import annotations

import numpy as np
import pytest

from services.offline.runner import run_closed_loop
from pfc_core.coefficients import CoefficientError
from pfc_core.fourier import FourierGrid
from pfc_core.lmmse import (
    LmmseCoefficients, LmmseController, find_discontinuities, lag_shifts, subaperture_classes, train_lmmse,
    window_index,
)
from services.assembly import build_fast_loop, build_reconstructor, measurement_gain
from services.config import load_config_text
from services.wire import WireError, decode_coefficients, encode_coefficients, load_coefficients, save_coefficients
from test_runner import TINY


@pytest.fixture(scope="module")
def tiny():
    return load_config_text(TINY, "tiny")


@pytest.fixture(scope="module")
def trained(tiny):
    """A predictor trained on another screen (atmosphere seed 7) than the one it is tested on (5)."""
    tr = run_closed_loop(tiny, "integrator", frames=800, atmosphere_seed=7)
    g = measurement_gain(build_reconstructor(tiny))
    cs = train_lmmse(tr.telemetry["pol"], tr.telemetry["tilt_pol_wfs"], velocity_subap_per_frame=(0.25, 0.0),
                     delay_frames=2, measurement_gain=g, history_frames=8, source="test, seed 7")
    cs.validate(n=16, delay_frames=2)
    return cs


def _frozen_flow(n, frames, shift_per_frame, rng, smooth=False):
    """Slopes (T, 2, N, N) of a random field moving by an integer number of subapertures per frame along x."""
    from scipy.ndimage import gaussian_filter

    big = rng.standard_normal((2, n + 4, n + frames * shift_per_frame + 8))
    if smooth:  # correlated neighbours: a shift changes a frame little, a new screen a lot
        big = gaussian_filter(big, (0, 2, 2))
    big = big.astype(np.float32)
    out = np.empty((frames, 2, n, n), np.float32)
    for t in range(frames):
        x0 = frames * shift_per_frame - t * shift_per_frame  # the window moves toward -x on the field
        out[t] = big[:, 2 : 2 + n, x0 : x0 + n]
    return out


def test_window_geometry():
    sh = lag_shifts((0.25, 0.0), 2, 4)
    np.testing.assert_array_equal(sh, [[0, 0], [0, 1], [0, 1], [0, 1]])  # round(0.25 * (2 + j)), (dy, dx)
    np.testing.assert_array_equal(lag_shifts((0.0, -0.5), 2, 2), [[-1, 0], [-2, 0]])
    idx = window_index(8, lag_shifts((1.0, 0.0), 2, 1))
    assert idx.shape == (64, 18)
    # subaperture (4, 5), lag 0 (2 upwind), x axis, centre of the window: (4, 3)
    assert idx[4 * 8 + 5, 4] == 4 * 8 + 3
    # clamped at the grid's edge
    assert idx[0, 0] == 0
    cls = subaperture_classes(8, lag_shifts((1.0, 0.0), 2, 4))
    # the leading columns see fewer upwind centres inside the pupil: their own classes
    assert len(np.unique(cls[3, :])) >= 4 and np.all(cls[3, 6:] == cls[3, 6])


def test_learns_a_pure_frozen_flow_shift():
    rng = np.random.default_rng(1)
    n, shift = 12, 1
    s = _frozen_flow(n, 300, shift, rng)
    half = FourierGrid(n).half_shape
    cs = train_lmmse(np.zeros((300, *half), complex), None, velocity_subap_per_frame=(float(shift), 0.0),
                     delay_frames=2, measurement_gain=np.ones(half), history_frames=2, ridge=1e-6, slopes=s)
    # the interior is exactly predictable; the leading edge (new turbulence entering) is not
    assert cs.training["heldout_relative_residual_per_class"][cs.interior_class()] < 1e-6
    w = cs.weights[cs.class_map[6, 8]].reshape(2, 2, 2, 3, 3)  # (out, lag, axis, a, b)
    # the two lags see the same patch at their centres: their weights share the value 1, nothing else
    assert w[0, :, 0, 1, 1].sum() == pytest.approx(1.0, abs=1e-4)
    assert w[1, :, 1, 1, 1].sum() == pytest.approx(1.0, abs=1e-4)
    w[0, :, 0, 1, 1] = 0
    w[1, :, 1, 1, 1] = 0
    assert np.abs(w).max() < 1e-3


def test_ridge_to_zero_is_least_squares():
    rng = np.random.default_rng(2)
    n, T, p = 8, 60, 2
    s = rng.standard_normal((T, 2, n, n)).astype(np.float32)
    half = FourierGrid(n).half_shape
    cs = train_lmmse(np.zeros((T, *half), complex), None, velocity_subap_per_frame=(0.5, 0.25), delay_frames=1,
                     measurement_gain=np.ones(half), history_frames=p, ridge=0.0, slopes=s,
                     max_samples_per_class=10**9, exclude=np.zeros(T, bool))
    # rebuild the fit of the interior class by hand: every sample, one in 8 held out in order
    sh = lag_shifts((0.5, 0.25), 1, p)
    idx = window_index(n, sh)
    c = cs.interior_class()
    subs = np.flatnonzero(cs.class_map.ravel() == c)
    jumps = find_discontinuities(s)
    ts = np.arange(p - 1, T - 1)
    cum = np.concatenate([[0], np.cumsum(jumps)])
    ts = ts[(cum[ts + 2] - cum[ts - p + 1]) == 0]
    pick = np.arange(ts.size * subs.size)
    tm, sm = ts[pick // subs.size], subs[pick % subs.size]
    hist = np.stack([s[tm - j] for j in range(p)], axis=1).reshape(tm.size, -1)  # (m, p*2*N*N)
    X = np.take_along_axis(hist, idx[sm], axis=1)
    Y = np.stack([s[tm + 1, 0].reshape(tm.size, -1)[np.arange(tm.size), sm],
                  s[tm + 1, 1].reshape(tm.size, -1)[np.arange(tm.size), sm]], axis=1)
    keep = np.ones(tm.size, bool)
    keep[::8] = False
    ref = np.linalg.lstsq(X[keep].astype(float), Y[keep].astype(float), rcond=None)[0].T
    np.testing.assert_allclose(cs.weights[c], ref, rtol=2e-3, atol=2e-4)


def test_training_leaves_out_resets():
    rng = np.random.default_rng(3)
    s = _frozen_flow(12, 200, 1, rng, smooth=True)
    s[120:] = _frozen_flow(12, 80, 1, np.random.default_rng(4), smooth=True)  # a new screen from frame 120
    flags = find_discontinuities(s)
    assert np.flatnonzero(flags).tolist() == [120]
    half = FourierGrid(12).half_shape
    cs = train_lmmse(np.zeros((200, *half), complex), None, velocity_subap_per_frame=(1.0, 0.0), delay_frames=2,
                     measurement_gain=np.ones(half), history_frames=2, ridge=1e-6, slopes=s)
    assert cs.training["discontinuities"] == 1
    # no sample spans the jump
    assert cs.training["heldout_relative_residual_per_class"][cs.interior_class()] < 1e-6


def test_coefficient_file_round_trip_and_validation(trained, tmp_path):
    path = save_coefficients(tmp_path / "lmmse.msgpack", trained)
    back = load_coefficients(path, n=16, delay_frames=2)
    assert isinstance(back, LmmseCoefficients) and back.kind == "lmmse"
    for name in ("shifts", "class_map", "weights", "weights_single", "measurement_gain", "aperture"):
        np.testing.assert_array_equal(getattr(back, name), getattr(trained, name))
    assert back.velocity_subap_per_frame == trained.velocity_subap_per_frame
    assert back.training["frames"] == 800 and back.source == "test, seed 7"
    with pytest.raises(WireError, match="grid"):
        load_coefficients(path, n=32)
    bad = trained.to_dict()
    bad["weights"] = bad["weights"].copy()
    bad["weights"][0, 0, 0] = np.nan
    with pytest.raises(CoefficientError, match="non-finite"):
        LmmseCoefficients.from_dict(bad).validate()
    bad = trained.to_dict()
    bad["class_map"] = bad["class_map"] + 100
    with pytest.raises(WireError, match="class"):
        decode_coefficients(encode_coefficients(LmmseCoefficients.from_dict(bad)))
    # a predictor that amplifies: unstable once the plant gain is off by the guard's 20 %
    hot = trained.to_dict()
    hot["weights"] = hot["weights"] * 10.0
    with pytest.raises(CoefficientError, match="unstable"):
        LmmseCoefficients.from_dict(hot).validate()


def test_beats_the_integrator_and_pfc_in_closed_loop_on_another_screen(tiny, trained):
    integ = run_closed_loop(tiny, "integrator", frames=600).summary
    pfc = run_closed_loop(tiny, "pfc", frames=600).summary
    lm = run_closed_loop(tiny, "lmmse", frames=600, coefficients=trained).summary
    assert lm["stable"] and lm["controller"] == "lmmse"
    # measured (N = 16, 0.25 subap/frame, resets every 128 frames): 49.5 / 22.9 / 17.1 nm
    assert lm["rms_residual_wfs_nm"] < 0.5 * integ["rms_residual_wfs_nm"]
    assert lm["rms_residual_wfs_nm"] < 0.9 * pfc["rms_residual_wfs_nm"]
    assert lm["rms_residual_wfs_no_reset_nm"] < 0.6 * pfc["rms_residual_wfs_no_reset_nm"]


def test_tilt_path_jump_detection_and_hot_swap(tiny, trained):
    from services.assembly import build_bench

    bench = build_bench(tiny, camera=False)
    loop = build_fast_loop(tiny, "integrator")
    ctrl = LmmseController(trained)
    rms = []
    for i in range(420):
        if i == 150:
            loop.set_controller(ctrl)  # hot swap, bumpless
            assert loop.tip_tilt_controller is ctrl.tip_tilt_controller
        sx, sy = bench.measure()
        out = loop.step(sx, sy)
        bench.apply(out.woofer_command, out.tweeter_command, out.tip_tilt_command)
        rms.append(float(np.sqrt(np.mean(np.abs(out.residual_modes) ** 2))))
        bench.advance()
    rms = np.array(rms)
    # the tilt command is the mean of the predicted slopes, sent on the loop's tilt path
    np.testing.assert_allclose(out.tip_tilt_state, ctrl._tilt_out)
    assert np.any(out.tip_tilt_state != 0)
    # resets at frames 256 and 384: each detected as an innovation jump
    assert ctrl.jumps >= 2
    # hitless: no frame right after the swap is worse than the integrator's worst before it
    assert rms[150:170].max() < 1.5 * rms[100:150].max()
    assert np.median(rms[300:]) < 0.7 * np.median(rms[100:150])


def test_cli_design_then_bench_run_runs_the_kind_the_file_holds(tmp_path, capsys):
    from services.cli import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    assert main(["bench", "run", "--config", str(cfg), "--controller", "integrator", "--frames", "600",
                 "--atmosphere-seed", "7", "--out", str(tmp_path / "train"), "--no-progress"]) == 0
    capsys.readouterr()
    coeffs = tmp_path / "lmmse.msgpack"
    assert main(["design", "lmmse", str(tmp_path / "train" / "telemetry.h5"), "--out", str(coeffs),
                 "--history", "8", "--wind", "0.25,0", "--json"]) == 0
    import json

    design = json.loads(capsys.readouterr().out)
    assert design["kind"] == "lmmse" and design["wind"] == "given" and design["history_frames"] == 8
    assert design["slope_source"] == "measured"  # the recording holds the loop's POL slopes
    assert main(["bench", "run", "--config", str(cfg), "--coefficients", str(coeffs), "--frames", "400",
                 "--json", "--no-progress"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["controller"] == "lmmse" and s["stable"]
    assert s["scenario"]["seeds"]["atmosphere"] == 5  # tested on the config's own screen, not the training one


def test_compiled_and_numpy_paths_agree(trained, monkeypatch):
    from pfc_core import _kernels

    if not _kernels.enabled():
        pytest.skip("numba not available")
    fast = LmmseController(trained)
    monkeypatch.setenv("PFC_NO_NUMBA", "1")
    slow = LmmseController(trained)
    assert fast._k_pred is not None and slow._k_pred is None
    rng = np.random.default_rng(9)
    half = FourierGrid(16).half_shape
    for i in range(40):
        r = (rng.standard_normal(half) + 1j * rng.standard_normal(half)) * 50
        fast.observe_tip_tilt(0.3 * i, -0.1)
        slow.observe_tip_tilt(0.3 * i, -0.1)
        a, b = fast.step(r), slow.step(r)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-3 * np.abs(b).max())
        np.testing.assert_allclose(fast.tip_tilt_controller.step(0, 0), slow.tip_tilt_controller.step(0, 0),
                                   rtol=1e-4, atol=1e-4)


def test_mirror_slope_model_matches_the_bench(tiny):
    from services.assembly import build_bench
    from pfc_core.lmmse import MirrorSlopeModel

    bench = build_bench(tiny, camera=False)
    loop = build_fast_loop(tiny, "integrator")
    model = MirrorSlopeModel(*loop._woofer_slopes(loop.reconstructor, loop.dm_chain))
    rng = np.random.default_rng(5)
    w = rng.standard_normal(loop.dm_chain.woofer.n_actuators) * 50
    t = rng.standard_normal((16, 16)) * 20
    tt = np.array([0.3, -0.2])
    bench.apply(w, t, tt)
    for _ in range(2):
        bench.advance()
    got = model.slopes_into(w, t, tt, np.zeros((2, 16, 16)))
    ref = np.stack(bench.mirror_slopes())
    assert np.sqrt(np.mean((got - ref) ** 2)) < 0.01 * np.sqrt(np.mean(ref**2))


def test_measured_pol_slopes_in_closed_loop(tiny):
    """Trained on the loop's measured POL slopes, run on them; the loop's slopes are the open-loop measurement."""
    tr = run_closed_loop(tiny, "integrator", frames=800, atmosphere_seed=7, keep_pol_slopes=True)
    s = tr.telemetry["pol_slopes"]
    assert s.shape == (800, 2, 16, 16)
    g = measurement_gain(build_reconstructor(tiny))
    cs = train_lmmse(tr.telemetry["pol"], None, velocity_subap_per_frame=(0.25, 0.0), delay_frames=2,
                     measurement_gain=g, history_frames=8, slopes=s)
    assert cs.slope_source == "measured"
    cs.validate()
    assert LmmseController(cs).wants_pol_slopes
    lm = run_closed_loop(tiny, "lmmse", frames=600, coefficients=cs).summary
    integ = run_closed_loop(tiny, "integrator", frames=600).summary
    assert lm["stable"] and lm["rms_residual_wfs_nm"] < 0.5 * integ["rms_residual_wfs_nm"]


def test_loop_pol_slopes_are_the_open_loop_measurement(tiny):
    from services.assembly import build_bench

    bench = build_bench(tiny, camera=False)
    loop = build_fast_loop(tiny, "integrator")
    loop.record_pol_slopes = True
    errs = []
    for i in range(60):
        sx, sy = bench.measure()
        ref = np.stack(bench.open_loop_measurement(bench.frame))
        out = loop.step(sx, sy)
        if i >= 2:
            errs.append(np.sqrt(np.mean((loop.pol_slopes - ref) ** 2)) / np.sqrt(np.mean(ref**2)))
        bench.apply(out.woofer_command, out.tweeter_command, out.tip_tilt_command)
        bench.advance()
    assert max(errs) < 0.01


def test_a_set_trained_without_the_tilt_leaves_the_tilt_loop_alone(tiny):
    tr = run_closed_loop(tiny, "integrator", frames=400, atmosphere_seed=7)
    g = measurement_gain(build_reconstructor(tiny))
    cs = train_lmmse(tr.telemetry["pol"], None, velocity_subap_per_frame=(0.25, 0.0), delay_frames=2,
                     measurement_gain=g, history_frames=4)
    assert not cs.predicts_tilt
    cs.validate()  # a fit, not yet a set a controller may run
    back = LmmseCoefficients.from_dict(cs.to_dict())
    assert not back.predicts_tilt
    back.validate()
    loop = build_fast_loop(tiny, LmmseController(back))
    assert loop.tip_tilt_controller is None  # the loop's tilt integrator
    r = run_closed_loop(tiny, "lmmse", frames=400, coefficients=cs).summary
    assert r["stable"]


def _grid_rms(tele, n):
    from pfc_core.replay import _plane_rms

    grid = FourierGrid(n)
    w = np.where(grid.piston_mask, 0.0, grid.mode_weight) / float(n) ** 4
    r = tele["residual"].astype(complex)
    modes = np.einsum("lk,tlk->t", w, r.real**2 + r.imag**2)
    return np.sqrt(modes + _plane_rms(n) ** 2 * np.sum(tele["tilt_residual"] ** 2, axis=1))


def test_replay_reproduces_the_closed_loop_and_judge_picks_by_margin(tiny, trained):
    from pfc_core.replay import judge, replay
    from services.assembly import build_controller

    g = measurement_gain(build_reconstructor(tiny))
    tt = dict(tip_tilt_gain=tiny.bench.dm.tip_tilt.gain, tip_tilt_leak=tiny.bench.dm.tip_tilt.leak)
    for kind, cs in (("integrator", None), ("pfc", None), ("lmmse", trained)):
        run = run_closed_loop(tiny, kind, frames=300, coefficients=cs, keep_pol_slopes=True)
        t = run.telemetry
        ctrl = build_controller(tiny, kind, cs)
        got = replay(ctrl, t["pol"], measurement_gain=g, tilt_pol=t["tilt_pol_wfs"],
                     pol_slopes=t.get("pol_slopes"), **tt)
        ref = _grid_rms(t, 16)
        # the woofer terms of the few uncompensated modes and complex64 telemetry: not exact
        np.testing.assert_allclose(got[10:], ref[10:], rtol=2e-2, err_msg=kind)
    # judged on the integrator's POL (another screen than the training one): the predictor wins
    t = run_closed_loop(tiny, "integrator", frames=400, keep_pol_slopes=True).telemetry
    cands = {k: build_controller(tiny, k, trained if k == "lmmse" else None) for k in ("integrator", "pfc", "lmmse")}
    j = judge(cands, t["pol"], measurement_gain=g, tilt_pol=t["tilt_pol_wfs"], current="pfc", margin=0.1, **tt)
    res = j["predicted_residual_nm"]
    assert res["lmmse"] < res["pfc"] < res["integrator"]
    assert j["pick"] == "lmmse" and j["best"] == "lmmse"
    j = judge(cands, t["pol"], measurement_gain=g, tilt_pol=t["tilt_pol_wfs"], current="pfc", margin=0.99, **tt)
    assert j["pick"] == "pfc"  # not by a 99 % margin


def _random_set(n, velocity, history_frames, aperture=None, delay_frames=2, seed=3):
    """A validated set trained on white POL: its weights are arbitrary but fixed (for the twin test)."""
    rng = np.random.default_rng(seed)
    half = FourierGrid(n).half_shape
    pol = (rng.standard_normal((160, *half)) + 1j * rng.standard_normal((160, *half))) * 30.0
    g = np.clip(np.abs(rng.standard_normal(half)), 0.3, 1.0)
    cs = train_lmmse(pol, rng.standard_normal((160, 2)), velocity_subap_per_frame=velocity,
                     delay_frames=delay_frames, measurement_gain=g, history_frames=history_frames,
                     aperture=aperture, ridge=1e-2, seed=seed)
    cs.validate()
    return cs


@pytest.mark.parametrize("velocity, history_frames, circular", [
    ((0.25, 0.0), 8, False),      # leading edge along x: column runs
    ((0.18, -0.27), 6, False),    # diagonal, negative y shifts: rows and columns
    ((-0.3, 0.1), 5, True),       # a circular pupil: irregular classes, many lone subapertures
])
def test_compiled_prediction_is_the_numpy_prediction_to_float32_rounding(monkeypatch, velocity, history_frames,
                                                                          circular):
    """The compiled step (padded float32 history, runs, single-precision FFTs) against the numpy gather.

    Every frame's predicted slopes and command agree to 1e-5 of their RMS, through the one-frame
    start, a detected jump, externally given POL slopes and a bumpless restart.
    """
    from pfc_core import _kernels
    from pfc_core.aperture import pupil_mask

    if not _kernels.enabled():
        pytest.skip("numba not available")
    n = 16
    ap = pupil_mask(n, 15.0, "circular", 0.0) if circular else None
    cs = _random_set(n, velocity, history_frames, ap)
    fast = LmmseController(cs)
    monkeypatch.setenv("PFC_NO_NUMBA", "1")
    slow = LmmseController(cs)
    assert fast._k_pred is not None and slow._k_pred is None
    assert len(fast._k_runs) and (len(fast._k_singles) or not circular)
    rng = np.random.default_rng(11)
    half = FourierGrid(n).half_shape
    rel = lambda a, b: np.abs(a - b).max() / np.sqrt(np.mean(np.abs(b) ** 2))
    worst_pred = worst_cmd = 0.0
    for i in range(70):
        r = (rng.standard_normal(half) + 1j * rng.standard_normal(half)) * (50 if i != 40 else 5000)  # 40: a jump
        if i == 55:
            for c in (fast, slow):
                c.start_from(c.state()["command"])
        if i == 30:
            ext = rng.standard_normal((2, n, n)) * 20
            fast.observe_pol_slopes(*ext)
            slow.observe_pol_slopes(*ext)
        fast.observe_tip_tilt(0.3 * np.sin(i), -0.1)
        slow.observe_tip_tilt(0.3 * np.sin(i), -0.1)
        a, b = fast.step(r), slow.step(r)
        head = (fast._head - 1) % fast.delay_frames
        pa, pb = fast._pred_ring[head], slow._pred_ring[head]
        worst_pred = max(worst_pred, rel(pa, pb))
        worst_cmd = max(worst_cmd, rel(a, b))
        np.testing.assert_allclose(fast.tip_tilt_controller.step(0, 0), slow.tip_tilt_controller.step(0, 0),
                                   rtol=0, atol=1e-5 * np.sqrt(np.mean(pb**2)))
        assert fast._countdown == slow._countdown
    assert fast.jumps == slow.jumps >= 1
    assert worst_pred < 1e-5 and worst_cmd < 1e-5, (worst_pred, worst_cmd)
    np.testing.assert_allclose(fast.state()["history"], slow.state()["history"], rtol=0,
                               atol=1e-6 * np.abs(slow.state()["history"]).max())


@pytest.mark.parametrize("circular, tilt", [(False, True), (True, True), (True, False)])
def test_mirror_slope_model_compiled_and_numpy_agree(monkeypatch, circular, tilt):
    from pfc_core import _kernels
    from pfc_core.aperture import pupil_mask
    from pfc_core.lmmse import MirrorSlopeModel

    if not _kernels.enabled():
        pytest.skip("numba not available")
    n, rng = 12, np.random.default_rng(6)
    wx, wy = rng.standard_normal((2, 9, n, n))
    ap = pupil_mask(n, 11.0, "circular", 0.0) if circular else None
    fast = MirrorSlopeModel(wx, wy, ap)
    monkeypatch.setenv("PFC_NO_NUMBA", "1")
    slow = MirrorSlopeModel(wx, wy, ap)
    assert fast._kernel is not None and slow._kernel is None
    w, t, tt = rng.standard_normal(9) * 30, rng.standard_normal((n, n)) * 20, (np.array([0.4, -0.3]) if tilt else None)
    a = fast.slopes_into(w, t.T, tt, np.full((2, n, n), np.nan))  # a non-contiguous command too
    b = slow.slopes_into(w, t.T, tt, np.full((2, n, n), np.nan))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    if circular:
        assert np.all(a[:, ~ap] == 0) and np.abs(a[:, ap]).max() > 1.0  # outside the pupil: no slopes
