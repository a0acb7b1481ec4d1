"""The UAS closed loop: linear interconnection, trim equilibrium, integration accuracy, API."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_discrete_lyapunov

from lftgym import linearize, zoh
from lftgym.control import hinf_norm
from lftgym.errors import ConfigError, ShapeError
from lftgym.systems.uas.closed_loop import ClosedLoop, linear_eom_step
from lftgym.systems.uas.controller import default_controller, design_controller
from lftgym.systems.uas.envelope import ENVELOPE_NAMES, default_envelope, flight_variables
from lftgym.systems.uas.eom import eom, eom_derivative
from lftgym.systems.uas.flight import FPA_POINTS_DEG, HEADING_POINTS_DEG
from lftgym.systems.uas.reference import control_point_values, relative_state
from lftgym.systems.uas.wind import DRYDEN_INTENSITIES


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop(turbulence="light")


def noise(rng, batch, steps):
    return dict(turbulence_noise=rng.standard_normal((batch, steps, 3)),
                sensor_noise=rng.standard_normal((batch, steps, 12)))


def test_default_controller_is_cached_and_certified():
    ctrl = default_controller()
    assert ctrl is default_controller(25.0, 0.02)
    assert ctrl.system.n == 7 and ctrl.system.nu == 12 and ctrl.system.ny == 4
    # The design loop meets the certified H-infinity level (independent frequency sweep).
    assert ctrl.design_loop.is_stable()
    assert hinf_norm(ctrl.design_loop)[0] <= ctrl.gamma * (1 + 1e-9)


def test_linear_interconnection_closes_to_linear_loop(loop):
    """Closing the interconnection with the ZOH-discretised EOM reproduces the linear loop."""
    lin = ClosedLoop(turbulence="light", eom_step=linear_eom_step(), linear_subsystems=True)
    rng = np.random.default_rng(1)
    batch, steps = 2, 150
    wind = rng.normal(0, 2, (batch, 3))
    final, seg = lin.advance(lin.initial_state(batch), steps=steps, fpa=0.0, heading=0.0,
                             steady_wind=wind, **noise(rng, batch, steps))
    ic = lin.linear_interconnection()
    assert ic.dt == 0.02 and ic.nu == 12 + lin.n_disturbance and ic.ny == 6
    model = linearize(eom(), lin.trim.x, lin.trim.u)
    Ad, Bd = zoh(model.A, model.B, lin.dt)
    # Hand-closed loop: state [x_bar; s], x_bar+ = Ad x + Bd u_bar, s+ = A s + Bx x + Bd_ d.
    x, s = np.zeros((batch, 12)), np.zeros((batch, ic.n))
    worst = 0.0
    for k in range(steps):
        d = seg.d[:, k]
        u = s @ ic.C.T + x @ ic.D[:, :12].T + d @ ic.D[:, 12:].T
        worst = max(worst, np.abs(x - seg.x_bar[:, k]).max(), np.abs(u - seg.u_bar[:, k]).max())
        x, s = x @ Ad.T + u @ Bd.T, s @ ic.A.T + x @ ic.B[:, :12].T + d @ ic.B[:, 12:].T
    assert worst < 1e-9
    assert np.abs(seg.x_bar).max() > 0.1        # the test is not trivially at zero
    # linear_closed_loop() is the same closed system.
    _, y = lin.linear_closed_loop().simulate(seg.d)
    assert np.abs(y - seg.x_bar).max() < 1e-9


def test_closed_loop_at_trim_is_schur_stable(loop):
    poles = loop.linear_closed_loop().poles
    assert poles.size == 12 + 4 + 7 + 5
    assert np.abs(poles).max() < 1.0


def test_trim_is_an_equilibrium_of_the_nonlinear_loop():
    calm = ClosedLoop(turbulence="none")
    batch, steps = 1, 100
    _, seg = calm.advance(calm.initial_state(batch), steps=steps, fpa=0.0, heading=0.0,
                          steady_wind=np.zeros((1, 3)), turbulence_noise=np.zeros((1, steps, 3)),
                          sensor_noise=np.zeros((1, steps, 12)))
    assert np.abs(seg.x_bar).max() < 1e-9 and np.abs(seg.u_bar).max() < 1e-8


def test_nonlinear_loop_matches_linear_loop_for_small_disturbances(loop):
    lin = ClosedLoop(turbulence="light", eom_step=linear_eom_step(), linear_subsystems=True)
    rng = np.random.default_rng(2)
    steps = 100
    kwargs = dict(steps=steps, fpa=0.0, heading=0.0, steady_wind=np.array([[0.01, -0.01, 0.005]]),
                  turbulence_noise=0.01 * rng.standard_normal((1, steps, 3)),
                  sensor_noise=0.01 * rng.standard_normal((1, steps, 12)))
    _, a = loop.advance(loop.initial_state(1), **kwargs)
    _, b = lin.advance(lin.initial_state(1), **kwargs)
    scale = np.abs(b.x_bar).max(axis=(0, 1))
    assert np.all(scale > 0)
    assert np.all(np.abs(a.x_bar - b.x_bar).max(axis=(0, 1)) <= 1e-2 * scale + 1e-12)


def test_rk4_eom_step_matches_solve_ivp(loop):
    rng = np.random.default_rng(3)
    x_bar = rng.normal(0, [0.3, 0.3, 0.3, 2, 2, 2, 0.3, 0.2, 1, 10, 10, 10], (4, 12))
    u_bar = rng.normal(0, [10, 10, 30, 3, 3, 2], (4, 6))
    ours = loop._eom_step(x_bar, u_bar)
    for i in range(4):
        u = u_bar[i] + loop.trim.u
        sol = solve_ivp(lambda t, x: eom_derivative(x, u), (0, loop.dt), x_bar[i] + loop.trim.x,
                        method="DOP853", rtol=1e-12, atol=1e-12)
        assert np.abs(ours[i] - (sol.y[:, -1] - loop.trim_state(loop.dt))).max() < 1e-7


def test_disturbance_channels_and_segments(loop):
    rng = np.random.default_rng(4)
    batch, steps = 3, 60
    wind = rng.normal(0, 1, (batch, 3))
    nz = noise(rng, batch, steps)
    heading = np.linspace(0, 0.2, steps)[None].repeat(batch, 0)
    start = loop.initial_state(batch)
    end, whole = loop.advance(start, steps=steps, fpa=0.05, heading=heading, steady_wind=wind, **nz)
    assert loop.n_disturbance == len(loop.disturbance_names) == 18 == whole.d.shape[2]
    assert np.array_equal(whole.d[..., :3], np.repeat(wind[:, None], steps, 1))
    assert np.array_equal(whole.d[..., 3:6], nz["turbulence_noise"])
    assert np.array_equal(whole.d[..., 6:], nz["sensor_noise"])           # per unit sigma
    assert loop.measurement_sigmas[0] == pytest.approx(np.radians(0.13))
    # Two segments give the same flight as one.
    mid, first = loop.advance(start, steps=25, fpa=0.05, heading=heading[:, :25], steady_wind=wind,
                              **{k: v[:, :25] for k, v in nz.items()})
    end2, second = loop.advance(mid, steps=35, fpa=0.05, heading=heading[:, 25:], steady_wind=wind,
                                **{k: v[:, 25:] for k, v in nz.items()})
    joined = np.concatenate([first.x_bar, second.x_bar], axis=1)
    assert np.abs(joined - whole.x_bar).max() < 1e-12
    assert np.abs(end2.x_bar - end.x_bar).max() < 1e-12 and end2.step == end.step == steps


def test_dryden_zoh_variance():
    """The held-noise discretisation gives gust sigmas within 1 % of the Dryden sigmas when driven
    by the physical turbulence in d's units: white samples of variance pi / dt."""
    loop = ClosedLoop(turbulence="moderate", controller=default_controller())
    P = solve_discrete_lyapunov(loop._Aw, loop._Bw @ loop._Bw.T * np.pi / loop.dt)
    sigma = np.sqrt(np.diag(loop._Cw @ P @ loop._Cw.T))
    assert np.allclose(sigma, DRYDEN_INTENSITIES["moderate"].sigmas, rtol=1e-2)


def test_simulate_is_seeded_and_tracks(loop):
    deg = np.pi / 180
    kwargs = dict(steady_wind=np.zeros((2, 3)), fpa_points=np.array([[0, 5], [0, -5]]) * deg,
                  heading_points=np.array([[0, 20], [0, -20]]) * deg, duration=4.0)
    a = loop.simulate(seed=7, **kwargs)
    b = loop.simulate(seed=7, **kwargs)
    c = loop.simulate(seed=8, **kwargs)
    assert np.array_equal(a.x_bar, b.x_bar) and not np.array_equal(a.x_bar, c.x_bar)
    assert a.x_bar.shape == (2, 200, 12) and a.u_bar.shape == (2, 200, 6) and a.time[-1] == pytest.approx(3.98)
    assert not a.diverged.any()
    assert np.abs(a.tracking_error[..., 9:12]).max() < 3.0
    # The turn goes the commanded way: heading +-(up to) 20 deg at the end.
    assert a.x_bar[0, -1, 8] > np.radians(10) and a.x_bar[1, -1, 8] < -np.radians(10)


def test_demo_flight_first_24_s_stays_in_default_envelope(loop):
    """The climb and the whole 90 deg turn of the demo flight (its first 24 s)."""
    deg = np.pi / 180
    steps = 1200
    t = np.arange(steps) * loop.dt
    fpa = control_point_values(np.array([FPA_POINTS_DEG]) * deg, t, 60.0)
    heading = control_point_values(np.array([HEADING_POINTS_DEG]) * deg, t, 60.0)
    rng = np.random.default_rng(0)
    _, seg = loop.advance(loop.initial_state(1), steps=steps, fpa=fpa, heading=heading,
                          steady_wind=np.zeros((1, 3)), **noise(rng, 1, steps))
    env = default_envelope()
    # H bounds the heading relative to the path (lftgym.systems.uas.envelope)
    values = env.select(flight_variables(loop, relative_state(seg.x_bar, seg.tracking_error), seg.u_bar),
                        ENVELOPE_NAMES)
    assert env.contains(values).all()
    assert seg.x_bar[0, -1, 8] == pytest.approx(np.pi / 2, abs=np.radians(8))
    assert np.linalg.norm(seg.tracking_error[0, :, 9:12], axis=1).max() < 6.0


def test_divergence_is_flagged_not_raised(loop):
    rng = np.random.default_rng(5)
    x0 = np.zeros((2, 12))
    x0[1, 3] = -30.0      # 5 m/s forward speed: the aircraft falls out of the sky
    steps = 100
    _, seg = loop.advance(loop.initial_state(2, x0), steps=steps, fpa=0.0, heading=0.0,
                          steady_wind=np.zeros((2, 3)), **noise(rng, 2, steps))
    assert seg.diverged.tolist() == [False, True]
    assert np.all(np.isfinite(seg.x_bar)) and np.all(np.isfinite(seg.u_bar))
    # The healthy trajectory is unaffected by its diverged neighbour.
    nz = noise(np.random.default_rng(5), 2, steps)
    _, alone = loop.advance(loop.initial_state(1), steps=steps, fpa=0.0, heading=0.0,
                            steady_wind=np.zeros((1, 3)), **{k: v[:1] for k, v in nz.items()})
    assert np.abs(alone.x_bar[0] - seg.x_bar[0]).max() < 1e-12


def test_bad_input(loop):
    state = loop.initial_state(2)
    good = dict(steps=5, fpa=0.0, heading=0.0, steady_wind=np.zeros((2, 3)),
                turbulence_noise=np.zeros((2, 5, 3)), sensor_noise=np.zeros((2, 5, 12)))
    with pytest.raises(ShapeError, match="steady_wind"):
        loop.advance(state, **{**good, "steady_wind": np.zeros((2, 2))})
    with pytest.raises(ShapeError, match="turbulence_noise"):
        loop.advance(state, **{**good, "turbulence_noise": np.zeros((2, 4, 3))})
    bad = np.zeros((2, 5, 12))
    bad[0, 0, 0] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        loop.advance(state, **{**good, "sensor_noise": bad})
    with pytest.raises(ShapeError, match="fpa"):
        loop.advance(state, **{**good, "fpa": np.zeros(3)})
    with pytest.raises(ShapeError, match="x0_bar"):
        loop.initial_state(2, np.zeros(11))
    with pytest.raises(ShapeError, match="x0_bar"):
        loop.initial_state(2, np.zeros((3, 12)))
    with pytest.raises(ConfigError, match="designed for dt"):
        ClosedLoop(dt=0.01, controller=default_controller())
    with pytest.raises(ConfigError, match="designed at 25"):
        ClosedLoop(airspeed=22.0, controller=default_controller())
    with pytest.raises(ConfigError, match="turbulence"):
        ClosedLoop(turbulence="severe", controller=default_controller())
    with pytest.raises(ConfigError, match="unknown weight"):
        design_controller(weights={"altitude": 1.0})
