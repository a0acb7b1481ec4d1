"""The state relative to the path: a flight and the same flight rotated about the vertical give the
same relative states, inputs and scheduling data; the Coverage env and H hold the relative heading."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.envs import Coverage
from lftgym.errors import ShapeError
from lftgym.systems.uas.closed_loop import ClosedLoop, physical_disturbance
from lftgym.systems.uas.envelope import default_envelope, flight_variables
from lftgym.systems.uas.reference import control_point_values, relative_state
from pipeline.coverage_data import sltv_bounds
from pipeline.study.cases import UASCase
from pipeline.study.config import load_config

ANGLE = 2.1                              # rad: the rotation of the second flight about the vertical
STEPS = 500                              # 10 s at dt = 0.02
SCHEDULING = [0, 1, 2, 6, 7, 8]          # p, q, r, phi, theta, psi: the UAS LPV's scheduling states


def _rotate(ne: np.ndarray, angle) -> np.ndarray:
    """North/east components (last axis, 2) rotated by ``angle`` (scalar or per row) about the vertical."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * ne[..., 0] - s * ne[..., 1], s * ne[..., 0] + c * ne[..., 1]], axis=-1)


def _flight(loop: ClosedLoop, angle: float):
    """A turning, climbing flight from a perturbed state in steady wind and turbulence, rotated by ``angle``."""
    rng = np.random.default_rng(3)
    t = np.arange(STEPS) * loop.dt
    heading = control_point_values(np.array([[0.0, 0.4, 1.2, 1.0]]), t, STEPS * loop.dt)
    fpa = control_point_values(np.array([[0.0, 0.08, 0.0]]), t, STEPS * loop.dt)
    x0 = np.zeros((1, 12))
    x0[0, [0, 4, 6, 8, 9, 10, 11]] = [0.2, 1.5, 0.1, 0.15, 4.0, -3.0, 1.0]
    wind = np.array([[2.0, -1.5, 0.3]])
    turbulence, sensor = physical_disturbance(rng, (1, STEPS), loop.dt)
    # the rotated flight: initial heading, position, wind, reference heading and the NED (GPS) noise turned
    x0[:, 8] += angle
    x0[:, 9:11] = _rotate(x0[:, 9:11], angle)           # the trim position is the origin
    wind[:, :2] = _rotate(wind[:, :2], angle)
    sensor[..., 9:11] = _rotate(sensor[..., 9:11], angle)   # sigma_n = sigma_e: unit noise rotates alike
    _, seg = loop.advance(loop.initial_state(1, x0), steps=STEPS, fpa=fpa, heading=heading + angle,
                          steady_wind=wind, turbulence_noise=turbulence, sensor_noise=sensor)
    return seg


@pytest.fixture(scope="module")
def flights():
    loop = ClosedLoop(turbulence="light")
    assert loop.trim.x[9:12] == pytest.approx(np.zeros(3)) and loop.trim.x[8] == 0.0
    assert loop.measurement_sigmas[9] == loop.measurement_sigmas[10]
    return loop, _flight(loop, 0.0), _flight(loop, ANGLE)


def test_a_rotated_flight_has_the_same_relative_states_and_scheduling_data(flights):
    loop, a, b = flights
    assert not a.diverged.any() and not b.diverged.any()
    # the rotation is real: absolute headings and NED positions differ
    np.testing.assert_allclose(b.x_bar[..., 8] - a.x_bar[..., 8], ANGLE, atol=1e-6)
    assert np.abs(b.x_bar[..., 9:11] - a.x_bar[..., 9:11]).max() > 100.0
    rel_a, rel_b = relative_state(a.x_bar, a.tracking_error), relative_state(b.x_bar, b.tracking_error)
    # rounding only: the loop is stable and the positions (10 s at 25 m/s: a few hundred metres) enter
    # through rotations, so differences of 1e-12 relative stay far below 1e-8
    np.testing.assert_allclose(rel_b, rel_a, rtol=0, atol=1e-8)
    np.testing.assert_allclose(b.u_bar, a.u_bar, rtol=0, atol=1e-8)
    np.testing.assert_allclose(rel_b[..., SCHEDULING], rel_a[..., SCHEDULING], rtol=0, atol=1e-10)
    env_a, env_b = (flight_variables(loop, r, s.u_bar) for r, s in ((rel_a, a), (rel_b, b)))
    np.testing.assert_allclose(env_b, env_a, rtol=0, atol=1e-8)


def test_relative_heading_and_path_frame_position(flights):
    """Computed independently of the loop: wrap(psi - psi_ref) and R_z(psi_ref)' (p - p_ref)."""
    loop, _, b = flights
    rel = relative_state(b.x_bar, b.tracking_error)
    psi_ref = b.reference.heading
    expected = (b.x_bar[..., 8] - psi_ref + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(rel[..., 8], expected, atol=1e-12)
    assert np.abs(b.x_bar[..., 8]).max() > 3.0 and np.abs(rel[..., 8]).max() < 0.5
    position = b.x_bar[..., 9:12] + loop.trim_state(np.arange(STEPS) * loop.dt)[..., 9:12]
    error = position - b.reference.position
    path = np.concatenate([_rotate(error[..., :2], -psi_ref), error[..., 2:]], axis=-1)
    np.testing.assert_allclose(rel[..., 9:12], path, atol=1e-9)
    np.testing.assert_array_equal(rel[..., :8], b.x_bar[..., :8])
    with pytest.raises(ShapeError, match="one shape"):
        relative_state(b.x_bar, b.tracking_error[..., :9])


def test_coverage_samples_are_relative_to_the_path():
    """A Coverage run that turns: its samples are the relative state of an independent simulation,
    and H's heading bound applies to the relative heading (the absolute one leaves it)."""
    rate, steps = 0.2, 300
    env = Coverage(signals={"turn_rate": (-rate, rate)}, interpolation="hold", n_segments=3, segment_steps=100)
    values, infos = env.evaluate(np.ones((1, 3)), seed=4, return_info=True)
    loop = ClosedLoop()
    heading = loop.dt * rate * np.arange(1, steps + 1)[None]
    turbulence, sensor = physical_disturbance(np.random.default_rng(4), (1, steps), loop.dt)   # the env's draws
    flight = loop.advance(loop.initial_state(1), steps=steps, fpa=loop.trim.flight_path_angle, heading=heading,
                          steady_wind=np.zeros((1, 3)), turbulence_noise=turbulence, sensor_noise=sensor)[1]
    rel = relative_state(flight.x_bar, flight.tracking_error)
    H = default_envelope()
    inside = H.contains(flight_variables(loop, rel, flight.u_bar))[0]
    assert inside.all() and not H.contains(flight_variables(loop, flight.x_bar, flight.u_bar))[0].all()
    samples = infos[0]["samples"]
    np.testing.assert_allclose(samples["x_bar"], rel[0], atol=1e-12)
    np.testing.assert_allclose(samples["psi_ref"], heading[0], atol=1e-12)
    w2 = H.width[:9] ** 2
    assert values[0] == pytest.approx(np.sum(rel[0, :, :9] ** 2 / w2), rel=1e-10)


def test_on_the_error_envs_straight_reference_the_relative_state_is_x_bar():
    """The UAS pairs fly a straight reference at heading 0 and the trim FPA (lftgym.envs.uas_pair), where
    the relative state is the deviation itself: their validity test on x_bar is H's test as it is."""
    loop = ClosedLoop(turbulence="moderate")
    turbulence, sensor = physical_disturbance(np.random.default_rng(7), (2, STEPS), loop.dt)
    wind = np.array([[1.0, -2.0, 0.2], [-2.5, 0.5, 0.0]])
    _, seg = loop.advance(loop.initial_state(2), steps=STEPS, fpa=loop.trim.flight_path_angle, heading=0.0,
                          steady_wind=wind, turbulence_noise=turbulence, sensor_noise=sensor)
    assert np.abs(seg.x_bar[..., 8]).max() > 0.01 and np.abs(seg.x_bar[..., 9:12]).max() > 0.1
    # the reference position (trapezoidal sums of the trim ground velocity) against t f(x_trim): rounding only
    np.testing.assert_allclose(relative_state(seg.x_bar, seg.tracking_error), seg.x_bar, rtol=0, atol=1e-9)


def test_the_studys_coverage_database_and_its_sltv_data_hold_the_relative_heading():
    """The UAS coverage database (pipeline.study.cases.UASCase.coverage) stores the relative heading with
    psi_ref beside it: runs that turn further than H's heading range keep psi, and the SLTV range taken
    from it, inside H's psi bound, where the absolute heading psi + psi_ref leaves it."""
    config = load_config(overrides={"coverage": {"agent": "monte-carlo", "budget": 4, "database": 4,
                                                 "n_segments": 4, "segment_steps": 100}})
    cov = UASCase(config).coverage(config.coverage)
    psi = np.concatenate([run[:, 8] for run in cov.runs])
    absolute = psi + np.concatenate(cov.psi_ref)
    lo, hi = default_envelope().bounds()["psi"]              # the trim heading is 0: deviation = absolute
    sltv = sltv_bounds(cov, lambda z: z[..., [8]], ["psi"], 0.0)["psi"]["range"]
    # the data's range and the operating point (psi_bar = 0), as sltv_bounds takes it
    assert sltv == pytest.approx([min(psi.min(), 0.0), max(psi.max(), 0.0)], abs=1e-12)
    assert lo <= sltv[0] and sltv[1] <= hi
    assert absolute.min() < lo or absolute.max() > hi          # the runs turned out of H's heading range
