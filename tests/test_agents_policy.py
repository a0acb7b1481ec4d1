"""Saved policies as agents: loading, rollouts under the budget, refinement, the benchmark and the
error-gain step, family training with checkpoints and resume. Tiny trainings: behaviour, not
learning quality (that is benchmarks/bench_transfer.py)."""

from __future__ import annotations

import json
import os
import re
import signal

import numpy as np
import pytest
import torch

import agents
from agents import benchmark, train
from agents.family_training import train_family
from lftgym.envs.family import make_family
from lftgym.envs.response import ResponseView
from lftgym.errors import ConfigError

torch.set_num_threads(1)

TINY = {"n_steps": 8, "batch_size": 32, "n_epochs": 1}


@pytest.fixture(scope="module")
def lti_policy(tmp_path_factory):
    out = tmp_path_factory.mktemp("lti-policy")
    family = make_family("lti", n_segments=4, segment_steps=5)
    train_family(family=family, out=out, episodes=32, n_envs=8, algo_kwargs=TINY, validation=2,
                 log=lambda *_: None)
    return out, family


@pytest.fixture(scope="module")
def saturated_policy(tmp_path_factory):
    out = tmp_path_factory.mktemp("saturated-policy")
    family = make_family("saturated", n_segments=4, segment_steps=5)
    train_family(family=family, out=out, episodes=16, n_envs=4, algo_kwargs=TINY, validation=1,
                 reference_budget=20, log=lambda *_: None)
    return out, family


def test_a_saved_policy_is_an_agent(lti_policy):
    out, family = lti_policy
    env = family.env(family.member("held-out", 0))
    result = agents.make("policy", path=str(out)).run(env, 7, seed=3)
    assert result.agent == "policy" and result.n_simulations == 7 and result.n_training_simulations == 0
    params = np.array([e.params for e in result.evaluations])
    # every rollout is a simulation of the env itself: its parameters replay its objective
    np.testing.assert_allclose(env.evaluate(params), result.objectives, rtol=1e-12)
    # the first rollout is the deterministic policy stepped on the env's response view
    model, _ = agents.policy.load_policy(out)
    view = ResponseView.of(env)                # the whole run: the family's 4 segments
    obs, _ = view.reset()
    for k in range(family.n_segments):
        action, _ = model.predict(obs, deterministic=True)
        np.testing.assert_allclose(action, params[0, 2 * k:2 * k + 2], atol=1e-6)
        obs, *_ = view.step(action)
    assert len({tuple(p) for p in params[1:]}) == 6          # the others are stochastic
    # the spec form of the name, as the benchmark and the settings files write it
    again = agents.make(f"policy:path={out}").run(env, 7, seed=3)
    np.testing.assert_array_equal(again.objectives, result.objectives)


def test_refined_policies_are_charged_every_simulation(lti_policy):
    out, family = lti_policy
    env = family.env(family.member("held-out", 1))
    result = agents.make("policy+power", path=str(out)).run(env, 5, seed=0)
    kinds = [e.info.get("kind") for e in result.evaluations]
    # one rollout, then two power iterations: a forward run and its adjoint (cost 2) each
    assert result.n_simulations == 5 and kinds == [None, "forward", "adjoint", "forward", "adjoint"]
    proposal = np.array(result.extras["proposal"])
    np.testing.assert_array_equal(result.evaluations[0].params, proposal)
    assert result.extras["refined"] and result.best_objective >= result.extras["proposal_objective"]
    # the power iteration starts from the proposal (scaled to the box: the ratio is scale-free)
    start = np.array(result.evaluations[1].params)
    np.testing.assert_allclose(start, proposal / np.abs(proposal).max(), rtol=1e-9)
    short = agents.make("policy+power", path=str(out)).run(env, 2, seed=0)
    assert short.n_simulations == 1 and not short.extras["refined"]   # below one iteration: proposals only
    cma = agents.make("policy+cmaes", path=str(out), proposals=2).run(env, 12, seed=0)
    assert cma.n_simulations == 12 and cma.extras["proposal_objective"] == max(cma.objectives[:2])


def test_black_box_members_refuse_adjoint_refinement(saturated_policy):
    out, family = saturated_policy
    env = family.env(family.member("held-out", 0))
    result = agents.make("policy+cmaes", path=str(out)).run(env, 10, seed=1)
    assert result.n_simulations == 10
    # replayed in another batch: the error (reference minus linear model, both of order 1) is
    # rounded differently by the BLAS kernels of another batch size, ~1e-16 of the signals
    np.testing.assert_allclose(env.evaluate(np.array([e.params for e in result.evaluations])),
                               result.objectives, rtol=1e-9, atol=1e-13)
    with pytest.raises(ConfigError, match="no exact gradient"):
        agents.make("policy+power", path=str(out)).run(env, 10, seed=1)


def test_a_policy_refuses_an_env_of_other_shapes_and_a_missing_folder(lti_policy, saturated_policy, tmp_path):
    out, _ = lti_policy
    sat_out, sat_family = saturated_policy
    env = sat_family.env(sat_family.member("held-out", 0))           # 1 signal, not 2
    with pytest.raises(ConfigError, match="takes observations of shape"):
        agents.make("policy", path=str(out)).run(env, 3, seed=0)
    with pytest.raises(ConfigError, match="holds no trained policy"):
        agents.make("policy", path=str(tmp_path))
    with pytest.raises(ConfigError, match="error_gain.agent: .*holds no trained policy"):
        agents.check_spec(f"policy:path={tmp_path}", "error_gain.agent")
    assert agents.check_spec(f"policy+power:path={sat_out}") == f"policy+power:path={sat_out}"


def test_the_error_gain_step_runs_a_policy_by_name(lti_policy):
    from pipeline.error_gain import falsify

    out, family = lti_policy
    env = family.env(family.member("hidden", 0))
    run = falsify(env, f"policy:path={out}", 6, 0)
    assert run["n_simulations"] == 6 and len(run["curve"]) == 6
    assert env.evaluate(np.array(run["best_params"]))[0] == pytest.approx(run["best"], rel=1e-12)
    assert run["curve"][-1] == run["best"] and run["invalid"]["total"] == 0


@pytest.mark.parametrize(("spec", "message"), [
    ("policy", "needs path=DIR"),
    ("policy:path", "must read key=value"),
    ("policy:path={out},proposals=2", "has no setting 'proposals'"),
    ("policy:path={out},deterministic_rollouts=-1", "deterministic_rollouts must be an integer >= 0"),
    ("policy+power:path={out},proposals=0", "proposals must be an integer >= 1"),
    ("policy+power:path={out},method=bogus", "policy\\+power, the settings of power: method must be one of"),
    ("policy+cmaes:path={out},sigma0=-1", "sigma0 must be a finite number in \\(0"),
    ("policy+power:path={out},x0=[1.0]", "drop x0"),
    ("policy+power:path={out},refine=cmaes", "fixes \\['refine'\\]"),
])
def test_bad_policy_specs_are_refused_when_made(lti_policy, spec, message):
    out, _ = lti_policy
    with pytest.raises(ConfigError, match=message):
        agents.make(spec.format(out=out))


@pytest.mark.parametrize(("argv", "message"), [
    (["--family", "lti:modes=0"], "modes must be an integer in \\[1"),
    (["--family", "lti:mode=2"], "family 'lti' has no setting 'mode'"),
    (["--family", "nope"], "unknown family 'nope'"),
    (["--family", "lti", "--n-envs", "0"], "--n-envs must be at least 1"),
    (["--family", "lti", "--env", "lti-4"], "give --env or --family, not both"),
    (["--family", "lti", "--algo-kwargs", '{"n_step": 4}'], "PPO takes no 'n_step'"),
])
def test_bad_training_settings_end_in_one_error_line(tmp_path, capsys, argv, message):
    try:
        status = train.main(argv + ["--out", str(tmp_path / "run")])
    except SystemExit as exc:                      # refused by the argument parser
        status = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith("error: ") and re.search(message, err[0])
    assert not (tmp_path / "run" / "checkpoint").exists()


def test_a_study_names_a_policy_agent_and_is_refused_a_missing_folder(lti_policy, tmp_path):
    from pipeline.study.config import load_config

    out, _ = lti_policy
    config = load_config(overrides={"error_gain": {"agent": f"policy+power:path={out}"}})
    assert config.error_gain.agent == f"policy+power:path={out}"
    with pytest.raises(ConfigError) as refused:
        load_config(overrides={"error_gain": {"agent": f"policy:path={tmp_path / 'none'}"}})
    message = str(refused.value)
    assert message.startswith("error_gain.agent: ") and "holds no trained policy" in message
    assert "\n" not in message
    with pytest.raises(ConfigError, match="coverage.agent: unknown agent 'cma'"):
        load_config(overrides={"coverage": {"agent": "cma"}})


def test_the_benchmark_runs_a_policy_by_name(lti_policy, tmp_path, capsys):
    out, _ = lti_policy
    rc = benchmark.main(["--problems", "lti-8", "pendulum", "--agents", f"policy:path={out}",
                         f"policy+power:path={out}", "--seeds", "2", "--budget", "5", "--out",
                         str(tmp_path / "bench")])
    assert rc == 0
    printed = capsys.readouterr().out
    # lti-8 has 2 channels x 4 segments (the family's shapes); the pendulum has one input
    assert "skipping policy:path=" in printed and "takes observations of shape" in printed
    data = json.loads((tmp_path / "bench" / "results.json").read_text())
    (block,) = data["problems"]
    assert {r["agent"] for r in block["runs"]} == {f"policy:path={out}", f"policy+power:path={out}"}
    assert all(r["n_simulations"] == 5 and r["best"] <= block["exact"] * (1 + 1e-9) for r in block["runs"])


def test_family_training_resumes_from_its_checkpoint(tmp_path, monkeypatch, capsys):
    from agents import family_training

    calls = {"n": 0}
    score = family_training.Validation.score

    def interrupt_second(self, model, seed):
        calls["n"] += 1
        if calls["n"] == 2:                # stopped as by `kill PID`: SIGTERM is Ctrl-C here
            assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN)
            os.kill(os.getpid(), signal.SIGTERM)
        return score(self, model, seed)

    monkeypatch.setattr(family_training.Validation, "score", interrupt_second)
    args = ["--family", "lti:n_segments=4,segment_steps=5", "--episodes", "32", "--n-envs", "8",
            "--checkpoint-every", "16", "--validation", "1", "--algo-kwargs", json.dumps(TINY),
            "--out", str(tmp_path)]
    handler = signal.getsignal(signal.SIGTERM)
    assert train.main(args) == 130 and signal.getsignal(signal.SIGTERM) is handler   # restored
    err = capsys.readouterr().err
    assert "interrupted: a checkpoint at episode 32 is saved" in err
    state = json.loads((tmp_path / "checkpoint" / "state.json").read_text())
    # the interrupted chunk's episodes are in the checkpoint; its validation row is not
    assert state["episodes"] == 32 and len(state["curve"]) == 1 and not (tmp_path / "model.zip").exists()
    monkeypatch.setattr(family_training.Validation, "score", score)
    longer = args[:3] + ["64"] + args[4:]
    assert train.main(longer) == 0                                   # train on to 64 episodes
    captured = capsys.readouterr()
    assert "resuming from the checkpoint" in captured.out and "32 of 64 episodes done" in captured.out
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["training"]["episodes"] == 64 and config["observation"] == {"kind": "response", "window": 4}
    # 5 rollouts on the 1 validation member at the checkpoints of 16, 48 and 64 episodes (the
    # interrupted one at 32 is not scored), over both runs
    assert config["training"]["validation_simulations"] == 3 * 5
    rows = (tmp_path / "learning_curve.csv").read_text().splitlines()
    assert rows[0].startswith("episodes,simulations") and [r.split(",")[0] for r in rows[1:]] == ["16", "48", "64"]
    assert "trained ppo on the family lti" in captured.out and "of the exact answer" in captured.out
    assert train.main(longer + ["--window", "2"]) == 2              # another training: refused
    assert "other settings (window)" in capsys.readouterr().err
    # the same training uninterrupted ends with the same policy and the same curve: the same
    # arithmetic in the same order (1e-9 allows for rounding only; one PPO update of these
    # settings moves the weights by ~1e-3, and a resume that drew other members or minibatches
    # would differ by that much)
    whole = tmp_path / "uninterrupted"
    assert train.main(longer[:-1] + [str(whole)]) == 0
    from agents.policy import load_policy

    resumed_model, _ = load_policy(tmp_path)
    whole_model, _ = load_policy(whole)
    for a, b in zip(resumed_model.policy.parameters(), whole_model.policy.parameters()):
        np.testing.assert_allclose(a.detach().numpy(), b.detach().numpy(), rtol=1e-9, atol=1e-12)
    curve = [r.split(",") for r in (whole / "learning_curve.csv").read_text().splitlines()[1:]]
    assert [r[0] for r in curve] == ["16", "32", "48", "64"]
    resumed_curve = [r.split(",") for r in rows[1:]]
    for got, want in zip(resumed_curve[1:], curve[2:]):              # episodes 48 and 64
        np.testing.assert_allclose(np.array(got[3:], float), np.array(want[3:], float), rtol=1e-9)


def test_train_on_one_env_prints_the_exact_answer(tmp_path, capsys):
    assert train.main(["--env", "lti-4", "--episodes", "4", "--rollouts", "2", "--algo-kwargs",
                       json.dumps({"n_steps": 4, "batch_size": 4, "n_epochs": 1}), "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    from agents.problems import problem

    exact = problem("lti-4").exact_gain(problem("lti-4").make())
    assert f"the exact answer is {exact:.6g}" in printed
    # the policy it saved is an agent on the env it was trained on (its own observation)
    result = agents.make("policy", path=str(tmp_path)).run(problem("lti-4").make(), 3, seed=0)
    assert result.n_simulations == 3 and result.best_objective <= exact * (1 + 1e-9)
