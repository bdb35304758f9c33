"""Mirror surfaces and their slopes: linear, and equal to the SH of the fine surface."""

import numpy as np
import pytest

from bench_sim.mirrors import MirrorError, Tweeter, Woofer, fried_slopes
from bench_sim.wfs import ShackHartmann
from pfc_core.dm import WooferModel
from pfc_core.ftr import forward_slopes


def test_fried_slopes_match_the_ftr_forward_model():
    rng = np.random.default_rng(0)
    p = rng.standard_normal((12, 12))
    for a, b in zip(fried_slopes(p), forward_slopes(p, "fried")):
        np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.parametrize("os_", [2, 3, 4])
def test_tweeter_sh_of_fine_surface_is_exact_fried(os_):
    n = 12
    rng = np.random.default_rng(os_)
    cmd = rng.standard_normal((n, n)) * 40
    tw = Tweeter(n, os_)
    wfs = ShackHartmann(n, os_)
    surf = tw.surface(cmd)
    assert surf.shape == (n * os_ + 1,) * 2
    # Pixel centres carry the actuator value; the corner (N, N) wraps to (0, 0).
    np.testing.assert_allclose(surf[::os_, ::os_][:n, :n], cmd)
    assert surf[-1, -1] == pytest.approx(cmd[0, 0])
    for a, b in zip(wfs.slopes(surf), tw.slopes(cmd)):
        np.testing.assert_allclose(a, b, atol=1e-10)


def test_woofer_slopes_linear_and_equal_to_sh_of_surface():
    n, os_ = 16, 3
    model = WooferModel(n, 4, 16)
    wfs = ShackHartmann(n, os_)
    w = Woofer(model, wfs)
    rng = np.random.default_rng(1)
    c1, c2 = rng.standard_normal((2, model.n_actuators)) * 100
    for a, b in zip(w.slopes(c1), wfs.slopes(w.surface(c1))):
        np.testing.assert_allclose(a, b, atol=1e-9)
    lin = w.slopes(2 * c1 - 0.5 * c2)
    for a, b1, b2 in zip(lin, w.slopes(c1), w.slopes(c2)):
        np.testing.assert_allclose(a, 2 * b1 - 0.5 * b2, atol=1e-9)
    # The fine surface agrees with the controller's model at the phase-grid points.
    np.testing.assert_allclose(w.surface(c1)[::os_, ::os_][:n, :n], model.surface_on_grid(c1), atol=1e-9)


def test_stroke_clipping_is_counted():
    tw = Tweeter(8, 2, stroke_nm=10.0)
    cmd = np.zeros((8, 8))
    cmd[0, :3] = [20, -30, 5]
    out = tw.clip(cmd)
    assert tw.clipped_last == 2 and out[0, 0] == 10 and out[0, 1] == -10 and out[0, 2] == 5
    model = WooferModel(8, 4, 8)
    wo = Woofer(model, ShackHartmann(8, 2), stroke_nm=1.0)
    wo.clip(np.full(16, 2.0))
    assert wo.clipped_last == 16 and wo.clipped_total == 16


def test_bad_commands():
    tw = Tweeter(8, 2)
    with pytest.raises(MirrorError, match="shape"):
        tw.clip(np.zeros((7, 8)))
    with pytest.raises(MirrorError, match="NaN"):
        tw.clip(np.full((8, 8), np.nan))
    wo = Woofer(WooferModel(8, 4, 8), ShackHartmann(8, 2))
    with pytest.raises(MirrorError, match="16 values"):
        wo.clip(np.zeros(15))
