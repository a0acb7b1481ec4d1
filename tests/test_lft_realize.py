"""LFT realisation of polynomial LPV systems: exactness, known minimal sizes, naive size, errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lftgym import ConfigError, PolyLPV
from pipeline.lft import block_lower_bounds, naive_size, realize


def random_lpv(rng, l: int, degree: int, n_terms: int, *, nx=3, nu=2, ny=1, max_rank=2) -> PolyLPV:
    exps = [e for e in itertools.product(range(degree + 1), repeat=l) if 0 < sum(e) <= degree]
    terms = {(0,) * l: rng.standard_normal((nx + ny, nx + nu))}
    chosen = rng.choice(len(exps), n_terms, replace=False)
    chosen[0] = next(i for i, e in enumerate(exps) if sum(e) == degree)   # reach the full degree
    for i in chosen:
        r = int(rng.integers(1, max_rank + 1))
        terms[exps[i]] = rng.standard_normal((nx + ny, r)) @ rng.standard_normal((r, nx + nu))
    return PolyLPV([f"rho{i}" for i in range(l)], terms, nx, nu)


def relative_error(lpv: PolyLPV, lft, rng, n=20) -> float:
    rho = rng.uniform(-1.5, 1.5, (n, lpv.n_params))
    want = lpv.matrices(rho)
    return float(np.max(np.linalg.norm(lft.matrices(rho) - want, axis=(1, 2))
                        / np.linalg.norm(want, axis=(1, 2))))


@pytest.mark.parametrize(("l", "degree", "n_terms"), [(1, 4, 4), (2, 3, 6), (3, 4, 10), (5, 3, 14)])
def test_random_lpv_exact_and_not_larger_than_naive(l, degree, n_terms):
    rng = np.random.default_rng(10 * l + degree)
    lpv = random_lpv(rng, l, degree, n_terms)
    lft = realize(lpv, dt=0.1)
    assert relative_error(lpv, lft, rng) < 1e-9
    assert lft.block_names == lpv.param_names and lft.dt == 0.1
    assert lft.size <= naive_size(lpv)
    bounds = block_lower_bounds(lpv)
    assert all(lft.block_sizes[k] >= b for k, b in bounds.items())
    assert lft.nx == 3 and lft.nu == 2 and lft.ny == 1


def test_single_parameter_reaches_the_hankel_rank():
    rng = np.random.default_rng(3)
    m = [rng.standard_normal((4, 5)) for _ in range(4)]
    m[2] = np.outer(rng.standard_normal(4), rng.standard_normal(5))          # rank deficient
    m[3] = rng.standard_normal((4, 2)) @ rng.standard_normal((2, 5))
    lpv = PolyLPV(["a"], {(k,): m[k] for k in range(4)}, 3, 2)
    z = np.zeros((4, 5))
    hankel = np.block([[m[1], m[2], m[3]], [m[2], m[3], z], [m[3], z, z]])
    lft = realize(lpv)
    assert lft.size == np.linalg.matrix_rank(hankel) < naive_size(lpv) == 4 + 2 + 6
    assert block_lower_bounds(lpv) == {"a": lft.size}
    assert relative_error(lpv, lft, rng) < 1e-9


def test_shared_factor_is_merged():
    # rho1 u v1^T + rho1 rho2 u v2^T = rho1 u (v1 + rho2 v2)^T: minimal size one copy of each.
    rng = np.random.default_rng(4)
    u, v1, v2 = rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(3)
    lpv = PolyLPV(["a", "b"], {(0, 0): np.eye(3), (1, 0): np.outer(u, v1), (1, 1): np.outer(u, v2)}, 2, 1)
    assert naive_size(lpv) == 3 and naive_size(lpv, by="entry") == 9 + 2 * 9
    lft = realize(lpv)
    assert lft.block_sizes == {"a": 1, "b": 1}
    assert relative_error(lpv, lft, rng) < 1e-9


def test_product_term_needs_its_rank_per_factor():
    rng = np.random.default_rng(5)
    coef = rng.standard_normal((4, 2)) @ rng.standard_normal((2, 4))
    lpv = PolyLPV(["a", "b", "c"], {(0, 0, 0): np.zeros((4, 4)), (1, 1, 0): coef}, 3, 1)
    lft = realize(lpv)
    assert lft.block_sizes == {"a": 2, "b": 2, "c": 0}
    rho = np.array([0.3, -2.0, 5.0])
    np.testing.assert_allclose(lft.matrices(rho), -0.6 * coef, rtol=1e-12, atol=1e-13)


def test_constant_lpv_and_parameter_scale():
    lpv = PolyLPV(["a"], {(0,): np.eye(2)}, 1, 1)
    lft = realize(lpv)
    assert lft.size == 0 and np.allclose(lft.matrices(np.array([3.0])), np.eye(2))
    rng = np.random.default_rng(6)
    big = PolyLPV(["a", "b"], {(0, 0): np.eye(2), (3, 0): 1e-6 * rng.standard_normal((2, 2)),
                               (1, 1): rng.standard_normal((2, 2))}, 1, 1)
    lft = realize(big, param_scale=[100.0, 1.0])
    rho = np.array([[80.0, 0.5], [-100.0, -1.0]])
    np.testing.assert_allclose(lft.matrices(rho), big.matrices(rho), rtol=1e-10)


def test_bad_input():
    lpv = PolyLPV(["a", "b"], {(0, 0): np.eye(2), (1, 1): np.ones((2, 2))}, 1, 1)
    with pytest.raises(ConfigError, match="rtol"):
        realize(lpv, rtol=0.5)
    with pytest.raises(ConfigError, match="permutation"):
        realize(lpv, letter_orders=[(0, 0)])
    with pytest.raises(ConfigError, match="param_scale"):
        realize(lpv, param_scale=[1.0, -1.0])
