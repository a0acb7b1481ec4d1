"""Closed-loop LFTs: equal, at every rho, to closing the loop on the LPV matrices directly."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym import LFT, ShapeError, StateSpace
from pipeline.interconnect import add_error_block, feedback


def _random(rng, nx=3, nu=2, ny=3, blocks={"a": 2, "b": 1}, nd=2, n2=2):
    nw = sum(blocks.values())
    G = 0.4 * rng.normal(size=(nx + nw + ny, nx + nw + nu))
    lft = LFT(G, nx, blocks, nu, ny, dt=0.1)
    rest = StateSpace(0.3 * rng.normal(size=(n2, n2)), rng.normal(size=(n2, ny + nd)),
                      rng.normal(size=(nu, n2)), 0.3 * rng.normal(size=(nu, ny + nd)), dt=0.1)
    return lft, rest


def _direct(lft, rest, rho):
    """Close the loop on M(rho) = [A B; C D] by hand."""
    M = lft.matrices(rho)
    nx, nu = lft.nx, lft.nu
    A, B, C, D = M[:nx, :nx], M[:nx, nx:], M[nx:, :nx], M[nx:, nx:]
    ny = C.shape[0]
    B1, Bd = rest.B[:, :ny], rest.B[:, ny:]
    D1, Dd = rest.D[:, :ny], rest.D[:, ny:]
    L = np.linalg.inv(np.eye(nu) - D1 @ D)
    # u = L (D1 C x1 + Cr x2 + Dd d); y = C x1 + D u.
    ux = L @ np.hstack([D1 @ C, rest.C])
    ud = L @ Dd
    yx = np.hstack([C, np.zeros((ny, rest.n))]) + D @ ux
    yd = D @ ud
    Acl = np.vstack([np.hstack([A, np.zeros((nx, rest.n))]) + B @ ux,
                     np.hstack([np.zeros((rest.n, nx)), rest.A]) + B1 @ yx])
    Bcl = np.vstack([B @ ud, Bd + B1 @ yd])
    return np.block([[Acl, Bcl], [yx, yd]])


def test_feedback_equals_direct_closure_at_random_rho():
    rng = np.random.default_rng(0)
    lft, rest = _random(rng)
    closed = feedback(lft, rest)
    for rho in rng.uniform(-1, 1, size=(5, 2)):
        assert np.allclose(closed.matrices(rho), _direct(lft, rest, rho), rtol=1e-10, atol=1e-12)
    assert closed.block_sizes == lft.block_sizes and (closed.nu, closed.ny) == (2, 3)


def test_error_block_adds_delta_e_times_d():
    rng = np.random.default_rng(1)
    lft, rest = _random(rng)
    closed = add_error_block(feedback(lft, rest))
    assert closed.block_sizes["E"] == 3
    # With the scalar-block convention Delta_E = e I (padded), y = y_model + e [I 0] d.
    rho = np.array([0.2, -0.5, 0.7])
    base = feedback(lft, rest).matrices(rho[:2])
    got = closed.matrices(rho)
    expected = base.copy()
    expected[closed.nx:, closed.nx:] += 0.7 * np.eye(3)[:, :2]
    assert np.allclose(got, expected)


def test_feedback_rejects_mismatched_sizes():
    rng = np.random.default_rng(2)
    lft, _ = _random(rng)
    wrong = StateSpace(np.zeros((1, 1)), np.zeros((1, 2)), np.zeros((2, 1)), np.zeros((2, 2)), dt=0.1)
    with pytest.raises(ShapeError, match="must map"):
        feedback(lft, wrong)
