"""Compiled (numba) and numpy paths of the fast loop give the same numbers.

Each object picks its path at construction from pfc_core._kernels.enabled()
(PFC_NO_NUMBA=1 forces numpy), so every test builds a twin on each path and
feeds both the same input. Agreement is to rounding: the kernels do the same
per-element arithmetic, only long sums may group their terms differently.
"""

from __future__ import annotations

import numpy as np
import pytest

import helpers
from pfc_core import _kernels
from pfc_core.controllers import LeakyIntegrator, PredictiveController
from pfc_core.dm import WooferModel
from pfc_core.dm_chain import DmChain
from pfc_core.fourier import FourierGrid
from pfc_core.ftr import FourierReconstructor, FTRInputError, forward_slopes
from pfc_core.kalman import WindLayer, design_pfc, frozen_flow_model
from pfc_core.loop import FastLoop
from pfc_core.priors import von_karman_mode_variance, white_noise_mode_variance

pytestmark = pytest.mark.skipif(not _kernels.numba_available(), reason="numba is not installed")

N = 16
TOL = 1e-12


def _twins(monkeypatch, factory):
    """(numpy-path object, compiled-path object) from the same factory."""
    monkeypatch.setenv("PFC_NO_NUMBA", "1")
    a = factory()
    monkeypatch.setenv("PFC_NO_NUMBA", "0")
    b = factory()
    return a, b


def _close(a, b, scale=None):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    if b.size == 0:
        return
    s = max(np.abs(b).max(), 1.0) if scale is None else scale
    np.testing.assert_allclose(a, b, rtol=0, atol=TOL * s)


def _crandn(rng, shape):
    return rng.normal(size=shape) + 1j * rng.normal(size=shape)


def test_switch_follows_the_environment(monkeypatch):
    monkeypatch.setenv("PFC_NO_NUMBA", "1")
    assert not _kernels.enabled()
    assert LeakyIntegrator(N, 0.3, 0.99, 2)._kernel is None
    monkeypatch.setenv("PFC_NO_NUMBA", "")
    assert _kernels.enabled()
    assert LeakyIntegrator(N, 0.3, 0.99, 2)._kernel is not None
    with pytest.raises(KeyError):
        _kernels.get("no_such_kernel")


def test_kernels_refuse_wrong_types_instead_of_compiling():
    # explicit signatures: a wrong dtype or layout is an error, never a silent compile mid-frame
    k = _kernels.get("integrator_step")
    z = np.zeros((N, N // 2 + 1), complex)
    with pytest.raises(TypeError):
        k(z.astype(np.complex64), z, z, 0.5)
    with pytest.raises(TypeError):
        k(np.zeros((N // 2 + 1, N), complex).T, z, z, 0.5)


@pytest.mark.parametrize("tip_tilt", [True, False])
@pytest.mark.parametrize("geometry", ["mod-hud", "fried"])
def test_ftr_same_modes_and_tilt(monkeypatch, tip_tilt, geometry):
    a, b = _twins(monkeypatch, lambda: FourierReconstructor(N, geometry, tip_tilt=tip_tilt))
    assert b._k_load is not None and a._k_load is None
    rng = np.random.default_rng(3)
    ra = np.zeros((N, N // 2 + 1), complex)
    rb = np.zeros_like(ra)
    for _ in range(5):
        sx, sy = rng.normal(size=(2, N, N)) * 7.0 + rng.normal(size=(2, 1, 1)) * 3.0
        a.reconstruct_modes(sx, sy, out=ra)
        b.reconstruct_modes(sx, sy, out=rb)
        _close(rb, ra)
        _close(b.last_tip_tilt, a.last_tip_tilt, scale=10.0)
        # the no-out call (numpy on both) is unchanged
        _close(b.reconstruct_modes(sx, sy), ra)
    # an independent forward model: a periodic phase comes back from its own Fried slopes
    grid = FourierGrid(N)
    phase = np.fft.irfft2(np.where(grid.waffle_mask, 0, _crandn(rng, grid.half_shape)), s=(N, N))
    b.reconstruct_modes(*forward_slopes(phase, geometry), out=rb)
    if geometry == "fried":
        _close(np.where(b.controlled, rb, 0), np.where(b.controlled, np.fft.rfft2(phase), 0))


def test_ftr_bad_slopes_raise_on_both_paths(monkeypatch):
    a, b = _twins(monkeypatch, lambda: FourierReconstructor(N, "mod-hud", tip_tilt=True))
    out = np.zeros((N, N // 2 + 1), complex)
    sx = np.zeros((N, N))
    sy = np.zeros((N, N))
    sy[3, 4] = np.nan
    for ftr in (a, b):
        out[...] = 1.0
        with pytest.raises(FTRInputError, match="sy contains 1 NaN"):
            ftr.reconstruct_modes(sx, sy, out=out)
        assert np.all(out == 1.0)  # nothing written before the error
    # non-contiguous / float32 input takes the numpy route on the compiled object: same result
    rng = np.random.default_rng(0)
    big = rng.normal(size=(N, 2 * N))
    a.reconstruct_modes(big[:, ::2], big[:, 1::2].astype(np.float32), out=out)
    ref = out.copy()
    b.reconstruct_modes(big[:, ::2], big[:, 1::2].astype(np.float32), out=out)
    _close(out, ref)


def _pfc_set(delay, n=N):
    layers = [WindLayer((0.25, 0.0), 0.5, 0.999), WindLayer((0.0, 0.125), 0.3, 0.998), WindLayer((-0.05, 0.05), 0.2)]
    return helpers.pfc_set(n, delay, layers, mode_variance=von_karman_mode_variance(n, 40.0, 120.0),
                           noise_variance=white_noise_mode_variance(n, 5.0), static_fraction=0.1)


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_pfc_same_commands_and_state(monkeypatch, delay):
    cs = _pfc_set(delay)
    a, b = _twins(monkeypatch, lambda: PredictiveController(cs))
    assert b._kernel is not None and a._kernel is None
    rng = np.random.default_rng(delay)
    for i in range(40):
        r = _crandn(rng, (N, N // 2 + 1)) * 10.0
        _close(b.step(r), a.step(r))
        if i == 20:  # bumpless restart mid-run on both
            cmd = a.state()["command"]
            a.start_from(cmd)
            b.start_from(cmd)
    sa, sb = a.state(), b.state()
    for key in sa:
        _close(sb[key], sa[key])
    a.reset()
    b.reset()
    r = _crandn(rng, (N, N // 2 + 1))
    _close(b.step(r), a.step(r))


def test_integrator_same_commands(monkeypatch):
    grid = FourierGrid(N)
    pmg = np.random.default_rng(1).uniform(0.5, 1.5, grid.half_shape)
    a, b = _twins(monkeypatch, lambda: LeakyIntegrator(N, 0.3, 0.99, 2, per_mode_gain=pmg))
    rng = np.random.default_rng(2)
    for _ in range(30):
        r = _crandn(rng, grid.half_shape)
        _close(b.step(r), a.step(r))


@pytest.mark.parametrize("compensate", [False, True])
@pytest.mark.parametrize("plain", [False, True])
def test_dm_chain_same_commands_with_clipping(monkeypatch, compensate, plain):
    woofer = WooferModel(N)
    rng = np.random.default_rng(5)
    patterns = rng.normal(size=(woofer.n_actuators + 2, N, N)) * 0.1

    def make():
        c = DmChain(woofer, 0.99, 0.995, 12.0, 25.0, plain_difference=plain)
        if compensate:
            c.set_wfs_compensation(patterns)
        return c

    a, b = _twins(monkeypatch, make)
    assert b._k_split is not None and a._k_split is None
    # a random walk plus a growing smooth bump: both mirrors drift into their strokes and clip
    bump = np.outer(np.hanning(N), np.hanning(N))
    walk = np.cumsum(rng.normal(size=(120, N, N)) * 3.0, axis=0) + np.arange(120)[:, None, None] * bump
    for i, d in enumerate(walk):
        tt = rng.normal(size=2) if i % 3 else None
        wa, ta = a.step(d, tt)
        wb, tb = b.step(d, tt)
        _close(wb, wa, scale=100.0)
        _close(tb, ta, scale=100.0)
        assert b.clip_counts == a.clip_counts
    assert a.clip_counts["tweeter_total"] > 0 and a.clip_counts["woofer_total"] > 0
    np.testing.assert_array_equal(b.tweeter_clips_per_actuator, a.tweeter_clips_per_actuator)
    np.testing.assert_array_equal(b.woofer_clips_per_actuator, a.woofer_clips_per_actuator)
    a.reset()
    b.reset()
    wa, ta = a.step(walk[0])
    wb, tb = b.step(walk[0])
    _close(wb, wa, scale=100.0)
    _close(tb, ta, scale=100.0)


class _Plant:
    """Fried-slope bench with a D-frame delay; the woofer as its (periodic) grid model."""

    def __init__(self, woofer, delay):
        self.woofer = woofer
        self.queue = [(np.zeros(woofer.n_actuators), np.zeros((N, N))) for _ in range(delay)]

    def slopes(self, phase):
        w, t = self.queue.pop(0)
        return forward_slopes(phase - t - self.woofer.surface_on_grid(w), "fried")

    def apply(self, w, t):
        self.queue.append((w.copy(), t.copy()))


@pytest.mark.parametrize(
    "delay, mirror, compensate, stroke",
    [(2, False, True, 1e4), (3, False, True, 1e4), (2, True, True, 1e4), (2, True, False, 1e4),
     (1, False, False, 1e4), (2, True, True, 3.0)],
)
def test_closed_loop_same_on_both_paths(monkeypatch, delay, mirror, compensate, stroke):
    """PFC + tip/tilt through the whole FastLoop on a frozen-flow screen, open/close and a swap.

    The compiled loop runs its fused frame (two kernels) while closed; tip/tilt to the woofer
    or to a mirror, with and without the woofer compensation, and with clipping mirrors.
    """
    woofer = WooferModel(N)
    cs = _pfc_set(delay)

    def make():
        ftr = FourierReconstructor(N, "mod-hud", tip_tilt=True)
        chain = DmChain(woofer, 0.99, 0.995, stroke, stroke)
        gain = np.where(ftr.controlled, 0.9, 1.0)
        return FastLoop(ftr, PredictiveController(cs), chain, delay, measurement_gain=gain,
                        compensate_woofer=compensate, tip_tilt_mirror=mirror)

    a, b = _twins(monkeypatch, make)
    assert b.compiled and not a.compiled
    assert b._fused and not a._fused
    assert b.warm_up() >= 0.0 and a.warm_up() >= 0.0
    pa, pb = _Plant(woofer, delay), _Plant(woofer, delay)
    rng = np.random.default_rng(7)
    grid = FourierGrid(N)
    modes = _crandn(rng, grid.half_shape) / np.maximum(np.hypot(grid.k, grid.l), 1) ** 2
    screen = np.fft.irfft2(np.where(grid.piston_mask, 0, modes), s=(N, N)) * 50.0
    tilt = np.add.outer(np.arange(N) * 0.3, np.arange(N) * -0.2)
    rms = []
    for i in range(90):
        phase = np.fft.irfft2(np.fft.rfft2(screen) * np.exp(-2j * np.pi * grid.k * 0.25 * i / N), s=(N, N))
        phase = phase + tilt * np.sin(0.1 * i)
        oa = a.step(*pa.slopes(phase))
        ob = b.step(*pb.slopes(phase))
        for name in ("woofer_command", "tweeter_command", "residual_modes", "pol_modes", "command_modes",
                     "position", "tip_tilt_residual", "tip_tilt_state", "tip_tilt_command"):
            _close(getattr(ob, name), getattr(oa, name), scale=1e3)
        pa.apply(oa.woofer_command, oa.tweeter_command)
        pb.apply(ob.woofer_command, ob.tweeter_command)
        rms.append(np.sqrt(np.mean(np.abs(oa.residual_modes) ** 2)))
        if i == 40:
            a.open_loop()
            b.open_loop()
        if i == 50:
            a.close_loop()
            b.close_loop()
        if i == 70:
            a.set_controller(PredictiveController(cs))
            b.set_controller(PredictiveController(cs))
        assert b.dm_chain.clip_counts == a.dm_chain.clip_counts
    assert a.counters == b.counters
    if stroke > 1e3:
        assert a.counters["woofer_clips"] == 0 and a.counters["tweeter_clips"] == 0
        assert rms[35] < 0.5 * rms[45]  # the loop does close (open-loop frames are worse)
    else:
        assert a.counters["tweeter_clips"] > 0  # the clipping branch of the fused chain ran


def test_fused_frame_rejects_bad_slopes_without_changing_state(monkeypatch):
    """Non-finite slopes raise before any state changes; other dtypes take the general path."""
    woofer = WooferModel(N)
    cs = _pfc_set(2)

    def make():
        ftr = FourierReconstructor(N, "mod-hud", tip_tilt=True)
        return FastLoop(ftr, PredictiveController(cs), DmChain(woofer, 0.99, 0.995, 1e4, 1e4), 2,
                        tip_tilt_mirror=True)

    a, b = _twins(monkeypatch, make)
    assert b._fused
    rng = np.random.default_rng(11)
    for _ in range(5):
        sx, sy = rng.normal(size=(2, N, N)) + 0.4
        a.step(sx, sy)
        b.step(sx, sy)
    before = {k: v.copy() for k, v in b.controller.state().items()}
    ring, act, head = b._ring.copy(), b._act_ring.copy(), b._head
    bad = rng.normal(size=(N, N))
    bad[3, 4] = np.nan
    with pytest.raises(FTRInputError, match="sy"):
        b.step(np.ones((N, N)), bad)
    with pytest.raises(FTRInputError, match="sx"):
        b.step(np.where(np.isnan(bad), np.inf, bad), np.zeros((N, N)))
    for k, v in b.controller.state().items():
        np.testing.assert_array_equal(v, before[k])
    np.testing.assert_array_equal(b._ring, ring)
    np.testing.assert_array_equal(b._act_ring, act)
    assert b._head == head and b.frame == a.frame
    # float32 and non-contiguous slopes: the general (validating) path, same numbers
    sx, sy = rng.normal(size=(2, N, N)) - 0.2
    oa = a.step(sx.astype(np.float32), np.asfortranarray(sy))
    ob = b.step(sx.astype(np.float32), np.asfortranarray(sy))
    for name in ("woofer_command", "tweeter_command", "pol_modes", "command_modes", "tip_tilt_command"):
        _close(getattr(ob, name), getattr(oa, name), scale=1e3)
    with pytest.raises(FTRInputError):
        b.step(np.zeros((N, N + 1)), np.zeros((N, N + 1)))


@pytest.mark.parametrize("variant", ["aperture", "complex_static_alpha", "no_gain", "two_layers"])
def test_fused_frame_variants_same_on_both_paths(monkeypatch, variant):
    """The fused frame's other branches: a managed aperture (slopes loaded and managed by the FTR,
    then packed for the one complex FFT), a static layer whose alpha is not real (complex product
    instead of the real scaling), no measurement gain (POL without the product) and another
    number of layers (its own specialisation of the kernel)."""
    from pfc_core.aperture import pupil_mask

    woofer = WooferModel(N)
    if variant == "two_layers":
        model = frozen_flow_model(N, von_karman_mode_variance(N, 40.0, 120.0), white_noise_mode_variance(N, 5.0),
                                  [WindLayer((0.2, -0.1), 1.0, 0.999)], static_fraction=0.2)
        cs = design_pfc(model, 2)
        assert cs.alphas.shape[0] == 2
    else:
        cs = _pfc_set(2)
    ap = pupil_mask(N, N - 4.0, "circular", 0.0) if variant == "aperture" else None

    def make():
        ftr = FourierReconstructor(N, "mod-hud", aperture=ap, tip_tilt=True)
        gain = None if variant == "no_gain" else np.where(ftr.controlled, 0.9, 1.0)
        return FastLoop(ftr, PredictiveController(cs), DmChain(woofer, 0.99, 0.995, 1e4, 1e4), 2,
                        measurement_gain=gain, tip_tilt_mirror=False)

    a, b = _twins(monkeypatch, make)
    assert b._fused and not a._fused
    assert b.controller._a0_real  # the static layer: a real leak
    if variant == "complex_static_alpha":
        b.controller._a0_real = False
        b._update_fused()  # the fused kernel's prepared arguments hold the flag
    assert (b.reconstructor._k_load_z is None) == (variant == "aperture")
    rng = np.random.default_rng(5)
    for i in range(30):
        sx, sy = rng.normal(size=(2, N, N)) * 3.0 + np.array([0.3, -0.2])[:, None, None] * np.sin(0.2 * i)
        oa, ob = a.step(sx, sy), b.step(sx, sy)
        for name in ("woofer_command", "tweeter_command", "residual_modes", "pol_modes", "command_modes",
                     "position", "tip_tilt_residual", "tip_tilt_state", "tip_tilt_command"):
            _close(getattr(ob, name), getattr(oa, name), scale=1e3)
    assert np.abs(ob.tip_tilt_state).max() > 0.01  # the tilt path carried a signal


@pytest.mark.skipif(not _kernels.numba_available(), reason="numba not importable")
def test_warm_up_builds_the_fused_kernel_of_the_layer_counts_a_swap_may_bring():
    # A controller of another layer count installed by a hot swap must find its fused kernel
    # built: compiling it then would hold the interpreter for seconds in the running loop.
    from pfc_core.loop import FastLoop

    ftr = FourierReconstructor(N, "mod-hud", tip_tilt=True)
    loop = FastLoop(ftr, PredictiveController(_pfc_set(2)), DmChain(WooferModel(N), 0.99, 0.995, 1e6, 1e6), 2)
    counts = (1, 2)  # counts the suite builds anyway: no extra compilation on a fresh checkout
    loop.warm_up(layers=counts)
    for n_layers in counts:
        assert ("loop_front", n_layers) in _kernels._compiled


def test_fused_frame_contract_each_part_exports_a_plan_and_the_loop_reads_nothing_else(monkeypatch):
    """The fused frame uses only what the reconstructor, controller and chain export (pfc_core.fused):
    the plans hold the parts' own buffers with the documented shapes, the fused step moves the
    controller's innovation ring only through the plan, and loop.py touches no other class's privates."""
    import re
    from pathlib import Path

    import pfc_core.loop as loop_mod
    from pfc_core.fused import FusedChain, FusedPredictor, FusedReconstruction

    if not _kernels.enabled():
        pytest.skip("compiled kernels disabled")
    half = FourierGrid(N).half_shape
    woofer = WooferModel(N)
    for delay in (1, 2, 3):
        cs = _pfc_set(delay)
        ctrl = PredictiveController(cs)
        ftr = FourierReconstructor(N, "mod-hud", tip_tilt=True)
        chain = DmChain(woofer, 0.99, 0.995, 1e4, 1e4)
        fp, cp, kp = ftr.fused_plan(), ctrl.fused_plan(), chain.fused_plan()
        assert isinstance(fp, FusedReconstruction) and isinstance(cp, FusedPredictor) and isinstance(kp, FusedChain)
        assert fp.filters.shape == (2, *half) and fp.filters.dtype == complex and fp.mean_slopes.shape == (2,)
        assert fp.count == N * N
        layers = cs.alphas.shape[0]
        assert cp.layers.shape == cp.alphas.shape == cp.gains.shape == (layers, *half)
        assert cp.filters.shape == (delay - 1, *half) and cp.history.shape == (max(delay - 1, 1), *half)
        assert cp.layer_count_token == (0,) * layers and kp.tilt_command.shape == (2,)
        loop = FastLoop(ftr, ctrl, chain, delay)
        assert loop._fused
        heads = [cp.head()]
        rng = np.random.default_rng(delay)
        for _ in range(4):
            loop.step(*rng.normal(size=(2, N, N)))
            heads.append(cp.head())
            np.testing.assert_array_equal(cp.layers, ctrl.state()["layer_prediction"])  # the controller's own state
        m = delay - 1
        assert heads == ([(-i) % m for i in range(5)] if m else [0] * 5)
    # a controller without a plan (the integrator): the fused front and chain around its own step
    loop.set_controller(LeakyIntegrator(N, 0.3, 0.99, delay, controlled=ftr.controlled))
    assert not loop._fused and loop._front
    source = Path(loop_mod.__file__).read_text()
    peeks = re.findall(r"\b(?:ftr|ctrl|chain|reconstructor|dm_chain|controller|c)\._[a-z]\w*", source)
    assert not peeks, f"loop.py reads private attributes of other classes: {sorted(set(peeks))}"


def _lmmse_set(gain, measured: bool):
    """A slope predictor for the N x N loop (white training data: arbitrary but fixed weights)."""
    from pfc_core.lmmse import train_lmmse

    rng = np.random.default_rng(4)
    half = FourierGrid(N).half_shape
    pol = _crandn(rng, (120, *half)) * 30.0
    slopes = rng.normal(size=(120, 2, N, N)) * 5.0 if measured else None
    cs = train_lmmse(pol, rng.normal(size=(120, 2)), velocity_subap_per_frame=(0.25, -0.1), delay_frames=2,
                     measurement_gain=gain, history_frames=6, ridge=1e-2, slopes=slopes)
    cs.validate()
    return cs


@pytest.mark.parametrize("kind, mirror", [("integrator", False), ("integrator", True), ("lmmse", True),
                                          ("lmmse", False), ("lmmse-measured", True)])
def test_front_frame_same_as_general_path(monkeypatch, kind, mirror):
    """A controller without a fused recursion (integrator, slope predictor) runs between the fused
    frame's front kernel (FTR, POL, tip/tilt) and its compiled chain: the same outputs as the general
    path with the same compiled parts, through open/close and a swap; the slope predictor's own tilt
    loop and measured POL slopes included."""
    from pfc_core.lmmse import LmmseController

    if not _kernels.enabled():
        pytest.skip("compiled kernels disabled")
    woofer = WooferModel(N)
    gain = np.where(FourierReconstructor(N, "mod-hud", tip_tilt=True).controlled, 0.9, 1.0)
    cs = _lmmse_set(gain, kind == "lmmse-measured") if kind != "integrator" else None

    def controller():
        if cs is None:
            return LeakyIntegrator(N, 0.3, 0.99, 2, measurement_gain=gain)
        return LmmseController(cs)

    def make():
        ftr = FourierReconstructor(N, "mod-hud", tip_tilt=True)
        return FastLoop(ftr, controller(), DmChain(woofer, 0.99, 0.995, 1e4, 1e4), 2, measurement_gain=gain,
                        tip_tilt_mirror=mirror)

    monkeypatch.setenv("PFC_NO_NUMBA", "0")
    a, b = make(), make()
    assert b._front and not b._fused and b.compiled
    a._front = False  # the general path
    assert (b.tip_tilt_controller is not None) == (kind != "integrator")
    fronts = []
    front = b._step_front
    b._step_front = lambda sx, sy: fronts.append(1) or front(sx, sy)
    pa, pb = _Plant(woofer, 2), _Plant(woofer, 2)
    rng = np.random.default_rng(8)
    grid = FourierGrid(N)
    modes = _crandn(rng, grid.half_shape) / np.maximum(np.hypot(grid.k, grid.l), 1) ** 2
    screen = np.fft.irfft2(np.where(grid.piston_mask, 0, modes), s=(N, N)) * 50.0
    tilt = np.add.outer(np.arange(N) * 0.3, np.arange(N) * -0.2)
    # the slope predictor's float32 arithmetic can round a last-bit difference of its input either way
    tol = TOL if cs is None else 1e-6
    for i in range(60):
        phase = np.fft.irfft2(np.fft.rfft2(screen) * np.exp(-2j * np.pi * grid.k * 0.25 * i / N), s=(N, N))
        phase = phase + tilt * np.sin(0.1 * i)
        mean = np.array([0.4, -0.3])[:, None, None] * np.sin(0.15 * i)  # a tilt the periodic plant cannot make
        oa = a.step(*(pa.slopes(phase) + mean))
        ob = b.step(*(pb.slopes(phase) + mean))
        for name in ("woofer_command", "tweeter_command", "residual_modes", "pol_modes", "command_modes",
                     "position", "tip_tilt_residual", "tip_tilt_state", "tip_tilt_command"):
            x, y = getattr(ob, name), getattr(oa, name)
            np.testing.assert_allclose(x, y, rtol=0, atol=tol * max(np.abs(y).max(), 1.0), err_msg=f"{name} {i}")
        if cs is not None and cs.slope_source == "measured":
            np.testing.assert_allclose(b.pol_slopes, a.pol_slopes, rtol=0, atol=1e-9 * np.abs(a.pol_slopes).max())
        pa.apply(oa.woofer_command, oa.tweeter_command)
        pb.apply(ob.woofer_command, ob.tweeter_command)
        if i == 25:
            a.open_loop()
            b.open_loop()
        if i == 30:
            a.close_loop()
            b.close_loop()
        if i == 45:
            a.set_controller(controller())
            b.set_controller(controller())
            a._front = False
    assert np.abs(ob.tip_tilt_state).max() > 0.01  # the tilt path carried a signal
    assert a.counters == b.counters
    assert len(fronts) == b.counters["closed_frames"]  # every closed frame took the front path
