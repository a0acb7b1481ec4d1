"""The stages of one study run: each computed once and stored, or read back from the cache
(:class:`pipeline.study.cache.StageCache`), alone or side by side in child processes.

:meth:`Stages.run` runs a stage in this process; :meth:`Stages.run_side_by_side` runs independent
stages (the falsification searches) up to a number at once, each in a spawned child
(:mod:`pipeline.study.child`); :meth:`Stages.run_analyses` schedules the IQC stage's jobs
(:class:`Analysis`: the analyses without Delta_E and with each Delta_E bound, and the frozen
lower bounds beside them) under a time limit. Every stage run is recorded in
:attr:`Stages.entries` (key, ref, whether it came from the cache, the seconds of its original
computation).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from lftgym.errors import LftgymError
from pipeline.study.cache import Artefact, CacheWriteError, StageCache
from pipeline.study.child import Children, origin

log = logging.getLogger("lftgym.pipeline")


class StageError(LftgymError, RuntimeError):
    """A stage of the study failed; the message names the stage and the module that raised."""


@dataclass(frozen=True)
class Analysis:
    """One job of the IQC stage (:meth:`Stages.run_analyses`): an analysis or a frozen lower bound.

    Attributes
    ----------
    name : str
        The stage's name (``iqc-m6-eom``, ``frozen-m6``, ...).
    settings, inputs : dict
        Its cache key: the settings and the refs of the artefacts it reads.
    compute : callable
        ``() -> dict`` with at least ``status`` and ``gamma``; run in a child process.
    size : int
        Delta size of its model: the larger start first.
    rank : int
        Order among the jobs of one size (lower first).
    after : str, optional
        The job it waits for (an analysis with Delta_E waits for the one without).
    """

    name: str
    settings: dict
    inputs: dict[str, str]
    compute: Callable[[], dict]
    size: int
    rank: int = 0
    after: str | None = None


class Stages:
    """The stages of one run on a cache folder.

    Parameters
    ----------
    cache : StageCache

    Attributes
    ----------
    entries : dict
        Per stage run: :meth:`pipeline.study.cache.Artefact.entry` (key, ref, from_cache, seconds,
        time_limited).
    """

    def __init__(self, cache: StageCache) -> None:
        self.cache = cache
        self.entries: dict[str, dict[str, Any]] = {}

    def run(self, name: str, settings: Any, compute: Callable[[], Any],
            inputs: dict[str, str] | None = None) -> tuple[Any, str]:
        """A stage's result (from the cache, or computed and stored) and its ref for the dependants.

        ``inputs`` maps names to the refs of the artefacts ``compute`` reads. A stage whose
        settings set a wall-clock budget (``max_seconds``: the CFNN's training) and that ran at
        least that long is recorded as ``time_limited``: its result may differ on another run.
        A write failure raises :class:`~pipeline.study.cache.CacheWriteError` (what is kept, how to resume).
        """
        def started():
            log.info("stage %s: started", name)
            return compute()

        limit = settings.get("max_seconds") if isinstance(settings, dict) else None
        try:
            art = self.cache.run(name, settings, started, inputs, time_limit=limit)
        except CacheWriteError:
            raise
        except LftgymError as exc:
            raise StageError(f"stage {name} failed: {exc}") from exc
        except Exception as exc:  # noqa: BLE001 - name the stage and the piece that failed
            where = origin(exc)
            raise StageError(f"stage {name} failed in {where}: {type(exc).__name__}: {exc}; the stages "
                             f"before it are stored, rerun to resume once it is fixed") from exc
        if not art.from_cache:
            log.info("stage %s: done in %.1f s%s", name, art.seconds,
                     f"; it reached max_seconds = {limit} s: its result may differ on another run"
                     if art.time_limited else "")
        self.entries[name] = art.entry()
        return art.value, art.ref

    def run_side_by_side(self, stages: dict[str, tuple], workers: int) -> dict[str, Any]:
        """Independent stages ``name -> (settings, compute, inputs)``, up to ``workers`` at once.

        Cached stages are read; the others run in spawned child processes (one BLAS thread each
        unless the user set one, see :mod:`pipeline.study.child`) and are stored as they end. A
        failure stops the others and raises :class:`StageError` (the stages stored so far are kept). Returns
        ``name -> value``.
        """
        values: dict[str, Any] = {}
        pending = []
        for name, (settings, compute, inputs) in stages.items():
            key, art = self.cache.lookup(name, settings, inputs)
            if art is not None:
                values[name] = art.value
                self.entries[name] = art.entry()
            else:
                pending.append((name, key, compute))
        with Children(workers) as children:
            while pending or children:
                while pending and children.free():
                    name, key, compute = pending.pop(0)
                    log.info("stage %s: started", name)
                    children.start((name, key), compute)
                for (name, key), out, seconds in children.ended():
                    if out[0] == "error":
                        raise StageError(f"stage {name} failed: {out[1]}; the stages before it are stored, "
                                         "rerun to resume once it is fixed")
                    art = self.cache.save(name, key, out[1], seconds=seconds)
                    log.info("stage %s: done in %.1f s", name, seconds)
                    values[name] = out[1]
                    self.entries[name] = art.entry()
        return values

    def run_analyses(self, jobs: Sequence[Analysis], *, workers: int, timeout_s: float | None,
                     retry_timeouts: bool) -> dict[str, dict]:
        """The IQC stage's :class:`Analysis` jobs, up to ``workers`` (``iqc.workers``) at once in child
        processes; returns ``name -> value``.

        The ready jobs start largest Delta first (then by ``rank``): the longest analyses. A job
        with ``after`` starts once that one has ended, and is recorded as infeasible without
        running when that one was (on theta_E = 0 the LMI with Delta_E bounds the one without from
        above). Cached stages are read. A failed job is reported (its entry, the log), not stored:
        the next run tries it again. A timeout is stored with status "timeout", marked
        ``time_limited``, and run again by the next run unless ``iqc.retry_timeouts`` is false and
        its limit was not raised since. Neither ``timeout_s`` nor ``retry_timeouts`` is part of a
        key: a finished analysis does not depend on them. A progress line follows every job that
        ends (how many of all are done, the stage's wall time so far, which are running), and one
        the stage's end (jobs, how many computed, wall time).
        """
        names = {job.name for job in jobs}
        unknown = sorted({job.after for job in jobs if job.after is not None} - names)
        if unknown:
            raise StageError(f"IQC jobs wait for {unknown}, which are not among the jobs")

        def retry(art: Artefact) -> str | None:
            value = art.value
            if value["status"] != "timeout":
                return None
            if retry_timeouts:
                return f"it timed out after {art.seconds:.1f} s (iqc.retry_timeouts is true)"
            if timeout_s is None or timeout_s > value["time_limit"]:
                return f"it timed out under iqc.timeout_s = {value['time_limit']} s, now {timeout_s}"
            return None

        done: dict[str, dict] = {}
        keys: dict[str, str] = {}
        looked_up: dict[str, tuple] = {}               # name -> (key, artefact or None), once each
        pending = sorted(jobs, key=lambda job: (-job.size, job.rank))
        start = time.perf_counter()
        with Children(workers, timeout_s) as children:
            while pending or children:
                for job in list(pending):
                    if job.after is not None:
                        if job.after not in done:
                            continue
                        if done[job.after]["status"] == "infeasible":
                            done[job.name] = {"gamma": None, "verified": False, "status": "infeasible",
                                              "lmi_dim": None, "seconds": 0.0,
                                              "message": f"implied by {job.after}: adding Delta_E only enlarges "
                                                         "the uncertainty set"}
                            log.info("stage %s: infeasible, implied by %s", job.name, job.after)
                            pending.remove(job)
                            continue
                    if job.name not in looked_up:
                        looked_up[job.name] = self.cache.lookup(job.name, job.settings, job.inputs, retry=retry)
                    key, art = looked_up[job.name]
                    if art is not None:
                        done[job.name] = art.value
                        self.entries[job.name] = art.entry()
                        pending.remove(job)
                    elif children.free():
                        log.info("stage %s: started", job.name)
                        keys[job.name] = key
                        children.start(job.name, job.compute)
                        pending.remove(job)
                for name, out, seconds in children.ended():
                    done[name] = self._analysis_outcome(name, keys[name], out, seconds, timeout_s)
                    running = ", ".join(children.running) or "none"
                    log.info("IQC stage: %d of %d done after %.1f s; running: %s", len(done), len(jobs),
                             time.perf_counter() - start, running)
        log.info("IQC stage: %d jobs (%d computed) in %.1f s of wall time, %d at a time", len(jobs), len(keys),
                 time.perf_counter() - start, workers)
        return {job.name: done[job.name] for job in jobs}

    def _analysis_outcome(self, name: str, key: str, out, seconds: float, timeout_s: float | None) -> dict:
        """The entry of an analysis that ended (``out`` from :meth:`pipeline.study.child.Child.poll`) or
        ran out of ``timeout_s`` (``out`` None); stored unless it failed (a timeout marked ``time_limited``).

        Raises
        ------
        StageError
            The result could not be stored: the message says what is kept, how to resume, and
            gives the result that was not stored.
        """
        if out is not None and out[0] == "error":
            message = f"stage {name} failed: the IQC analysis failed: {out[1]}"
            log.error("stage %s: failed: the IQC analysis failed: %s", name, out[1])
            return {"gamma": None, "verified": False, "status": "failed", "lmi_dim": None, "seconds": None,
                    "message": message}
        if out is None:
            log.warning("IQC analysis stopped after the time limit iqc.timeout_s = %s s", timeout_s)
            value = {"gamma": None, "verified": False, "status": "timeout", "lmi_dim": None,
                     "message": f"no result within iqc.timeout_s = {timeout_s} s", "seconds": seconds,
                     "time_limit": timeout_s}
        else:
            value = out[1]
        try:
            art = self.cache.save(name, key, value, seconds=seconds, time_limited=out is None)
        except CacheWriteError as exc:
            raise StageError(f"{exc}; the result of {name}, not stored: status {value['status']}, gamma = "
                             f"{value['gamma']}, verified = {value.get('verified')}") from exc
        log.info("stage %s: done in %.1f s", name, seconds)
        self.entries[name] = art.entry()
        return value
