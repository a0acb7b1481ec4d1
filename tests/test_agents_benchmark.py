"""The benchmark and training commands, the metrics, and the optional PSY-TaLiRo peer."""

from __future__ import annotations

import csv
import json
import sys

import numpy as np
import pytest
from test_agents_doubles import QuadraticEnv

import agents
from agents import benchmark, train
from agents.problems import Problem, lti_pair, make_env, problem
from lftgym.errors import ConfigError


def test_metrics_on_a_known_block():
    curve_a = [0.5, 0.96, 0.96, 1.0]
    curve_b = [0.2, 0.3, 0.9, 0.97]
    block = {"problem": "p", "exact": 1.0, "best_known": 1.0, "threshold": 0.99, "runs": [
        {"agent": "a", "budget": 4, "best": c[-1], "curve": c, "wall_s": w, "n_training": 0}
        for c, w in ((curve_a, 1.0), (curve_b, 3.0))]}
    (row,) = benchmark.summarise(block)
    assert benchmark.sims_to(np.array(curve_a), 0.95) == 2
    assert benchmark.sims_to(np.array(curve_b), 0.99) is None
    assert row["median_fraction"] == pytest.approx(0.985) and row["worst_fraction"] == 0.97
    assert row["sims_to_95"] == "3"  # median of 2 and 4
    assert row["sims_to_99"] == "never"  # median of 4 and never
    assert row["falsification_rate"] == 0.5 and row["median_wall_s"] == 2.0


def test_parse_agent_settings():
    assert benchmark.parse_agent("cmaes:popsize=8,restarts=False,study_name=x") == (
        "cmaes", {"popsize": 8, "restarts": False, "study_name": "x"})
    with pytest.raises(ConfigError, match="known agents"):
        benchmark.parse_agent("annealer")
    with pytest.raises(ConfigError, match="key=value"):
        benchmark.parse_agent("cmaes:popsize")


def test_benchmark_command_writes_its_outputs(tmp_path, capsys):
    rc = benchmark.main(["--problems", "lti-4", "--agents", "monte-carlo", "cmaes", "staliro-sa",
                         "--seeds", "2", "--budget", "12", "--scale", "3", "--out", str(tmp_path)])
    assert rc == 0
    for name in ("runs.csv", "summary.csv", "table.md", "results.json", "curves-lti-4.png"):
        assert (tmp_path / name).stat().st_size > 0
    with open(tmp_path / "runs.csv") as fh:
        runs = list(csv.DictReader(fh))
    assert len(runs) == 2 * 4  # (mc, mc x3, cmaes, staliro-sa) x 2 seeds
    assert {int(r["n_simulations"]) for r in runs if r["agent"] == "monte-carlo x3"} == {36}
    data = json.loads((tmp_path / "results.json").read_text())
    block = data["problems"][0]
    env = problem("lti-4").make()
    assert block["exact"] == pytest.approx(problem("lti-4").exact_gain(env))
    for run in block["runs"]:  # no run beats the exact answer; the best replays
        assert run["best"] <= block["exact"] * (1 + 1e-9)
        assert env.unwrapped.evaluate(np.array(run["best_params"]))[0] == pytest.approx(run["best"])
    assert "| monte-carlo x3 | 36 | 2 |" in capsys.readouterr().out


def test_problems_and_env_specs():
    reference, model = lti_pair()
    assert reference[0].shape == (6, 6) and model[0].shape == (4, 4)
    assert np.all(np.abs(np.linalg.eigvals(reference[0])) < 1)
    env = problem("lti-20").make()
    assert env.unwrapped.param_dim == 20 and env.unwrapped.n_segments == 10
    assert isinstance(make_env("test_agents_doubles:make_quadratic", n_segments=2), QuadraticEnv)
    with pytest.raises(ConfigError, match="even number"):
        problem("lti-7")
    with pytest.raises(ConfigError, match="known"):
        problem("rocket")


def test_train_command_saves_model_config_and_curve(tmp_path):
    out = tmp_path / "ppo"
    assert train.main(["--env", "lti-4", "--algo", "ppo", "--episodes", "6", "--rollouts", "2",
                       "--algo-kwargs", '{"n_steps": 8, "batch_size": 8, "n_epochs": 1}',
                       "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["episodes"] == 6 and config["timesteps"] == 12 and config["sb3_class"] == "PPO"
    with open(out / "learning_curve.csv") as fh:
        rows = list(csv.DictReader(fh))
    result = agents.FalsificationResult.load(out / "result.json")
    assert len(rows) == 6 == result.n_training_simulations and result.n_simulations == 8
    np.testing.assert_allclose([float(r["objective"]) for r in rows], result.objectives[:6])
    assert (out / "model.zip").stat().st_size > 0 and (out / "learning_curve.png").stat().st_size > 0
    from stable_baselines3 import PPO

    model = PPO.load(out / "model.zip", device="cpu")
    env = make_env("lti-4")
    obs, _ = env.reset()
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, result.evaluations[6].params[:2], atol=1e-6)


@pytest.mark.parametrize("name", ["psy-uniform", "psy-annealing"])
def test_psytaliro_peer_respects_the_budget(name):
    pytest.importorskip("staliro")
    env = QuadraticEnv(n_segments=1, action_dim=2)
    result = agents.make(name).run(env, 30, seed=2)
    assert result.n_simulations == 30 and result.best_objective > 0.9
    again = agents.make(name).run(env, 30, seed=2)
    np.testing.assert_array_equal(again.curve, result.curve)


def test_psytaliro_missing_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "staliro", None)
    with pytest.raises(ConfigError, match=r"lftgym\[psytaliro\]"):
        agents.make("psy-uniform")
    assert benchmark.available_agents(["cmaes", "psy-uniform"], log=lambda m: None) == ["cmaes"]


def test_benchmark_rows_of_the_structure_exploiting_agents(tmp_path, capsys):
    rc = benchmark.main(["--problems", "lti-8", "--agents", "power", "gradient:starts=1",
                         "seeded:agent=monte-carlo", "--scaled", "--seeds", "2", "--budget", "20",
                         "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "results.json").read_text())
    rows = {r["agent"]: r for r in data["summary"]}
    assert set(rows) == {"power", "gradient:starts=1", "seeded:agent=monte-carlo"}
    assert rows["power"]["median_fraction"] >= 0.999 and rows["power"]["sims_to_999"] != "never"
    for run in data["problems"][0]["runs"]:
        assert run["n_simulations"] <= 20 and run["best"] <= data["problems"][0]["exact"] * (1 + 1e-9)
    assert "| power | 20 | 2 | 1.0000 |" in capsys.readouterr().out


def test_agents_without_what_they_need_are_skipped_with_a_reason():
    quad = Problem("quad", QuadraticEnv, False, "quadratic")
    assert "no exact gradient" in benchmark.agent_unsupported(quad, QuadraticEnv(), "power", {})
    assert benchmark.agent_unsupported(quad, QuadraticEnv(), "seeded", {}) == "the problem has no seeding model"
    assert benchmark.agent_unsupported(quad, QuadraticEnv(), "cmaes", {}) is None
    lti = problem("lti-8")
    assert benchmark.agent_unsupported(lti, lti.make(), "seeded", {"agent": "power"}) is None


def test_optuna_cmaes_is_optunas_own_loop():
    # Optuna's sampler asked and told one trial at a time by hand takes the same steps (the
    # same code path: equal to rounding)
    import optuna
    from optuna.distributions import FloatDistribution

    env = QuadraticEnv()
    result = agents.make("optuna-cmaes").run(env, 40, seed=3)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.CmaEsSampler(
        seed=3, warn_independent_sampling=False))
    dists = {f"p{i}": FloatDistribution(-1.0, 1.0) for i in range(env.param_dim)}
    for _ in range(40):
        trial = study.ask(dists)
        x = np.array([[trial.params[f"p{i}"] for i in range(env.param_dim)]])
        study.tell(trial, float(env.evaluate(x)[0]))
    np.testing.assert_allclose(result.objectives, [t.value for t in study.trials], rtol=0,
                               atol=1e-12)
    assert result.best_objective > 0.9  # it searches (the quadratic's maximum is 1)
