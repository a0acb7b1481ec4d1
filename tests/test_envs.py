"""Tests of the falsification environments on the LTI and small-system pairs (fast, no UAS)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import lftgym  # noqa: F401  (registers the environments)
from lftgym.envs import ErrorGain, LTIPair, Signal, SignalSet, exact_gain, lti_error_gain
from lftgym.errors import ConfigError, ShapeError
from lftgym.linearize import linearize
from lftgym.polylpv import PolyLPV
from lftgym.systems import academic, pendulum


def _stable(rng, n, nu, ny, radius=0.9):
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.standard_normal((n, nu)), rng.standard_normal((ny, n)), rng.standard_normal((ny, nu))


@pytest.fixture(scope="module")
def lti_pair():
    rng = np.random.default_rng(7)
    return _stable(rng, 3, 2, 2), _stable(rng, 2, 2, 2, radius=0.7)


def _make(kind, lti_pair):
    ref, mod = lti_pair
    if kind == "lti":
        return lti_error_gain(ref, mod, 5, 4)
    if kind == "lti-linear":
        return ErrorGain(pair="lti", reference=ref, model=mod, n_segments=4, segment_steps=6, points=2,
                         interpolation="linear")
    if kind == "small":
        return ErrorGain(pair="small", system="pendulum", n_segments=4, segment_steps=5)
    return ErrorGain(pair="small", system="academic", n_segments=3, segment_steps=4, interpolation="linear")


KINDS = ["lti", "lti-linear", "small", "small-linear-interp"]


def _episode(env, actions, seed=0):
    env.reset(seed=seed)
    total, info = 0.0, {}
    for a in actions:
        _, reward, terminated, truncated, info = env.step(a)
        total += reward
        assert not truncated
        if terminated:
            break
    return total, info


@pytest.mark.parametrize("kind", KINDS)
def test_env_checkers_pass(kind, lti_pair):
    env = _make(kind, lti_pair)
    check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)


def test_registered_envs_make_and_check(lti_pair):
    ref, mod = lti_pair
    env = gym.make("lftgym/ErrorGain-v0", pair="lti", reference=ref, model=mod, n_segments=3, segment_steps=4)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped)
    assert env.unwrapped.param_dim == 3 * 2 and env.unwrapped.action_dim == 2
    gain, params = exact_gain(env)                      # a wrapped env is accepted
    assert gain == pytest.approx(exact_gain(lti_error_gain(ref, mod, 3, 4))[0], rel=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_rewards_telescope_and_agree_with_evaluate(kind, lti_pair):
    env = _make(kind, lti_pair)
    rng = np.random.default_rng(3)
    params = rng.uniform(-1, 1, (3, env.param_dim))
    objectives = env.evaluate(params)
    for row, objective in zip(params, objectives):
        total, info = _episode(env, row.reshape(env.n_segments, env.action_dim))
        assert info["objective"] == pytest.approx(objective, rel=1e-9, abs=1e-12)
        assert total == pytest.approx(objective, rel=1e-9, abs=1e-12)
        assert info["error_norm"] / info["input_norm"] == pytest.approx(objective, rel=1e-12)
        np.testing.assert_allclose(info["params"], row)
        assert not info["diverged"]
    assert np.all(objectives > 0)


def test_lti_objective_is_the_ratio_of_an_independent_simulation(lti_pair):
    ref, mod = lti_pair
    env = lti_error_gain(ref, mod, 5, 4)
    p = np.random.default_rng(0).uniform(-1, 1, env.param_dim)
    d = np.repeat(p.reshape(5, 2), 4, axis=0)                # held over each segment's 4 samples
    def outputs(A, B, C, D):
        x, ys = np.zeros(A.shape[0]), []
        for u in d:
            ys.append(C @ x + D @ u)
            x = A @ x + B @ u
        return np.array(ys)
    expected = np.linalg.norm(outputs(*ref) - outputs(*mod)) / np.linalg.norm(d)
    assert env.evaluate(p)[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("interpolation", ["hold", "linear"])
def test_exact_gain_is_attained_and_never_exceeded(interpolation, lti_pair):
    ref, mod = lti_pair
    if interpolation == "hold":
        env = lti_error_gain(ref, mod, 6, 5)
    else:   # two interpolated control points per segment: d is still linear in the parameters
        env = ErrorGain(pair="lti", reference=ref, model=mod, n_segments=3, segment_steps=6, points=2,
                        interpolation="linear")
    gain, params = exact_gain(env)
    assert params.shape == (env.param_dim,) and np.max(np.abs(params)) == pytest.approx(1.0)
    assert env.evaluate(params)[0] == pytest.approx(gain, rel=1e-9)
    rng = np.random.default_rng(11)
    samples = np.concatenate([rng.uniform(-1, 1, (9000, env.param_dim)),
                              rng.choice([-1.0, 1.0], (1000, env.param_dim))])
    values = env.evaluate(samples)
    assert values.shape == (10000,)
    assert values.max() <= gain * (1 + 1e-9)
    assert values.max() > 0.5 * gain          # the random search is not trivially far off


def test_exact_gain_of_static_pair_is_the_top_singular_value():
    # y = D x d for both (no dynamics): the ratio is ||(D1 - D2) d|| / ||d|| <= sigma_max, attained
    rng = np.random.default_rng(2)
    D1, D2 = rng.standard_normal((2, 3)), rng.standard_normal((2, 3))
    zero = lambda D: (np.zeros((1, 1)), np.zeros((1, 3)), np.zeros((2, 1)), D)  # noqa: E731
    env = lti_error_gain(zero(D1), zero(D2), 4, 3)
    gain, params = exact_gain(env)
    assert gain == pytest.approx(np.linalg.svd(D1 - D2, compute_uv=False)[0], rel=1e-10)
    assert env.evaluate(params)[0] == pytest.approx(gain, rel=1e-10)


def test_exact_gain_single_segment_closed_form(lti_pair):
    # one segment, one channel: the only direction is d = constant, gain = ||step response|| / sqrt(N)
    ref, mod = lti_pair
    one = lambda s: (s[0], s[1][:, :1], s[2][:1], s[3][:1, :1])  # noqa: E731
    r, m = one(ref), one(mod)
    N = 7
    step = []
    for k in range(N):   # Markov sums: y(k) = D + sum_{j<k} C A^j B
        def resp(A, B, C, D):
            return D[0, 0] + sum((C @ np.linalg.matrix_power(A, j) @ B)[0, 0] for j in range(k))
        step.append(resp(*r) - resp(*m))
    env = lti_error_gain(r, m, 1, N)
    gain, params = exact_gain(env)
    assert gain == pytest.approx(np.linalg.norm(step) / np.sqrt(N), rel=1e-10)
    assert abs(params[0]) == 1.0


def test_exact_gain_errors():
    with pytest.raises(ConfigError, match="LTI pair"):
        exact_gain(ErrorGain(pair="small", system="pendulum", n_segments=2, segment_steps=3))
    A = (np.array([[0.5]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
    asym = ErrorGain(pair="lti", reference=A, model=A, n_segments=2, segment_steps=3, signals={"d0": (0.0, 1.0)})
    with pytest.raises(ConfigError, match="not linear"):
        exact_gain(asym)


def test_vector_env_matches_single(lti_pair):
    ref, mod = lti_pair
    n_envs, rng = 4, np.random.default_rng(5)
    venv = gym.make_vec("lftgym/ErrorGain-v0", num_envs=n_envs, vectorization_mode="vector_entry_point",
                        pair="lti", reference=ref, model=mod, n_segments=5, segment_steps=4)
    single = lti_error_gain(ref, mod, 5, 4)
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (n_envs,) + single.observation_space.shape
    actions = rng.uniform(-1, 1, (5, n_envs, 2))
    total = np.zeros(n_envs)
    for k in range(5):
        obs, rewards, terminated, truncated, infos = venv.step(actions[k])
        total += rewards
        assert venv.observation_space.contains(obs)
    assert terminated.all() and not truncated.any()
    expected = single.evaluate(actions.transpose(1, 0, 2).reshape(n_envs, -1))
    np.testing.assert_allclose(infos["objective"], expected, rtol=1e-12)
    np.testing.assert_allclose(total, expected, rtol=1e-9)
    # next step autoresets (NEXT_STEP mode): reward 0, fresh observations
    obs, rewards, terminated, _, _ = venv.step(actions[0])
    assert np.all(rewards == 0) and not terminated.any()
    np.testing.assert_allclose(obs, np.broadcast_to(single.reset(seed=0)[0], obs.shape))


def test_vector_env_small_system_matches_evaluate():
    venv = gym.make_vec("lftgym/ErrorGain-v0", num_envs=3, vectorization_mode="vector_entry_point",
                        pair="small", system="duffing", n_segments=3, segment_steps=5)
    venv.reset(seed=1)
    actions = np.random.default_rng(0).uniform(-1, 1, (3, 3, 1))
    for k in range(3):
        _, _, _, _, infos = venv.step(actions[k])
    expected = venv.unwrapped.evaluate(actions.transpose(1, 0, 2).reshape(3, -1))
    np.testing.assert_allclose(infos["objective"], expected, rtol=1e-12)


def test_diverging_model_ends_with_flags_and_no_nan():
    ref = (np.array([[0.5]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
    unstable = (np.array([[50.0]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
    env = lti_error_gain(ref, unstable, 4, 4)
    params = np.array([0.3, -0.8, 1.0, 0.5])
    values, infos = env.evaluate(np.stack([params, params]), return_info=True)
    assert np.all(np.isfinite(values)) and infos[0]["diverged"]
    # 50^7 > 1e8: the second segment diverges, so the objective is that of the first segment alone
    first = lti_error_gain(ref, unstable, 1, 4).evaluate(params[:1])[0]
    assert values[0] == pytest.approx(first, rel=1e-12) and first > 0
    env.reset(seed=0)
    obs, reward, terminated, _, info = env.step(params[:1])
    assert not terminated and reward == pytest.approx(first)
    obs, reward, terminated, _, info = env.step(params[1:2])
    assert terminated and info["diverged"] and reward == 0.0
    assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs)
    assert info["objective"] == pytest.approx(first)
    np.testing.assert_allclose(info["params"], [0.3, -0.8, 0.0, 0.0])     # replayable
    assert env.evaluate(info["params"])[0] == pytest.approx(first, rel=1e-12)
    with pytest.raises(ConfigError, match="reset"):
        env.step(params[2:3])


def test_vector_env_autoresets_a_diverged_row_alone():
    ref = (np.array([[0.5]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
    unstable = (np.array([[50.0]]), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
    venv = gym.make_vec("lftgym/ErrorGain-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        pair="lti", reference=ref, model=unstable, n_segments=3, segment_steps=4,
                        signals={"d0": (-1.0, 1.0)})
    venv.reset(seed=0)
    # row 0 is fed zeros (never diverges), row 1 diverges in its second step
    _, r, term, _, _ = venv.step(np.array([[0.0], [1.0]]))
    _, r, term, _, info = venv.step(np.array([[0.0], [1.0]]))
    assert list(term) == [False, True] and info["diverged"][1]
    _, r, term, _, info = venv.step(np.array([[0.0], [1.0]]))
    assert list(term) == [True, False] and r[1] == 0.0 and info["segment"][1] == 0
    assert info["objective"][0] == 0.0      # zero input: ratio reported as 0


def test_small_pair_polylpv_nominal_equals_linear_model():
    small = pendulum()
    lin = linearize(small.system, small.x0, small.u0).discretize(0.05)
    nominal = np.block([[lin.A, lin.B], [lin.C, lin.D]])
    lpv = PolyLPV(["theta"], {(0,): nominal, (1,): np.zeros_like(nominal)}, nx=2, nu=1)
    params = np.random.default_rng(4).uniform(-1, 1, (4, 3))
    linear = ErrorGain(pair="small", system=small, n_segments=3, segment_steps=6).evaluate(params)
    poly = ErrorGain(pair="small", system=small, model=lpv, n_segments=3, segment_steps=6).evaluate(params)
    np.testing.assert_allclose(poly, linear, rtol=1e-12)


def test_small_pair_quasi_lpv_schedules_on_the_model_state():
    # model x(k+1) = (0.5 + 0.3 x1(k)) x1 ... checked against a hand-written loop on the state
    small = academic()
    M0 = np.array([[0.5, 0.0, 0.1], [0.0, 0.6, 0.0]])
    M1 = np.array([[0.0, 0.3, 0.0], [0.2, 0.0, 0.0]])
    lpv = PolyLPV(["x1"], {(0,): M0, (1,): M1}, nx=2, nu=1)           # ny = 0: states compared
    env = ErrorGain(pair="small", system=small, model=lpv, n_segments=2, segment_steps=3, dt=0.1)
    p = np.array([0.7, -0.4])
    u = np.repeat(p, 3)
    xr, xm, err = np.zeros(2), np.zeros(2), []
    from lftgym.integrate import rk4_step
    for k in range(6):
        err.append(xr - xm)
        xm = (M0 + xm[0] * M1) @ np.concatenate([xm, [u[k]]])
        xr = rk4_step(small.system.f, xr, np.array([u[k]]), 0.1, 4)
    assert env.evaluate(p)[0] == pytest.approx(np.linalg.norm(err) / np.linalg.norm(u), rel=1e-10)


def test_bad_configuration_errors(lti_pair):
    ref, mod = lti_pair
    with pytest.raises(ConfigError, match="unknown signal"):
        ErrorGain(pair="lti", reference=ref, model=mod, signals={"wind": (-1, 1)})
    with pytest.raises(ConfigError, match="exceeds"):
        ErrorGain(pair="lti", reference=ref, model=mod, signals={"d0": (1.0, -1.0)})
    small_model = (mod[0], mod[1][:, :1], mod[2], mod[3][:, :1])
    with pytest.raises(ShapeError, match="input"):
        lti_error_gain(ref, small_model, 2, 2)
    with pytest.raises(ShapeError, match="output"):
        LTIPair(ref, (mod[0], mod[1], mod[2][:1], mod[3][:1]))
    with pytest.raises(ConfigError, match="unknown pair"):
        ErrorGain(pair="quadrotor")
    with pytest.raises(ConfigError, match="unknown small system"):
        ErrorGain(pair="small", system="rocket")
    wrong = PolyLPV(["q"], {(0,): np.zeros((3, 4))}, nx=3, nu=1)
    with pytest.raises(ShapeError, match="nx"):
        ErrorGain(pair="small", system="duffing", model=wrong)
    unscheduled = PolyLPV(["alpha"], {(0,): np.zeros((2, 3))}, nx=2, nu=1)
    with pytest.raises(ConfigError, match="scheduling"):
        ErrorGain(pair="small", system="duffing", model=unscheduled)
    env = lti_error_gain(ref, mod, 2, 2)
    with pytest.raises(ShapeError, match="params"):
        env.evaluate(np.zeros((3, 5)))


def test_signal_parametrisation():
    s = SignalSet([Signal("a", -2.0, 2.0, initial=0.0), Signal("b", 0.0, 1.0, constant=True)],
                  segment_steps=4, interpolation="linear")
    first = s.control_points(np.array([[0.5, 1.0]]))          # a -> 1.0, b -> 1.0
    np.testing.assert_allclose(s.segment(first, s.start_values(first))[0, :, 0], [0.0, 0.25, 0.5, 0.75])
    second = s.hold_constants(s.control_points(np.array([[-0.5, -1.0]])), first[:, :, 0])
    values = s.segment(second, first[:, :, -1])[0]
    np.testing.assert_allclose(values[:, 0], [1.0, 0.5, 0.0, -0.5])
    np.testing.assert_allclose(values[:, 1], 1.0)             # the run constant keeps its first value
    held = SignalSet([Signal("a", -1.0, 3.0)], segment_steps=4, points=2)
    np.testing.assert_allclose(held.segment(held.control_points(np.array([[1.0, -1.0]])), None)[0, :, 0],
                               [3.0, 3.0, -1.0, -1.0])
    with pytest.raises(ConfigError, match="multiple"):
        SignalSet([Signal("a", 0, 1)], segment_steps=5, points=2)
    with pytest.raises(ConfigError, match="duplicate"):
        SignalSet([Signal("a", 0, 1), Signal("a", 0, 1)], segment_steps=2)


def test_evaluate_seed_and_determinism(lti_pair):
    env = gym.make("lftgym/ErrorGain-v0", pair="small", system="pendulum", n_segments=2, segment_steps=3)
    p = np.full((2, 2), 0.4)
    a, b = env.unwrapped.evaluate(p), env.unwrapped.evaluate(p, seed=123)
    np.testing.assert_array_equal(a, b)          # no unsearched noise in this pair
    assert a.dtype == np.float64 and a.shape == (2,)
