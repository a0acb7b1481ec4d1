"""CMA-ES on Optuna storage: resume a stopped study, IPOP restarts, worker processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest
from optuna.trial import create_trial
from test_agents_doubles import QuadraticEnv

import agents
from agents.base import FalsificationResult
from agents.cmaes import (island_name, islands, latest_run, run_name, stored_evaluations,
                          study_trials)
from agents.storage import open_storage
from agents.writer_lock import WriterLock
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
    assert all(len(t.user_attrs["batches"]) == 1 for t in trials)  # write_interval_s=0
    batches = [t.user_attrs["batches"][0] for t in trials]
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
            [batch] = first.user_attrs["batches"]
            assert batch["x"] == [first.user_attrs["cmaes"]["x0"]] and batch["generation"] == -1
            assert first.user_attrs["cmaes"]["popsize"] == 4 * 2**k
            checked += 1
    assert checked >= 2


def test_resumed_run_draws_new_restart_points():
    # with the same seed, a resumed process must not restart where the first part did
    storage = optuna.storages.InMemoryStorage()
    env = QuadraticEnv()
    parts = [agents.make("cmaes", storage=storage, study_name="r", popsize=4, tol_x=0.35).run(
        env, budget, seed=1) for budget in (60, 60)]
    assert parts[1].extras["runs"][-1] > parts[0].extras["runs"][-1] >= 1  # restarts in both parts
    starts = [tuple(optuna.load_study(study_name=run_name("r", k), storage=storage).trials[0]
                    .user_attrs["cmaes"]["x0"]) for k in range(1, parts[1].extras["runs"][-1] + 1)]
    assert len(set(starts)) == len(starts) >= 2


def test_replay_tells_the_first_popsize_simulations_of_a_generation():
    from cmaes import CMA

    storage, dim = optuna.storages.InMemoryStorage(), QuadraticEnv().param_dim
    agent = agents.make("cmaes", storage=storage, study_name="r", restarts=False)
    # the run as its creator leaves it: trial 0 holds its settings and its start point
    study_id = storage.create_new_study([optuna.study.StudyDirection.MAXIMIZE], "r")
    start = {"generation": -1, "x": [[0.1] * dim], "values": [-0.06]}
    settings = {"param_dim": dim, "popsize": 4, "sigma0": 0.2, "separable": False,
                "x0": [0.1] * dim}
    storage.create_new_trial(study_id, create_trial(
        value=-0.06, user_attrs={"cmaes": settings, "batches": [start]}))
    # generation 0 as workers could leave it: a tail of 2 and a full batch in one trial (a
    # buffered writer), then a surplus batch
    rng = np.random.default_rng(5)
    batches = [rng.uniform(-1.0, 1.0, (n, dim)) for n in (2, 4, 4)]
    for trial in ([batches[0], batches[1]], [batches[2]]):
        stored = [{"generation": 0, "x": xs.tolist(), "values": (-np.sum(xs**2, axis=1)).tolist()}
                  for xs in trial]
        storage.create_new_trial(study_id, create_trial(
            value=max(v for b in stored for v in b["values"]), user_attrs={"batches": stored}))
    lock = WriterLock(storage, "r", exclusive=False)
    run = agent._open_run(storage, 0, dim, np.random.default_rng(0), 0, None, lock)
    agent._replay(run, dim)
    assert run.optimizer.generation == 1 and not run.pending
    # told: the tail, then the first 2 of the full batch (in the unit box, objective negated)
    assert run.n_seen == 3 and run.popsize == 4  # the stored settings, not the agent's default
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


def test_buffered_run_stores_what_it_evaluated_and_replays_like_one_trial_per_batch():
    env, runs = QuadraticEnv(), {}
    for interval in (0.0, 1e9):  # 1e9: a trial at each restart and at the end of each part
        storage = optuna.storages.InMemoryStorage()
        agent = agents.make("cmaes", storage=storage, study_name="b", popsize=4, tol_x=0.35,
                            write_interval_s=interval)
        # the budgets end mid-generation; the second part resumes from the stored trials
        parts = [agent.run(env, 61, seed=1), agent.run(env, 39, seed=2)]
        stored = stored_evaluations(storage, "b")
        assert len(stored) == 100
        np.testing.assert_array_equal([e.value for e in stored],
                                      np.concatenate([r.objectives for r in parts]))
        np.testing.assert_array_equal([e.x for e in stored],
                                      [e.params for r in parts for e in r.evaluations])
        trials = study_trials(storage, "b")
        assert all(t.value == max(v for b in t.user_attrs["batches"] for v in b["values"])
                   for t in trials)
        runs[interval] = parts, trials
    (plain, plain_trials), (buffered, buffered_trials) = runs[0.0], runs[1e9]
    assert len(buffered[0].extras["runs"]) >= 2  # restarts happened in the first part
    # one trial per study-run that each part wrote to, against one per batch
    assert len(buffered_trials) == sum(len(r.extras["runs"]) for r in buffered)
    assert len(plain_trials) > 3 * len(buffered_trials)
    # the same search: the buffered writer told its batches as the replay tells them
    for a, b in zip(plain, buffered):
        np.testing.assert_array_equal(a.objectives, b.objectives)
        assert a.extras["runs"] == b.extras["runs"]
    assert buffered[1].extras["resumed_simulations"] == 61


class _IntruderEnv(QuadraticEnv):
    """The quadratic env; its third simulated batch lets a second agent try the study ``b`` (it
    must be refused before it simulates anything), then a writer that takes no lock (an older
    version, a foreign tool) store a trial in it."""

    def __init__(self, storage) -> None:
        super().__init__()
        self.storage, self.calls, self.refusal = storage, 0, None

    def evaluate(self, params, *, seed=None, return_info=False):
        self.calls += 1
        if self.calls == 3:
            second = QuadraticEnv()
            with pytest.raises(ConfigError) as refused:
                agents.make("cmaes", storage=self.storage, study_name="b", popsize=4).run(
                    second, 4, seed=9)
            self.refusal = str(refused.value)
            study_id = self.storage.get_study_id_from_name("b")
            batch = {"id": "foreign", "generation": 0, "x": [[0.0] * 6], "values": [0.0]}
            self.storage.create_new_trial(study_id, create_trial(
                value=0.0, user_attrs={"batches": [batch]}))
        return super().evaluate(params, seed=seed, return_info=return_info)


def test_a_second_writer_on_a_buffered_island_is_refused_before_it_simulates():
    storage = optuna.storages.InMemoryStorage()
    agent = agents.make("cmaes", storage=storage, study_name="b", popsize=4,
                        write_interval_s=1e-9)  # buffered, but writes every batch
    env = _IntruderEnv(storage)
    with pytest.raises(ConfigError, match=r"study 'b' has 1 trial\(s\) that this process did not "
                                          r"write: two writers share it, but a buffered writer"):
        agent.run(env, 40, seed=0)
    assert env.refusal.startswith("island 'b' in the storage in memory has a buffered writer")
    # what was written is stored, whole: 2 batches of the buffered writer, the foreign trial, then
    # the batch of the buffered writer that found it (the refused agent stored nothing)
    trials = study_trials(storage, "b")
    assert [len(t.user_attrs["batches"][0]["x"]) for t in trials] == [1, 4, 1, 4]
    assert trials[2].user_attrs["batches"][0]["id"] == "foreign"
    with pytest.raises(ConfigError, match=r"write_interval_s must be a number in \[0, inf\]"):
        agents.make("cmaes", write_interval_s=-1.0)


def test_a_batch_slower_than_the_interval_is_stored_when_it_ends(monkeypatch):
    # simulated time: each batch takes 10 s against an interval of 1 s, so each must be stored as
    # soon as it is simulated (not after the next one: a kill would lose a whole batch more)
    import agents.cmaes as cmaes_module
    from agents.base import CountingEvaluator

    clock = [0.0]
    evaluate = CountingEvaluator.evaluate

    def slow(self, params, **kwargs):
        clock[0] += 10.0
        return evaluate(self, params, **kwargs)

    monkeypatch.setattr(cmaes_module.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(CountingEvaluator, "evaluate", slow)
    storage = optuna.storages.InMemoryStorage()
    agents.make("cmaes", storage=storage, study_name="t", popsize=4, restarts=False,
                write_interval_s=1.0).run(QuadraticEnv(), 21, seed=0)
    trials = study_trials(storage, "t")
    assert [len(t.user_attrs["batches"]) for t in trials] == [1] * 6  # the start point, 5 generations


class _FailingEnv(QuadraticEnv):
    """The quadratic env; its fourth simulated batch raises."""

    calls = 0

    def evaluate(self, params, *, seed=None, return_info=False):
        self.calls += 1
        if self.calls == 4:
            raise RuntimeError("simulator crashed")
        return super().evaluate(params, seed=seed, return_info=return_info)


def test_a_buffered_run_keeps_its_batches_when_a_simulation_fails():
    storage = optuna.storages.InMemoryStorage()
    agent = agents.make("cmaes", storage=storage, study_name="f", popsize=4, write_interval_s=1e9)
    with pytest.raises(RuntimeError, match="simulator crashed"):
        agent.run(_FailingEnv(), 40, seed=0)
    assert [len(b["x"]) for t in study_trials(storage, "f") for b in t.user_attrs["batches"]] == [1, 4, 4]


def test_islands_are_listed_and_summed():
    storage, env = optuna.storages.InMemoryStorage(), QuadraticEnv()
    results = {name: agents.make("cmaes", storage=storage, study_name=name, popsize=4,
                                 tol_x=0.35, write_interval_s=1.0).run(env, n, seed=n)
               for name, n in [(island_name("i", 10), 30), ("i", 5), (island_name("i", 2), 50),
                               ("i.wx", 4), ("i.w2.w0", 4), ("j", 4)]}
    assert islands(storage, "i") == ["i", "i.w2", "i.w10"]  # by index, not by name
    assert latest_run(storage, "i.w2") >= 1  # an island's restarts are its own study-runs
    stored = stored_evaluations(storage, "i")
    assert [e.island for e in stored] == ["i"] * 5 + ["i.w2"] * 50 + ["i.w10"] * 30
    for name in islands(storage, "i"):
        np.testing.assert_array_equal([e.value for e in stored if e.island == name],
                                      results[name].objectives)
    trials = study_trials(storage, "i")
    assert sum(len(b["x"]) for t in trials for b in t.user_attrs["batches"]) == 85
    assert islands(storage, "none") == [] and stored_evaluations(storage, "none") == []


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

    def command(*extra):
        return subprocess.run(
            [sys.executable, "-m", "agents.workers", "--storage", url, "--study", "w",
             "--env", "test_agents_doubles:make_quadratic", "--budget", "14", "--popsize", "4",
             "--out", str(tmp_path / "out"), *extra],
            capture_output=True, text=True, env=env, timeout=180, cwd=TESTS.parent)

    proc = command("--workers", "2")
    assert proc.returncode == 0, proc.stderr
    # a second machine: its workers take the next indices, islands 2 and 3
    second = command("--workers", "2", "--first-worker", "2", "--write-interval", "0")
    assert second.returncode == 0, second.stderr
    results = [FalsificationResult.load(tmp_path / "out" / f"worker-{i}.json") for i in range(4)]
    assert [r.n_simulations for r in results] == [14] * 4
    assert [r.seed for r in results] == [0, 1, 2, 3]
    assert [r.settings["write_interval_s"] for r in results] == [1.0, 1.0, 0.0, 0.0]
    storage = open_storage(url)
    assert islands(storage, "w") == [island_name("w", i) for i in range(4)]
    stored, trials = stored_evaluations(storage, "w"), study_trials(storage, "w")
    assert len(stored) == 56 and len({(e.island, e.run, e.trial) for e in stored}) == len(trials)
    # each island holds its worker's simulations, in the order simulated
    for i, r in enumerate(results):
        np.testing.assert_array_equal([e.value for e in stored if e.island == f"w.w{i}"],
                                      r.objectives)
    # --write-interval 0: one trial per batch (start point, 3 generations, a tail of 1); else fewer
    n_trials = [len(study_trials(storage, island_name("w", i))) for i in range(4)]
    assert n_trials[2:] == [5, 5] and max(n_trials[:2]) < 5 and sum(n_trials) == len(trials)
    assert "worker 2: 14 simulations" in second.stdout and "worker 0" not in second.stdout
    assert f"study w: 4 islands, {len(trials)} trials holding 56 simulations (28 simulated by " \
           "these workers)" in second.stdout


class _LostAnswerStorage(optuna.storages.InMemoryStorage):
    """An in-memory storage whose every third trial is committed but answered by a lost
    connection (the server went away after the commit), as a PostgreSQL restart can do."""

    creations = 0

    def create_new_trial(self, study_id, template_trial=None):
        from sqlalchemy.exc import OperationalError

        trial_id = super().create_new_trial(study_id, template_trial)
        self.creations += 1
        if self.creations % 3 == 0:
            raise OperationalError("COMMIT", {}, Exception("server closed the connection"))
        return trial_id


@pytest.mark.parametrize("interval", [0.0, 1e-9])
def test_a_write_whose_answer_was_lost_is_not_stored_twice(interval):
    storage = _LostAnswerStorage()
    result = agents.make("cmaes", storage=storage, study_name="l", popsize=4, tol_x=0.35,
                         write_interval_s=interval, retry_s=5.0).run(QuadraticEnv(), 60, seed=0)
    stored = stored_evaluations(storage, "l")
    assert storage.creations >= 12  # a trial per batch: several answers were lost
    np.testing.assert_array_equal([e.value for e in stored], result.objectives)  # each once
    ids = [b["id"] for t in study_trials(storage, "l") for b in t.user_attrs["batches"]]
    assert len(ids) == len(set(ids))
