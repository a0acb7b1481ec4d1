"""The response view, the families, the family envs and the stacked LTI family."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from lftgym.envs import ErrorGain, exact_gain, lti_error_gain
from lftgym.envs.family import BlackBoxPair, LTIFamily, make_family
from lftgym.envs.family_env import FamilyEnv, LTIStack, stacked_env
from lftgym.envs.gradients import check_gradients
from lftgym.envs.response import ResponseView, response_dim
from lftgym.errors import ConfigError
from lftgym.systems import small


def _lti_env(scale: float = 1.0):
    A = np.array([[0.9, 0.2], [-0.2, 0.9]])
    B = np.array([[1.0, 0.0], [0.5, 1.0]])
    C = np.array([[1.0, -0.5], [0.0, 1.0]])
    D = np.zeros((2, 2))
    return lti_error_gain((A, B, scale * C, D), (0.5 * A, B, scale * C, D), n_segments=4, segment_steps=5)


def test_response_view_simulates_what_the_env_simulates():
    env = _lti_env()
    view = ResponseView.of(env, window=2)
    params = np.random.default_rng(0).uniform(-1, 1, (6, env.param_dim))
    # the same pair and segment code: the same objectives (no reordering of the arithmetic)
    np.testing.assert_array_equal(view.evaluate(params), env.evaluate(params))
    obs, _ = view.reset()
    assert obs.shape == view.observation_space.shape == (response_dim(2, 2, 2) + 1,)
    assert not obs.any()                       # nothing has happened yet, time 0
    total = 0.0
    for k in range(env.n_segments):
        obs, reward, terminated, _, info = view.step(params[0, 2 * k:2 * k + 2])
        total += reward
    assert terminated and obs[-1] == 1.0       # the time fraction
    # the rewards telescope to the objective (float rounding of 4 differences)
    assert total == pytest.approx(env.evaluate(params[0])[0], rel=1e-12)
    np.testing.assert_array_equal(info["params"], params[0])
    # the last segment's inputs are the actions (held signals in [-1, 1]), most recent first
    np.testing.assert_allclose(obs[:2], params[0, 6:8], rtol=1e-6)
    np.testing.assert_allclose(obs[7:9], params[0, 4:6], rtol=1e-6)


def test_response_observation_is_independent_of_the_gain_scale():
    # the error output scaled by 100: the objective scales, the observation does not (it is the
    # response normalised by its own RMS; float32 rounding of values of order 1)
    small_env, big_env = ResponseView.of(_lti_env(1.0)), ResponseView.of(_lti_env(100.0))
    actions = np.random.default_rng(1).uniform(-1, 1, (4, 2))
    small_env.reset()
    big_env.reset()
    for a in actions:
        o1, r1, *_ = small_env.step(a)
        o2, r2, *_ = big_env.step(a)
        assert r2 == pytest.approx(100 * r1, rel=1e-10)
        np.testing.assert_allclose(o1, o2, rtol=1e-5, atol=1e-6)
        assert np.abs(o1).max() > 0.1          # not all zero


@pytest.mark.parametrize("spec", ["lti", "saturated", "small"])
def test_family_env_passes_the_env_checkers(spec):
    env = FamilyEnv(family=make_family(spec, n_segments=3, segment_steps=4))
    check_env(env, skip_render_check=True)
    sb3_check_env(env)


def test_family_env_reward_is_the_fraction_of_the_members_exact_gain():
    family = LTIFamily(n_segments=4, segment_steps=5)
    env = FamilyEnv(family=family)
    env.reset(seed=3)
    gain, best = exact_gain(env.member_env)
    total = 0.0
    for k in range(family.n_segments):
        _, reward, terminated, _, info = env.step(best[2 * k:2 * k + 2])
        total += reward
    assert terminated
    # the exact maximiser reaches the exact gain: fraction 1 (eigen-solver rounding)
    assert info["fraction"] == pytest.approx(1.0, rel=1e-9) and total == pytest.approx(1.0, rel=1e-9)
    assert info["reference"] == pytest.approx(gain, rel=1e-12)
    env.reset(seed=3)                          # the seed replays the member
    assert exact_gain(env.member_env)[0] == pytest.approx(gain, rel=1e-12)


def test_member_streams_are_reproducible_and_distinct():
    family = make_family("lti")
    a, b = family.member("held-out", 0), family.member("held-out", 0)
    np.testing.assert_array_equal(a.pair.A, b.pair.A)
    others = [family.member("held-out", 1), family.member("validation", 0), family.member("hidden", 0),
              family.draw(np.random.default_rng(0))]
    assert all(not np.allclose(a.pair.B, m.pair.B) for m in others)
    assert make_family(family.spec()).spec() == family.spec()      # the spec rebuilds the family
    with pytest.raises(ConfigError, match="no setting 'mode'"):
        make_family("lti:mode=3")
    with pytest.raises(ConfigError, match="unknown family"):
        make_family("lqr")


def test_stacked_members_have_their_exact_gains_and_fractions():
    family = LTIFamily(n_segments=4, segment_steps=5)
    stack = LTIStack(family, seed=11)
    mats = stack.members(3)
    stack.reseed(11)
    members = [family.draw(stack.rng) for _ in range(3)]
    envs = [family.env(m) for m in members]
    # exact.py computes each gain from StateSpace.simulate, the stack from its batched recursion
    np.testing.assert_allclose(mats["g"], [exact_gain(e)[0] for e in envs], rtol=1e-9)
    env = stacked_env(family, seed=11)
    ro = env.rollout(3)
    params = np.random.default_rng(2).uniform(-1, 1, (3, family.n_segments * 2))
    for k in range(family.n_segments):
        ro.advance(params[:, 2 * k:2 * k + 2])
    plain = np.array([e.evaluate(p)[0] for e, p in zip(envs, params)])
    np.testing.assert_allclose(ro.objective, plain / mats["g"], rtol=1e-9)
    ro.reset_rows(np.array([True, False, False]))   # a restarted row draws a new member
    A = ro.state["inner"]["A"]
    assert not np.allclose(A[0], mats["A"][0]) and np.allclose(A[1], mats["A"][1])


def test_saturated_members_are_black_boxes():
    family = make_family("saturated", n_segments=3, segment_steps=4)
    member = family.member("held-out", 0)
    assert isinstance(member.pair, BlackBoxPair) and member.kind == "saturated"
    env = family.env(member)
    with pytest.raises(ConfigError, match="no exact gradient"):
        check_gradients(env)
    assert family.reference(env) is None
    # the new small system: the force saturates at the limit
    sat = small.saturated(limit=0.5, cubic=0.0, damping=0.0, stiffness=0.0)
    f = sat.system.f(np.zeros((3, 2)), np.array([[0.2], [0.9], [-3.0]]))
    np.testing.assert_allclose(f[:, 1], [0.2, 0.5, -0.5])
    # with inputs inside the limit and small excursions the error is that of the cubic spring only
    plain = ErrorGain(pair="small", system=small.saturated(cubic=0.0), n_segments=3, segment_steps=4)
    assert plain.evaluate(np.full(plain.param_dim, 0.2))[0] < 1e-9
    assert plain.evaluate(np.full(plain.param_dim, 1.0))[0] > 1e-3


def test_response_view_refuses_a_non_error_gain_env():
    from lftgym.envs import Coverage

    with pytest.raises(ConfigError, match="needs an ErrorGain env"):
        ResponseView.of(Coverage.__new__(Coverage))


def test_uas_family_members_are_built_once_and_observed_alike():
    family = make_family("uas", n_segments=2, segment_steps=25, airspeeds=(25.0,),
                         turbulence=("light",))
    env = FamilyEnv(family=family)
    # 18 disturbance channels, 12 error outputs (x_bar), two segments of history and the time
    assert env.observation_space.shape == (response_dim(18, 12, 2) + 1,) and env.action_space.shape == (18,)
    env.reset(seed=0)
    for _ in range(2):
        _, _, terminated, _, info = env.step(np.full(18, 0.3, np.float32))
    assert terminated and info["member"]["kind"] in ("uas-iqc", "uas-eom") and info["reference"] is None
    # the member's own env simulates the same run (its parameters replay the objective)
    replay = env.member_env.evaluate(info["params"])[0]
    assert replay == pytest.approx(info["objective"], rel=1e-9)
    kinds = {family.member("held-out", i).kind: family.member("held-out", i).pair for i in range(6)}
    assert set(kinds) == {"uas-iqc", "uas-eom"}
    again = {family.member("held-out", i).kind: family.member("held-out", i).pair for i in range(6)}
    assert all(again[k] is kinds[k] for k in kinds)          # one pair per setting, kept
