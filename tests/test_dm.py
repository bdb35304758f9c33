"""Woofer influence functions, SVD reconstructor, tweeter pixels."""

import numpy as np
import pytest

import helpers
from pfc_core.dm import DmGeometryError, TweeterModel, WooferModel


@pytest.fixture(scope="module")
def woofer():
    return helpers.woofer(36)


def test_geometry_of_default_woofer(woofer):
    assert woofer.n_actuators == 16
    assert woofer.pitch_subap == pytest.approx(9.0)
    # 4 actuators across, centred on the pupil centre (18, 18)
    assert sorted(set(woofer.actuator_x)) == pytest.approx([4.5, 13.5, 22.5, 31.5])
    assert np.mean(woofer.actuator_y) == pytest.approx(18.0)
    assert woofer.influence_on_grid.shape == (16, 36, 36)
    assert woofer.reconstructor.shape == (16, 36 * 36)


def test_pinned_edge_zero_outside_frame_and_small_at_frame(woofer):
    h = woofer.pinned_half_width_subap
    c = woofer.centre_subap
    t = np.linspace(-20, 60, 401)
    # on and outside the frame: exactly zero, for every actuator
    for yy, xx in [(np.full_like(t, c - h), t), (t, np.full_like(t, c + h + 0.3)), (np.full_like(t, -40.0), t)]:
        assert np.all(woofer.influence(yy, xx) == 0.0)
    # just inside the frame the surface tends to zero continuously
    eps = 1e-3
    near = woofer.influence(np.full_like(t, c + h - eps), t)
    assert np.abs(near).max() < 1e-4
    # the outer actuators are reduced by the pinned envelope: peak response below the inner ones
    peaks = woofer.influence(woofer.actuator_y, woofer.actuator_x).diagonal()
    inner = (np.abs(woofer.actuator_y - c) < 5) & (np.abs(woofer.actuator_x - c) < 5)
    assert peaks[~inner].max() < peaks[inner].min() <= 1.0


def test_influence_is_smooth_and_consistent_with_grid(woofer):
    yy, xx = np.mgrid[0:36, 0:36].astype(float)
    np.testing.assert_allclose(woofer.influence(yy, xx), woofer.influence_on_grid, rtol=0, atol=1e-15)
    # smooth: on a fine line the second difference is tiny compared with the peak
    t = np.linspace(0, 36, 3601)
    f = woofer.influence(np.full_like(t, 13.5), t)
    step = t[1] - t[0]
    second = np.abs(np.diff(f, 2, axis=-1)) / step**2
    assert second.max() < 0.05  # curvature bounded ~ 1/sigma^2, no kinks inside the frame
    # Gaussian coupling: an inner actuator's response at its inner neighbour, divided by the envelope, is 15 %
    a = 5  # actuator (1, 1) at (13.5, 13.5); neighbour (1, 2) at (13.5, 22.5)
    env = woofer.influence(np.array([13.5]), np.array([22.5]))[6, 0]  # neighbour's own peak = envelope there
    assert woofer.influence(np.array([13.5]), np.array([22.5]))[a, 0] / env == pytest.approx(0.15, rel=1e-12)


def test_surface_fast_path_matches_sum_of_influences(woofer):
    rng = np.random.default_rng(0)
    cmd = rng.normal(size=16)
    ref = np.tensordot(cmd, woofer.influence_on_grid, axes=1)
    out = np.empty((36, 36))
    woofer.surface_on_grid(cmd, out=out)
    np.testing.assert_allclose(out, ref, atol=1e-12)
    y = rng.uniform(-5, 40, size=50)
    x = rng.uniform(-5, 40, size=50)
    np.testing.assert_allclose(woofer.surface(cmd, y, x), cmd @ woofer.influence(y, x), atol=1e-12)


def test_reconstructor_reproduces_a_woofer_shape_in_the_kept_space(woofer):
    rng = np.random.default_rng(1)
    kept = woofer.mode_commands[:, : woofer.modes_kept]
    cmd = kept @ rng.normal(size=woofer.modes_kept) * 100.0  # nm
    shape = woofer.surface_on_grid(cmd)
    rec = woofer.fit(shape)
    np.testing.assert_allclose(rec, cmd, atol=1e-9)
    np.testing.assert_allclose(woofer.surface_on_grid(rec), shape, atol=1e-9)
    # a shape the woofer cannot make (spatial period 2.4 subap << pitch 9) is mostly left to the tweeter
    yy, xx = np.mgrid[0:36, 0:36]
    fine = 100.0 * np.cos(2 * np.pi * 15 * xx / 36)
    assert woofer.surface_on_grid(woofer.fit(fine)).std() < 0.05 * fine.std()


def test_reconstructor_drops_high_order_modes(woofer):
    s = woofer.singular_values
    assert woofer.modes_kept == int(np.count_nonzero(s >= 0.3 * s[0])) < 16
    assert np.all(np.diff(s) <= 0)
    dropped = woofer.mode_commands[:, -1]  # smallest singular value: the woofer checkerboard
    # it alternates in sign between neighbours
    grid = dropped.reshape(4, 4)
    assert np.all(grid[:, 1:] * grid[:, :-1] < 0) and np.all(grid[1:, :] * grid[:-1, :] < 0)
    shape = woofer.surface_on_grid(100.0 * dropped)
    assert np.abs(woofer.fit(shape)).max() < 1e-9
    # keeping every mode makes the reconstructor an exact left inverse
    full = WooferModel(36, modes_kept=16)
    np.testing.assert_allclose(full.reconstructor @ full.influence_on_grid.reshape(16, -1).T, np.eye(16), atol=1e-9)
    three = WooferModel(36, modes_kept=3)
    assert np.linalg.matrix_rank(three.reconstructor) == 3


def test_circular_pupil_fits_only_pupil_points():
    w = WooferModel(40, pupil_diameter_subap=34, pupil_shape="circular")
    outside = ~w.fit_mask
    assert outside.any()
    assert np.all(w.reconstructor[:, outside.ravel()] == 0.0)
    assert w.pitch_subap == pytest.approx(8.5)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(n=35),
        dict(n=36, actuators_across=1),
        dict(n=36, pupil_diameter_subap=40),
        dict(n=36, modes_kept=0),
        dict(n=36, modes_kept=17),
        dict(n=36, coupling=1.5),
        dict(n=36, pupil_shape="hexagon"),
    ],
)
def test_bad_woofer_parameters_raise(kwargs):
    with pytest.raises(DmGeometryError):
        WooferModel(**kwargs)


def test_bad_commands_raise(woofer):
    with pytest.raises(DmGeometryError, match="shape"):
        woofer.surface(np.zeros(15), 0.0, 0.0)
    with pytest.raises(DmGeometryError, match="shape"):
        woofer.fit(np.zeros((36, 35)))
    with pytest.raises(DmGeometryError, match="shape"):
        TweeterModel(8).surface(np.zeros((8, 9)), 0.0, 0.0)


def test_tweeter_pixels_are_centred_on_corners_and_periodic():
    tw = TweeterModel(8)
    cmd = np.arange(64, dtype=float).reshape(8, 8)
    assert tw.surface(cmd, 3.0, 5.0) == cmd[3, 5]
    assert tw.surface(cmd, 3.49, 5.49) == cmd[3, 5]
    assert tw.surface(cmd, 2.51, 4.51) == cmd[3, 5]
    assert tw.surface(cmd, 3.5, 5.5) == cmd[4, 6]
    assert tw.surface(cmd, 8.2, -0.2) == cmd[0, 0]


def test_tweeter_shack_hartmann_response_is_fried():
    """Mean gradient over each subaperture of the pixel surface == the Fried slope."""
    n = 8
    tw = TweeterModel(n)
    rng = np.random.default_rng(3)
    cmd = rng.normal(size=(n, n))
    m = 16  # samples along each subaperture edge (even: none on a pixel boundary)
    off = (np.arange(m) + 0.5) / m
    y0, x0 = np.mgrid[0:n, 0:n].astype(float)
    # mean x-gradient = (1/area) * integral over y of [phi(x+1) - phi(x)] (no wrapping issue: periodic)
    yy = y0[..., None] + off
    sx = (tw.surface(cmd, yy, x0[..., None] + 1.0) - tw.surface(cmd, yy, x0[..., None])).mean(-1)
    xx = x0[..., None] + off
    sy = (tw.surface(cmd, y0[..., None] + 1.0, xx) - tw.surface(cmd, y0[..., None], xx)).mean(-1)
    r = lambda a, dy, dx: np.roll(a, (-dy, -dx), axis=(0, 1))  # noqa: E731  a[y+dy, x+dx]
    fried_x = 0.5 * ((r(cmd, 0, 1) - cmd) + (r(cmd, 1, 1) - r(cmd, 1, 0)))
    fried_y = 0.5 * ((r(cmd, 1, 0) - cmd) + (r(cmd, 1, 1) - r(cmd, 0, 1)))
    np.testing.assert_allclose(sx, fried_x, atol=1e-12)
    np.testing.assert_allclose(sy, fried_y, atol=1e-12)


@pytest.mark.parametrize("n", [16, 64])
def test_fast_fit_matches_the_dense_reconstructor(n):
    w = WooferModel(n)
    assert w._separable is not None  # square pupil: Kronecker structure used
    d = np.random.default_rng(n).normal(size=(n, n)) * 50
    np.testing.assert_allclose(w.fit_fast(d), w.reconstructor @ d.ravel(), atol=1e-10)
    assert WooferModel(n + 4, pupil_diameter_subap=n, pupil_shape="circular")._separable is None
