"""System core: NonlinearSystem, Envelope, StateSpace/ZOH/Van Loan, Jacobians, RK4, PolyLPV, LFT."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp, quad_vec
from scipy.linalg import expm

from lftgym import (LFT, Envelope, EnvelopeError, NonlinearSystem, PolyLPV, ShapeError, StateSpace,
                    jacobian, linearize, simulate, van_loan, zoh)
from lftgym.systems import academic, duffing, pendulum


def test_envelope_rejects_lower_above_upper():
    with pytest.raises(EnvelopeError, match="exceeds its upper bound"):
        Envelope({"a": (1.0, 0.0)})


def test_envelope_contains_normalise_clip_roundtrip():
    env = Envelope({"a": (-1.0, 3.0), "b": (0.0, 2.0)})
    pts = np.array([[0.0, 1.0], [4.0, 1.0], [-1.0, 2.0]])
    assert env.contains(pts).tolist() == [True, False, True]
    unit = env.normalise(pts)
    assert np.allclose(unit[0], [0.25, 0.5])
    assert np.allclose(env.denormalise(unit), pts)
    assert np.allclose(env.clip(pts)[1], [3.0, 1.0])


def test_envelope_halton_is_seeded_and_inside():
    env = Envelope({"a": (-1.0, 3.0), "b": (0.0, 2.0), "c": (5.0, 6.0)})
    s1, s2 = env.halton(256, seed=3), env.halton(256, seed=3)
    assert np.array_equal(s1, s2)
    assert env.contains(s1).all()
    # Low discrepancy: each coordinate's mean is close to the centre.
    assert np.allclose(s1.mean(axis=0), env.center, atol=0.02 * env.width.max())


def test_envelope_select_and_errors():
    env = Envelope({"b": (0.0, 1.0), "a": (0.0, 1.0)})
    pts = np.array([[1.0, 2.0, 3.0]])
    assert env.select(pts, ["a", "b", "c"]).tolist() == [[2.0, 1.0]]
    with pytest.raises(EnvelopeError, match="lack"):
        env.select(pts[:, :1], ["a"])
    with pytest.raises(ShapeError, match="NaN"):
        env.contains([[np.nan, 0.0]])
    with pytest.raises(ShapeError, match="last dimension 2"):
        env.contains([[0.0, 0.0, 0.0]])


def test_zoh_matches_integral_definition():
    rng = np.random.default_rng(0)
    A, B, dt = rng.normal(size=(4, 4)), rng.normal(size=(4, 2)), 0.3
    Ad, Bd = zoh(A, B, dt)
    assert np.allclose(Ad, expm(A * dt))
    integral, _ = quad_vec(lambda s: expm(A * s) @ B, 0.0, dt, epsabs=1e-13)
    assert np.allclose(Bd, integral, atol=1e-11)


def test_van_loan_matches_integral_definition():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3)) - 2 * np.eye(3)
    L = rng.normal(size=(3, 3))
    Q, dt = L @ L.T, 0.2
    Ad, Qd = van_loan(A, Q, dt)
    integral, _ = quad_vec(lambda s: expm(A * s) @ Q @ expm(A.T * s), 0.0, dt, epsabs=1e-13)
    assert np.allclose(Ad, expm(A * dt))
    assert np.allclose(Qd, integral, atol=1e-11)


def test_statespace_simulate_batch_equals_loop():
    rng = np.random.default_rng(2)
    sys = StateSpace(0.5 * rng.normal(size=(3, 3)) / 2, rng.normal(size=(3, 2)), rng.normal(size=(1, 3)),
                     rng.normal(size=(1, 2)), dt=0.1)
    u = rng.normal(size=(5, 7, 2))
    x, y = sys.simulate(u)
    for b in range(5):
        xk = np.zeros(3)
        for k in range(7):
            assert np.allclose(y[b, k], sys.C @ xk + sys.D @ u[b, k])
            xk = sys.A @ xk + sys.B @ u[b, k]
        assert np.allclose(x[b, -1], xk)


def test_statespace_rejects_bad_shapes():
    with pytest.raises(ShapeError, match="inconsistent"):
        StateSpace(np.eye(2), np.ones((3, 1)), np.ones((1, 2)), np.zeros((1, 1)))


def test_complex_step_jacobian_matches_analytic():
    # f(z) = [z0^2 z1, sin(z0) + exp(z1)]: analytic Jacobian known.
    fun = lambda z: np.stack([z[..., 0] ** 2 * z[..., 1], np.sin(z[..., 0]) + np.exp(z[..., 1])], axis=-1)
    z0 = np.array([0.7, -0.3])
    exact = np.array([[2 * 0.7 * -0.3, 0.7**2], [np.cos(0.7), np.exp(-0.3)]])
    assert np.allclose(jacobian(fun, z0), exact, rtol=1e-14, atol=1e-15)
    assert np.allclose(jacobian(fun, z0, method="central"), exact, rtol=1e-8)


def test_linearize_pendulum_analytic():
    p = pendulum(damping=0.5, omega0=2.0, gain=1.5)
    ss = linearize(p.system, [np.pi, 0.0], [0.0])
    assert np.allclose(ss.A, [[0.0, 1.0], [4.0, -0.5]], atol=1e-14)
    assert np.allclose(ss.B, [[0.0], [1.5]])
    assert np.allclose(ss.C, np.eye(2)) and np.allclose(ss.D, 0.0)


def test_linearize_output_map():
    a = academic()
    ss = linearize(a.system, [0.2, 0.4], [0.0])
    assert np.allclose(ss.C, [[1.0, 0.8]])
    assert np.allclose(ss.A, [[-1.0, 0.8], [0.4, -1.8]])


def test_linearize_rejects_nan_and_batches():
    p = pendulum()
    with pytest.raises(ShapeError, match="NaN"):
        linearize(p.system, [np.nan, 0.0], [0.0])
    with pytest.raises(ShapeError, match="one operating point"):
        linearize(p.system, np.zeros((2, 2)), np.zeros((2, 1)))


def test_rk4_batch_matches_solve_ivp():
    d = duffing()
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-1, 1, size=(4, 2))
    u = rng.uniform(-1, 1, size=(4, 20, 1))
    dt = 0.05
    xs = simulate(d.system.f, x0, u, dt, substeps=4)
    for b in range(4):
        x = x0[b]
        for k in range(20):
            sol = solve_ivp(lambda t, s: d.system.f(s, u[b, k]), (0, dt), x, rtol=1e-12, atol=1e-12)
            x = sol.y[:, -1]
        assert np.allclose(xs[b, -1], x, atol=1e-8)


def test_nonlinear_system_names_and_errors():
    a = academic()
    assert a.system.variable_names == ("x1", "x2", "u")
    assert a.system.state_index(["u", "x1"]) == [2, 0]
    with pytest.raises(ShapeError, match="unknown variable"):
        a.system.state_index(["nope"])
    with pytest.raises(ShapeError, match="output_names"):
        NonlinearSystem(f=lambda x, u: x, h=lambda x, u: x, state_names=["a"], input_names=["b"])


def _random_polylpv(rng, l=3, nx=3, nu=2, ny=1, degree=3):
    terms = {(0,) * l: rng.normal(size=(nx + ny, nx + nu))}
    for _ in range(6):
        exp = tuple(rng.multinomial(rng.integers(1, degree + 1), np.ones(l) / l))
        terms[exp] = rng.normal(size=(nx + ny, nx + nu))
    return PolyLPV([f"r{i}" for i in range(l)], terms, nx, nu)


def test_polylpv_matrices_equal_direct_sum():
    rng = np.random.default_rng(4)
    lpv = _random_polylpv(rng)
    rho = rng.normal(size=(5, 3))
    got = lpv.matrices(rho)
    for b in range(5):
        direct = sum(np.prod(rho[b] ** np.array(e)) * c for e, c in lpv.terms.items())
        assert np.allclose(got[b], direct, rtol=1e-13)
    x, u = rng.normal(size=(5, 3)), rng.normal(size=(5, 2))
    xn, y = lpv.step(x, u, rho)
    assert np.allclose(xn[0], got[0, :3] @ np.r_[x[0], u[0]])
    assert lpv.ny == 1


def test_lft_matrices_equal_closed_form():
    # A one-block LFT: M(rho) = G11 + G12 rho (1 - G22 rho)^{-1} G21, scalar block.
    rng = np.random.default_rng(5)
    nx, nu, ny = 2, 1, 1
    G = rng.normal(size=(nx + 1 + ny, nx + 1 + nu))
    lft = LFT(G, nx, {"a": 1}, nu, ny, dt=0.1)
    rho = 0.3
    keep_r, keep_c = [0, 1, 3], [0, 1, 3]
    expected = G[np.ix_(keep_r, keep_c)] + np.outer(G[keep_r, 2], G[2, keep_c]) * rho / (1 - G[2, 2] * rho)
    assert np.allclose(lft.matrices(np.array([rho])), expected)
    assert np.allclose(lft.matrices({"a": rho}), expected)
    with pytest.raises(ShapeError, match="must match the blocks"):
        lft.matrices({"b": rho})


def test_lft_of_polynomial_matches_polylpv():
    # M(rho) = M0 + rho M1 + rho^2 M2 realised by hand with two copies of rho.
    rng = np.random.default_rng(6)
    nx, nu = 2, 1
    M0, M1, M2 = (rng.normal(size=(nx, nx + nu)) for _ in range(3))
    lpv = PolyLPV(["r"], {(0,): M0, (1,): M1, (2,): M2}, nx, nu)
    # varphi1 = z, varphi2 = rho z: vartheta1 = rho z, vartheta2 = rho^2 z, each of size nx + nu.
    k = nx + nu
    G = np.zeros((nx + 2 * k, nx + 2 * k + nu))
    G[:nx, :nx], G[:nx, nx + 2 * k:] = M0[:, :nx], M0[:, nx:]
    G[:nx, nx:nx + k], G[:nx, nx + k:nx + 2 * k] = M1, M2
    G[nx:nx + k, :nx], G[nx:nx + k, nx + 2 * k:] = np.eye(k)[:, :nx], np.eye(k)[:, nx:]
    G[nx + k:nx + 2 * k, nx:nx + k] = np.eye(k)
    lft = LFT(G, nx, {"r": 2 * k}, nu, 0, dt=0.1)
    rho = rng.normal(size=(6, 1))
    assert np.allclose(lft.matrices(rho), lpv.matrices(rho), rtol=1e-12)
