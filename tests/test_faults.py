"""Fault injection on SQLite, a journal file and a throwaway PostgreSQL server.

Kills at random times (the loss bound), kills at every step of creating a restart's study-run, a
second writer on a buffered island, a database that stays away for longer than the retry window,
and a parent that is killed or interrupted. The searches run in processes forked from a
forkserver that has imported everything once (a kill costs no interpreter start); the commands
run as the user runs them. Every simulated batch is logged by the env (:class:`LoggedEnv`), so
what a fault lost is what the log has and the storage lacks.
"""

from __future__ import annotations

import contextlib
import io
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_agents_doubles import QuadraticEnv

from agents import workers
from agents.cmaes import CmaEs, island_name, islands, latest_run, run_name, stored_evaluations
from agents.storage import open_storage
from agents.study_records import run_trials, trial_batches
from lftgym.errors import ConfigError

TESTS = Path(__file__).resolve().parent
KINDS = ["sqlite", "journal", "postgresql"]
DELAY_S = 0.01  # seconds per simulated batch of the logged env
_CTX = mp.get_context("forkserver")
# everything a searcher imports, its storage's (opening an RDB storage imports alembic) included
_CTX.set_forkserver_preload(["numpy", "optuna", "cmaes", "agents.cmaes", "test_faults",
                             "optuna.storages._rdb.storage", "alembic.command", "alembic.migration",
                             "sqlalchemy.orm", "sqlalchemy.dialects.sqlite",
                             "sqlalchemy.dialects.postgresql", "psycopg"])


class LoggedEnv(QuadraticEnv):
    """The quadratic env, ``delay`` seconds per batch, that logs each batch to the file ``log``:
    ``{"begin": t0}`` before it simulates, ``{"t0", "t1", "x"}`` once it has (monotonic times).
    With ``hold``, its fourth batch waits until the file ``hold`` exists."""

    def __init__(self, *, log: str, delay: float = DELAY_S, hold: str | None = None) -> None:
        super().__init__()
        self.log, self.delay, self.hold, self.batches = log, delay, hold, 0

    def _write(self, record: dict) -> None:
        with open(self.log, "a") as f:  # one write() per line: lines of processes do not mix
            f.write(json.dumps(record) + "\n")

    def evaluate(self, params, *, seed=None, return_info=False):
        self.batches += 1
        while self.hold is not None and self.batches == 4 and not os.path.exists(self.hold):
            time.sleep(0.01)
        t0 = time.monotonic()
        self._write({"begin": t0})
        time.sleep(self.delay)
        out = super().evaluate(params, seed=seed, return_info=return_info)
        x = np.atleast_2d(np.asarray(params, dtype=float)).tolist()
        self._write({"t0": t0, "t1": time.monotonic(), "x": x})
        return out


def make_logged_env(log: str, delay: float = DELAY_S, hold: str | None = None) -> LoggedEnv:
    """Factory for ``--env test_faults:make_logged_env --env-kwargs '{"log": ...}'``."""
    return LoggedEnv(log=log, delay=delay, hold=hold)


def _log(path) -> tuple[list[dict], float | None]:
    """The batches a log holds (each with its rows as tuples) and the last begin time; a last
    line still being written (or cut by a kill) is left out."""
    batches, last_begin = [], None
    if Path(path).exists():
        for line in Path(path).read_bytes().split(b"\n")[:-1]:
            record = json.loads(line)
            if "begin" in record:
                last_begin = record["begin"]
            else:
                record["rows"] = [tuple(x) for x in record["x"]]
                batches.append(record)
    return batches, last_begin


def _stored_rows(url: str, study: str) -> list[tuple]:
    return [tuple(e.x) for e in stored_evaluations(open_storage(url), study)]


def _url(kind: str, tmp_path: Path, request) -> str:
    if kind == "postgresql":
        return request.getfixturevalue("pg_url")
    return {"sqlite": f"sqlite:///{tmp_path}/s.db", "journal": f"journal:///{tmp_path}/s.log"}[kind]


def _search(url: str, study: str, log: str, spill: str, budget: int, seed: int,
            interval: float, die_at: str | None = None, tol_x: float = 1e-8,
            delay: float = DELAY_S, hold: str | None = None) -> None:
    """A forked searcher: CMA-ES on ``study`` with a spill file; ``die_at`` names the step of
    creating restart 1's study-run after which it kills itself (:func:`_die_creating_restart`)."""
    storage = open_storage(url)
    env = LoggedEnv(log=log, delay=delay, hold=hold)
    if die_at is not None:
        _die_creating_restart(storage, env, die_at)
    CmaEs(storage=storage, study_name=study, popsize=4, tol_x=tol_x, write_interval_s=interval,
          spill_file=spill).run(env, budget, seed=seed)


def _die_creating_restart(storage, env: LoggedEnv, step: str) -> None:
    """Make this process SIGKILL itself right after ``step`` of creating study-run ``:ipop1``:
    ``created`` (the study exists, empty), ``simulated`` (its start point simulated, not yet in
    the spill file), ``spilled`` (in the spill file, not yet stored), ``stored`` (its trial 0
    committed, the spill file not yet emptied)."""
    from agents import spill as spill_module

    def die() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    creating = [False]
    create_study, create_trial, evaluate = (storage.create_new_study, storage.create_new_trial,
                                            env.evaluate)
    spill_batch = spill_module.Spill.batch

    def create_new_study(directions, name):
        study_id = create_study(directions, name)
        creating[0] = name.endswith(":ipop1")
        if creating[0] and step == "created":
            die()
        return study_id

    def evaluated(params, **kwargs):
        out = evaluate(params, **kwargs)
        if creating[0] and step == "simulated":
            die()
        return out

    def spilled(self, k, batch):
        spill_batch(self, k, batch)
        if creating[0] and step == "spilled":
            die()

    def create_new_trial(study_id, template):
        trial_id = create_trial(study_id, template)
        if creating[0] and step == "stored":
            die()
        return trial_id

    storage.create_new_study, storage.create_new_trial = create_new_study, create_new_trial
    env.evaluate = evaluated
    spill_module.Spill.batch = spilled


def _wait_for(condition, what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _assert_island(url: str, study: str) -> list:
    """Every study-run of the island is defined by its trial 0 (settings and start point), holds
    one start point, and no batch is stored twice; returns the stored simulations."""
    storage = open_storage(url)
    ids = []
    for k in range(latest_run(storage, study) + 1):
        trials = run_trials(storage, study, k)
        if not trials:  # a run created last, with nothing simulated in it yet
            assert k == latest_run(storage, study)
            continue
        assert "cmaes" in trials[0].user_attrs and trials[0].user_attrs["batches"][0]["generation"] == -1
        batches = [b for t in trials for b in trial_batches(t, run_name(study, k))]
        assert [b["generation"] for b in batches].count(-1) == 1
        ids += [b["id"] for b in batches]
    assert len(ids) == len(set(ids))
    stored = stored_evaluations(storage, study)
    assert len({tuple(e.x) for e in stored}) == len(stored)
    return stored


KILLS = 5


def check_kill(url: str, folder: Path, i: int, interval: float, rng, delay: float = DELAY_S) -> dict:
    """Kill a searcher at a random time, check the loss without and with its spill file, store
    what it kept; returns the kill's record (batches lost without the spill file, the age of the
    oldest at the kill, batches lost with it)."""
    log, spill = folder / f"kill{i}.log", str(folder / "k.spill")
    proc = _CTX.Process(target=_search, args=(url, "k", str(log), spill, 10**6, i, interval),
                        kwargs={"delay": delay})
    proc.start()
    try:
        _wait_for(lambda: len(_log(log)[0]) >= 3, "the searcher to start")
        time.sleep(rng.uniform(0.0, 2 * interval))
        killed = time.monotonic()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
    batches, last_begin = _log(log)
    stored = set(_stored_rows(url, "k"))
    # without the spill file: lost are the last batch and those begun in the write interval
    # before the batch before it ended (the last one checked for a write)
    lost = [b for b in batches if not set(b["rows"]) <= stored]
    assert all(b["t0"] > batches[-2]["t1"] - interval for b in lost if b is not batches[-1])
    # the next run with the same spill file stores them: only the last batch may be missing,
    # killed after it was simulated and before it reached the spill file (nothing began since)
    CmaEs(storage=url, study_name="k", popsize=4, write_interval_s=interval,
          spill_file=spill).run(LoggedEnv(log=str(folder / f"rerun{i}.log")), 4, seed=100 + i)
    stored = set(_stored_rows(url, "k"))
    missing = [b for b in batches if not set(b["rows"]) <= stored]
    assert missing == [] or (missing == [batches[-1]] and last_begin == batches[-1]["t0"])
    return {"lost": len(lost), "oldest_s": killed - min((b["t0"] for b in lost), default=killed),
            "missing": len(missing), "rescued": sum(b is not batches[-1] for b in lost)}


def check_island_simulated(url: str, folder: Path, study: str) -> None:
    """The island is consistent and holds only simulations that the kills' and reruns' logs in
    ``folder`` have."""
    logs = [*folder.glob("kill*.log"), *folder.glob("rerun*.log")]
    simulated = {r for log in logs for b in _log(log)[0] for r in b["rows"]}
    assert {tuple(e.x) for e in _assert_island(url, study)} <= simulated


@pytest.mark.parametrize("kind", KINDS)
def test_a_kill_loses_at_most_the_batch_in_flight(kind, tmp_path, request):
    # interval 0.3 s against 10 ms batches: a kill at a random time mostly finds unsaved batches
    url, rng = _url(kind, tmp_path, request), np.random.default_rng(3)
    kills = [check_kill(url, tmp_path, i, 0.3, rng) for i in range(KILLS)]
    check_island_simulated(url, tmp_path, "k")
    assert sum(k["rescued"] for k in kills) > 0  # the spill file was needed: without it, lost


STEPS = ["created", "simulated", "spilled", "stored"]


def check_half_created(url: str, folder: Path, step: str) -> None:
    """Kill a searcher right after ``step`` of creating a restart's study-run; the rerun with
    its spill file completes the run at once, and loses nothing that reached the spill file."""
    spill, log = str(folder / "h.spill"), folder / "h.log"
    # tol_x 0.35: the first run converges after a few generations and restarts
    proc = _CTX.Process(target=_search, args=(url, "h", str(log), spill, 10**6, 0, 0.2, step, 0.35))
    proc.start()
    proc.join(timeout=120)
    assert proc.exitcode == -signal.SIGKILL  # it reached the step and died there
    assert latest_run(open_storage(url), "h") == 1
    before, _ = _log(log)
    start = time.monotonic()
    rerun = CmaEs(storage=url, study_name="h", popsize=4, tol_x=0.35, write_interval_s=0.2,
                  spill_file=spill).run(LoggedEnv(log=str(folder / "rerun.log")), 40, seed=1)
    assert time.monotonic() - start < 20  # no wait for settings that will never come
    assert rerun.n_simulations == 40 and rerun.extras["runs"][0] == 1  # it went on with run 1
    stored = _assert_island(url, "h")
    rows = {tuple(e.x) for e in stored}
    missing = [b for b in before if not set(b["rows"]) <= rows]
    # the start point of run 1 is lost only when the kill came before it reached the spill file
    assert missing == ([before[-1]] if step == "simulated" else [])
    assert len(stored) == sum(len(b["rows"]) for b in before) - len(missing) + 40


@pytest.mark.parametrize("step", STEPS)
@pytest.mark.parametrize("kind", KINDS)
def test_a_kill_while_creating_a_restart_is_completed_by_the_rerun(kind, step, tmp_path, request):
    check_half_created(_url(kind, tmp_path, request), tmp_path, step)


def check_second_writer(url: str, folder: Path) -> None:
    """A second writer on a buffered island, by the command and by the agent, is refused before
    it simulates anything; the first one goes on to the end of its budget; nothing is stored
    twice."""
    study, log, second = island_name("s", 0), folder / "first.log", folder / "second.log"
    hold = folder / "go"
    open_storage(url)  # the tables, as the command does before its workers
    # the first writer's fourth batch waits for the file `go`: it runs while the second one tries
    first = _CTX.Process(target=_search, args=(url, study, str(log), str(folder / "a.spill"),
                                               240, 0, 0.01), kwargs={"hold": str(hold)})
    first.start()
    try:
        _wait_for(lambda: len(_log(log)[0]) >= 3 and _stored_rows(url, study), "the first writer")
    except BaseException:
        first.kill()
        raise
    # the command checks the island before it starts a worker: one line, exit status 2
    argv = ["--storage", url, "--study", "s", "--workers", "1", "--budget", "40", "--popsize",
            "4", "--env", "test_faults:make_logged_env", "--env-kwargs",
            json.dumps({"log": str(second)}), "--out", str(folder / "b")]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert workers.main(argv) == 2
    err = err.getvalue()
    assert err.count("\n") == 1 and err.startswith("error: island 's.w0' in ") and \
        "is being written by another process" in err, err
    # so does the agent itself, before it simulates anything
    with pytest.raises(ConfigError, match="is being written by another process"):
        CmaEs(storage=url, study_name=study, popsize=4, write_interval_s=0.1).run(
            LoggedEnv(log=str(second)), 40, seed=5)
    assert first.is_alive() and not second.exists()
    hold.touch()
    first.join(timeout=120)
    assert first.exitcode == 0  # the first writer went on to the end of its budget
    stored = _assert_island(url, study)
    batches, _ = _log(log)
    assert [tuple(e.x) for e in stored] == [r for b in batches for r in b["rows"]]
    assert len(stored) == 240


@pytest.mark.parametrize("kind", KINDS)
def test_a_second_writer_on_a_buffered_island_is_refused_while_the_first_goes_on(
        kind, tmp_path, request):
    check_second_writer(_url(kind, tmp_path, request), tmp_path)


def _workers_command(url: str, out: Path, log: Path, *, budget: int, delay: float = DELAY_S,
                     hold: Path | None = None, extra=()) -> list[str]:
    env = {"log": str(log), "delay": delay, **({"hold": str(hold)} if hold else {})}
    return [sys.executable, "-m", "agents.workers", "--storage", url, "--study", "w",
            "--workers", "2", "--budget", str(budget), "--popsize", "4", "--env",
            "test_faults:make_logged_env", "--env-kwargs", json.dumps(env), "--out", str(out),
            *extra]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), str(TESTS.parent)]),
                OPENBLAS_NUM_THREADS="1")


def _both_stored(url: str, proc) -> None:
    def ready():
        assert proc.poll() is None, "the workers ended too early"
        stored = stored_evaluations(open_storage(url), "w")
        return all(sum(e.island == island_name("w", i) for e in stored) >= 8 for i in range(2))

    _wait_for(ready, "both workers to store batches", timeout=120)


def check_outage(postgres, url: str, folder: Path) -> None:
    """The database stops for longer than the workers' retry window: each worker ends with one
    line naming the database and its spill file, the parent prints its summary, and each
    worker's next run stores every simulated batch, none twice."""
    out, log = folder / "out", folder / "w.log"
    command = _workers_command(url, out, log, budget=10**6,
                               extra=["--retry-window", "2", "--write-interval", "0.2"])
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=TESTS.parent)
    _both_stored(url, proc)
    postgres.pause()
    try:
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        postgres.resume()
    assert proc.returncode == 1 and "Traceback" not in stderr, stdout + stderr
    lines = stdout.splitlines()
    for i in range(2):  # one line per worker: the database, the window, where its work is
        [line] = [line for line in lines if line.startswith(f"worker {i} failed: ")]
        assert "127.0.0.1" in line and "is unreachable" in line and "retried for 2 s" in line
        assert f"are kept in {out / f'worker-{i}.spill'}" in line, line
    # the parent's summary, although it cannot read the study
    assert lines[-1].startswith("study w: cannot be read now") and "kept in" in lines[-1], stdout
    # a worker's next run (that of the same command: tests/test_workers.py) stores what it kept
    for i in range(2):
        again = CmaEs(storage=url, study_name=island_name("w", i), popsize=4,
                      write_interval_s=0.2, spill_file=out / f"worker-{i}.spill").run(
            LoggedEnv(log=str(folder / "again.log")), 8, seed=10 + i)
        assert again.extras["spilled_simulations"] > 0
    stored = [e for i in range(2) for e in _assert_island(url, island_name("w", i))]
    rows = [tuple(e.x) for e in stored]
    simulated = [r for path in (log, folder / "again.log") for b in _log(path)[0] for r in b["rows"]]
    assert sorted(rows) == sorted(simulated)  # every simulated batch stored, none twice
    assert not list(out.glob("*.spill"))  # emptied, and removed


def test_an_outage_past_the_retry_window_loses_no_batch(postgres, pg_url, tmp_path):
    check_outage(postgres, pg_url, tmp_path)


def check_short_outage(postgres, url: str, folder: Path) -> None:
    """The database stops for 1.5 s, within the retry window, while the workers simulate and
    write: they store everything themselves."""
    out, log, hold = folder / "out", folder / "w.log", folder / "go"
    # each worker's fourth batch waits for the file `go`, created once the server is down
    proc = subprocess.Popen(_workers_command(url, out, log, budget=400, hold=hold,
                                             extra=["--write-interval", "0.05"]),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
                            cwd=TESTS.parent)
    _wait_for(lambda: len(_log(log)[0]) == 6, "both workers to simulate 3 batches", timeout=120)
    postgres.pause()
    try:
        hold.touch()
        time.sleep(1.5)
    finally:
        postgres.resume()
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout + stderr
    stored = stored_evaluations(open_storage(url), "w")
    assert sorted(tuple(e.x) for e in stored) == sorted(r for b in _log(log)[0] for r in b["rows"])
    assert len(stored) == 800 and "800 simulations (800 simulated by these workers)" in stdout


def test_a_short_outage_is_ridden_out_by_the_same_worker(postgres, pg_url, tmp_path):
    check_short_outage(postgres, pg_url, tmp_path)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped by init, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _workers_of(pid: int) -> list[int]:
    return [int(c) for t in os.listdir(f"/proc/{pid}/task")
            for c in Path(f"/proc/{pid}/task/{t}/children").read_text().split()
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]


PARENT_ENDS = ["SIGKILL to the parent", "Ctrl-C"]


def check_parent_end(folder: Path, how: str) -> None:
    """The workers command is killed (SIGKILL) or interrupted (SIGINT to its process group, as a
    terminal's Ctrl-C): its workers end within seconds, having stored or kept what they
    simulated but the batch each was simulating."""
    url, out, log = f"sqlite:///{folder}/o.db", folder / "out", folder / "w.log"
    # SIGINT as in a terminal, also when this process was started with it ignored (`cmd &`)
    proc = subprocess.Popen(_workers_command(url, out, log, budget=10**6), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(), cwd=TESTS.parent,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _both_stored(url, proc)
    children = _workers_of(proc.pid)
    assert len(children) == 2
    if how == "Ctrl-C":
        os.killpg(proc.pid, signal.SIGINT)  # the terminal sends it to the whole process group
    else:
        os.kill(proc.pid, signal.SIGKILL)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        alive = [c for c in children if _alive(c)]
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        raise AssertionError(f"the command did not end (workers alive: {alive}): {stdout} "
                             f"{stderr}") from None
    _wait_for(lambda: not any(_alive(c) for c in children), "the workers to end", timeout=30)
    if how == "Ctrl-C":
        assert proc.returncode == 130 and "Traceback" not in stderr, stderr
        assert stderr.strip().splitlines()[-1].startswith("interrupted: the workers stored")
        assert "study w: 2 islands" in stdout
    # what they simulated is stored, or kept in their spill files (a worker's next run stores it)
    for i in range(2):
        CmaEs(storage=url, study_name=island_name("w", i), popsize=4, write_interval_s=1.0,
              spill_file=out / f"worker-{i}.spill").run(LoggedEnv(log=str(folder / "again.log")),
                                                        4, seed=10 + i)
    rows = {tuple(e.x) for i in range(2) for e in _assert_island(url, island_name("w", i))}
    lost = [b for b in _log(log)[0] if not set(b["rows"]) <= rows]
    assert len(lost) <= 2  # at most the batch each worker was simulating when it was stopped
    assert islands(open_storage(url), "w") == ["w.w0", "w.w1"]


@pytest.mark.parametrize("how", PARENT_ENDS)
def test_workers_end_with_their_parent(how, tmp_path):
    check_parent_end(tmp_path, how)
