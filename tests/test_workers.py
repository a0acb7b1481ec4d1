"""Worker processes on one study: PostgreSQL for real, a SIGKILLed worker, journal faults, errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
from pg_server import free_port
from test_agents_doubles import QuadraticEnv

import agents
from agents import workers
from agents.base import FalsificationResult
from agents.cmaes import (island_name, islands, latest_run, run_name, stored_evaluations,
                          study_trials)
from agents.storage import open_storage

TESTS = Path(__file__).resolve().parent
SLOW_S = 0.03  # seconds per evaluate() of the slow env: long enough to kill a worker mid-run


class SlowQuadraticEnv(QuadraticEnv):
    """The quadratic test env, ``SLOW_S`` seconds per batch (a simulation that takes time)."""

    def evaluate(self, params, *, seed=None, return_info=False):
        time.sleep(SLOW_S)
        return super().evaluate(params, seed=seed, return_info=return_info)


def make_slow_quadratic() -> SlowQuadraticEnv:
    """Factory for ``--env test_workers:make_slow_quadratic``."""
    return SlowQuadraticEnv()


def _workers_cmd(url: str, out: Path, *, budget: int, env: str = "quadratic", extra=()):
    spec = {"quadratic": "test_agents_doubles:make_quadratic",
            "slow": "test_workers:make_slow_quadratic"}[env]
    return [sys.executable, "-m", "agents.workers", "--storage", url, "--study", "w",
            "--workers", "2", "--env", spec, "--budget", str(budget), "--popsize", "4",
            "--out", str(out), *extra]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), str(TESTS.parent)]),
                OPENBLAS_NUM_THREADS="1")


def _all_trials(url: str) -> list:
    """The trials (any state) of each study-run of each island of study ``w``, a list per run."""
    storage = open_storage(url)
    return [optuna.load_study(study_name=run_name(name, k), storage=storage).get_trials()
            for name in islands(storage, "w") for k in range(latest_run(storage, name) + 1)]


def _assert_consistent(url: str, param_dim: int) -> list:
    """The study holds only complete trials of whole batches, numbered 0..n-1 in each study-run;
    returns its stored simulations."""
    runs = _all_trials(url)
    trials = [t for run in runs for t in run]
    assert {t.state for t in trials} == {optuna.trial.TrialState.COMPLETE}
    for t in trials:
        batches = t.user_attrs["batches"]
        assert batches and t.value == max(v for b in batches for v in b["values"])
        for b in batches:
            assert isinstance(b["generation"], int) and b["generation"] >= -1
            assert 1 <= len(b["x"]) == len(b["values"]) <= 4  # at most one population
            assert all(len(x) == param_dim for x in b["x"]) and np.all(np.isfinite(b["values"]))
    assert all(sorted(t.number for t in run) == list(range(len(run))) for run in runs)
    stored = stored_evaluations(open_storage(url), "w")
    assert len(stored) == sum(len(b["x"]) for t in trials for b in t.user_attrs["batches"])
    return stored


def _island_values(stored, index: int) -> list[float]:
    """The objectives stored in island ``index`` of study ``w``, in replay order."""
    return [e.value for e in stored if e.island == island_name("w", index)]


def test_two_workers_on_postgresql(pg_url, tmp_path):
    proc = subprocess.run(_workers_cmd(pg_url, tmp_path, budget=14), capture_output=True,
                          text=True, env=_env(), timeout=300, cwd=TESTS.parent, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    results = [FalsificationResult.load(tmp_path / f"worker-{i}.json") for i in range(2)]
    assert [r.n_simulations for r in results] == [14, 14]
    # simulations requested = stored, all trials complete, each number once in its study-run,
    # each island holding its worker's simulations in the order simulated
    stored = _assert_consistent(pg_url, QuadraticEnv().param_dim)
    assert len(stored) == 28
    for i, r in enumerate(results):
        np.testing.assert_array_equal(_island_values(stored, i), r.objectives)
    best = max(r.best_objective for r in results)
    assert max(e.value for e in stored) == best
    assert max(t.value for t in study_trials(open_storage(pg_url), "w")) == best
    n_trials = len(study_trials(open_storage(pg_url), "w"))
    assert f"study w: 2 islands, {n_trials} trials holding 28 simulations (28 simulated by these " \
           "workers)" in proc.stdout


def _children(pid: int) -> list[int]:
    """The worker processes started by process ``pid`` (multiprocessing's spawned children)."""
    found = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        for child in Path(f"/proc/{pid}/task/{tid}/children").read_text().split():
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
            if b"spawn_main" in cmdline:
                found.append(int(child))
    return found


# (kills on SQLite and PostgreSQL too, and their loss bound: tests/test_faults.py)
@pytest.mark.parametrize("kind", ["journal"])
def test_sigkilled_worker_leaves_a_consistent_study_that_continues(kind, tmp_path, request):
    url = {"sqlite": f"sqlite:///{tmp_path}/w.db", "journal": f"journal:///{tmp_path}/w.log",
           "postgresql": None}[kind] or request.getfixturevalue("pg_url")
    budget, interval = 120, ["--write-interval", "0.1"]
    proc = subprocess.Popen(_workers_cmd(url, tmp_path / "a", budget=budget, env="slow",
                                         extra=interval),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=TESTS.parent)
    storage, deadline = open_storage(url), time.monotonic() + 120
    while True:  # both workers have stored some of their batches: kill one
        stored = stored_evaluations(storage, "w")
        if all(len(_island_values(stored, i)) >= 8 for i in range(2)):
            break
        assert proc.poll() is None and time.monotonic() < deadline, "workers ended too early"
        time.sleep(0.05)
    victims = _children(proc.pid)
    assert len(victims) == 2
    os.kill(max(victims), signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stdout + stderr
    failed = [line for line in stdout.splitlines() if "failed" in line]
    assert len(failed) == 1 and failed[0].endswith("failed: killed by signal SIGKILL"), stdout
    victim = int(failed[0].split()[1])
    kept = FalsificationResult.load(tmp_path / "a" / f"worker-{1 - victim}.json")
    assert kept.n_simulations == budget
    assert f"worker {1 - victim}: {budget} simulations" in stdout and stderr == ""
    # nothing RUNNING, nothing half-written; the survivor's island holds its simulations, the
    # victim's the batches it wrote before it was killed
    stored = _assert_consistent(url, QuadraticEnv().param_dim)
    np.testing.assert_array_equal(_island_values(stored, 1 - victim), kept.objectives)
    before = [len(_island_values(stored, i)) for i in range(2)]
    assert 8 <= before[victim] < budget
    # running the workers again (the same --out) stores what the victim kept in its spill file,
    # then continues the same islands, each from its newest run
    newest = [latest_run(open_storage(url), island_name("w", i)) for i in range(2)]
    again = subprocess.run(_workers_cmd(url, tmp_path / "a", budget=16, extra=interval),
                           capture_output=True, text=True, env=_env(), timeout=300,
                           cwd=TESTS.parent, check=False)
    assert again.returncode == 0, again.stdout + again.stderr
    after = _assert_consistent(url, QuadraticEnv().param_dim)
    for i in range(2):
        r = FalsificationResult.load(tmp_path / "a" / f"worker-{i}.json")
        spilled = r.extras["spilled_simulations"]
        assert spilled == 0 or i == victim
        assert r.extras["resumed_simulations"] == before[i] + spilled
        assert r.extras["runs"][0] == newest[i]
        assert len(_island_values(after, i)) == before[i] + spilled + 16
        np.testing.assert_array_equal(_island_values(after, i)[-16:], r.objectives)  # stored last
        # no run was started over: each run of the island has at most one start point
        island = [e for e in after if e.island == island_name("w", i)]
        assert all([e.generation for e in island if e.run == k].count(-1) <= 1
                   for k in range(newest[i] + len(r.extras["runs"])))
        assert [e.generation for e in island if e.run == 0].count(-1) == 1


def test_torn_last_journal_line_is_cut_by_the_next_write(tmp_path):
    from optuna.storages.journal import JournalFileBackend

    path = tmp_path / "s.log"
    url = f"journal:///{path}"
    env = QuadraticEnv()
    agents.make("cmaes", storage=url, study_name="s", restarts=False).run(env, 10, seed=0)
    with open(path, "ab") as f:  # a writer killed half-way through its line
        f.write(b'{"op_code":6,"worker_id":"dead","study_id":0,"datetime_st')
    assert len(stored_evaluations(open_storage(url), "s")) == 10  # readable while it is the last
    second = agents.make("cmaes", storage=url, study_name="s", restarts=False).run(env, 10, seed=1)
    assert second.extras["resumed_simulations"] == 10
    assert path.read_bytes().endswith(b"\n") and b'"dead"' not in path.read_bytes()
    plain = optuna.storages.JournalStorage(JournalFileBackend(str(path)))  # Optuna's own reader
    # batches of 1 (the start point) and 9, then 9 and 1 (the popsize of 6 parameters is 9)
    assert sorted(t.number for t in study_trials(plain, "s")) == list(range(4))
    assert len(stored_evaluations(plain, "s")) == 20


def test_journal_lock_of_a_killed_writer_is_not_waited_for(tmp_path):
    path = tmp_path / "s.log"
    holder = subprocess.Popen(
        [sys.executable, "-c", ("import time; from agents.storage import _flock\n"
                                f"with _flock({str(path) + '.flock'!r}):\n"
                                "    print('held', flush=True); time.sleep(600)")],
        stdout=subprocess.PIPE, text=True, env=_env(), cwd=TESTS.parent)
    assert holder.stdout.readline().strip() == "held"
    holder.kill()
    holder.wait(timeout=30)
    start = time.monotonic()
    agents.make("cmaes", storage=f"journal:///{path}", study_name="s").run(QuadraticEnv(), 5, seed=0)
    assert time.monotonic() - start < 10  # Optuna's lock files would make it wait 30 s
    assert len(stored_evaluations(open_storage(f"journal:///{path}"), "s")) == 5


@pytest.mark.parametrize("url, message", [
    ("nowhere", "unknown storage URL 'nowhere'"),
    ("sqlite:////no/such/folder/s.db", "cannot open storage sqlite:////no/such/folder/s.db"),
    ("foo://host/db", "unknown database kind"),
    ("postgresql://u:secret@127.0.0.1:notaport/db", "cannot parse storage URL"),
    ("postgresql://u:secret@127.0.0.1:{port}/db", "Connection refused"),
    ("journal:///no/such/folder/s.log", "folder of journal file /no/such/folder/s.log"),
])
def test_storage_errors_are_one_line(url, message, capsys, tmp_path):
    url = url.format(port=free_port())
    assert workers.main(["--storage", url, "--study", "s", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err, err
    assert "secret" not in err


def test_missing_postgresql_driver_says_what_to_install(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "psycopg", None)  # as if psycopg were not installed
    url = f"postgresql://postgres@127.0.0.1:{free_port()}/db"
    assert workers.main(["--storage", url, "--study", "s", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "driver is missing" in err and "lftgym[postgres]" in err


def test_worker_rides_out_a_postgresql_restart(postgres, pg_url):
    import threading

    storage, results = open_storage(pg_url), []  # the tables, before the worker (as the parent)
    worker = threading.Thread(target=lambda: results.append(agents.make(
        "cmaes", storage=pg_url, study_name="r", popsize=4).run(SlowQuadraticEnv(), 40, seed=0)))
    worker.start()
    deadline = time.monotonic() + 120
    while len(stored_evaluations(storage, "r")) < 8 and time.monotonic() < deadline:
        time.sleep(0.02)
    # down for longer than Optuna's own retries of a trial's creation last (5 tries, < 8 s)
    postgres.restart(down_s=10.0)
    worker.join(timeout=180)
    assert results and results[0].n_simulations == 40
    stored = stored_evaluations(open_storage(pg_url), "r")
    assert len(stored) == 40
    np.testing.assert_allclose([e.value for e in stored], results[0].objectives)
