"""Mirror surfaces and their slopes: linear, and equal to the SH of the fine surface."""

import numpy as np
import pytest

from bench_sim.mirrors import MirrorError, TipTiltMirror, Tweeter, Woofer, fried_slopes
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


def test_in_place_slopes_equal_the_reference_forms():
    """Woofer (separable products) and tweeter (wrapped Fried differences) into a buffer, against
    the dense response, the SH of the fine surface and fried_slopes."""
    n, os_ = 16, 3
    wfs = ShackHartmann(n, os_)
    wo, tw = Woofer(WooferModel(n, 4, 14), wfs), Tweeter(n, os_)
    assert wo._separable is not None
    rng = np.random.default_rng(5)
    for _ in range(3):
        c, t = rng.standard_normal(16) * 100, rng.standard_normal((n, n)) * 40
        out = np.full((2, n, n), np.nan)
        wo.slopes_into(c, out)
        np.testing.assert_allclose(out, np.stack(wfs.slopes(wo.surface(c), masked=False)), atol=1e-9)
        np.testing.assert_allclose(out, np.stack(wo.slopes(c)), atol=1e-9)
        plane = rng.standard_normal(2) * 30
        wo.slopes_into(c, out, constant=plane)
        np.testing.assert_allclose(out, np.stack(wo.slopes(c)) + plane[:, None, None], atol=1e-9)
        dense = Woofer(WooferModel(n, 4, 14), wfs)
        dense._separable = None   # the dense product, for models that are not separable
        dense.slopes_into(c, out, constant=plane)
        np.testing.assert_allclose(out, np.stack(wo.slopes(c)) + plane[:, None, None], atol=1e-9)
        out = np.full((2, n, n), np.nan)
        tw.slopes_into(t, out)
        np.testing.assert_allclose(out, np.stack(fried_slopes(t)), atol=1e-12)
    with pytest.raises(MirrorError, match="C-contiguous"):
        wo.slopes_into(c, np.zeros((2, n, 2 * n))[:, :, ::2])


@pytest.mark.parametrize("stroke", [7.0, np.inf])
def test_clip_counts_and_values_match_the_plain_rule(stroke):
    """Count |c| > stroke, clip to +-stroke, a new array each time; values at the stroke are not clipped."""
    tw = Tweeter(8, 2, stroke_nm=stroke)
    wo = Woofer(WooferModel(8, 4, 8), ShackHartmann(8, 2), stroke_nm=stroke)
    tt = TipTiltMirror(8, 2, stroke_nm=stroke)
    rng = np.random.default_rng(6)
    totals = dict(tw=0, wo=0, tt=0)
    for k in range(20):
        for name, mirror, shape in (("tw", tw, (8, 8)), ("wo", wo, (16,)), ("tt", tt, (2,))):
            c = rng.standard_normal(shape) * (2.0 if k % 2 else 10.0)
            if k == 4:
                c.flat[0] = 7.0  # exactly at the stroke
            out = mirror.clip(c.astype(np.float32) if k % 3 == 0 else c)
            ref = np.asarray(c.astype(np.float32) if k % 3 == 0 else c, dtype=float)
            expected = int(np.count_nonzero(np.abs(ref) > stroke))
            totals[name] += expected
            assert mirror.clipped_last == expected and mirror.clipped_total == totals[name]
            clipped = np.clip(ref, -stroke, stroke)
            np.testing.assert_array_equal(out, clipped)
            assert out.dtype == np.float64 and not np.shares_memory(out, c)
            if k == 1:
                c[...] = 1e9  # the mirror keeps its own copy
                np.testing.assert_array_equal(out, clipped)
    assert stroke == np.inf or min(totals.values()) > 0
    for mirror, shape in ((tw, (8, 8)), (wo, (16,)), (tt, (2,))):
        for bad in (np.nan, np.inf, -np.inf):
            c = np.zeros(shape)
            c.flat[-1] = bad
            with pytest.raises(MirrorError, match="NaN or inf"):
                mirror.clip(c)
