"""FastLoop against a perfect synthetic plant (the test's own forward model of the timing)."""

import numpy as np
import pytest

from pfc_core.controllers import LeakyIntegrator
from pfc_core.dm import WooferModel
from pfc_core.dm_chain import DmChain
from pfc_core.fourier import FourierGrid
from pfc_core.ftr import FourierReconstructor, forward_slopes
from pfc_core.loop import TIMING_STAGES, FastLoop, LoopError

N = 16


class Plant:
    """Noise-free Shack-Hartmann bench on the phase grid, with the timing of docs/ARCHITECTURE.md.

    Slopes of frame n: Fried slopes of ``phi[n] - S[n]``, with ``S[n]`` the
    mirrors made by the commands of frame ``n - D``: the tweeter periodic (its
    pixels are Fried-exact), the woofer a real, non-periodic surface sampled on
    corners 0..N (corner N is not corner 0 for it).
    """

    def __init__(self, woofer, delay):
        self.woofer = woofer
        self.queue = [(np.zeros(woofer.n_actuators), np.zeros((N, N))) for _ in range(delay)]
        c = np.arange(N + 1, dtype=float)
        self._yy, self._xx = np.meshgrid(c, c, indexing="ij")

    def woofer_slopes(self, w):
        s = self.woofer.surface(w, self._yy, self._xx)
        dx = s[:, 1:] - s[:, :-1]
        dy = s[1:, :] - s[:-1, :]
        return 0.5 * (dx[:-1] + dx[1:]), 0.5 * (dy[:, :-1] + dy[:, 1:])

    def slopes(self, phase):
        w, t = self.queue[0]
        px, py = forward_slopes(phase - t, "fried")
        wx, wy = self.woofer_slopes(w)
        return px - wx, py - wy

    def apply(self, woofer_cmd, tweeter_cmd):
        self.queue.pop(0)
        self.queue.append((woofer_cmd.copy(), tweeter_cmd.copy()))


def smooth_phase(seed, rms=100.0):
    rng = np.random.default_rng(seed)
    grid = FourierGrid(N)
    f = np.hypot(grid.k, grid.l)
    modes = (rng.normal(size=grid.half_shape) + 1j * rng.normal(size=grid.half_shape)) / np.maximum(f, 1) ** 2
    phase = np.fft.irfft2(np.where(grid.waffle_mask, 0, modes), s=(N, N))
    phase -= phase.mean()
    return phase * rms / phase.std()


def shifted(phase, shift_x):
    """Periodic frozen-flow translation toward +x by shift_x subapertures."""
    grid = FourierGrid(N)
    modes = np.fft.rfft2(phase) * np.exp(-2j * np.pi * grid.k * shift_x / N)
    return np.fft.irfft2(modes, s=(N, N))


def make_loop(delay=2, gain=0.4, leak=1.0, **chain_kw):
    ftr = FourierReconstructor(N, "fried")  # exact inverse of the plant's Fried slopes: measurement gain 1
    woofer = WooferModel(N)
    chain_args = dict(woofer_leak=0.99, tweeter_leak=0.995, woofer_stroke_nm=1e6, tweeter_stroke_nm=1e6)
    chain_args.update(chain_kw)
    chain = DmChain(woofer, **chain_args)
    ctrl = LeakyIntegrator(N, gain, leak, delay, controlled=ftr.controlled)
    return FastLoop(ftr, ctrl, chain, delay), Plant(woofer, delay)


def run(loop, plant, phases, gain=1.0):
    """Step loop + plant over phases; returns measured residual RMS, relative POL errors, positions."""
    res_rms, pol_err, cmds = [], [], []
    grid = loop.grid
    ctrl_mask = loop.reconstructor.controlled
    for phase in phases:
        sx, sy = plant.slopes(phase)
        out = loop.step(sx, sy)
        plant.apply(out.woofer_command, out.tweeter_command)
        res_rms.append(float(grid.rms_from_modes(out.residual_modes)))
        true_modes = np.where(ctrl_mask, gain * np.fft.rfft2(phase), 0)
        pol_err.append(np.abs(out.pol_modes - true_modes).max() / np.abs(true_modes).max())
        cmds.append(out.position.copy())
    return np.array(res_rms), np.array(pol_err), np.array(cmds)


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_integrator_converges_on_a_static_phase(delay):
    loop, plant = make_loop(delay=delay, gain=0.3)
    phase = smooth_phase(1)
    rms, pol_err, cmds = run(loop, plant, [phase] * 150)
    assert rms[0] == pytest.approx(phase.std())
    assert rms[-1] < 1e-6 * rms[0]
    np.testing.assert_allclose(cmds[-1], cmds[-2], atol=1e-6 * np.abs(phase).max())  # settled
    assert pol_err.max() < 1e-10  # POL equals the true phase at every frame


def test_pol_equals_true_phase_under_frozen_flow_and_leaks():
    loop, plant = make_loop(delay=2, gain=0.25, leak=0.99)
    base = smooth_phase(2)
    phases = [shifted(base, 0.25 * n) for n in range(120)]
    rms, pol_err, _ = run(loop, plant, phases)
    assert pol_err.max() < 1e-10
    # closed loop lowers the residual well below the open-loop phase
    assert rms[-20:].mean() < 0.5 * base.std()


def test_pol_with_mod_hud_on_fried_slopes_is_the_measured_phase():
    """mod-hud FTR on a Fried sensor: with g = its transfer, POL = T FFT(phi) exactly, closed loop."""
    ftr = FourierReconstructor(N, "mod-hud")
    gain = ftr.transfer("fried").real
    woofer = WooferModel(N)
    chain = DmChain(woofer, 0.99, 0.995, 1e6, 1e6)
    ctrl = LeakyIntegrator(N, 0.3, 0.99, 2, controlled=ftr.controlled)
    loop = FastLoop(ftr, ctrl, chain, 2, measurement_gain=gain)
    base = smooth_phase(3)
    rms, pol_err, _ = run(loop, Plant(woofer, 2), [shifted(base, 0.2 * n) for n in range(80)], gain=gain)
    assert pol_err.max() < 1e-10
    assert rms[-10:].mean() < 0.5 * rms[0]
    # with g = 1 the POL would be wrong wherever T < 1
    loop1 = FastLoop(ftr, LeakyIntegrator(N, 0.3, 0.99, 2, controlled=ftr.controlled),
                     DmChain(woofer, 0.99, 0.995, 1e6, 1e6), 2)
    _, pol_err1, _ = run(loop1, Plant(woofer, 2), [shifted(base, 0.2 * n) for n in range(80)], gain=gain)
    assert pol_err1[10:].max() > 1e-3


def test_bumpless_controller_swap_keeps_the_command_continuous():
    base = smooth_phase(4)
    phases = [shifted(base, 0.1 * n) for n in range(200)]
    jumps = {}
    for bumpless in (True, False):
        loop, plant = make_loop(delay=2, gain=0.3, leak=0.99)
        _, _, before = run(loop, plant, phases[:100])
        new = LeakyIntegrator(N, 0.5, 0.995, 2, controlled=loop.reconstructor.controlled)
        loop.set_controller(new, bumpless=bumpless)
        assert loop.controller is new
        _, pol_err, after = run(loop, plant, phases[100:])
        typical = np.abs(np.diff(before[-20:], axis=0)).max()
        jumps[bumpless] = (np.abs(after[0] - before[-1]).max(), typical)
        assert pol_err.max() < 1e-10  # the ring buffer survives the swap
        assert loop.counters["controller_swaps"] == 1
    jump, typical = jumps[True]
    assert jump < 2 * typical  # no bump: the first new command continues the old one
    jump_reset, _ = jumps[False]
    assert jump_reset > 5 * typical  # a reset controller restarts from ~0: a bump


def test_open_and_close_loop():
    loop, plant = make_loop(delay=2, gain=0.3)
    phase = smooth_phase(5)
    run(loop, plant, [phase] * 60)
    state_before = loop.controller.state()["command"].copy()
    loop.open_loop()
    assert not loop.loop_closed
    ctrl_mask = loop.reconstructor.controlled
    for n in range(5):
        sx, sy = plant.slopes(phase)
        out = loop.step(sx, sy)
        assert not out.loop_closed
        assert not out.woofer_command.any() and not out.tweeter_command.any()  # flat
        assert not out.command_modes.any()
        plant.apply(out.woofer_command, out.tweeter_command)
        true_modes = np.where(ctrl_mask, np.fft.rfft2(phase), 0)
        np.testing.assert_allclose(out.pol_modes, true_modes, atol=1e-9)  # POL still right while in flight
        if n >= 2:  # the last closed-loop commands have landed: residual == phase
            np.testing.assert_allclose(out.pol_modes, out.residual_modes, atol=1e-9)
            np.testing.assert_allclose(out.residual_modes, true_modes, atol=1e-9)
    np.testing.assert_array_equal(loop.controller.state()["command"], state_before)  # not stepped
    loop.close_loop()
    assert loop.loop_closed
    rms, _, _ = run(loop, plant, [phase] * 100)
    assert rms[-1] < 1e-4 * phase.std()
    c = loop.counters
    assert c["open_frames"] == 5 and c["closed_frames"] == 160 and c["frames"] == 165


def test_outputs_are_reused_buffers_and_timings_filled():
    loop, plant = make_loop()
    phase = smooth_phase(6)
    sx, sy = plant.slopes(phase)
    o1 = loop.step(sx, sy)
    buffers = (o1.woofer_command, o1.tweeter_command, o1.pol_modes, o1.position)
    o2 = loop.step(sx, sy)
    assert o2 is o1 and o2.frame == 1
    for a, b in zip(buffers, (o2.woofer_command, o2.tweeter_command, o2.pol_modes, o2.position)):
        assert a is b
    assert o2.timings_ns.shape == (len(TIMING_STAGES),)
    assert o2.timings_ns[-1] >= o2.timings_ns[:-1].sum() > 0
    assert set(o2.timings) == set(TIMING_STAGES)


def test_bad_slopes_raise_before_any_state_change():
    loop, plant = make_loop()
    phase = smooth_phase(7)
    sx, sy = plant.slopes(phase)
    loop.step(sx, sy)
    before = loop.last_command_modes.copy()
    sx_bad = sx.copy()
    sx_bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        loop.step(sx_bad, sy)
    with pytest.raises(ValueError, match="shape"):
        loop.step(sx[:-1], sy)
    assert loop.frame == 1
    np.testing.assert_array_equal(loop.last_command_modes, before)


def test_construction_errors():
    ftr = FourierReconstructor(N)
    chain = DmChain(WooferModel(N), 0.99, 0.995, 1e3, 1e3)
    ctrl = LeakyIntegrator(N, 0.3, 0.99, 2)
    with pytest.raises(LoopError, match="delay"):
        FastLoop(ftr, ctrl, chain, 4)
    with pytest.raises(LoopError, match="delay"):
        FastLoop(ftr, ctrl, chain, 1)  # controller designed for 2
    with pytest.raises(LoopError, match="grid"):
        FastLoop(ftr, ctrl, DmChain(WooferModel(N + 2), 0.99, 0.995, 1e3, 1e3), 2)
    with pytest.raises(LoopError, match="grid"):
        FastLoop(ftr, LeakyIntegrator(N + 2, 0.3, 0.99, 2), chain, 2)
    with pytest.raises(LoopError, match="measurement_gain"):
        FastLoop(ftr, ctrl, chain, 2, measurement_gain=np.ones((3, 3)))
    loop = FastLoop(ftr, ctrl, chain, 2)
    with pytest.raises(LoopError, match="step"):
        loop.set_controller(object())


def test_woofer_compensation_makes_the_plant_g_d():
    """The FTR sees the real (non-periodic) woofer + tweeter as g d in every compensated mode."""
    ftr = FourierReconstructor(N, "mod-hud", tip_tilt=True)
    g = ftr.transfer("fried").real
    woofer = WooferModel(N)
    chain = DmChain(woofer, 0.99, 0.995, 1e6, 1e6)
    loop = FastLoop(ftr, LeakyIntegrator(N, 0.3, 0.99, 2, controlled=ftr.controlled), chain, 2, measurement_gain=g)
    ok = loop.compensated_modes
    assert ok.sum() > 0.8 * ftr.controlled.sum()
    plant = Plant(woofer, 1)
    d = smooth_phase(8)
    want = g * np.fft.rfft2(d)
    measured_tilt = []
    for tilt in (np.zeros(2), np.array([3.0, -2.0])):
        chain.reset()
        w, t = chain.step(d, tilt)
        plant.apply(w, t)
        sx, sy = plant.slopes(np.zeros((N, N)))
        seen = -ftr.reconstruct_modes(sx, sy)  # what the FTR measures of the mirrors
        np.testing.assert_allclose(seen[ok], want[ok], atol=1e-9 * np.abs(want).max())
        measured_tilt.append(-np.array(ftr.last_tip_tilt))
    # the tilt command reaches the WFS as exactly the commanded mean slopes
    response = measured_tilt[1] - measured_tilt[0]
    np.testing.assert_allclose(response, [3.0, -2.0], rtol=1e-9)  # calibrated by the loop
    # without the compensation the woofer's edges change what the FTR sees
    chain.set_wfs_compensation(None)
    chain.reset()
    plant.apply(*chain.step(d))
    seen = -ftr.reconstruct_modes(*plant.slopes(np.zeros((N, N))))
    assert np.abs(seen - want)[ok].max() > 1e-2 * np.abs(want).max()


def test_step_allocates_no_grid_sized_array():
    import tracemalloc

    n = 32
    ftr = FourierReconstructor(n, "mod-hud", tip_tilt=True)
    chain = DmChain(WooferModel(n), 0.99, 0.995, 1e6, 1e6)
    loop = FastLoop(ftr, LeakyIntegrator(n, 0.3, 0.99, 2, controlled=ftr.controlled), chain, 2,
                    measurement_gain=ftr.transfer("fried").real)
    rng = np.random.default_rng(0)
    slopes = rng.normal(size=(4, 2, n, n))
    for i in range(5):
        loop.step(*slopes[i % 4])
    tracemalloc.start()
    try:
        for i in range(20):
            loop.step(*slopes[i % 4])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < n * n * 8 / 2  # less than half of one (N, N) float map


def test_tip_tilt_loop_on_a_tip_tilt_mirror_or_on_the_woofer():
    """A static tilted phase: the tilt loop nulls the measured mean slopes either way."""
    n = N
    tilt = np.array([2.0, -1.5])  # nm/subap
    for mirror in (True, False):
        ftr = FourierReconstructor(n, "fried", tip_tilt=True)
        woofer = WooferModel(n)
        chain = DmChain(woofer, 0.99, 0.995, 1e6, 1e6)
        loop = FastLoop(ftr, LeakyIntegrator(n, 0.3, 1.0, 2, controlled=ftr.controlled), chain, 2,
                        tip_tilt_gain=0.3, tip_tilt_leak=1.0, tip_tilt_mirror=mirror)
        plant = Plant(woofer, 2)
        tt_queue = [np.zeros(2), np.zeros(2)]
        phase = smooth_phase(9)
        for _ in range(200):
            sx, sy = plant.slopes(phase)
            # true tilt of the phase (not periodic: added to the slopes) minus a tip/tilt mirror's plane
            sx = sx + tilt[0] - tt_queue[0][0]
            sy = sy + tilt[1] - tt_queue[0][1]
            out = loop.step(sx, sy)
            plant.apply(out.woofer_command, out.tweeter_command)
            tt_queue = tt_queue[1:] + [out.tip_tilt_command.copy()]
        # the measured tilt (phase + the non-periodic woofer's own mean slope) is nulled
        assert np.abs(out.tip_tilt_residual).max() < 1e-6
        assert loop.grid.rms_from_modes(out.residual_modes) < 1e-6 * phase.std()
        if mirror:
            # the mirror also takes back the woofer's mean slopes, so the tilt loop's state is
            # the phase's tilt alone and the mirror's command differs from it by the woofer's
            wx, wy = plant.woofer_slopes(out.woofer_command)
            woofer_mean = np.array([wx.mean(), wy.mean()])
            assert np.abs(woofer_mean).max() > 1e-3  # the check below is not vacuous
            np.testing.assert_allclose(out.tip_tilt_state, tilt, atol=1e-6)
            np.testing.assert_allclose(out.tip_tilt_command, out.tip_tilt_state - woofer_mean, atol=1e-9)
        else:
            assert not out.tip_tilt_command.any()  # nothing for a tip/tilt mirror
            assert np.abs(out.tip_tilt_state).max() > 0.1
