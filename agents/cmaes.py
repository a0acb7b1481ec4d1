"""CMA-ES falsification on Optuna studies, with IPOP restarts and persistent, shareable storage.

The search is CMA-ES from the ``cmaes`` package (the engine behind Optuna's ``CmaEsSampler``); the
Optuna study is its record and its meeting point. Each generation is asked locally, simulated as
ONE batch through ``evaluate`` and then stored, each trial complete in one transaction
(``study.add_trial``: its value, its parameters in the user attribute ``x``, its ``generation``),
so a killed worker can leave no trial RUNNING and nothing half-written. The CMA-ES state is not
stored: it is a deterministic function of the study's trials (the first ``popsize`` trials by
number of each generation are told, in that order), so every worker, and every resumed run,
replays the same state from the storage, reading only the trials it has not seen yet.
Optuna 5 ignores ``restart_strategy``, so the IPOP restarts (Auger & Hansen 2005) are ours: when
a generation has converged or the run has stalled, a new study-run starts at a random point with
the population multiplied by ``inc_popsize``; the decision is replayed like the state, so workers
on one study restart together.

Study-runs are named ``NAME`` (run 0) and ``NAME:ipopK`` (restart K) in one Optuna storage: in memory
by default; ``sqlite:///file.db`` or ``journal:///path/file.log`` (a journal file) to persist and
resume; an RDB URL (``postgresql://...``) shared by worker processes on several machines (see
``python -m agents.workers``). The process that creates a study-run evaluates its start point
(``generation`` -1) first; the others join it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import optuna
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState, create_trial

from agents.base import Agent, CountingEvaluator, check_int
from lftgym.errors import ConfigError

__all__ = ["CmaEs", "latest_run", "open_storage", "run_name", "study_trials"]

_ATTR_WAIT_S = 30.0
_RETRY_S = 60.0  # how long a worker waits for a database that went away
_CREATE_TRIES = 3  # tries to open an RDB storage (the first may lose a race to create its tables)
_START = -1  # the generation label of a study-run's start point


@contextlib.contextmanager
def _flock(path: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) for the ``with`` block.

    Optuna's journal locks are lock *files*, which a killed holder leaves behind: the other
    workers then wait out a 30 s grace period. The kernel releases a ``flock`` when its holder dies.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the last descriptor releases the lock


class _JournalFile(JournalFileBackend):
    """Optuna's journal file, written under :func:`_flock`, that survives a torn last line.

    A writer killed in the middle of a write leaves a last line without its newline. Optuna's
    reader skips such a line while it is the last one, but the next write would be glued to it
    and the file would no longer parse; so each write first cuts a torn tail off (under the lock,
    where no other writer can be half-way through a line).
    """

    def __init__(self, path: str) -> None:
        super().__init__(path)
        self._file = path

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        """Append ``logs`` after removing a torn last line, if any."""
        data = ("\n".join(json.dumps(log, separators=(",", ":")) for log in logs) + "\n").encode()
        with _flock(self._file + ".flock"), open(self._file, "rb+") as f:
            end = f.seek(0, os.SEEK_END)
            if end:
                f.seek(end - 1)
                if f.read(1) != b"\n":
                    f.truncate(_last_line_end(f, end))
            f.seek(0, os.SEEK_END)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def _last_line_end(f, end: int, chunk: int = 1 << 16) -> int:
    """Offset just after the last newline of the binary file ``f`` of size ``end`` (0 if none)."""
    pos = end
    while pos > 0:
        start = max(0, pos - chunk)
        f.seek(start)
        i = f.read(pos - start).rfind(b"\n")
        if i >= 0:
            return start + i + 1
        pos = start
    return 0


def open_storage(url):
    """An Optuna storage from a URL: ``None`` (in memory), ``journal:PATH``, or an RDB URL.

    ``journal:///abs/path.log`` and ``journal:rel/path.log`` give a journal-file storage (Optuna's
    ``JournalStorage`` on its file backend, with a lock that a killed worker cannot leave held and
    a repair of a torn last line); ``sqlite:///...``, ``postgresql://...`` and other SQLAlchemy URLs
    give an ``RDBStorage``, whose tables are created on first use. A storage object is returned
    as it is.

    Raises
    ------
    ConfigError
        For a URL that cannot be parsed, a missing database driver, or a database that cannot be
        reached; the message names the URL without its password.
    """
    if url is None:
        return optuna.storages.InMemoryStorage()
    if not isinstance(url, str):
        return url  # already a storage object
    if url.startswith("journal:"):
        path = url[len("journal:"):]
        path = path[2:] if path.startswith("///") else path
        if not path:
            raise ConfigError("a journal storage URL needs a file: journal:///path/to/study.log")
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise ConfigError(f"the folder of journal file {path} does not exist; create it first")
        return optuna.storages.JournalStorage(_JournalFile(path))
    if "://" in url:
        return _open_rdb(url)
    raise ConfigError(f"unknown storage URL {url!r}; use journal:///path.log, sqlite:///path.db or "
                      "an RDB URL such as postgresql://user@host/db")


def _open_rdb(url: str):
    """``RDBStorage(url)`` with its failures turned into one-line :class:`ConfigError` messages."""
    from sqlalchemy import exc as sa_exc
    from sqlalchemy.engine import make_url

    try:
        shown = make_url(url).render_as_string(hide_password=True)
    except (sa_exc.ArgumentError, ValueError):
        raise ConfigError(f"cannot parse storage URL {url.split('@')[-1]!r}; write it as "
                          "dialect://user:password@host:port/database") from None
    for attempt in range(_CREATE_TRIES):
        try:
            return optuna.storages.RDBStorage(url, engine_kwargs={"pool_pre_ping": True})
        except sa_exc.NoSuchModuleError:
            raise ConfigError(f"storage URL {shown}: unknown database kind; use sqlite:///path.db "
                              "or postgresql://user@host/db") from None
        except ImportError as exc:
            cause = exc.__cause__ or exc
            hint = " (pip install 'lftgym[postgres]')" if shown.startswith("postgresql") else ""
            raise ConfigError(f"storage URL {shown}: its database driver is missing: {cause}{hint}"
                              ) from None
        except (sa_exc.SQLAlchemyError, optuna.exceptions.StorageInternalError) as exc:
            # two processes (on two machines, say) that create the tables of a new database at
            # once: one of them fails ("already exists", a duplicate key); the tables are there
            # on the next try
            error = getattr(exc, "orig", None) or exc.__cause__ or exc
            if attempt + 1 < _CREATE_TRIES:
                time.sleep(0.5)
    first = (str(error).strip().splitlines() or [type(error).__name__])[0]
    raise ConfigError(f"cannot open storage {shown}: {first}")


def _retry(op: Callable[[], Any], wait_s: float = _RETRY_S) -> Any:
    """``op()``, tried again for up to ``wait_s`` seconds while the database cannot be reached.

    A database server that restarts (or a network that drops, or a SQLite file locked too long)
    fails the operations in flight with an ``OperationalError`` (Optuna wraps those of a commit in
    a ``StorageInternalError``); the connection pool replaces its dead connections
    (``pool_pre_ping``), so the worker waits and goes on instead of dying. A commit whose answer
    was lost with its connection is written again: the one case where a trial can be stored twice.
    """
    from sqlalchemy.exc import OperationalError, PendingRollbackError

    deadline = time.monotonic() + wait_s
    pause = 0.1
    while True:
        try:
            return op()
        except (OperationalError, optuna.exceptions.StorageInternalError) as exc:
            # the connection was lost, or its session still holds the transaction it broke
            causes = [exc]
            while len(causes) < 10 and (causes[-1].__cause__ or causes[-1].__context__):
                causes.append(causes[-1].__cause__ or causes[-1].__context__)
            lost = any(isinstance(c, (OperationalError, PendingRollbackError)) for c in causes)
            if not lost or time.monotonic() + pause > deadline:
                raise
            time.sleep(pause)
            pause = min(2 * pause, 2.0)


def run_name(study_name: str, k: int) -> str:
    """Name of study-run ``k`` (0: the first run, k >= 1: the k-th IPOP restart)."""
    return study_name if k == 0 else f"{study_name}:ipop{k}"


def _has_study(storage, name: str) -> bool:
    try:
        storage.get_study_id_from_name(name)
    except KeyError:
        return False
    return True


def latest_run(storage, study_name: str) -> int:
    """Index of the newest study-run of ``study_name`` in ``storage``, -1 if there is none."""
    k = -1
    while _has_study(storage, run_name(study_name, k + 1)):
        k += 1
    return k


def study_trials(storage, study_name: str) -> list:
    """All finished trials of every study-run of ``study_name``."""
    trials = []
    for k in range(latest_run(storage, study_name) + 1):
        study = optuna.load_study(study_name=run_name(study_name, k), storage=storage,
                                  sampler=optuna.samplers.RandomSampler())
        trials += study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return trials


def _sub_seed(seed: int | None, *keys: int) -> int | None:
    if seed is None:
        return None
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0] % (2**31 - 1))


def _ask_seed(seed: int | None, rng: np.random.Generator, *keys: int) -> int:
    """A sampling seed: derived from ``seed`` and ``keys``, or drawn from ``rng`` without a seed."""
    sub = _sub_seed(seed, *keys)
    return int(rng.integers(2**31 - 1)) if sub is None else sub


class _Run:
    """One study-run: its study, its CMA-ES state replayed from the study's trials, its history.

    Parameters
    ----------
    study : optuna.Study
        The study-run.
    k : int
        Restart index.
    optimizer : cmaes.CMA or cmaes.SepCMA
        The CMA-ES state at the run's start (mean ``(x0 + 1) / 2`` in the unit box).
    """

    def __init__(self, study, k: int, optimizer) -> None:
        self.study, self.k, self.optimizer = study, k, optimizer
        self.popsize = int(optimizer.population_size)
        self.n_seen = 0  # trials of the study already filed
        self.pending: dict[int, list[tuple[np.ndarray, float]]] = {}  # generation -> (x, value)
        self.best_history: list[float] = []  # best told objective after each told generation
        self.asks = 0  # generations asked by this process (a new sampling seed each time)
        self.converged = False

    def read(self) -> None:
        """File the trials written since the last read under their generation."""
        trials = self.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        for t in sorted(trials[self.n_seen:], key=lambda t: t.number):
            g = t.user_attrs.get("generation")
            if g is None or "x" not in t.user_attrs:
                raise ConfigError(f"trial {t.number} of study {self.study.study_name!r} was not "
                                  "written by agents.cmaes; use another study name")
            if g >= self.optimizer.generation:
                self.pending.setdefault(g, []).append((np.asarray(t.user_attrs["x"]), t.value))
        self.n_seen = len(trials)


class CmaEs(Agent):
    """CMA-ES (the ``cmaes`` package) on an Optuna study, with IPOP restarts.

    Parameters
    ----------
    popsize : int, optional
        Population of the first run; default ``4 + floor(3 ln param_dim)``.
    sigma0 : float, optional
        Initial step size in the unit box; default Optuna's (a sixth of the box width).
    x0 : array_like, optional
        Initial mean of the first run; default the box centre. Restarts draw theirs at random.
    restarts : bool
        Whether to restart (IPOP) when a run converges or stalls.
    inc_popsize : int
        Population multiplier at each restart (2: IPOP's doubling).
    tol_fun : float
        Convergence: a generation's objective spread below ``tol_fun * max(1, |best|)``.
    tol_x : float
        Convergence: the largest standard deviation of a generation's parameters below ``tol_x``.
    patience : int, optional
        Stall: no improvement above ``tol_fun`` for this many generations; default
        ``10 + ceil(30 param_dim / popsize)`` (Hansen's TolHistFun length).
    storage : str, optional
        Storage URL or storage object (see :func:`open_storage`); default in memory.
    study_name : str
        Base name of the study-runs.
    separable : bool
        Use separable CMA (diagonal covariance), cheaper in high dimension.

    Notes
    -----
    The settings that define a study-run's CMA-ES state (``popsize``, ``sigma0``, ``x0``,
    ``separable``) are stored with the run by the process that creates it; a process that joins
    the run uses the stored ones, so that all workers replay one state.
    """

    name = "cmaes"

    def __init__(self, *, popsize: int | None = None, sigma0: float | None = None, x0=None,
                 restarts: bool = True, inc_popsize: int = 2, tol_fun: float = 1e-10,
                 tol_x: float = 1e-8, patience: int | None = None, storage: str | None = None,
                 study_name: str = "cmaes", separable: bool = False) -> None:
        if popsize is not None:
            check_int(popsize, "popsize", 2)
        if sigma0 is not None and not sigma0 > 0:
            raise ConfigError(f"sigma0 must be positive, got {sigma0!r}")
        self.popsize = popsize
        self.sigma0 = sigma0
        self.x0 = None if x0 is None else [float(v) for v in np.ravel(x0)]
        self.restarts = bool(restarts)
        self.inc_popsize = check_int(inc_popsize, "inc_popsize", 1)
        self.tol_fun = float(tol_fun)
        self.tol_x = float(tol_x)
        self.patience = patience
        self.storage = storage
        self.study_name = study_name
        self.separable = bool(separable)

    # -- study-runs -------------------------------------------------------------------------------
    def _popsize(self, dim: int, k: int) -> int:
        base = self.popsize or 4 + math.floor(3 * math.log(dim))
        return int(base * self.inc_popsize**k)

    def _open_run(self, storage, k: int, dim: int, rng, seed: int | None) -> tuple[_Run, bool]:
        """Create study-run ``k`` (or join it if another process created it).

        Returns the run and whether this call created it.
        """
        name = run_name(self.study_name, k)
        if k == 0 and self.x0 is not None and len(self.x0) != dim:
            raise ConfigError(f"x0 has {len(self.x0)} entries, the env has {dim} parameters")
        try:
            study = optuna.create_study(storage=storage, study_name=name, direction="maximize",
                                        sampler=optuna.samplers.RandomSampler())
        except optuna.exceptions.DuplicatedStudyError:
            study = optuna.load_study(study_name=name, storage=storage,
                                      sampler=optuna.samplers.RandomSampler())
            created = False
        else:
            if k == 0 and self.x0 is not None:
                x0 = np.clip(self.x0, -1.0, 1.0)
            else:
                x0 = np.zeros(dim) if k == 0 else rng.uniform(-1.0, 1.0, dim)
            study.set_user_attr("param_dim", dim)
            study.set_user_attr("popsize", self._popsize(dim, k))
            study.set_user_attr("sigma0", self.sigma0 or 1.0 / 6.0)
            study.set_user_attr("separable", self.separable)
            study.set_user_attr("x0", [float(v) for v in x0])  # last: the others wait for it
            created = True
        attrs = self._wait_attrs(study)
        if attrs["param_dim"] != dim:
            raise ConfigError(f"study {name!r} searches {attrs['param_dim']} parameters but the env "
                              f"has {dim}; use another study name")
        # imported here: the cmaes package imports scipy.stats, about 1 s
        from cmaes import CMA, SepCMA

        mean = (np.asarray(attrs["x0"], dtype=float) + 1.0) / 2.0
        cls = SepCMA if attrs["separable"] and dim > 1 else CMA
        optimizer = cls(mean=mean, sigma=attrs["sigma0"], bounds=np.tile([0.0, 1.0], (dim, 1)),
                        seed=_ask_seed(seed, rng, k), n_max_resampling=10 * dim,
                        population_size=attrs["popsize"])
        return _Run(study, k, optimizer), created

    @staticmethod
    def _wait_attrs(study) -> dict:
        """The run's attributes; another worker may still be writing them, so wait a little."""
        deadline = time.monotonic() + _ATTR_WAIT_S
        while True:
            attrs = study.user_attrs
            if "x0" in attrs:
                return attrs
            if time.monotonic() > deadline:
                raise ConfigError(f"study {study.study_name!r} has no CMA-ES attributes; it was not "
                                  "created by agents.cmaes, use another study name")
            time.sleep(0.05)

    def _should_restart(self, run: _Run, params: np.ndarray, values: np.ndarray, dim: int) -> bool:
        best = run.best_history[-1]
        scale = max(1.0, abs(best))
        if len(values) > 1 and (np.ptp(values) <= self.tol_fun * scale
                                or params.std(axis=0).max() <= self.tol_x):
            return True
        patience = self.patience or 10 + math.ceil(30 * dim / run.popsize)
        hist = run.best_history
        return len(hist) > patience and hist[-1] - hist[-1 - patience] <= self.tol_fun * scale

    def _replay(self, run: _Run, dim: int) -> None:
        """Read the run's new trials and tell every generation that is complete.

        A generation is complete when the study holds ``popsize`` of its trials; the first
        ``popsize`` by trial number are told (trial numbers follow commit order in every Optuna
        storage, so every process tells the same ones). Sets ``run.converged`` when the run
        should restart.
        """
        _retry(run.read)
        opt = run.optimizer
        while not run.converged and len(run.pending.get(opt.generation, ())) >= run.popsize:
            told = run.pending.pop(opt.generation)[: run.popsize]
            params = np.array([x for x, _ in told])
            values = np.array([v for _, v in told])
            opt.tell([((x + 1.0) / 2.0, -v) for x, v in told])
            run.best_history.append(max([float(values.max()), *run.best_history[-1:]]))
            run.converged = self.restarts and self._should_restart(run, params, values, dim)

    @staticmethod
    def _write(run: _Run, params: np.ndarray, values: np.ndarray, generation: int) -> None:
        """Store a batch of evaluated parameters as complete trials, each in one transaction."""
        for x, v in zip(params, values):
            trial = create_trial(value=float(v), user_attrs={"x": [float(p) for p in x],
                                                             "generation": int(generation)})
            _retry(lambda t=trial: run.study.add_trial(t))

    # -- search -----------------------------------------------------------------------------------
    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        dim = evaluator.param_dim
        storage = open_storage(self.storage)
        rng = np.random.default_rng(seed)
        resumed = len(study_trials(storage, self.study_name))
        k = max(latest_run(storage, self.study_name), 0)
        runs_used: list[_Run] = []
        while evaluator.remaining > 0:
            run, created = self._open_run(storage, k, dim, rng, seed)
            runs_used.append(run)
            if created:  # the creator evaluates the start point
                x0 = np.asarray(run.study.user_attrs["x0"])[None, :]
                self._write(run, x0, evaluator.evaluate(x0), _START)
            self._replay(run, dim)
            while evaluator.remaining > 0 and not run.converged:
                n = min(run.popsize, evaluator.remaining)
                generation = run.optimizer.generation
                run.optimizer.reseed_rng(_ask_seed(seed, rng, run.k, generation, run.asks))
                run.asks += 1
                params = 2.0 * np.array([run.optimizer.ask() for _ in range(n)]) - 1.0
                self._write(run, params, evaluator.evaluate(params), generation)
                self._replay(run, dim)
            k = run.k + 1
        evaluator.result.extras.update(
            study_name=self.study_name, runs=[r.k for r in runs_used],
            popsizes=[r.popsize for r in runs_used], resumed_trials=resumed)
