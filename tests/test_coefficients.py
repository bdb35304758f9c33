"""CoefficientSet: validation with reasons, serialisation, and the documented sign traps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import helpers
from pfc_core import transfer
from pfc_core.coefficients import CoefficientError, CoefficientSet, WindLayer
from pfc_core.controllers import PredictiveController
from pfc_core.fourier import FourierGrid
from pfc_core.kalman import design_pfc, frozen_flow_model
from pfc_core.priors import von_karman_mode_variance, white_noise_mode_variance

N = 36


@pytest.fixture(scope="module")
def paper_set() -> CoefficientSet:
    layers = [WindLayer((0.25, 0.0), 1.0), WindLayer((0.05, 0.0), 0.5), WindLayer((0.125, 0.0), 0.5)]
    return helpers.pfc_set(N, 2, layers, mode_variance=von_karman_mode_variance(N, 60.0, 180.0),
                           noise_variance=white_noise_mode_variance(N, 10.0), version=3, source="paper bench")


def _replace(cs, **kw):
    return dataclasses.replace(cs, **kw)


def test_designed_set_validates(paper_set):
    paper_set.validate()
    paper_set.validate(n=N, delay_frames=2)
    assert np.all(np.abs(paper_set.closed_loop_poles()[paper_set.controlled]) < 1)


def test_rejects_mismatched_loop(paper_set):
    with pytest.raises(CoefficientError, match="36x36 grid, the loop runs 48x48"):
        paper_set.validate(n=48)
    with pytest.raises(CoefficientError, match="2-frame delay, the loop runs 3"):
        paper_set.validate(delay_frames=3)


def test_rejects_bad_shapes(paper_set):
    with pytest.raises(CoefficientError, match="alphas has shape"):
        _replace(paper_set, alphas=paper_set.alphas[:, :, :-1]).validate()
    with pytest.raises(CoefficientError, match="gains has shape"):
        _replace(paper_set, gains=paper_set.gains[:2]).validate()
    with pytest.raises(CoefficientError, match="controlled has shape"):
        _replace(paper_set, controlled=np.ones((N, N), bool)).validate()
    with pytest.raises(CoefficientError, match="measurement_gain has shape"):
        _replace(paper_set, measurement_gain=np.ones(3)).validate()
    with pytest.raises(CoefficientError, match="kind"):
        _replace(paper_set, kind="magic").validate()
    with pytest.raises(CoefficientError, match="dc-lqg set has exactly one"):
        _replace(paper_set, kind="dc-lqg").validate()
    with pytest.raises(CoefficientError, match="delay_frames must be 1, 2 or 3"):
        _replace(paper_set, delay_frames=5).validate()
    with pytest.raises(CoefficientError, match="delay_fraction must be in"):
        _replace(paper_set, delay_fraction=1.5).validate()


def test_rejects_non_finite(paper_set):
    g = paper_set.gains.copy()
    g[1, 4, 5] = np.nan
    with pytest.raises(CoefficientError, match="gains has 1 non-finite"):
        _replace(paper_set, gains=g).validate()
    a = paper_set.alphas.copy()
    a[0, 2, 2] = np.inf
    with pytest.raises(CoefficientError, match="alphas has 1 non-finite"):
        _replace(paper_set, alphas=a).validate()


def test_rejects_alpha_at_or_above_one(paper_set):
    a = paper_set.alphas.copy()
    a[2, 5, 3] = 1.0001 * np.exp(0.3j)
    with pytest.raises(CoefficientError, match=r"\|alpha\| >= 1 .* layer 2, mode k=3, l=5"):
        _replace(paper_set, alphas=a).validate()


def test_rejects_hermitian_and_nyquist_violations(paper_set):
    grid = FourierGrid(N)
    g = paper_set.gains.copy()
    row, col, _ = grid.index(0, 4)
    g[1, row, col] *= np.exp(0.01j)  # partner (0, -4) no longer its conjugate
    with pytest.raises(CoefficientError, match="gains breaks Hermitian symmetry"):
        _replace(paper_set, gains=g).validate()
    a = paper_set.alphas.copy()
    row, col, _ = grid.index(18, 3)
    a[1, row, col] = 0.99 * np.exp(0.2j)
    a[1, (-row) % N, col] = np.conj(a[1, row, col])  # keep the partner consistent: only Nyquist-real fails
    with pytest.raises(CoefficientError, match="alphas must be real at the Nyquist modes"):
        _replace(paper_set, alphas=a).validate()


def test_rejects_gain_on_uncontrolled_mode(paper_set):
    g = paper_set.gains.copy()
    g[0, 0, 0] = 0.1
    with pytest.raises(CoefficientError, match="not controlled"):
        _replace(paper_set, gains=g).validate()


def test_rejects_unstable_sets(paper_set):
    with pytest.raises(CoefficientError, match="closed loop unstable for a 2-frame delay.*worst mode"):
        _replace(paper_set, gains=4.0 * paper_set.gains).validate()
    unstable = _replace(paper_set, gains=4.0 * paper_set.gains)
    with pytest.raises(CoefficientError, match="unstable"):
        unstable.validate()
    # a set that failed validation stays unaccepted: no controller runs it
    with pytest.raises(CoefficientError, match="never validated"):
        PredictiveController(unstable)


def test_trap_row_instead_of_column_is_unstable(paper_set):
    """K taken from the ROW of the phi state (its conjugate) destabilises the loop (docs/METHOD.md P2)."""
    with pytest.raises(CoefficientError, match="unstable"):
        _replace(paper_set, gains=np.conj(paper_set.gains)).validate()


def test_trap_minus_sign_denominator_is_unstable(paper_set):
    """The paper's printed closed form (minus in the denominator) is unstable in our convention."""
    cs = paper_set
    c = cs.controlled
    alphas, gains = cs.alphas[:, c], cs.gains[:, c]
    num, den = transfer.pfc_poly(alphas, gains, 2)
    assert np.all(transfer.is_stable(num, den, 2))
    # C = [Q^-1 sum p alpha/(1 - alpha x)] / [1 - x Q^-1 sum p]: flip the sign of the x term.
    one = np.ones((1, alphas.shape[1]), dtype=complex)
    a_all = one
    for j in range(alphas.shape[0]):
        a_all = transfer.poly_mul(a_all, np.stack([one[0], -alphas[j]]))
    den_minus = transfer.poly_mul(np.stack([one[0], -gains.sum(axis=0)]), a_all)
    den_plus = transfer.poly_mul(np.stack([one[0], gains.sum(axis=0)]), a_all)
    np.testing.assert_allclose(den_plus, den, atol=1e-12)  # our den is the PLUS form
    unstable = ~transfer.is_stable(num, den_minus, 2)
    assert unstable.sum() > 0.05 * unstable.size


def test_to_dict_round_trip(paper_set):
    d = paper_set.to_dict()
    for key, val in d.items():
        assert isinstance(val, (int, float, str, list, np.ndarray)), key
    assert d["wind_layers"][0] == {"velocity_subap_per_frame": [0.25, 0.0], "power_fraction": 1.0, "alpha_magnitude": 0.999}
    back = CoefficientSet.from_dict(d)
    for name in ("version", "kind", "n", "delay_frames", "delay_fraction", "wind_layers", "source", "created_unix"):
        assert getattr(back, name) == getattr(paper_set, name), name
    for name in ("alphas", "gains", "controlled", "measurement_gain"):
        np.testing.assert_array_equal(getattr(back, name), getattr(paper_set, name))
    back.validate(n=N, delay_frames=2)
    # Plain lists (as a JSON-ish decoder would give) work too.
    plain = dict(d, alphas=d["alphas"].tolist(), gains=d["gains"].tolist())
    np.testing.assert_array_equal(CoefficientSet.from_dict(plain).gains, paper_set.gains)
    with pytest.raises(CoefficientError, match="missing field.*gains"):
        CoefficientSet.from_dict({k: v for k, v in d.items() if k != "gains"})


def test_with_version(paper_set):
    v = paper_set.with_version(42)
    assert v.version == 42 and paper_set.version == 3
    assert v.gains is paper_set.gains
    with pytest.raises(CoefficientError, match="version"):
        paper_set.with_version(-1).validate()


def test_trap_measurement_gain_mismatch_checked_against_real_plant():
    """docs/METHOD.md P11: low-noise gains designed for g = 1 go unstable on a plant with g = 0.2; designing with g fixes it."""
    V = von_karman_mode_variance(N, 60.0, 180.0)
    nv = white_noise_mode_variance(N, 0.1)
    layers = [WindLayer((0.25, 0.0), 1.0)]
    naive = design_pfc(frozen_flow_model(N, V, nv, layers), 2)
    naive.validate()
    naive.validate(plant_gain=0.8)
    with pytest.raises(CoefficientError, match="unstable"):
        naive.validate(plant_gain=0.2)
    honest = design_pfc(frozen_flow_model(N, V, nv, layers, measurement_gain=0.2), 2)
    honest.validate(plant_gain=0.2)
    assert np.max(np.abs(honest.closed_loop_poles(plant_gain=0.2)[honest.controlled])) < 1
    with pytest.raises(CoefficientError, match="plant_gain"):
        naive.validate(plant_gain=np.full((N, N // 2 + 1), np.nan))


def test_an_accepted_set_is_frozen_and_accepted_again_without_a_new_check(paper_set, monkeypatch):
    """validate() is a pure function of an immutable value: the second call skips the stability check
    but still refuses a loop of another grid or delay."""
    cs = paper_set.with_version(11)  # a fresh object on the same (shared) arrays
    cs.validate()
    assert not cs.gains.flags.writeable and not cs.alphas.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        cs.gains[0, 1, 1] = 0.0
    calls = []
    monkeypatch.setattr(CoefficientSet, "_check_stability", lambda *a, **k: calls.append(1))
    cs.validate(n=N, delay_frames=2)
    assert calls == []
    with pytest.raises(CoefficientError, match="grid"):
        cs.validate(n=48)
    with pytest.raises(CoefficientError, match="delay"):
        cs.validate(delay_frames=3)
    # a plant other than the designed one is always checked anew
    cs.validate(plant_gain=0.5)
    assert calls == [1]
    # and a new object (another version) is checked anew too
    cs.with_version(12).validate()
    assert calls == [1, 1]


def test_an_accepted_set_sent_to_another_process_arrives_accepted_and_frozen(paper_set):
    """The fast loop's worker process checks sets and pickles them back: no second check, no mutation."""
    import pickle

    paper_set.validate()
    back = pickle.loads(pickle.dumps(paper_set))
    assert back._validated
    for name in ("alphas", "gains", "measurement_gain"):
        arr = getattr(back, name)
        assert not arr.flags.writeable and np.array_equal(arr, getattr(paper_set, name))
    fresh = pickle.loads(pickle.dumps(dataclasses.replace(paper_set, version=paper_set.version + 1)))
    assert not fresh._validated  # a set never accepted is not trusted because it was pickled
