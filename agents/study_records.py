"""What a CMA-ES study holds: its islands, their study-runs, and the batches in their trials.

A study ``NAME`` written by :class:`agents.cmaes.CmaEs` is a family of Optuna studies in one
storage. An *island* (``NAME`` itself when a single process ran it, ``NAME.wI`` for worker I of
``lftgym workers``: :func:`island_name`) is one IPOP-CMA-ES run family: study-runs ``ISLAND``
(run 0) and ``ISLAND:ipopK`` (restart K: :func:`run_name`). Each study-run holds complete trials
only; a trial's user attribute ``batches`` lists the simulated batches it stores (``id``,
``generation``: -1 for the run's start point, ``x``: the parameter vectors in [-1, 1],
``values``: their objectives), its value is their best objective, and the first trial of a
study-run (number 0) also holds the run's CMA-ES settings (user attribute ``cmaes``): a study-run
is either empty or defined by its trial 0, whatever moment its creator was killed at.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from optuna.trial import TrialState

from lftgym.errors import ConfigError

__all__ = ["StoredEvaluation", "island_name", "islands", "latest_run", "run_name", "run_settings",
           "run_trials", "stored_evaluations", "stored_in", "study_trials", "trial_batches"]

START = -1  # the generation label of a study-run's start point
SETTINGS = "cmaes"  # user attribute of a study-run's trial 0: the settings of its CMA-ES state
BATCHES = "batches"  # trial user attribute: its batches (id, generation, parameters, objectives)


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


def find_study(storage, name: str) -> int | None:
    """The id of study ``name`` in ``storage``, ``None`` if there is none."""
    try:
        return storage.get_study_id_from_name(name)
    except KeyError:
        return None


def latest_run(storage, study_name: str) -> int:
    """Index of the newest study-run named ``study_name`` (one island, see :func:`islands`) in
    ``storage``, -1 if there is none."""
    k = -1
    while find_study(storage, run_name(study_name, k + 1)) is not None:
        k += 1
    return k


def run_trials(storage, study_name: str, k: int) -> list:
    """The complete trials of study-run ``k`` of ``study_name``, by trial number."""
    sid = storage.get_study_id_from_name(run_name(study_name, k))
    return storage.get_all_trials(sid, deepcopy=False, states=(TrialState.COMPLETE,))


def study_trials(storage, study_name: str) -> list:
    """All complete trials of every study-run of every island of ``study_name``."""
    return [t for name in islands(storage, study_name) for k in range(latest_run(storage, name) + 1)
            for t in run_trials(storage, name, k)]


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
            for e in stored_in(storage, name, latest_run(storage, name))]


def stored_in(storage, name: str, latest: int) -> list[StoredEvaluation]:
    """Every simulation stored in study-runs 0 to ``latest`` of island ``name``, in replay order."""
    return [StoredEvaluation(name, k, t.number, b["generation"], x, v)
            for k in range(latest + 1) for t in run_trials(storage, name, k)
            for b in trial_batches(t, run_name(name, k)) for x, v in zip(b["x"], b["values"])]


def trial_batches(trial, study_name: str) -> list[dict]:
    """The batches (``generation``, ``x``, ``values``) of a trial written by ``agents.cmaes``."""
    batches = trial.user_attrs.get(BATCHES)
    if not isinstance(batches, list) or not all(
            isinstance(b, dict) and {"generation", "x", "values"} <= b.keys() for b in batches):
        raise ConfigError(f"trial {trial.number} of study {study_name!r} holds no CMA-ES batches "
                          "(it was not written by this version of agents.cmaes); use another study "
                          "name")
    return batches


def run_settings(trials: list, study_name: str) -> dict | None:
    """The CMA-ES settings of a study-run from its trials (those of trial 0), None if it has none.

    Raises
    ------
    ConfigError
        If trial 0 holds no settings (a study-run not written by this version of agents.cmaes).
    """
    if not trials:
        return None
    settings = trials[0].user_attrs.get(SETTINGS)
    if not isinstance(settings, dict) or not {"param_dim", "popsize", "sigma0", "separable",
                                              "x0"} <= settings.keys():
        raise ConfigError(f"study {study_name!r} has no CMA-ES settings in its first trial (it was "
                          "not written by this version of agents.cmaes); use another study name")
    return settings
