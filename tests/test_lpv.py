"""LPV factorisation: exactness, the priority-order search, the UAS parameters, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym import ConfigError, Envelope
from lftgym.systems.uas import eom, trim
from pipeline.lft import block_lower_bounds, naive_size, realize
from pipeline.lpv import LPVFactorization, _max_independent_sets, factorize
from pipeline.pnlss import PNLSS, PolynomialModel
from pipeline.study.lpv_study import run

NAMES = ("x1", "x2", "u")


def hand_model() -> PolynomialModel:
    """x1+ = x1 + 2 x1 x2^2; x2+ = x2 - 3 x1 u; y = x2 + 0.5 x2^2 (nominal the identity)."""
    nominal = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 1.0, 0]])
    return PolynomialModel(
        variable_names=NAMES, nx=2, nu=1, ny=1, nominal=nominal,
        exponents=[np.array([[1, 2, 0]]), np.array([[1, 0, 1]]), np.array([[0, 2, 0]])],
        coefficients=[np.array([2.0]), np.array([-3.0]), np.array([0.5])],
        x0=np.zeros(2), u0=np.zeros(1), dt=0.1)


def test_factorization_by_hand():
    lpv, W1 = factorize(hand_model(), ["x1"])
    # x1 x2^2 -> x1 (x2^2); x1 u -> x1 (u); x2^2 -> x2 (x2): rho = (x2, u)
    assert lpv.param_names == ("x2", "u")
    np.testing.assert_array_equal(W1, [[0, 1, 0], [0, 0, 1]])
    terms = lpv.terms
    assert set(terms) == {(0, 0), (2, 0), (0, 1), (1, 0)}
    assert terms[(2, 0)][0, 0] == 2.0 and terms[(0, 1)][1, 0] == -3.0 and terms[(1, 0)][2, 1] == 0.5
    lpv_u, _ = factorize(hand_model(), ["u", "x2"])
    assert lpv_u.param_names == ("x1", "x2")     # x1 u -> u (x1), x1 x2^2 -> x2 (x1 x2)


def test_automatic_order_minimises_parameters():
    est = LPVFactorization().fit(hand_model())
    # x2 has degree 2, so it is always a parameter; x1 and u share a monomial: one stays.
    assert est.lpv_.n_params == 2 and "x2" in est.lpv_.param_names
    assert est.lft_size_ == min(size for _, n, size in est.candidates_ if n == 2)


def test_max_independent_sets():
    # path 0-1-2-3 plus isolated 4: maximum sets of size 3
    edges = {frozenset(e) for e in ((0, 1), (1, 2), (2, 3))}
    sets = {frozenset(s) for s in _max_independent_sets([0, 1, 2, 3, 4], edges)}
    assert sets == {frozenset(s) for s in ((0, 2, 4), (0, 3, 4), (1, 3, 4))}


@pytest.fixture(scope="module")
def uas_model():
    condition = trim(25.0)
    x0 = condition.x
    env = Envelope({"p": (-0.5, 0.5), "q": (-0.5, 0.5), "r": (-0.5, 0.5), "u": (x0[3] - 3, x0[3] + 3),
                    "v": (-3, 3), "w": (x0[5] - 3, x0[5] + 3), "phi": (-0.5, 0.5),
                    "theta": (x0[7] - 0.3, x0[7] + 0.3), "psi": (-0.5, 0.5),
                    "Fx": (condition.u[0] - 5, condition.u[0] + 5)})
    return PNLSS(dt=0.02, degree=3, n_samples=300, seed=0).fit(eom(), env, x0, condition.u).model_


def test_uas_velocity_first_gives_rates_and_angles(uas_model):
    auto = LPVFactorization().fit(uas_model)
    assert auto.lpv_.param_names == ("p", "q", "r", "phi", "theta", "psi")
    assert auto.order_[:3] == ("u", "v", "w")
    given = LPVFactorization(order=["u", "v", "w"]).fit(uas_model)
    assert given.lpv_.param_names == auto.lpv_.param_names and given.lft_size_ is None
    W1 = auto.scheduling_matrix_
    assert W1.shape == (6, 18) and np.array_equal(np.flatnonzero(W1.sum(axis=0)), [0, 1, 2, 6, 7, 8])
    # Exactness: M(rho(z)) z equals the PNLSS prediction.
    rng = np.random.default_rng(0)
    zbar = rng.uniform(-1, 1, (50, 18)) * np.r_[0.5, 0.5, 0.5, 3, 3, 3, 0.5, 0.3, 0.5, 10, 10, 10,
                                                  5, 1, 1, 1, 1, 1]
    x_next, y = auto.lpv_.step(zbar[:, :12], zbar[:, 12:], zbar @ W1.T)
    want = uas_model.predict(zbar)
    got = np.concatenate([x_next, y], axis=1)
    assert np.max(np.linalg.norm(got - want, axis=1) / np.linalg.norm(want, axis=1)) < 1e-12
    # The realisation is exact and smaller than the naive one.
    lft = realize(auto.lpv_)
    assert lft.size <= auto.lft_size_ < naive_size(auto.lpv_)
    # Within one of the per-block lower bounds (36 against 35 here: theta needs 12, bound 11).
    bounds = block_lower_bounds(auto.lpv_)
    assert all(lft.block_sizes[k] >= b for k, b in bounds.items())
    assert lft.size <= sum(bounds.values()) + 1
    rho = zbar[:10] @ W1.T
    err = np.linalg.norm(lft.matrices(rho) - auto.lpv_.matrices(rho), axis=(1, 2))
    assert np.max(err / np.linalg.norm(auto.lpv_.matrices(rho), axis=(1, 2))) < 1e-9


def test_rates_first_needs_more_parameters(uas_model):
    est = LPVFactorization(order=["p", "q", "r"]).fit(uas_model)
    assert {"v", "w"} <= set(est.lpv_.param_names) and est.lpv_.n_params > 6


def test_bad_order():
    with pytest.raises(ConfigError, match="unknown variable"):
        LPVFactorization(order=["x1", "speed"]).fit(hand_model())
    with pytest.raises(ConfigError, match="repeats"):
        LPVFactorization(order=["x1", "x1"]).fit(hand_model())
    with pytest.raises(ConfigError, match="search"):
        LPVFactorization(search="random").fit(hand_model())


def test_exhaustive_search_agrees_with_greedy():
    greedy = LPVFactorization().fit(hand_model())
    full = LPVFactorization(search="exhaustive").fit(hand_model())
    assert full.lpv_.n_params == greedy.lpv_.n_params == 2
    assert full.lft_size_ == greedy.lft_size_ == realize(full.lpv_).size


def test_study_runs_on_a_small_system():
    out = run("academic", samples=200, degree=2)
    fact = out["factorizations"]["auto"]
    assert fact.lpv_.param_names == ("x2",)          # x1 enters linearly: factored out first
    assert out["lfts"]["auto"].block_sizes == {"x2": 2}
    assert {"regression", "order search", "realisation, auto"} <= set(out["timings"])
