"""Aerosonde aerodynamics and propulsion: check points, independent formulas, symmetry, complex step."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lftgym.linearize import jacobian
from lftgym.systems.uas import (AEROSONDE, air_data, forces_moments, lift_drag_coefficients,
                                propeller, wind_to_body)

P = AEROSONDE
RNG = np.random.default_rng(3)


def test_propeller_check_point():
    thrust, torque = propeller(25.0, 0.5)
    assert abs(thrust - (-12.43072534597213)) < 1e-10
    assert abs(torque - (-0.49879620097737)) < 1e-10


def test_propeller_vectorised_increasing_in_throttle_and_complex_step():
    va = np.array([15.0, 25.0, 35.0])
    throttle = np.array([[0.3], [0.7], [1.0]])
    thrust, torque = propeller(va, throttle)
    assert thrust.shape == (3, 3)
    for i in range(3):
        for j in range(3):
            t, q = propeller(va[j], throttle[i, 0])
            assert thrust[i, j] == pytest.approx(t, rel=1e-14)
            assert torque[i, j] == pytest.approx(q, rel=1e-14)
    assert np.all(np.diff(thrust, axis=0) > 0) and np.all(np.diff(thrust, axis=1) < 0)
    h = 1e-30
    d_thrust = propeller(25.0 + 1j * h, 0.7)[0].imag / h
    central = (propeller(25.0 + 1e-6, 0.7)[0] - propeller(25.0 - 1e-6, 0.7)[0]) / 2e-6
    assert d_thrust == pytest.approx(central, rel=1e-6)


def test_air_data_known_values_and_wind():
    x = np.zeros(12)
    x[3:6] = [20.0, 3.0, 4.0]
    va, alpha, beta = air_data(x, np.zeros(3))
    assert va == pytest.approx(np.sqrt(425.0))
    assert alpha == pytest.approx(np.arctan2(4.0, 20.0))
    assert beta == pytest.approx(np.arcsin(3.0 / np.sqrt(425.0)))
    va, alpha, beta = air_data(x, np.array([-5.0, 3.0, 4.0]))    # relative velocity (25, 0, 0)
    assert (va, alpha, beta) == pytest.approx((25.0, 0.0, 0.0))


def test_wind_to_body_is_inverse_rotation():
    for _ in range(4):
        x = np.zeros(12)
        x[6:9] = RNG.uniform(-1.0, 1.0, 3)
        wind = RNG.normal(size=3) * 5
        rot = Rotation.from_euler("ZYX", [x[8], x[7], x[6]]).as_matrix()
        np.testing.assert_allclose(wind_to_body(x, wind), rot.T @ wind, atol=1e-13)


def test_lift_blend_limits():
    c_lift, c_drag = lift_drag_coefficients(np.array([0.0, 0.1, 1.2, -1.2]))
    assert c_lift[0] == pytest.approx(P.C_L_0, abs=1e-9)
    assert c_lift[1] == pytest.approx(P.C_L_0 + 0.1 * P.C_L_alpha, rel=1e-6)
    plate = 2 * np.sin(1.2) ** 2 * np.cos(1.2)
    assert c_lift[2] == pytest.approx(plate, rel=1e-6)
    assert c_lift[3] == pytest.approx(-plate, rel=1e-6)
    assert c_drag[1] == pytest.approx((P.C_L_0 + 0.1 * P.C_L_alpha) ** 2 / (np.pi * P.e * P.AR))


def _reference_forces(x, controls):
    """Scalar re-derivation: stability-axis lift and drag rotated into body axes by a matrix."""
    u, v, w = x[3:6]
    p, q, r = x[:3]
    va = np.sqrt(u * u + v * v + w * w)
    alpha, beta = np.arctan2(w, u), np.arcsin(v / va)
    de, da, dr, dt = controls
    qbar = 0.5 * P.rho * va**2
    c_lift, c_drag = lift_drag_coefficients(alpha)
    lift = qbar * P.S_wing * (c_lift + P.C_L_q * P.c * q / (2 * va) + P.C_L_delta_e * de)
    drag = qbar * P.S_wing * (c_drag + P.C_D_q * P.c * q / (2 * va) + P.C_D_delta_e * de)
    rot = np.array([[np.cos(alpha), -np.sin(alpha)], [np.sin(alpha), np.cos(alpha)]])
    fx, fz = rot @ np.array([-drag, -lift])
    thrust, torque = propeller(va, dt)
    lat = np.array([1.0, beta, P.b * p / (2 * va), P.b * r / (2 * va), da, dr])
    cy = np.array([P.C_Y_0, P.C_Y_beta, P.C_Y_p, P.C_Y_r, P.C_Y_delta_a, P.C_Y_delta_r]) @ lat
    cl = np.array([P.C_ell_0, P.C_ell_beta, P.C_ell_p, P.C_ell_r, P.C_ell_delta_a, P.C_ell_delta_r]) @ lat
    cn = np.array([P.C_n_0, P.C_n_beta, P.C_n_p, P.C_n_r, P.C_n_delta_a, P.C_n_delta_r]) @ lat
    cm = P.C_m_0 + P.C_m_alpha * alpha + P.C_m_q * P.c * q / (2 * va) + P.C_m_delta_e * de
    force = np.array([fx + thrust, qbar * P.S_wing * cy, fz])
    moment = qbar * P.S_wing * np.array([P.b * cl, P.c * cm, P.b * cn]) - np.array([torque, 0, 0])
    return force, moment


def _random_flight(rng):
    x = np.zeros(12)
    x[:3] = rng.normal(size=3) * 0.5
    x[3:6] = [24.0, 0.0, 0.0] + rng.normal(size=3) * 2.0
    x[6:9] = rng.normal(size=3) * 0.3
    controls = np.array([*rng.normal(size=3) * 0.1, rng.uniform(0.3, 1.0)])
    return x, controls


def test_forces_moments_match_independent_formulas():
    for _ in range(5):
        x, controls = _random_flight(RNG)
        force, moment = forces_moments(x, controls, np.zeros(3))
        ref_force, ref_moment = _reference_forces(x, controls)
        np.testing.assert_allclose(force, ref_force, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(moment, ref_moment, rtol=1e-12, atol=1e-10)


def test_lateral_mirror_symmetry():
    x, controls = _random_flight(RNG)
    mirror_x, mirror_c = x.copy(), controls.copy()
    mirror_x[[0, 2, 4]] *= -1                     # p, r, v
    mirror_c[[1, 2]] *= -1                        # aileron, rudder
    force, moment = forces_moments(x, controls, np.zeros(3))
    m_force, m_moment = forces_moments(mirror_x, mirror_c, np.zeros(3))
    torque = propeller(air_data(x, np.zeros(3))[0], controls[3])[1]
    np.testing.assert_allclose(m_force, force * [1, -1, 1], rtol=1e-12, atol=1e-12)
    # The propeller torque does not mirror: the aerodynamic roll moment does.
    np.testing.assert_allclose(m_moment + [torque, 0, 0], (moment + [torque, 0, 0]) * [-1, 1, -1],
                               rtol=1e-12, atol=1e-12)


def test_forces_moments_batched_and_complex_step():
    xs, cs = zip(*(_random_flight(RNG) for _ in range(4)))
    x, controls = np.array(xs), np.array(cs)
    wind = RNG.normal(size=(4, 3))
    force, moment = forces_moments(x, controls, wind)
    assert force.shape == moment.shape == (4, 3)
    f2, m2 = forces_moments(x[2], controls[2], wind[2])
    np.testing.assert_allclose(force[2], f2, rtol=1e-14)
    np.testing.assert_allclose(moment[2], m2, rtol=1e-14)
    for sign in (1.0, -1.0):                       # positive and negative angle of attack
        z0 = np.concatenate([x[0], controls[0], wind[0]])
        z0[5] = sign * 3.0

        def fun(z):
            f, m = forces_moments(z[..., :12], z[..., 12:16], z[..., 16:])
            return np.concatenate([f, m], axis=-1)

        exact = jacobian(fun, z0)
        approx = jacobian(fun, z0, method="central")
        np.testing.assert_allclose(exact, approx, rtol=1e-6, atol=1e-6 * np.max(np.abs(exact)))
