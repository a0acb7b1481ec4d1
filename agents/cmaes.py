"""CMA-ES falsification on Optuna studies, with IPOP restarts and persistent, shareable storage.

Each generation is asked from Optuna's ``CmaEsSampler`` (backed by the ``cmaes`` package), simulated
as ONE batch through ``evaluate`` and told back. Optuna 5 ignores ``restart_strategy``, so the
IPOP restarts (Auger & Hansen 2005) are ours: when a generation has converged or the run has stalled,
a new study-run starts at a random point with the population multiplied by ``inc_popsize``.

Study-runs are named ``NAME`` (run 0) and ``NAME:ipopK`` (restart K) in one Optuna storage: in memory
by default; ``sqlite:///file.db`` or ``journal:///path/file.log`` (a journal file) to persist and
resume; an RDB URL (``postgresql://...``) shared by worker processes on several machines. Workers on
one study cooperate: the sampler restores its state from the storage's trials, and a restart
created by one worker is joined by the others (see ``python -m agents.workers``).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import optuna
from optuna.distributions import FloatDistribution
from optuna.trial import TrialState

from agents.base import Agent, CountingEvaluator, check_int
from lftgym.errors import ConfigError

_ATTR_WAIT_S = 30.0


def open_storage(url: str | None):
    """An Optuna storage from a URL: ``None`` (in memory), ``journal:PATH``, or an RDB URL.

    ``journal:///abs/path.log`` and ``journal:rel/path.log`` give a
    ``JournalStorage(JournalFileBackend(path))``; ``sqlite:///...``, ``postgresql://...`` and other
    SQLAlchemy URLs give an ``RDBStorage``.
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
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(path))
    if "://" in url:
        return optuna.storages.RDBStorage(url)
    raise ConfigError(f"unknown storage URL {url!r}; use journal:///path.log, sqlite:///path.db or "
                      "an RDB URL such as postgresql://user@host/db")


def run_name(study_name: str, k: int) -> str:
    """Name of study-run ``k`` (0: the first run, k >= 1: the k-th IPOP restart)."""
    return study_name if k == 0 else f"{study_name}:ipop{k}"


def latest_run(storage, study_name: str) -> int:
    """Index of the newest study-run of ``study_name`` in ``storage``, -1 if there is none."""
    names = {s.study_name for s in storage.get_all_studies()}
    k = -1
    while run_name(study_name, k + 1) in names:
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


class _Run:
    """One study-run: its Optuna study, restart index, population size and stall history."""

    def __init__(self, study, k: int, popsize: int) -> None:
        self.study, self.k, self.popsize = study, k, popsize
        self.best_history: list[float] = []


class CmaEs(Agent):
    """CMA-ES through Optuna's ``CmaEsSampler`` with IPOP restarts.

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
        Storage URL (see :func:`open_storage`); default in memory.
    study_name : str
        Base name of the study-runs.
    separable : bool
        Use separable CMA (diagonal covariance), cheaper in high dimension.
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
        base = self.popsize or 4 + int(math.floor(3 * math.log(dim)))
        return int(base * self.inc_popsize**k)

    def _open_run(self, storage, k: int, dim: int, rng, seed: int | None) -> _Run:
        """Create study-run ``k`` (or join it if another worker created it) with its sampler."""
        name = run_name(self.study_name, k)
        try:
            study = optuna.create_study(storage=storage, study_name=name, direction="maximize",
                                        sampler=optuna.samplers.RandomSampler())
        except optuna.exceptions.DuplicatedStudyError:
            study = optuna.load_study(study_name=name, storage=storage,
                                      sampler=optuna.samplers.RandomSampler())
        else:
            if k == 0 and self.x0 is not None:
                if len(self.x0) != dim:
                    raise ConfigError(f"x0 has {len(self.x0)} entries, the env has {dim} parameters")
                x0 = np.clip(self.x0, -1.0, 1.0)
            else:
                x0 = np.zeros(dim) if k == 0 else rng.uniform(-1.0, 1.0, dim)
            study.set_user_attr("param_dim", dim)
            study.set_user_attr("popsize", self._popsize(dim, k))
            study.enqueue_trial({f"p{i}": float(v) for i, v in enumerate(x0)})
            study.set_user_attr("x0", [float(v) for v in x0])
        attrs = self._wait_attrs(study)
        if attrs["param_dim"] != dim:
            raise ConfigError(f"study {name!r} searches {attrs['param_dim']} parameters but the env "
                              f"has {dim}; use another study name")
        x0 = attrs["x0"]
        with warnings.catch_warnings():
            # x0 and sigma0 are deprecated since Optuna 4.9 (removal planned for 6.0) but still
            # honoured in 5.x; restarts need x0, so keep using them and silence the notice.
            warnings.filterwarnings("ignore", message=".*(x0|sigma0).*deprecated.*",
                                    category=FutureWarning)
            study.sampler = optuna.samplers.CmaEsSampler(
                x0=None if not any(x0) else {f"p{i}": v for i, v in enumerate(x0)},
                sigma0=self.sigma0, popsize=attrs["popsize"], n_startup_trials=0,
                seed=_sub_seed(seed, k),
                independent_sampler=optuna.samplers.RandomSampler(seed=_sub_seed(seed, k, 1)),
                warn_independent_sampling=False, use_separable_cma=self.separable)
        return _Run(study, k, attrs["popsize"])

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
        best = run.study.best_value
        run.best_history.append(best)
        scale = max(1.0, abs(best))
        if len(values) > 1 and (np.ptp(values) <= self.tol_fun * scale
                                or params.std(axis=0).max() <= self.tol_x):
            return True
        patience = self.patience or 10 + math.ceil(30 * dim / run.popsize)
        hist = run.best_history
        return len(hist) > patience and hist[-1] - hist[-1 - patience] <= self.tol_fun * scale

    # -- search -----------------------------------------------------------------------------------
    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        dim = evaluator.param_dim
        storage = open_storage(self.storage)
        rng = np.random.default_rng(seed)
        dists = {f"p{i}": FloatDistribution(-1.0, 1.0) for i in range(dim)}
        resumed = len(study_trials(storage, self.study_name))
        run = self._open_run(storage, max(latest_run(storage, self.study_name), 0), dim, rng, seed)
        runs_used = [run]
        while evaluator.remaining > 0:
            newest = latest_run(storage, self.study_name)
            if newest > run.k:  # another worker restarted: join its run
                run = self._open_run(storage, newest, dim, rng, seed)
                runs_used.append(run)
            first = not run.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
            n = min(1 if first else run.popsize, evaluator.remaining)
            trials = [run.study.ask(fixed_distributions=dists) for _ in range(n)]
            params = np.array([[p[f"p{i}"] for i in range(dim)] for p in (t.params for t in trials)])
            try:
                values = evaluator.evaluate(params)
            except BaseException:
                for t in trials:
                    run.study.tell(t, state=TrialState.FAIL)
                raise
            for t, v in zip(trials, values):
                run.study.tell(t, float(v))
            if not first and self.restarts and self._should_restart(run, params, values, dim):
                run = self._open_run(storage, run.k + 1, dim, rng, seed)
                runs_used.append(run)
        evaluator.result.extras.update(
            study_name=self.study_name, runs=[r.k for r in runs_used],
            popsizes=[r.popsize for r in runs_used], resumed_trials=resumed)
