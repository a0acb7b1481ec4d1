"""Tests of the UAS falsification environments: ErrorGain on the closed loop, and Coverage.

Short flights (3 segments of 10 samples, 0.6 s) keep them fast; the controller design is done
once per process (cached by the closed-loop module).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import lftgym  # noqa: F401  (registers the environments)
from lftgym.envs import ErrorGain
from lftgym.envs.coverage import Coverage
from lftgym.errors import ConfigError, ShapeError
from lftgym.linearize import linearize
from lftgym.polylpv import PolyLPV
from lftgym.statespace import zoh
from lftgym.systems.uas.closed_loop import ClosedLoop, linear_eom_step
from lftgym.systems.uas.envelope import default_envelope, flight_variables
from lftgym.systems.uas.eom import eom

SHORT = dict(n_segments=3, segment_steps=10)
IDS = ["lftgym/ErrorGain-v0", "lftgym/Coverage-v0"]


@pytest.fixture(scope="module")
def loops():
    return ClosedLoop(), ClosedLoop(eom_step=linear_eom_step(), linear_subsystems=True)


@pytest.mark.parametrize("env_id", IDS)
def test_uas_envs_pass_the_checkers(env_id):
    env = gym.make(env_id, **SHORT)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)


@pytest.mark.parametrize("env_id", IDS)
def test_uas_rewards_telescope_and_agree_with_evaluate(env_id):
    env = gym.make(env_id, **SHORT)
    base = env.unwrapped
    params = np.random.default_rng(0).uniform(-1, 1, (2, base.param_dim))
    objectives = base.evaluate(params, seed=4)
    for row, objective in zip(params, objectives):
        env.reset(seed=4)
        total = 0.0
        for a in base.actions(row)[0]:
            _, reward, terminated, _, info = env.step(a)
            total += reward
            if terminated:          # at the end, or where the run left the envelope
                break
        assert terminated
        assert info["objective"] == pytest.approx(objective, rel=1e-9)
        assert total == pytest.approx(objective, rel=1e-9, abs=1e-12)
    assert objectives.min() >= 0 and objectives.max() > 0


def test_uas_error_gain_equals_an_independent_closed_loop_simulation(loops):
    # the searched d (wind and turbulence channels, piecewise linear from 0) fed to both loops by hand
    reference, model = loops
    env = ErrorGain(signals={"wind_n": (-3.0, 3.0), "turb_w": (-2.0, 2.0)}, **SHORT)
    params = np.array([[0.5, -1.0, 0.2, 0.3, -0.4, 0.1], [-0.2, 0.3, 0.0, 0.6, 1.0, -1.0]])
    d = np.zeros((2, 30, 18))
    knots = np.concatenate([np.zeros((2, 1, 2)), params.reshape(2, 3, 2) * [3.0, 2.0]], axis=1)
    t = np.arange(30) / 10.0                                   # in segments: knot k at t = k
    for c, channel in enumerate((0, 5)):
        d[:, :, channel] = [np.interp(t, np.arange(4), knots[i, :, c]) for i in range(2)]
    runs = []
    for loop in loops:
        _, seg = loop.advance(loop.initial_state(2), steps=30, fpa=loop.trim.flight_path_angle, heading=0.0,
                              steady_wind=d[..., :3], turbulence_noise=d[..., 3:6], sensor_noise=d[..., 6:])
        runs.append(seg.x_bar)
    expected = np.linalg.norm(runs[0] - runs[1], axis=(1, 2)) / np.linalg.norm(d, axis=(1, 2))
    np.testing.assert_allclose(env.evaluate(params), expected, rtol=1e-10)


@pytest.mark.parametrize("kind", ["iqc", "eom", "gain"])
def test_uas_every_parameter_has_an_effect(kind):
    # the default UAS envs search every channel of d; no coordinate is dead
    env = ErrorGain(kind=kind, n_segments=2, segment_steps=10)
    assert env.param_dim == 2 * 18 and env.signals.names == env.pair.signal_names
    base = np.full(env.param_dim, 0.01)
    perturbed = np.tile(base, (env.param_dim, 1)) + 0.01 * np.eye(env.param_dim)
    values = env.evaluate(np.vstack([base, perturbed]))
    assert np.all(np.abs(values[1:] - values[0]) > 1e-12 * values[0])


def test_uas_run_counts_up_to_where_it_leaves_the_envelope(loops):
    # a large pitch-attitude sensor error drives the reference out of H: the ratio is that of the
    # samples before. Ramped to 500 sigma, the flight variables reach 2.0 to 2.2 half-widths from
    # H's centre (with this controller and the two earlier SDP designs); 200 sigma reached 0.96 to
    # 1.34, a verdict that depended on the machine. The 5 sigma run stays within 0.18 of them.
    reference = loops[0]
    env = ErrorGain(kind="gain", signals={"noise_theta": (-500.0, 500.0)}, n_segments=4, segment_steps=25)
    values, infos = env.evaluate(np.array([[1.0, 1.0, 1.0, 1.0], [0.01, 0.01, 0.01, 0.01]]), return_info=True)
    assert infos[0]["invalid"] == "left_envelope" and infos[0]["segment"] < 4
    assert infos[1]["invalid"] is None and infos[1]["segment"] == 4
    d = np.zeros((1, 100, 18))
    d[0, :, 13] = np.interp(np.arange(100) / 25.0, np.arange(5), [0.0, 500.0, 500.0, 500.0, 500.0])
    _, seg = reference.advance(reference.initial_state(1), steps=100, fpa=reference.trim.flight_path_angle,
                               heading=0.0, steady_wind=d[..., :3], turbulence_noise=d[..., 3:6],
                               sensor_noise=d[..., 6:])
    H = default_envelope()
    inside = H.contains(flight_variables(reference, seg.x_bar, seg.u_bar))[0]
    first_out = int(np.argmin(inside))
    assert 0 < first_out < 100 and inside[:first_out].all()
    expected = np.linalg.norm(seg.x_bar[0, :first_out]) / np.linalg.norm(d[0, :first_out])
    assert values[0] == pytest.approx(expected, rel=1e-10)


def test_uas_scheduling_bounds_end_a_run():
    # an LPV model whose scheduling (q) must stay in a tight box: the run ends when it leaves
    loop = ClosedLoop()
    lin = linearize(eom(), loop.trim.x, loop.trim.u)
    Ad, Bd = zoh(lin.A, lin.B, loop.dt)
    M = np.hstack([Ad, Bd])
    lpv = PolyLPV(["q"], {(0,): M, (1,): np.zeros_like(M)}, nx=12, nu=6)
    kwargs = dict(signals={"turb_w": (-5.0, 5.0)}, n_segments=4, segment_steps=25, model=lpv)
    p = np.full((1, 4), 0.5)
    free, infos = ErrorGain(**kwargs).evaluate(p, return_info=True)
    assert infos[0]["invalid"] is None
    bounded, infos = ErrorGain(scheduling_bounds=([-1e-3], [1e-3]), **kwargs).evaluate(p, return_info=True)
    assert infos[0]["invalid"] == "scheduling" and bounded[0] < free[0]


def test_uas_polylpv_nominal_model_equals_linear_model():
    loop = ClosedLoop()
    lin = linearize(eom(), loop.trim.x, loop.trim.u)
    Ad, Bd = zoh(lin.A, lin.B, loop.dt)
    M = np.hstack([Ad, Bd])
    lpv = PolyLPV(["q", "phi"], {(0, 0): M, (1, 0): np.zeros_like(M), (0, 1): np.zeros_like(M)}, nx=12, nu=6)
    params = np.random.default_rng(1).uniform(-0.1, 0.1, (2, 3 * 18))
    linear = ErrorGain(**SHORT).evaluate(params)
    poly = ErrorGain(model=lpv, **SHORT).evaluate(params)
    np.testing.assert_allclose(poly, linear, rtol=1e-10)
    assert np.all(linear > 0)


def test_coverage_objective_and_samples_from_an_independent_simulation(loops):
    loop = loops[0]
    env = Coverage(signals={"x0_q": (-0.2, 0.2), "x0_v": (-2.0, 2.0), "wind_e": (-3.0, 3.0)},
                   interpolation="hold", **SHORT)
    params = np.array([[1.0, -0.5, 0.4], [-0.6, 1.0, -1.0]])     # run constants: once each
    assert env.param_dim == 3
    values, infos = env.evaluate(params, seed=2, return_info=True)
    H = default_envelope()
    w2 = H.width[:9] ** 2
    n_inside = 0
    for i in range(2):     # batch 1: the same noise draws as the env
        x0 = np.zeros((1, 12))
        x0[0, 1], x0[0, 4] = 0.2 * params[i, 0], 2.0 * params[i, 1]
        wind = np.array([[0.0, 3.0 * params[i, 2], 0.0]])
        flight = loop.simulate(x0_bar=x0, steady_wind=wind, fpa_points=np.zeros((1, 1)),
                               heading_points=np.zeros((1, 1)), duration=30 * loop.dt, seed=2)
        inside = H.contains(flight_variables(loop, flight.x_bar, flight.u_bar))[0]
        x_in, u_in = flight.x_bar[0, inside], flight.u_bar[0, inside]
        assert values[i] == pytest.approx(np.sum(x_in[:, :9] ** 2 / w2), rel=1e-10)
        np.testing.assert_allclose(infos[i]["samples"]["x_bar"], x_in)
        np.testing.assert_allclose(infos[i]["samples"]["u_bar"], u_in)
        assert infos[i]["n_inside"] == inside.sum()
        n_inside += inside.sum()
    assert n_inside > 0


@pytest.mark.parametrize("env_id", IDS)
def test_uas_vector_env_matches_single(env_id):
    n_envs = 3
    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", **SHORT)
    venv.reset(seed=5)
    dim = venv.single_action_space.shape[0]
    # small actions: every run stays inside H for the whole episode (no autoreset mid-way)
    actions = np.random.default_rng(2).uniform(-0.05, 0.05, (SHORT["n_segments"], n_envs, dim))
    total = np.zeros(n_envs)
    for a in actions:
        _, rewards, terminated, _, infos = venv.step(a)
        total += rewards
    base = venv.unwrapped.env
    expected = base.evaluate(actions.transpose(1, 0, 2).reshape(n_envs, -1)[:, base.live], seed=5)
    np.testing.assert_allclose(infos["objective"][terminated], expected[terminated], rtol=1e-10)
    np.testing.assert_allclose(total, expected, rtol=1e-9)
    if env_id == "lftgym/Coverage-v0":        # per-row in-envelope samples, as an object array
        assert infos["_samples"].all()
        for i, samples in enumerate(infos["samples"]):
            assert samples["x_bar"].shape == (infos["n_inside"][i], 12)


def test_uas_bad_configuration():
    with pytest.raises(ConfigError, match="unknown signal"):
        ErrorGain(signals={"gust": (0.0, 1.0)}, **SHORT)
    with pytest.raises(ConfigError, match="exceeds"):
        Coverage(signals={"wind_n": (2.0, -2.0)}, **SHORT)
    with pytest.raises(ConfigError, match="unknown initial state"):
        Coverage(initial_states=("alpha",), **SHORT)
    with pytest.raises(ShapeError, match="nx=12"):
        ErrorGain(model=PolyLPV(["p"], {(0,): np.zeros((2, 3))}, nx=2, nu=1), **SHORT)
    with pytest.raises(ConfigError, match="excludes the trim point in \\['u'\\]"):
        ErrorGain(envelope=default_envelope().__class__({**default_envelope().bounds(), "u": (26.0, 28.0)}),
                  **SHORT)
    with pytest.raises(ConfigError, match="unknown UAS pair kind"):
        ErrorGain(kind="full", **SHORT)


def test_uas_bad_actions_and_batches():
    env = ErrorGain(**SHORT)
    env.reset(seed=0)
    for bad, match in ((np.zeros((2, 9)), "shape"), (np.full(18, np.nan), "NaN"),
                       (np.zeros(18, complex), "real"), (np.zeros(14), "shape")):
        with pytest.raises(ShapeError, match=match):
            env.step(bad)
    for bad, match in ((np.zeros((0, env.param_dim)), "empty"), (np.zeros((2, 7)), "shape"),
                       (np.array([["a"] * env.param_dim]), "real")):
        with pytest.raises(ShapeError, match=match):
            env.evaluate(bad)


def test_exact_gain_of_the_linear_loop_in_the_uas_parametrisation(loops):
    """The UAS parametrisation of d (18 channels, piecewise linear from 0, one knot per segment) on
    the linear closed loop d -> x_bar: the env's best over its class is the top generalised
    eigenvalue, computed here from a hand-built interpolation matrix and scipy's dlsim."""
    from scipy.linalg import eigh
    from scipy.signal import dlsim

    from lftgym.envs import LTIPair, exact_gain
    from lftgym.envs.uas_pair import UASPair
    cl = loops[0].linear_closed_loop()
    zero = (np.zeros((1, 1)), np.zeros((1, 18)), np.zeros((12, 1)), np.zeros((12, 18)))
    box = UASPair().box(loops[0].disturbance_names)
    n_seg, steps = 4, 15
    pair = LTIPair((cl.A, cl.B, cl.C, cl.D), zero, input_names=loops[0].disturbance_names)
    pair.initial_values = dict.fromkeys(box, 0.0)          # d ramps from 0, as in the UAS pairs
    env = ErrorGain(pair=pair, signals=box, n_segments=n_seg, segment_steps=steps, interpolation="linear")
    gain, best = exact_gain(env)
    # L: parameter (segment k, channel c) -> d; the knot of segment k is reached at sample (k + 1) steps
    horizon, P = n_seg * steps, n_seg * 18
    t = np.arange(horizon) / steps
    L = np.zeros((horizon * 18, P))
    for k in range(n_seg):
        hat = np.interp(t, np.arange(n_seg + 1), np.eye(n_seg + 1)[k + 1])
        for c, name in enumerate(loops[0].disturbance_names):
            d = np.zeros((horizon, 18))
            d[:, c] = box[name][1] * hat
            L[:, k * 18 + c] = d.ravel()
    F = np.column_stack([dlsim((cl.A, cl.B, cl.C, cl.D, cl.dt), L[:, j].reshape(horizon, 18))[1].ravel()
                         for j in range(P)])
    lam = eigh(F.T @ F, L.T @ L, eigvals_only=True)[-1]
    assert gain == pytest.approx(np.sqrt(lam), rel=1e-8)
    assert env.evaluate(best)[0] == pytest.approx(gain, rel=1e-9)


def test_uas_rows_do_not_depend_on_the_rest_of_the_batch():
    # a row that leaves H early makes the others run as a subset; their values must not change.
    # In a box 10 times the default, the first row's flight variables reach 1.46 to 1.56
    # half-widths from H's centre (this controller and the two earlier SDP designs; 5 times reached
    # 1.03 to 1.25), the second row's at most 0.18.
    short = dict(n_segments=3, segment_steps=10)
    wide = {n: (10 * lo, 10 * hi) for n, (lo, hi) in ErrorGain(**short).pair.default_bounds.items()}
    env = ErrorGain(kind="iqc", signals=wide, **short)
    p = np.random.default_rng(0).uniform(-1, 1, (2, env.param_dim)) * np.array([[1.0], [0.1]])
    _, infos = env.evaluate(p, return_info=True)
    assert infos[0]["invalid"] == "left_envelope" and infos[1]["invalid"] is None
    assert env.evaluate(p)[1] == pytest.approx(env.evaluate(p[1])[0], rel=1e-12)


def test_uas_run_ends_where_a_loop_diverges_in_both_simulation_paths():
    # an unstable model loop diverges (and is frozen) long before the reference leaves H: the run
    # counts up to the divergence in evaluate and in the adjoint path's forward run alike
    from lftgym.envs.gradients import simulate
    M = np.zeros((12, 18))
    M[:12, :12], M[:12, 12:] = 1.05 * np.eye(12), 1e-4
    env = ErrorGain(kind="eom", model=PolyLPV((), {(): M}, 12, 6), signals={"wind_d": (-15.0, 15.0)},
                    n_segments=1, segment_steps=500)
    values, infos = env.evaluate(np.array([[1.0]]), return_info=True)
    run = simulate(env, np.array([[1.0]]))
    assert infos[0]["invalid"] == "diverged" and run.pair.reason[0] == "diverged"
    assert run.objective[0] == pytest.approx(values[0], rel=1e-9) and values[0] > 0


def test_uas_channels_without_effect_are_left_out():
    env = ErrorGain(kind="gain", turbulence="none", n_segments=2, segment_steps=10)
    assert env.signals.names == tuple(n for n in env.pair.signal_names if not n.startswith("turb_"))
    with pytest.raises(ConfigError, match="no effect"):
        env.pair.box(["turb_u"])
