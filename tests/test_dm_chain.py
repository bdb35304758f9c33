"""Leak-matched differentiators, woofer/tweeter split, per-DM integrators, clipping."""

import numpy as np
import pytest

import helpers
from pfc_core.dm_chain import DmChain, DmChainError

N = 16


@pytest.fixture(scope="module")
def woofer():
    return helpers.woofer(N)


def _random_positions(rng, frames, scale=50.0):
    """A smooth-ish random walk of position maps (nm), as a controller would output."""
    steps = rng.normal(size=(frames, N, N)) * scale * 0.1
    return np.cumsum(steps, axis=0) + rng.normal(size=(1, N, N)) * scale


def test_no_clipping_commands_equal_shares_exactly(woofer):
    chain = DmChain(woofer, woofer_leak=0.99, tweeter_leak=0.995, woofer_stroke_nm=np.inf, tweeter_stroke_nm=1e9)
    rng = np.random.default_rng(0)
    for d in _random_positions(rng, 300):
        w_cmd, t_cmd = chain.step(d)
        w_share = woofer.reconstructor @ d.ravel()
        t_share = d - woofer.surface_on_grid(w_share)
        # bit-exact: the leak-matched differentiator cancels the integrator
        assert np.array_equal(w_cmd, chain.woofer_share)
        assert np.array_equal(t_cmd, chain.tweeter_share)
        # the shares themselves: equal to rounding (the compiled split sums in another order)
        np.testing.assert_allclose(w_cmd, w_share, rtol=0, atol=1e-12 * np.abs(d).max())
        np.testing.assert_allclose(t_cmd, t_share, rtol=0, atol=1e-12 * np.abs(d).max())
        # the mirrors together make exactly the controller's position
        np.testing.assert_allclose(woofer.surface_on_grid(w_cmd) + t_cmd, d, rtol=0, atol=1e-10)
    assert chain.clip_counts == {"woofer": 0, "tweeter": 0, "woofer_total": 0, "tweeter_total": 0}


@pytest.mark.parametrize("leaks", [(0.9, 0.995), (1.0, 0.5), (0.99, 0.99)])
def test_leak_matched_exact_for_any_pair_of_leaks(woofer, leaks):
    chain = DmChain(woofer, leaks[0], leaks[1], 1e12, 1e12)
    rng = np.random.default_rng(1)
    for d in _random_positions(rng, 50):
        w_cmd, t_cmd = chain.step(d)
        np.testing.assert_allclose(woofer.surface_on_grid(w_cmd) + t_cmd, d, rtol=0, atol=1e-10)


def test_split_sends_woofer_shapes_to_woofer_and_the_rest_to_tweeter(woofer):
    chain = DmChain(woofer, 0.99, 0.995, 1e6, 1e6)
    cmd = woofer.mode_commands[:, 0] * 300.0  # lowest woofer mode
    shape = woofer.surface_on_grid(cmd)
    w_cmd, t_cmd = chain.step(shape)
    np.testing.assert_allclose(w_cmd, cmd, atol=1e-9)
    assert np.abs(t_cmd).max() < 1e-9
    # a tweeter-only pattern (pixel checkerboard) leaves the woofer nearly idle
    chain.reset()
    yy, xx = np.mgrid[0:N, 0:N]
    checker = 100.0 * (-1.0) ** (yy + xx)
    w_cmd, t_cmd = chain.step(checker)
    assert np.abs(woofer.surface_on_grid(w_cmd)).max() < 2.0  # < 2 % of the pattern
    np.testing.assert_allclose(t_cmd, checker, atol=2.0)


def _dc_response(chain, frames):
    """Total DM surface at one point for a unit DC position step, per frame."""
    d = np.ones((N, N)) * 100.0
    out = []
    for _ in range(frames):
        w, t = chain.step(d)
        out.append((chain.woofer.surface_on_grid(w) + t)[N // 2, N // 2] / 100.0)
    return np.array(out)


def test_plain_difference_with_leaks_bleeds_dc_and_leak_matched_does_not(woofer):
    lw, lt = 0.99, 0.995
    matched = _dc_response(DmChain(woofer, lw, lt, 1e9, 1e9), 400)
    plain_chain = DmChain(woofer, lw, lt, 1e9, 1e9, plain_difference=True)
    plain = _dc_response(plain_chain, 400)
    np.testing.assert_allclose(matched, 1.0, atol=1e-12)
    # plain differencing: each share's step response is lambda^n, and the two mirrors leak differently
    n = np.arange(400)
    w_frac = (woofer.surface_on_grid(woofer.fit(np.ones((N, N)))))[N // 2, N // 2]
    expected = w_frac * lw**n + (1 - w_frac) * lt**n
    np.testing.assert_allclose(plain, expected, atol=1e-9)
    assert plain[-1] < 0.2  # the DC has bled away


def test_plain_difference_low_frequency_response_matches_closed_form(woofer):
    """Steady-state complex gain on a slow sinusoid: (1 - z^-1)/(1 - lambda z^-1) vs exactly 1."""
    leak = 0.98
    f = 0.002  # cycles/frame, below the leak corner (1 - leak)/(2 pi) ~ 0.0032
    frames = 4000
    t = np.arange(frames)
    u = np.cos(2 * np.pi * f * t)
    base = np.random.default_rng(2).normal(size=(N, N)) * 10.0
    t0 = base - woofer.surface_on_grid(woofer.fit(base))  # tweeter share of the base pattern
    p = np.unravel_index(np.argmax(np.abs(t0)), t0.shape)
    tail = slice(frames // 2, None)
    e = np.exp(2j * np.pi * f * t[tail])
    gains = {}
    for plain in (False, True):
        chain = DmChain(woofer, leak, leak, 1e9, 1e9, plain_difference=plain)
        y = np.empty(frames)
        for i in range(frames):
            _, tw = chain.step(base * u[i])
            y[i] = tw[p] / t0[p]
        # complex gain: project the steady state on exp(i w n); the input has amplitude 1/2 there
        gains[plain] = np.vdot(e, y[tail]) / np.vdot(e, u[tail])
    z = np.exp(2j * np.pi * f)
    h = (1 - 1 / z) / (1 - leak / z)
    assert abs(gains[False] - 1.0) < 1e-9
    assert abs(gains[True] - h) < 0.02 * abs(h)
    assert abs(h) < 0.6  # the plain form removes a large part of the low frequencies


def test_clipping_counted_bounded_and_no_windup(woofer):
    lw, lt = 0.99, 0.995
    s_w, s_t = 200.0, 50.0
    rng = np.random.default_rng(4)
    pattern = rng.normal(size=(N, N)) * 100.0  # tweeter share exceeds 50 nm in many pixels

    def run(saturated_frames):
        chain = DmChain(woofer, lw, lt, s_w, s_t)
        for _ in range(saturated_frames):
            w, t = chain.step(pattern * 10.0)
            assert np.abs(w).max() <= s_w and np.abs(t).max() <= s_t
        counts = chain.clip_counts
        w_share = woofer.reconstructor @ (pattern * 10.0).ravel()
        t_share = pattern * 10.0 - woofer.surface_on_grid(w_share)
        assert counts["tweeter"] == np.count_nonzero(np.abs(t_share) > s_t)
        assert counts["woofer"] == np.count_nonzero(np.abs(w_share) > s_w)
        assert counts["tweeter_total"] == saturated_frames * counts["tweeter"]
        assert np.array_equal(chain.tweeter_clips_per_actuator, saturated_frames * (np.abs(t_share) > s_t))
        # back inside the stroke: the mismatch decays as lambda^n, whatever the saturation lasted
        small = pattern * 0.1
        w_small = woofer.reconstructor @ small.ravel()
        t_small = small - woofer.surface_on_grid(w_small)
        err = []
        for _ in range(300):
            w, t = chain.step(small)
            err.append(np.abs(t - t_small).max())
        assert chain.clip_counts["tweeter"] == 0
        return np.array(err)

    short, long_ = run(5), run(500)
    np.testing.assert_allclose(short, long_, rtol=1e-9, atol=1e-12)  # no windup: history does not matter
    ratio = long_[1:] / long_[:-1]
    np.testing.assert_allclose(ratio, lt, rtol=1e-9)
    assert long_[0] <= 2 * s_t + np.abs(pattern).max()


def test_reset_flattens_and_keeps_totals(woofer):
    chain = DmChain(woofer, 0.99, 0.995, 10.0, 10.0)
    chain.step(np.full((N, N), 1000.0) + np.arange(N * N).reshape(N, N))
    total = chain.clip_counts["tweeter_total"]
    assert total > 0
    chain.reset()
    assert not chain.woofer_command.any() and not chain.tweeter_command.any()
    assert chain.clip_counts["tweeter_total"] == total
    d = np.random.default_rng(0).normal(size=(N, N))
    w, t = chain.step(d)
    np.testing.assert_array_equal(w, chain.woofer_share)  # exact again after the reset
    np.testing.assert_allclose(w, woofer.reconstructor @ d.ravel(), rtol=0, atol=1e-12 * np.abs(d).max())


def test_step_reuses_buffers(woofer):
    chain = DmChain(woofer, 0.99, 0.995, 1e3, 1e3)
    w1, t1 = chain.step(np.zeros((N, N)))
    w2, t2 = chain.step(np.ones((N, N)))
    assert w1 is w2 and t1 is t2


@pytest.mark.parametrize(
    "args",
    [(0.0, 0.99, 1, 1), (0.99, 1.2, 1, 1), (0.99, 0.99, -1, 1), (0.99, 0.99, 1, float("nan")), (np.nan, 0.9, 1, 1)],
)
def test_bad_parameters_raise(woofer, args):
    with pytest.raises(DmChainError):
        DmChain(woofer, *args)


def test_bad_position_raises(woofer):
    chain = DmChain(woofer, 0.99, 0.995, 1e3, 1e3)
    with pytest.raises(DmChainError, match="shape"):
        chain.step(np.zeros((N, N + 1)))
    with pytest.raises(DmChainError, match="WooferModel"):
        DmChain("woofer", 0.99, 0.99, 1, 1)
