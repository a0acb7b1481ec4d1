"""One CMA-ES study-run: its state replayed from the study's trials, and its writes.

:class:`StudyRun` holds the CMA-ES state of one study-run of an island (see
:mod:`agents.study_records` for the layout), files the batches of the trials it reads under their
generations, and stores the batches it simulates, each batch in the spill file first (if any),
in one complete trial per write (:func:`store_once`: a write repeated after a lost connection is
looked up first, so no batch is stored twice). :class:`agents.cmaes.CmaEs` drives it.
"""

from __future__ import annotations

import secrets
import time

import numpy as np
from optuna.trial import TrialState, create_trial

from agents.spill import Spill
from agents.storage import describe, retry
from agents.study_records import BATCHES, SETTINGS, run_settings, trial_batches
from agents.writer_lock import WriterLock
from lftgym.errors import ConfigError

__all__ = ["StudyRun", "optimizer_at_start", "store_once"]


def optimizer_at_start(settings: dict, seed: int):
    """The CMA-ES state at a study-run's start (mean ``(x0 + 1) / 2`` in the unit box)."""
    from cmaes import CMA, SepCMA  # imported here: the cmaes package imports scipy.stats, ~1 s

    dim = settings["param_dim"]
    mean = (np.asarray(settings["x0"], dtype=float) + 1.0) / 2.0
    cls = SepCMA if settings["separable"] and dim > 1 else CMA
    return cls(mean=mean, sigma=settings["sigma0"], bounds=np.tile([0.0, 1.0], (dim, 1)),
               seed=seed, n_max_resampling=10 * dim, population_size=settings["popsize"])


def store_once(storage, study_id: int, batches: list[dict], settings: dict | None,
                wait_s: float, where: str) -> int:
    """Store ``batches`` (and ``settings``, for a study-run's trial 0) as one complete trial and
    return its id; a write repeated after a lost connection first looks for the trial holding the
    first batch's id (the lost answer may have been that of a commit), so none is stored twice."""
    attrs = {BATCHES: batches, **({SETTINGS: settings} if settings is not None else {})}
    trial = create_trial(value=max(v for b in batches for v in b["values"]), user_attrs=attrs)
    tries = 0

    def store() -> int:
        nonlocal tries
        if tries:
            for t in reversed(storage.get_all_trials(study_id, deepcopy=False,
                                                     states=(TrialState.COMPLETE,))):
                if next(iter(t.user_attrs.get(BATCHES) or []), {}).get("id") == batches[0]["id"]:
                    return t._trial_id
        tries += 1
        return storage.create_new_trial(study_id, trial)

    return retry(store, wait_s, where)


class StudyRun:
    """One study-run: its study, its CMA-ES state replayed from the study's trials, its history.

    Parameters
    ----------
    storage, study_id, name, k
        The storage, the study-run's id and name in it, its restart index.
    settings : dict
        Its CMA-ES settings (``param_dim``, ``popsize``, ``sigma0``, ``separable``, ``x0``).
    seed : int
        The optimizer's sampling seed (reseeded before each ask).
    spill : Spill, optional
        Where each simulated batch goes before it is stored.
    lock : WriterLock
        The island's lock, checked before each write.
    write_interval_s : float
        0: store each batch as its own trial before filing it; > 0: file each batch at once and
        store the batches that have waited this long in one trial (a single writer).
    retry_s : float
        How long a write waits for a database that went away.
    """

    def __init__(self, storage, study_id: int, name: str, k: int, settings: dict, seed: int,
                 spill: Spill | None, lock: WriterLock, *, write_interval_s: float,
                 retry_s: float) -> None:
        self.storage, self.study_id, self.name, self.k = storage, study_id, name, k
        self.write_interval_s, self.retry_s = write_interval_s, retry_s
        self.where = describe(storage)
        self.spill, self.lock, self.seed = spill, lock, seed
        self._adopt(settings)
        self.n_seen = 0  # trials of the study already filed (numbers 0 .. n_seen - 1)
        self.unsaved: list[dict] = []  # batches not stored yet (already filed if buffered)
        self.unsaved_since = 0.0  # time.monotonic() when the oldest unsaved batch began simulating
        self.shared = False  # another process was found writing to this (buffered) study-run
        self.best_history: list[float] = []  # best told objective after each told generation
        self.asks = 0  # generations asked by this process (a new sampling seed each time)
        self.converged = False

    def _adopt(self, settings: dict) -> None:
        """Start the CMA-ES state from ``settings`` (nothing filed or told yet)."""
        self.settings = settings
        self.optimizer = optimizer_at_start(settings, self.seed)
        self.x0 = settings["x0"]
        self.popsize = int(settings["popsize"])
        self.pending: dict[int, list[tuple[np.ndarray, float]]] = {}  # generation -> (x, value)

    def _retry(self, op, wait_s: float | None = None):
        return retry(op, self.retry_s if wait_s is None else wait_s, self.where)

    def _file(self, batch: dict) -> None:
        """File a batch under its generation (unless that one was told already)."""
        if batch["generation"] >= self.optimizer.generation:
            self.pending.setdefault(batch["generation"], []).extend(
                (np.asarray(x, dtype=float), float(v)) for x, v in zip(batch["x"], batch["values"]))

    def read(self, trials: list | None = None) -> None:
        """File the batches of the trials written since the last read (``trials``: the study-run's
        complete trials, if just read). Trial 0 defines the run: a process that found the run
        empty and lost the race to write it takes trial 0's settings."""
        if trials is None:
            trials = self._retry(lambda: self.storage.get_all_trials(
                self.study_id, deepcopy=False, states=(TrialState.COMPLETE,)))
        if self.n_seen == 0 and trials:
            settings = run_settings(trials, self.name)
            if settings != self.settings:
                self._adopt(settings)
        for t in trials[self.n_seen:]:
            for batch in trial_batches(t, self.name):
                self._file(batch)
            self.n_seen += 1

    def add(self, params: np.ndarray, values: np.ndarray, generation: int, started: float) -> None:
        """Queue a batch whose simulation began at ``started`` (``time.monotonic()``) for
        :meth:`write`: spill it, and file it at once if buffered."""
        batch = {"id": secrets.token_hex(8), "generation": int(generation),
                 "x": [[float(p) for p in x] for x in params], "values": [float(v) for v in values]}
        if self.spill is not None:
            if self.n_seen == 0 and not self.unsaved:
                self.spill.run(self.k, self.settings)
            self.spill.batch(self.k, batch)
        if self.write_interval_s > 0:
            self._file(batch)
        if not self.unsaved:
            self.unsaved_since = started
        self.unsaved.append(batch)

    def write(self, force: bool = False, wait_s: float | None = None) -> bool:
        """Store the unsaved batches as one complete trial (one transaction) once the oldest began
        simulating ``write_interval_s`` ago (or with ``force``); trial 0 also stores the run's
        settings. Returns whether every stored trial is filed (else :meth:`read`, which only an
        unbuffered writer needs).

        Raises
        ------
        ConfigError
            For a buffered writer whose trial is not the next one of the study-run: another
            process writes to it too.
        StorageUnavailable
            When the database stays unreachable for ``wait_s`` (default the run's ``retry_s``).
        """
        if not self.unsaved or (not force and time.monotonic() - self.unsaved_since
                                < self.write_interval_s):
            return True
        wait_s = self.retry_s if wait_s is None else wait_s
        self.lock.check(wait_s)
        batches = self.unsaved
        trial_id = store_once(self.storage, self.study_id, batches,
                               self.settings if self.n_seen == 0 else None, wait_s, self.where)
        # trial numbers are dense and follow commit order: a trial numbered n_seen has no unread
        # predecessor (Optuna's RDB cache and the in-memory storage know the number of the trial
        # they wrote; the journal reads its file's new lines)
        number = self._retry(lambda: self.storage.get_trial_number_from_id(trial_id), wait_s)
        self.unsaved = []
        if self.spill is not None:
            self.spill.clear()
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
