"""Reference trajectory: control-point histories, turn geometry, climb, causality."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.errors import ConfigError, ShapeError
from lftgym.systems.uas import reference as ref
from lftgym.systems.uas.eom import eom_derivative
from lftgym.systems.uas.trim import trim

DT = 0.02


@pytest.fixture(scope="module")
def condition():
    return trim(25.0)


def test_control_points_linear_and_constant():
    points = np.array([[0.0, 1.0, -1.0], [2.0, 2.0, 2.0]])
    t = np.array([0.0, 2.5, 5.0, 7.5, 10.0, 12.0])
    lin = ref.control_point_values(points, t, 10.0)
    assert np.allclose(lin[0], [0.0, 0.5, 1.0, 0.0, -1.0, -1.0])
    assert np.allclose(lin[1], 2.0)
    const = ref.control_point_values(points, t, 10.0, interpolation="constant")
    # Three equal pieces of 10/3 s each.
    assert np.allclose(const[0], [0.0, 0.0, 1.0, -1.0, -1.0, -1.0])
    one = ref.control_point_values(np.array([[0.3]]), t, 10.0)
    assert np.allclose(one, 0.3)
    with pytest.raises(ConfigError, match="interpolation"):
        ref.control_point_values(points, t, 10.0, interpolation="cubic")
    with pytest.raises(ShapeError, match="NaN"):
        ref.control_point_values(np.array([[np.nan]]), t, 10.0)


def test_reference_at_trim_follows_the_trim_path(condition):
    steps = 100
    state, seg = ref.advance(condition, ref.initial_reference(condition, 2), np.zeros((2, steps)),
                             np.zeros((2, steps)), DT)
    rate = eom_derivative(condition.x, condition.u)[9:12]
    expected = np.arange(steps)[:, None] * DT * rate
    assert np.allclose(seg.position, expected, atol=1e-10)
    assert np.allclose(seg.state[..., :9], condition.x[:9], atol=1e-15)
    assert np.all(np.isinf(seg.radius)) and np.all(seg.heading_rate == 0)
    assert np.allclose(state.position, expected[-1], atol=1e-10)


def test_constant_turn_geometry(condition):
    omega = np.radians(10.0)           # deg/s turn
    steps = 500
    heading = omega * DT * np.arange(steps)[None, :]
    _, seg = ref.advance(condition, ref.initial_reference(condition, 1), np.zeros((1, steps)), heading, DT)
    assert np.allclose(seg.heading_rate[0, 1:], omega, rtol=1e-12)
    vn, ve, _ = eom_derivative(condition.x, condition.u)[9:12]
    speed = np.hypot(vn, ve)
    assert np.allclose(seg.radius[0, 1:], condition.airspeed / omega)
    # The position lies on a circle of radius speed/omega, centred a radius to the right of the
    # initial ground velocity; the trapezoidal rule is second order (error ~ R (omega dt)^2 / 8).
    radius = speed / omega
    centre = radius * np.array([-ve, vn]) / speed
    dist = np.linalg.norm(seg.position[0, :, :2] - centre, axis=1)
    assert np.abs(dist - radius).max() < 1e-3
    # Coordinated turn: the Euler kinematics of the reference state give phi' = theta' = 0 and
    # psi' = omega (an independent check through the EOM's kinematics rows).
    x = seg.state[0, 10]
    kin = eom_derivative(x, np.zeros(6))[6:9]
    assert np.allclose(kin, [0.0, 0.0, omega], atol=1e-14)
    assert np.tan(x[6]) == pytest.approx(condition.airspeed * omega / 9.81, rel=1e-12)


def test_climb_rate(condition):
    gamma = np.radians(8.0)
    steps = 250
    _, seg = ref.advance(condition, ref.initial_reference(condition, 1), np.full((1, steps), gamma),
                         np.zeros((1, steps)), DT)
    vn, _, vd = eom_derivative(condition.x, condition.u)[9:12]
    climb = -seg.position[0, -1, 2]
    assert climb == pytest.approx((vn * np.sin(gamma) - vd * np.cos(gamma)) * DT * (steps - 1), rel=1e-12)
    assert seg.state[0, 0, 7] == pytest.approx(condition.x[7] + gamma)


def test_segment_by_segment_equals_one_segment(condition):
    rng = np.random.default_rng(0)
    fpa = np.cumsum(rng.normal(0, 0.002, (3, 120)), axis=1)
    heading = np.cumsum(rng.normal(0, 0.01, (3, 120)), axis=1)
    _, whole = ref.advance(condition, ref.initial_reference(condition, 3), fpa, heading, DT)
    state = ref.initial_reference(condition, 3)
    parts = []
    for lo, hi in ((0, 50), (50, 51), (51, 120)):
        state, seg = ref.advance(condition, state, fpa[:, lo:hi], heading[:, lo:hi], DT)
        parts.append(seg)
    for name in ("position", "state", "heading_rate"):
        joined = np.concatenate([getattr(p, name) for p in parts], axis=1)
        assert np.allclose(joined, getattr(whole, name), rtol=0, atol=1e-12)


def test_shape_errors(condition):
    with pytest.raises(ShapeError, match="batch=2"):
        ref.advance(condition, ref.initial_reference(condition, 2), np.zeros((3, 5)), np.zeros((3, 5)), DT)
