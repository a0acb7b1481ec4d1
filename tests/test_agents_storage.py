"""CMA-ES on Optuna storage: resume a stopped study, IPOP restarts, worker processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest
from test_agents_doubles import QuadraticEnv

import agents
from agents.base import FalsificationResult
from agents.cmaes import latest_run, open_storage, run_name, study_trials
from lftgym.errors import ConfigError

TESTS = Path(__file__).resolve().parent


def test_stopped_study_resumes_from_journal(tmp_path):
    url = f"journal:///{tmp_path}/study.log"
    env = QuadraticEnv()
    first = agents.make("cmaes", storage=url, study_name="s", restarts=False).run(env, 20, seed=0)
    # a fresh agent (as after a crash) reloads the study and continues its CMA-ES state
    second = agents.make("cmaes", storage=url, study_name="s", restarts=False).run(env, 25, seed=0)
    assert second.extras["resumed_trials"] == 20
    trials = study_trials(open_storage(url), "s")
    assert len(trials) == 45 == first.n_simulations + second.n_simulations
    assert sorted(t.number for t in trials) == list(range(45))
    # the resumed run did not start over from the initial point (it is trial 0 only)
    centre = [t for t in trials if np.allclose(t.user_attrs["x"], 0.0)]
    assert [t.number for t in centre] == [0] and trials[0].user_attrs["generation"] == -1
    # the stored values are the simulated objectives, in order
    stored = [t.value for t in sorted(trials, key=lambda t: t.number)]
    np.testing.assert_allclose(stored, np.concatenate([first.objectives, second.objectives]))
    # continuing improves on the first part (CMA-ES state was restored, not reset)
    assert second.best_objective > first.best_objective


def test_ipop_restarts_double_the_population(tmp_path):
    storage = optuna.storages.InMemoryStorage()
    env = QuadraticEnv()
    result = agents.make("cmaes", storage=storage, study_name="ipop", popsize=4, tol_x=0.35).run(
        env, 120, seed=1)
    runs = result.extras["runs"]
    assert len(runs) >= 3 and runs == list(range(len(runs)))
    assert result.extras["popsizes"] == [4 * 2**k for k in runs]
    assert latest_run(storage, "ipop") == runs[-1]
    assert FalsificationResult.load(result.save(tmp_path / "r.json")).extras["runs"] == runs
    assert len(study_trials(storage, "ipop")) == result.n_simulations == 120
    checked = 0
    for k in runs[1:]:  # each restart starts at its own random point (its first trial)
        study = optuna.load_study(study_name=run_name("ipop", k), storage=storage)
        first = study.trials[0]
        if first.state == optuna.trial.TrialState.COMPLETE:  # (the last run may be unstarted)
            assert first.user_attrs["x"] == study.user_attrs["x0"]
            assert first.user_attrs["generation"] == -1
            checked += 1
    assert checked >= 2


def test_study_of_another_dimension_is_refused(tmp_path):
    url = f"journal:///{tmp_path}/s.log"
    agents.make("cmaes", storage=url, study_name="d").run(QuadraticEnv(), 3, seed=0)
    with pytest.raises(ConfigError, match="searches 6 parameters but the env has 4"):
        agents.make("cmaes", storage=url, study_name="d").run(QuadraticEnv(n_segments=2), 3, seed=0)
    with pytest.raises(ConfigError, match="unknown storage URL"):
        open_storage("nowhere")


def test_two_worker_processes_lose_no_trial(tmp_path):
    url = f"journal:///{tmp_path}/workers.log"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), str(TESTS.parent)]))
    cmd = [sys.executable, "-m", "agents.workers", "--storage", url, "--study", "w", "--workers", "2",
           "--env", "test_agents_doubles:make_quadratic", "--budget", "14", "--popsize", "4",
           "--out", str(tmp_path / "out")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=180,
                          cwd=TESTS.parent)
    assert proc.returncode == 0, proc.stderr
    results = [FalsificationResult.load(tmp_path / "out" / f"worker-{i}.json") for i in range(2)]
    assert [r.n_simulations for r in results] == [14, 14]
    assert [r.seed for r in results] == [0, 1]
    trials = study_trials(open_storage(url), "w")
    assert len(trials) == 28 and len({t.number for t in trials}) == 28
    # every simulation of every worker is a trial with the same objective
    stored = sorted(t.value for t in trials)
    simulated = sorted(np.concatenate([r.objectives for r in results]))
    np.testing.assert_allclose(stored, simulated)
    assert "28 complete trials (28 simulated by these workers)" in proc.stdout
