"""Rigid-body EOM of the UAS: REFERENCE check point, independent physics, complex step, shapes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lftgym.errors import ShapeError
from lftgym.linearize import jacobian, linearize
from lftgym.systems.uas import AEROSONDE, INPUT_NAMES, STATE_NAMES, eom, eom_derivative

P = AEROSONDE
RNG = np.random.default_rng(7)


def _random_state(rng, batch=()):
    x = rng.normal(size=batch + (12,))
    x[..., 3] += 22.0
    x[..., 6:9] *= 0.6          # moderate Euler angles (theta well away from 90 deg)
    x[..., 9:] *= 100.0
    return x


def _rotation(x):
    """Body-to-inertial rotation from scipy (3-2-1: yaw, pitch, roll)."""
    return Rotation.from_euler("ZYX", [x[8], x[7], x[6]]).as_matrix()


def test_rotational_check_point():
    x = np.zeros(12)
    x[:3] = [1.0, 0.5, 0.0]
    u = np.zeros(6)
    u[4] = 14.0
    np.testing.assert_allclose(eom_derivative(x, u)[:3], [0.06073576, 12.22872247, -0.08413156],
                               atol=5e-9)


def test_rotational_dynamics_equal_euler_equation():
    inertia = np.array([[P.Jx, 0, -P.Jxz], [0, P.Jy, 0], [-P.Jxz, 0, P.Jz]])
    for _ in range(5):
        x, u = _random_state(RNG), RNG.normal(size=6) * 5
        omega = x[:3]
        expected = np.linalg.solve(inertia, u[3:] - np.cross(omega, inertia @ omega))
        np.testing.assert_allclose(eom_derivative(x, u)[:3], expected, rtol=1e-12, atol=1e-12)


def test_translational_dynamics_with_gravity_and_coriolis():
    for _ in range(5):
        x, u = _random_state(RNG), RNG.normal(size=6) * 20
        gravity_body = _rotation(x).T @ np.array([0.0, 0.0, P.gravity])
        expected = -np.cross(x[:3], x[3:6]) + u[:3] / P.mass + gravity_body
        np.testing.assert_allclose(eom_derivative(x, u)[3:6], expected, rtol=1e-12, atol=1e-12)


def test_at_rest_weight_balanced_by_force_gives_no_acceleration():
    x = np.zeros(12)
    u = np.array([0.0, 0.0, -P.mass * P.gravity, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(eom_derivative(x, u), 0.0, atol=1e-14)
    x[6:9] = [0.3, -0.2, 1.0]                      # banked and pitched: weight along R^T e3
    u[:3] = -P.mass * (_rotation(x).T @ [0.0, 0.0, P.gravity])
    np.testing.assert_allclose(eom_derivative(x, u)[3:6], 0.0, atol=1e-13)


def test_euler_rates_and_position_match_rotation_matrix():
    for _ in range(5):
        x, u = _random_state(RNG), np.zeros(6)
        d = eom_derivative(x, u)
        # d/dt R(lambda(t)) = R [omega]_x: compare a central difference along lambda'.
        h = 1e-6
        xp, xm = x.copy(), x.copy()
        xp[6:9] += h * d[6:9]
        xm[6:9] -= h * d[6:9]
        r_dot = (_rotation(xp) - _rotation(xm)) / (2 * h)
        p, q, r = x[:3]
        skew = np.array([[0, -r, q], [r, 0, -p], [-q, p, 0]])
        np.testing.assert_allclose(r_dot, _rotation(x) @ skew, atol=1e-7)
        np.testing.assert_allclose(d[9:], _rotation(x) @ x[3:6], rtol=1e-12, atol=1e-10)


def test_batched_and_broadcast():
    x = _random_state(RNG, (2, 3))
    u = RNG.normal(size=(3, 6))
    out = eom_derivative(x, u)
    assert out.shape == (2, 3, 12)
    np.testing.assert_allclose(out[1, 2], eom_derivative(x[1, 2], u[2]), rtol=1e-14)


def test_complex_step_jacobian_matches_central_differences():
    z0 = np.concatenate([_random_state(RNG), RNG.normal(size=6) * 10])

    def fun(z):
        return eom_derivative(z[..., :12], z[..., 12:])

    exact = jacobian(fun, z0)
    approx = jacobian(fun, z0, method="central")
    assert exact.shape == (12, 18)
    np.testing.assert_allclose(exact, approx, rtol=1e-6, atol=1e-6 * np.max(np.abs(exact)))


def test_eom_system_names_linearisation_and_shape_errors():
    system = eom()
    assert system.state_names == STATE_NAMES and system.input_names == INPUT_NAMES
    assert system.n == 12 and system.nu == 6 and system.output_is_state
    x0 = np.zeros(12)
    x0[3] = 25.0
    x0[7] = 0.1
    lin = linearize(system, x0, np.zeros(6))
    # d(pd')/du = -sin(theta), d(u')/dtheta = -g cos(theta), d(w')/dFz = 1/m
    assert lin.A[11, 3] == pytest.approx(-np.sin(0.1), rel=1e-12)
    assert lin.A[3, 7] == pytest.approx(-P.gravity * np.cos(0.1), rel=1e-12)
    assert lin.B[5, 2] == pytest.approx(1.0 / P.mass, rel=1e-12)
    with pytest.raises(ShapeError, match="last dimension 12"):
        system.f(np.zeros(11), np.zeros(6))
    with pytest.raises(ShapeError, match="last dimension 6"):
        system.f(np.zeros((4, 12)), np.zeros((4, 4)))
    with pytest.raises(ShapeError, match="AerosondeParams"):
        eom(params={"mass": 1.0})
