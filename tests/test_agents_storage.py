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
from agents.cmaes import (latest_run, open_storage, run_name, stored_evaluations,
                          study_trials)
from lftgym.errors import ConfigError

TESTS = Path(__file__).resolve().parent


def test_stopped_study_resumes_from_journal(tmp_path):
    url = f"journal:///{tmp_path}/study.log"
    env = QuadraticEnv()
    first = agents.make("cmaes", storage=url, study_name="s", restarts=False, popsize=6).run(
        env, 20, seed=0)
    # a fresh agent (as after a crash) reloads the study and continues its CMA-ES state
    second = agents.make("cmaes", storage=url, study_name="s", restarts=False, popsize=6).run(
        env, 25, seed=0)
    assert second.extras["resumed_simulations"] == 20
    # one trial per batch: the start point, 3 generations and a tail of 1; then 4 batches and a
    # tail of 1 (generation 3 is told its first 6 simulations: the tail of the first part, then 5)
    trials = sorted(study_trials(open_storage(url), "s"), key=lambda t: t.number)
    assert [t.number for t in trials] == list(range(10))
    batches = [t.user_attrs["batch"] for t in trials]
    assert [len(b["x"]) for b in batches] == [1, 6, 6, 6, 1, 6, 6, 6, 6, 1]
    assert [b["generation"] for b in batches] == [-1, 0, 1, 2, 3, 3, 4, 5, 6, 7]
    assert [t.value for t in trials] == [max(b["values"]) for b in batches]
    stored = stored_evaluations(open_storage(url), "s")
    assert len(stored) == 45 == first.n_simulations + second.n_simulations
    # the resumed run did not start over from the initial point (the first simulation only)
    assert [i for i, e in enumerate(stored) if np.allclose(e.x, 0.0)] == [0]
    assert stored[0].generation == -1 and stored[0].trial == 0
    # the stored simulations are the simulated ones, in order
    np.testing.assert_allclose([e.value for e in stored],
                               np.concatenate([first.objectives, second.objectives]))
    np.testing.assert_allclose([e.x for e in stored],
                               [e.params for r in (first, second) for e in r.evaluations])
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
    stored = stored_evaluations(storage, "ipop")
    assert len(stored) == result.n_simulations == 120
    assert [e.run for e in stored] == sorted(e.run for e in stored)
    checked = 0
    for k in runs[1:]:  # each restart starts at its own random point (its first trial)
        study = optuna.load_study(study_name=run_name("ipop", k), storage=storage)
        first = study.trials[0]
        if first.state == optuna.trial.TrialState.COMPLETE:  # (the last run may be unstarted)
            assert first.user_attrs["batch"]["x"] == [study.user_attrs["cmaes"]["x0"]]
            assert first.user_attrs["batch"]["generation"] == -1
            assert study.user_attrs["cmaes"]["popsize"] == 4 * 2**k
            checked += 1
    assert checked >= 2


def test_replay_tells_the_first_popsize_simulations_of_a_generation():
    from cmaes import CMA
    from optuna.trial import create_trial

    storage, dim = optuna.storages.InMemoryStorage(), QuadraticEnv().param_dim
    agent = agents.make("cmaes", storage=storage, study_name="r", popsize=4, restarts=False)
    agent.run(QuadraticEnv(), 1, seed=0)  # creates the run and stores its start point
    study_id = storage.get_study_id_from_name("r")
    # generation 0 as three workers could leave it: a tail of 2, a full batch, a surplus batch
    rng = np.random.default_rng(5)
    batches = [rng.uniform(-1.0, 1.0, (n, dim)) for n in (2, 4, 4)]
    for xs in batches:
        values = -np.sum(xs**2, axis=1)
        storage.create_new_trial(study_id, create_trial(value=values.max(), user_attrs={"batch": {
            "generation": 0, "x": xs.tolist(), "values": values.tolist()}}))
    run, created = agent._open_run(storage, 0, dim, np.random.default_rng(0), 0)
    agent._replay(run, dim)
    assert not created and run.optimizer.generation == 1 and not run.pending
    # told: the tail, then the first 2 of the full batch (in the unit box, objective negated)
    settings = storage.get_study_user_attrs(study_id)["cmaes"]
    ref = CMA(mean=(np.asarray(settings["x0"]) + 1.0) / 2.0, sigma=settings["sigma0"],
              bounds=np.tile([0.0, 1.0], (dim, 1)), population_size=4)
    ref.tell([((x + 1.0) / 2.0, float(np.sum(x**2))) for x in np.concatenate(batches)[:4]])
    np.testing.assert_allclose(run.optimizer.mean, ref.mean, rtol=0, atol=1e-12)
    assert not np.allclose(run.optimizer.mean, (np.asarray(settings["x0"]) + 1.0) / 2.0)


class _CountingStorage(optuna.storages.InMemoryStorage):
    """An in-memory storage that counts the reads of a study's trials."""

    reads = 0

    def get_all_trials(self, *args, **kwargs):
        self.reads += 1
        return super().get_all_trials(*args, **kwargs)


def test_a_lone_worker_reads_the_study_only_to_join_it():
    storage, env = _CountingStorage(), QuadraticEnv()
    agents.make("cmaes", storage=storage, study_name="c", popsize=4, restarts=False).run(
        env, 41, seed=0)
    assert storage.reads == 0  # it created the run, and each trial it wrote was the newest
    again = agents.make("cmaes", storage=storage, study_name="c", popsize=4, restarts=False).run(
        env, 20, seed=1)
    assert storage.reads == 2  # what to resume, and the run it joins; then its trials are newest
    assert again.extras["resumed_simulations"] == 41
    assert len(stored_evaluations(storage, "c")) == 61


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
    storage = open_storage(url)
    stored, trials = stored_evaluations(storage, "w"), study_trials(storage, "w")
    assert len(stored) == 28 and len({(e.run, e.trial) for e in stored}) == len(trials)
    # every simulation of every worker is stored with the same objective
    simulated = sorted(np.concatenate([r.objectives for r in results]))
    np.testing.assert_allclose(sorted(e.value for e in stored), simulated)
    assert f"{len(trials)} trials holding 28 simulations (28 simulated by these workers)" in (
        proc.stdout)
