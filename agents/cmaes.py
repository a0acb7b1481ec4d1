"""CMA-ES falsification on Optuna studies, with IPOP restarts and persistent, shareable storage.

The search is CMA-ES from the ``cmaes`` package (the engine behind Optuna's ``CmaEsSampler``); the
Optuna study is its record and its meeting point (its layout: :mod:`agents.study_records`). Each
generation is asked locally and simulated as ONE batch through ``evaluate``; batches are stored as
complete trials, one transaction each, so a killed worker can leave no trial RUNNING and nothing
half-written. The CMA-ES state is not stored: it is a deterministic function of the study's trials
(for each generation, the first ``popsize`` simulations of its batches, by trial number, then batch
order, then position, are told), so every resumed run replays the same state from the storage.

Two ways to write. With ``write_interval_s=0`` (the default) each batch is its own trial, written
before it is told: several processes may then share a study-run, each reading only the trials it
has not seen yet, and none after a write that no unread trial precedes. With ``write_interval_s >
0`` the process must be the island's only writer (:class:`~agents.writer_lock.WriterLock` refuses
a second one before it simulates anything): it tells each batch at once and, once the oldest
unsaved batch began simulating that long ago, stores the unsaved batches in one trial (the rest at
a restart, at the end of the run and when a simulation fails). With a spill file
(:mod:`agents.spill`) each simulated batch is on local disk before it is sent, so neither a kill
nor an outage of the database loses it: the next run with the same file stores what the storage
lacks. A write that loses its connection is tried again for ``retry_s`` seconds, and never stores
a batch twice (each has an id, looked up before a write is repeated).

Optuna 5 ignores ``restart_strategy``, so the IPOP restarts (Auger & Hansen 2005) are ours: when
a generation has converged or the run has stalled, a new study-run starts at a random point with
the population multiplied by ``inc_popsize``; the decision is replayed like the state, so workers
on one study restart together. A study-run is defined by its first trial (the run's settings and
its start point): the process that finds a study-run without trials (new, or left so by a process
killed right after creating it) draws the settings, evaluates the start point and stores both in
one trial; a process that finds trial 0 uses its settings, so all replay one state.

Storages (:func:`agents.storage.open_storage`): in memory by default; ``sqlite:///file.db`` or
``journal:///path/file.log`` to persist and resume; an RDB URL (``postgresql://...``) shared by
worker processes on several machines (``python -m agents.workers``).
"""

from __future__ import annotations

import contextlib
import math
import os
import time

import numpy as np
import optuna
from optuna.study import StudyDirection
from optuna.trial import TrialState

from agents._checks import check_bool, check_float, check_int, check_memory, evaluations_bytes
from agents.base import Agent, CountingEvaluator
from agents.cmaes_run import StudyRun, store_once
from agents.spill import Spill
from agents.storage import RETRY_S, StorageUnavailable, describe, open_storage, retry
from agents.study_records import (START, StoredEvaluation, find_study, island_name, islands,
                                  latest_run, run_name, run_settings, run_trials,
                                  stored_evaluations, stored_in, study_trials, trial_batches)
from agents.writer_lock import WriterLock
from lftgym.errors import ConfigError

__all__ = ["CmaEs", "StoredEvaluation", "island_name", "islands", "latest_run", "run_name",
           "stored_evaluations", "study_trials"]


def _sub_seed(seed: int | None, *keys: int) -> int | None:
    if seed is None:
        return None
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0] % (2**31 - 1))


def _ask_seed(seed: int | None, rng: np.random.Generator, *keys: int) -> int:
    """A sampling seed: derived from ``seed`` and ``keys``, or drawn from ``rng`` without a seed."""
    sub = _sub_seed(seed, *keys)
    return int(rng.integers(2**31 - 1)) if sub is None else sub


class CmaEs(Agent):
    """CMA-ES (the ``cmaes`` package) on an Optuna study, with IPOP restarts.

    Parameters
    ----------
    popsize : int, optional
        Population of the first run (at most the budget); default ``4 + floor(3 ln param_dim)``.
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
        Base name of the study-runs (the island).
    separable : bool
        Use separable CMA (diagonal covariance), cheaper in high dimension.
    write_interval_s : float
        0 (default): store each batch as its own trial, so several processes may share the study.
        > 0: this process must be the island's only writer; it stores its batches in one trial
        once the oldest began simulating ``write_interval_s`` ago, the rest at a restart and at
        the end.
    spill_file : str or path, optional
        A local file where each simulated batch goes before it is stored (:mod:`agents.spill`);
        what it keeps from an earlier run is stored first.
    retry_s : float
        How long a write or read waits for a database that went away before the run stops with
        :class:`~agents.storage.StorageUnavailable`.
    """

    name = "cmaes"

    def __init__(self, *, popsize: int | None = None, sigma0: float | None = None, x0=None,
                 restarts: bool = True, inc_popsize: int = 2, tol_fun: float = 1e-10,
                 tol_x: float = 1e-8, patience: int | None = None, storage=None,
                 study_name: str = "cmaes", separable: bool = False,
                 write_interval_s: float = 0.0, spill_file: str | os.PathLike | None = None,
                 retry_s: float = RETRY_S) -> None:
        self.popsize = None if popsize is None else check_int(popsize, "popsize", 2)
        self.sigma0 = None if sigma0 is None else check_float(sigma0, "sigma0", 0.0, open_low=True)
        if x0 is not None:
            try:
                x0 = np.asarray(x0, dtype=float).ravel()
            except (TypeError, ValueError):
                raise ConfigError(f"x0 must be a vector of numbers, got {x0!r}") from None
            if x0.size == 0 or not np.all(np.isfinite(x0)):
                raise ConfigError(f"x0 must be a non-empty vector of finite numbers, got {x0!r}")
        self.x0 = None if x0 is None else [float(v) for v in x0]
        self.restarts = check_bool(restarts, "restarts")
        self.inc_popsize = check_int(inc_popsize, "inc_popsize", 1)
        self.tol_fun = check_float(tol_fun, "tol_fun", 0.0)
        self.tol_x = check_float(tol_x, "tol_x", 0.0)
        self.patience = None if patience is None else check_int(patience, "patience", 1)
        if storage is not None and not isinstance(storage, (str, optuna.storages.BaseStorage)):
            raise ConfigError(f"storage must be a URL or an Optuna storage, got {storage!r}")
        self.storage = storage
        if not isinstance(study_name, str) or not study_name:
            raise ConfigError(f"study_name must be a non-empty string, got {study_name!r}")
        self.study_name = study_name
        self.separable = check_bool(separable, "separable")
        self.write_interval_s = check_float(write_interval_s, "write_interval_s", 0.0, finite=False)
        if spill_file is not None and not isinstance(spill_file, (str, os.PathLike)):
            raise ConfigError(f"spill_file must be a path, got {spill_file!r}")
        self.spill_file = None if spill_file is None else os.fspath(spill_file)
        self.retry_s = check_float(retry_s, "retry_s", 0.0)

    # -- what a run needs -------------------------------------------------------------------------
    def _popsize(self, dim: int, k: int) -> int:
        base = self.popsize or 4 + math.floor(3 * math.log(dim))
        return int(base * self.inc_popsize**k)

    def memory_bytes(self, param_dim: int, budget: int) -> int:
        """Estimated peak memory of a run (bytes): its stored simulations, and CMA-ES's state at
        the largest population that a budget can tell (``16 popsize param_dim^2`` in a tell, the
        ``popsize`` outer products of the rank-mu update; measured) and create (``40 popsize``)."""
        told = k = 0
        while self._popsize(param_dim, k) <= budget and (k == 0 or self.inc_popsize > 1):
            told = self._popsize(param_dim, k)
            k += 1
        created = max(self._popsize(param_dim, k), told)
        return (evaluations_bytes(budget, param_dim) + 16 * told * param_dim**2 + 40 * created
                + 64 * param_dim**2)

    def check_run(self, param_dim: int, budget: int, processes: int = 1) -> None:
        """Refuse a run whose population (when set) exceeds the budget (no generation would
        complete), whose ``x0`` does not fit the env, or which does not fit in the free memory.

        Raises
        ------
        ConfigError
            Naming the setting.
        """
        popsize = self._popsize(param_dim, 0)
        if self.popsize is not None and popsize > budget:
            raise ConfigError(f"popsize {popsize} exceeds the budget of {budget} simulations: no "
                              "generation would complete; use a popsize of at most the budget")
        if self.x0 is not None and len(self.x0) != param_dim:
            raise ConfigError(f"x0 has {len(self.x0)} entries, the env has {param_dim} parameters")
        check_memory(self.memory_bytes(param_dim, budget),
                     f"CMA-ES with popsize {popsize} on {param_dim} parameters and a budget of "
                     f"{budget} simulations", "lower the popsize or the budget", processes)

    def check_island(self, storage, param_dim: int) -> None:
        """Refuse an island whose stored runs search another number of parameters (ConfigError)."""
        name = run_name(self.study_name, 0)
        if self._retry(lambda: find_study(storage, name), storage) is None:
            return
        settings = run_settings(self._retry(lambda: run_trials(storage, self.study_name, 0),
                                            storage), name)
        self._check_dim(settings, name, param_dim)

    @staticmethod
    def _check_dim(settings: dict | None, name: str, dim: int) -> None:
        if settings is not None and settings["param_dim"] != dim:
            raise ConfigError(f"study {name!r} searches {settings['param_dim']} parameters but the "
                              f"env has {dim}; use another study name")

    # -- study-runs -------------------------------------------------------------------------------
    def _retry(self, op, storage):
        return retry(op, self.retry_s, describe(storage))

    def _run_id(self, storage, name: str) -> tuple[int, bool]:
        """The id of study-run ``name`` (created if missing) and whether it was created now."""
        try:
            return self._retry(lambda: storage.create_new_study([StudyDirection.MAXIMIZE], name),
                               storage), True
        except optuna.exceptions.DuplicatedStudyError:
            return self._retry(lambda: storage.get_study_id_from_name(name), storage), False

    def _open_run(self, storage, k: int, dim: int, rng, seed: int | None, spill, lock) -> StudyRun:
        """Study-run ``k``: joined from its trial 0, or (new, or left empty by a killed process)
        with new settings, whose start point the caller evaluates (``run.n_seen == 0``)."""
        name = run_name(self.study_name, k)
        study_id, new = self._run_id(storage, name)
        trials = [] if new else self._retry(lambda: storage.get_all_trials(
            study_id, deepcopy=False, states=(TrialState.COMPLETE,)), storage)
        settings = run_settings(trials, name)
        if settings is None:
            if k == 0 and self.x0 is not None:
                x0 = np.clip(self.x0, -1.0, 1.0)
            else:
                x0 = np.zeros(dim) if k == 0 else rng.uniform(-1.0, 1.0, dim)
            settings = {"param_dim": dim, "popsize": self._popsize(dim, k),
                        "sigma0": self.sigma0 or 1.0 / 6.0, "separable": self.separable,
                        "x0": [float(v) for v in x0]}
        self._check_dim(settings, name, dim)
        run = StudyRun(storage, study_id, name, k, settings, _ask_seed(seed, rng, k), spill, lock,
                       write_interval_s=self.write_interval_s, retry_s=self.retry_s)
        run.read(trials)
        return run

    def _store_spilled(self, storage, spill: Spill) -> int:
        """Store the batches that ``spill`` keeps and the storage lacks; returns their simulations."""
        stored = 0
        for k, entry in sorted(spill.pending().items()):
            if not entry["batches"]:
                continue
            name = run_name(self.study_name, k)
            study_id, _ = self._run_id(storage, name)
            trials = self._retry(lambda: storage.get_all_trials(
                study_id, deepcopy=False, states=(TrialState.COMPLETE,)), storage)
            have = {b.get("id") for t in trials for b in trial_batches(t, name)}
            missing = [b for b in entry["batches"] if b["id"] not in have]
            if not missing:
                continue
            if not trials and entry["settings"] is None:
                raise ConfigError(f"the spill file {spill.path} keeps batches of study-run {name!r} "
                                  "but not its settings; move the file away")
            store_once(storage, study_id, missing, None if trials else entry["settings"],
                        self.retry_s, describe(storage))
            stored += sum(len(b["x"]) for b in missing)
        spill.clear()
        return stored

    def _should_restart(self, run: StudyRun, params: np.ndarray, values: np.ndarray, dim: int) -> bool:
        best = run.best_history[-1]
        scale = max(1.0, abs(best))
        if len(values) > 1 and (np.ptp(values) <= self.tol_fun * scale
                                or params.std(axis=0).max() <= self.tol_x):
            return True
        patience = self.patience or 10 + math.ceil(30 * dim / run.popsize)
        hist = run.best_history
        return len(hist) > patience and hist[-1] - hist[-1 - patience] <= self.tol_fun * scale

    def _replay(self, run: StudyRun, dim: int, read: bool = True) -> None:
        """Read the run's new trials (unless ``read`` is false) and tell every complete generation.

        A generation is complete when the study's batches of that generation hold ``popsize``
        simulations; the first ``popsize`` by trial number, then batch, then position are told
        (trial numbers follow commit order in every Optuna storage, so every process tells the
        same ones; a buffered writer files its batches in that order before storing them). Sets
        ``run.converged`` when the run should restart.
        """
        if read:
            run.read()
        opt = run.optimizer
        while not run.converged and len(run.pending.get(opt.generation, ())) >= run.popsize:
            told = run.pending.pop(opt.generation)[: run.popsize]
            params = np.array([x for x, _ in told])
            values = np.array([v for _, v in told])
            opt.tell([((x + 1.0) / 2.0, -v) for x, v in told])
            run.best_history.append(max([float(values.max()), *run.best_history[-1:]]))
            run.converged = self.restarts and self._should_restart(run, params, values, dim)

    # -- search -----------------------------------------------------------------------------------
    def _simulate(self, run: StudyRun, evaluator: CountingEvaluator, params: np.ndarray, generation: int,
                  dim: int) -> None:
        """Simulate a batch, queue it, write what is due, tell every complete generation."""
        started = time.monotonic()
        run.add(params, evaluator.evaluate(params), generation, started)
        self._replay(run, dim, read=not run.write())

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        storage = open_storage(self.storage)
        lock = WriterLock(storage, self.study_name, exclusive=self.write_interval_s > 0,
                          retry_s=self.retry_s)
        spill = None if self.spill_file is None else Spill(self.spill_file, self.study_name)
        with lock:
            try:
                self._search_island(storage, evaluator, seed, spill, lock)
            except StorageUnavailable as exc:
                kept = ("the simulations not stored since its last write are lost (no spill file)"
                        if spill is None else
                        f"the {spill.simulations()} simulation(s) not stored are kept in "
                        f"{spill.path}; run it again with the same spill file (lftgym workers: "
                        "the same --out) to store them")
                raise StorageUnavailable(f"{exc}; {kept}") from exc
            finally:
                if spill is not None:
                    spill.close()

    def _search_island(self, storage, evaluator: CountingEvaluator, seed: int | None,
                       spill: Spill | None, lock: WriterLock) -> None:
        dim = evaluator.param_dim
        spilled = 0 if spill is None else self._store_spilled(storage, spill)
        k = self._retry(lambda: latest_run(storage, self.study_name), storage)
        resumed = self._retry(lambda: len(stored_in(storage, self.study_name, k)), storage)
        k = max(k, 0)
        if resumed and seed is not None:  # new restart points and samples, not the first run's again
            seed = _sub_seed(seed, resumed)
        rng = np.random.default_rng(seed)
        runs_used: list[StudyRun] = []
        while evaluator.remaining > 0:
            run = self._open_run(storage, k, dim, rng, seed, spill, lock)
            runs_used.append(run)
            try:
                if run.n_seen == 0:  # a new (or empty) run: its start point, stored with its settings
                    self._simulate(run, evaluator, np.asarray([run.x0]), START, dim)
                else:
                    self._replay(run, dim, read=False)
                while evaluator.remaining > 0 and not run.converged:
                    n = min(run.popsize, evaluator.remaining)
                    generation = run.optimizer.generation
                    run.optimizer.reseed_rng(_ask_seed(seed, rng, run.k, generation, run.asks))
                    run.asks += 1
                    params = 2.0 * np.array([run.optimizer.ask() for _ in range(n)]) - 1.0
                    self._simulate(run, evaluator, params, generation, dim)
                run.write(force=True)  # a restart or the end of the budget: nothing stays unsaved
            except StorageUnavailable:
                raise
            except BaseException:  # a failed simulation, Ctrl-C: keep what was simulated before it
                if not run.shared:
                    # once, without waiting: an interrupted process must end now (a spill keeps it)
                    with contextlib.suppress(Exception):
                        run.write(force=True, wait_s=0.0)
                raise
            k = run.k + 1
        evaluator.result.extras.update(
            study_name=self.study_name, runs=[r.k for r in runs_used],
            popsizes=[r.popsize for r in runs_used], resumed_simulations=resumed,
            spilled_simulations=spilled)
