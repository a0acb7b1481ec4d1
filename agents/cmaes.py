"""CMA-ES falsification on Optuna studies, with IPOP restarts and persistent, shareable storage.

The search is CMA-ES from the ``cmaes`` package (the engine behind Optuna's ``CmaEsSampler``); the
Optuna study is its record and its meeting point. Each generation is asked locally and simulated as
ONE batch through ``evaluate``; batches are stored as complete trials, one transaction each
(``create_new_trial``): a trial's value is the best objective of its batches, its user attribute
``batches`` lists them, each with its ``generation``, parameter vectors ``x`` and objectives
``values``; so a killed worker can leave no trial RUNNING and nothing half-written. The CMA-ES state
is not stored: it is a deterministic function of the study's trials (for each generation, the first
``popsize`` simulations of its batches, by trial number, then batch order, then position, are
told), so every resumed run replays the same state from the storage.

Two ways to write. With ``write_interval_s=0`` (the default) each batch is its own trial, written
before it is told: several workers may then share a study-run, each reading only the trials it has
not seen yet, and none after a write that no unread trial precedes. With ``write_interval_s > 0``
the process must be the study-run's only writer: it tells each batch at once and, once the oldest
unsaved batch began simulating that long ago, stores the unsaved batches in one trial (the rest at a
restart, at the end of the run and when a simulation fails), so a kill loses at most the batches
begun in the last ``write_interval_s`` and the one in flight; a trial of another writer in its
study-run is a :class:`ConfigError`. ``lftgym workers`` gives each worker its own study, an *island* named
``NAME.wI`` (:func:`island_name`, :func:`islands`). :func:`stored_evaluations` and
:func:`study_trials` list what a study and its islands hold.
Optuna 5 ignores ``restart_strategy``, so the IPOP restarts (Auger & Hansen 2005) are ours: when
a generation has converged or the run has stalled, a new study-run starts at a random point with
the population multiplied by ``inc_popsize``; the decision is replayed like the state, so workers
on one study restart together.

Study-runs are named ``NAME`` (run 0) and ``NAME:ipopK`` (restart K) in one Optuna storage: in memory
by default; ``sqlite:///file.db`` or ``journal:///path/file.log`` (a journal file) to persist and
resume; an RDB URL (``postgresql://...``) shared by worker processes on several machines (see
``python -m agents.workers``; :func:`agents.storage.open_storage` opens them). The process that creates a study-run stores its settings (the user
attribute ``cmaes``) and evaluates its start point (``generation`` -1) first; the others join it.
"""

from __future__ import annotations

import contextlib
import math
import re
import time
from typing import NamedTuple

import numpy as np
import optuna
from optuna.study import StudyDirection
from optuna.trial import TrialState, create_trial

from agents.base import Agent, CountingEvaluator, check_int
from agents.storage import open_storage, retry
from lftgym.errors import ConfigError

__all__ = ["CmaEs", "StoredEvaluation", "island_name", "islands", "latest_run", "run_name",
           "stored_evaluations", "study_trials"]

_ATTR_WAIT_S = 30.0
_START = -1  # the generation label of a study-run's start point
_SETTINGS = "cmaes"  # study user attribute: the settings that define a run's CMA-ES state
_BATCHES = "batches"  # trial user attribute: its batches (generation, parameters, objectives)


def run_name(study_name: str, k: int) -> str:
    """Name of study-run ``k`` (0: the first run, k >= 1: the k-th IPOP restart)."""
    return study_name if k == 0 else f"{study_name}:ipop{k}"


def island_name(study_name: str, index: int) -> str:
    """Name of island ``index`` of ``study_name`` (the study of worker ``index`` of
    ``lftgym workers``)."""
    return f"{study_name}.w{index}"


def islands(storage, study_name: str) -> list[str]:
    """The islands of ``study_name`` in ``storage`` (``study_name`` itself if a single process ran
    it, then ``study_name.wI`` by index I), each a family of study-runs (see :func:`run_name`)."""
    names = {s.study_name for s in storage.get_all_studies()}
    pattern = re.compile(re.escape(study_name) + r"\.w(\d+)")
    found = sorted((int(m[1]), n) for n in names if (m := pattern.fullmatch(n)))
    return [study_name] * (study_name in names) + [n for _, n in found]


def _study_id(storage, name: str) -> int | None:
    """The id of study ``name`` in ``storage``, ``None`` if there is none."""
    try:
        return storage.get_study_id_from_name(name)
    except KeyError:
        return None


def latest_run(storage, study_name: str) -> int:
    """Index of the newest study-run named ``study_name`` (one island, see :func:`islands`) in
    ``storage``, -1 if there is none."""
    k = -1
    while _study_id(storage, run_name(study_name, k + 1)) is not None:
        k += 1
    return k


def _run_trials(storage, study_name: str, k: int) -> list:
    """The complete trials of study-run ``k`` of ``study_name``, by trial number."""
    study_id = storage.get_study_id_from_name(run_name(study_name, k))
    return storage.get_all_trials(study_id, deepcopy=False, states=(TrialState.COMPLETE,))


def study_trials(storage, study_name: str) -> list:
    """All complete trials of every study-run of every island of ``study_name``."""
    return [t for name in islands(storage, study_name) for k in range(latest_run(storage, name) + 1)
            for t in _run_trials(storage, name, k)]


class StoredEvaluation(NamedTuple):
    """One stored simulation: its island, study-run, trial, generation, parameters and objective."""

    island: str
    run: int
    trial: int
    generation: int
    x: list[float]
    value: float


def stored_evaluations(storage, study_name: str) -> list[StoredEvaluation]:
    """Every simulation stored in the islands of ``study_name``, in replay order within each
    island (run, trial number, batch in the trial, position in the batch)."""
    return [e for name in islands(storage, study_name)
            for e in _stored(storage, name, latest_run(storage, name))]


def _stored(storage, name: str, latest: int) -> list[StoredEvaluation]:
    """Every simulation stored in study-runs 0 to ``latest`` of island ``name``, in replay order."""
    return [StoredEvaluation(name, k, t.number, b["generation"], x, v)
            for k in range(latest + 1) for t in _run_trials(storage, name, k)
            for b in _batches(t, run_name(name, k)) for x, v in zip(b["x"], b["values"])]


def _batches(trial, study_name: str) -> list[dict]:
    """The batches (``generation``, ``x``, ``values``) of a trial written by :class:`CmaEs`."""
    batches = trial.user_attrs.get(_BATCHES)
    if not isinstance(batches, list) or not all(
            isinstance(b, dict) and {"generation", "x", "values"} <= b.keys() for b in batches):
        raise ConfigError(f"trial {trial.number} of study {study_name!r} holds no CMA-ES batches "
                          "(it was not written by this version of agents.cmaes); use another study "
                          "name")
    return batches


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
    storage : optuna.storages.BaseStorage
        The storage (from :func:`open_storage`).
    study_id, name : int, str
        The study-run's id and name in ``storage``.
    k : int
        Restart index.
    optimizer : cmaes.CMA or cmaes.SepCMA
        The CMA-ES state at the run's start (mean ``(x0 + 1) / 2`` in the unit box).
    x0 : list of float
        The run's start point in [-1, 1].
    write_interval_s : float
        0: store each batch as its own trial before filing it; > 0: file each batch at once and
        store the batches that have waited this long in one trial (a single writer).
    """

    def __init__(self, storage, study_id: int, name: str, k: int, optimizer, x0,
                 write_interval_s: float) -> None:
        self.storage, self.study_id, self.name = storage, study_id, name
        self.k, self.optimizer, self.x0 = k, optimizer, x0
        self.write_interval_s = write_interval_s
        self.popsize = int(optimizer.population_size)
        self.n_seen = 0  # trials of the study already filed (numbers 0 .. n_seen - 1)
        self.pending: dict[int, list[tuple[np.ndarray, float]]] = {}  # generation -> (x, value)
        self.unsaved: list[dict] = []  # batches not stored yet (already filed if buffered)
        self.unsaved_since = 0.0  # time.monotonic() when the oldest unsaved batch began simulating
        self.shared = False  # another process was found writing to this (buffered) study-run
        self.best_history: list[float] = []  # best told objective after each told generation
        self.asks = 0  # generations asked by this process (a new sampling seed each time)
        self.converged = False

    def _file(self, batch: dict) -> None:
        """File a batch under its generation (unless that one was told already)."""
        if batch["generation"] >= self.optimizer.generation:
            self.pending.setdefault(batch["generation"], []).extend(
                (np.asarray(x, dtype=float), float(v)) for x, v in zip(batch["x"], batch["values"]))

    def read(self) -> None:
        """File the batches of the trials written since the last read."""
        trials = self.storage.get_all_trials(self.study_id, deepcopy=False,
                                             states=(TrialState.COMPLETE,))
        for t in trials[self.n_seen:]:
            for batch in _batches(t, self.name):
                self._file(batch)
            self.n_seen += 1

    def add(self, params: np.ndarray, values: np.ndarray, generation: int, started: float) -> None:
        """Queue a batch whose simulation began at ``started`` (``time.monotonic()``) for
        :meth:`write`, and file it at once if buffered."""
        batch = {"generation": int(generation), "x": [[float(p) for p in x] for x in params],
                 "values": [float(v) for v in values]}
        if self.write_interval_s > 0:
            self._file(batch)
        if not self.unsaved:
            self.unsaved_since = started
        self.unsaved.append(batch)

    def write(self, force: bool = False) -> bool:
        """Store the unsaved batches as one complete trial (one transaction) once the oldest began
        simulating ``write_interval_s`` ago (or with ``force``). Returns whether every stored trial
        is filed (else :meth:`read`, which only an unbuffered writer needs).

        Raises
        ------
        ConfigError
            For a buffered writer whose trial is not the next one of the study-run: another
            process writes to it too.
        """
        if not self.unsaved or (not force and time.monotonic() - self.unsaved_since
                                < self.write_interval_s):
            return True
        batches, self.unsaved = self.unsaved, []
        trial = create_trial(value=max(v for b in batches for v in b["values"]),
                             user_attrs={_BATCHES: batches})
        trial_id = retry(lambda: self.storage.create_new_trial(self.study_id, trial))
        # trial numbers are dense and follow commit order: a trial numbered n_seen has no unread
        # predecessor (Optuna's RDB cache and the in-memory storage know the number of the trial
        # they wrote; the journal reads its file's new lines)
        number = retry(lambda: self.storage.get_trial_number_from_id(trial_id))
        if number == self.n_seen:
            self.n_seen += 1
            if self.write_interval_s == 0:
                for batch in batches:
                    self._file(batch)
            return True
        if self.write_interval_s > 0:
            self.shared = True
            raise ConfigError(
                f"study {self.name!r} has {number - self.n_seen} trial(s) that this process did "
                "not write: two writers share it, but a buffered writer (write_interval_s > 0; "
                "lftgym workers: --write-interval) must be its only one; give each process its "
                "own study (lftgym workers: its own --first-worker range on each machine), or "
                "store each batch at once (write_interval_s=0) to share one")
        return False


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
    write_interval_s : float
        0 (default): store each batch as its own trial, so several processes may share the study.
        > 0: this process must be the study's only writer; it stores its batches in one trial once
        the oldest began simulating ``write_interval_s`` ago, the rest at a restart and at the end.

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
                 study_name: str = "cmaes", separable: bool = False,
                 write_interval_s: float = 0.0) -> None:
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
        if not write_interval_s >= 0:
            raise ConfigError(f"write_interval_s must be >= 0, got {write_interval_s!r}")
        self.write_interval_s = float(write_interval_s)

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
            study_id = storage.create_new_study([StudyDirection.MAXIMIZE], name)
        except optuna.exceptions.DuplicatedStudyError:
            study_id = retry(lambda: storage.get_study_id_from_name(name))
            settings = self._wait_settings(storage, study_id, name)
            created = False
        else:
            if k == 0 and self.x0 is not None:
                x0 = np.clip(self.x0, -1.0, 1.0)
            else:
                x0 = np.zeros(dim) if k == 0 else rng.uniform(-1.0, 1.0, dim)
            settings = {"param_dim": dim, "popsize": self._popsize(dim, k),
                        "sigma0": self.sigma0 or 1.0 / 6.0, "separable": self.separable,
                        "x0": [float(v) for v in x0]}
            retry(lambda: storage.set_study_user_attr(study_id, _SETTINGS, settings))
            created = True
        if settings["param_dim"] != dim:
            raise ConfigError(f"study {name!r} searches {settings['param_dim']} parameters but the "
                              f"env has {dim}; use another study name")
        # imported here: the cmaes package imports scipy.stats, about 1 s
        from cmaes import CMA, SepCMA

        mean = (np.asarray(settings["x0"], dtype=float) + 1.0) / 2.0
        cls = SepCMA if settings["separable"] and dim > 1 else CMA
        optimizer = cls(mean=mean, sigma=settings["sigma0"], bounds=np.tile([0.0, 1.0], (dim, 1)),
                        seed=_ask_seed(seed, rng, k), n_max_resampling=10 * dim,
                        population_size=settings["popsize"])
        return _Run(storage, study_id, name, k, optimizer, settings["x0"],
                    self.write_interval_s), created

    @staticmethod
    def _wait_settings(storage, study_id: int, name: str) -> dict:
        """The run's settings; the worker that created the run may still be writing them."""
        deadline = time.monotonic() + _ATTR_WAIT_S
        while True:
            settings = retry(lambda: storage.get_study_user_attrs(study_id)).get(_SETTINGS)
            if settings is not None:
                return settings
            if time.monotonic() > deadline:
                raise ConfigError(f"study {name!r} has no CMA-ES settings (it was not created by "
                                  "this version of agents.cmaes); use another study name")
            time.sleep(0.01)

    def _should_restart(self, run: _Run, params: np.ndarray, values: np.ndarray, dim: int) -> bool:
        best = run.best_history[-1]
        scale = max(1.0, abs(best))
        if len(values) > 1 and (np.ptp(values) <= self.tol_fun * scale
                                or params.std(axis=0).max() <= self.tol_x):
            return True
        patience = self.patience or 10 + math.ceil(30 * dim / run.popsize)
        hist = run.best_history
        return len(hist) > patience and hist[-1] - hist[-1 - patience] <= self.tol_fun * scale

    def _replay(self, run: _Run, dim: int, read: bool = True) -> None:
        """Read the run's new trials (unless ``read`` is false) and tell every complete generation.

        A generation is complete when the study's batches of that generation hold ``popsize``
        simulations; the first ``popsize`` by trial number, then batch, then position are told
        (trial numbers follow commit order in every Optuna storage, so every process tells the
        same ones; a buffered writer files its batches in that order before storing them). Sets
        ``run.converged`` when the run should restart.
        """
        if read:
            retry(run.read)
        opt = run.optimizer
        while not run.converged and len(run.pending.get(opt.generation, ())) >= run.popsize:
            told = run.pending.pop(opt.generation)[: run.popsize]
            params = np.array([x for x, _ in told])
            values = np.array([v for _, v in told])
            opt.tell([((x + 1.0) / 2.0, -v) for x, v in told])
            run.best_history.append(max([float(values.max()), *run.best_history[-1:]]))
            run.converged = self.restarts and self._should_restart(run, params, values, dim)

    # -- search -----------------------------------------------------------------------------------
    def _simulate(self, run: _Run, evaluator: CountingEvaluator, params: np.ndarray, generation: int,
                  dim: int) -> None:
        """Simulate a batch, queue it, write what is due, tell every complete generation."""
        started = time.monotonic()
        run.add(params, evaluator.evaluate(params), generation, started)
        self._replay(run, dim, read=not run.write())

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        dim = evaluator.param_dim
        storage = open_storage(self.storage)
        k = retry(lambda: latest_run(storage, self.study_name))
        resumed = retry(lambda: len(_stored(storage, self.study_name, k)))  # none to read if new
        k = max(k, 0)
        if resumed and seed is not None:  # new restart points and samples, not the first run's again
            seed = _sub_seed(seed, resumed)
        rng = np.random.default_rng(seed)
        runs_used: list[_Run] = []
        while evaluator.remaining > 0:
            run, created = self._open_run(storage, k, dim, rng, seed)
            runs_used.append(run)
            try:
                if created:  # the creator evaluates the start point
                    self._simulate(run, evaluator, np.asarray([run.x0]), _START, dim)
                else:
                    self._replay(run, dim)
                while evaluator.remaining > 0 and not run.converged:
                    n = min(run.popsize, evaluator.remaining)
                    generation = run.optimizer.generation
                    run.optimizer.reseed_rng(_ask_seed(seed, rng, run.k, generation, run.asks))
                    run.asks += 1
                    params = 2.0 * np.array([run.optimizer.ask() for _ in range(n)]) - 1.0
                    self._simulate(run, evaluator, params, generation, dim)
            except BaseException:  # a failed simulation, Ctrl-C: keep what was simulated before it
                if not run.shared:
                    with contextlib.suppress(Exception):
                        run.write(force=True)
                raise
            run.write(force=True)  # a restart or the end of the budget: nothing stays unsaved
            k = run.k + 1
        evaluator.result.extras.update(
            study_name=self.study_name, runs=[r.k for r in runs_used],
            popsizes=[r.popsize for r in runs_used], resumed_simulations=resumed)
