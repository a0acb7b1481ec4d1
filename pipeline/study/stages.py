"""The stages of one study run: each computed once and stored, or read back from the cache
(:class:`pipeline.study.cache.StageCache`), alone or side by side in child processes.

:meth:`Stages.run` runs a stage in this process; :meth:`Stages.run_side_by_side` runs independent
stages (the falsification searches) up to a number at once, each in a forked child
(:mod:`pipeline.study.child`); :meth:`Stages.run_analyses` schedules the IQC analyses, with and
without Delta_E, under a time limit. Every stage run is recorded in :attr:`Stages.entries` (key,
ref, whether it came from the cache, the seconds of its original computation).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from lftgym.errors import LftgymError
from pipeline.study.cache import Artefact, CacheWriteError, StageCache
from pipeline.study.child import Children, origin

log = logging.getLogger("lftgym.pipeline")


class StageError(LftgymError, RuntimeError):
    """A stage of the study failed; the message names the stage and the module that raised."""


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

        Cached stages are read; the others run in forked child processes (one BLAS thread each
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

    def run_analyses(self, analysed: list[int], analyse: Callable[[int, float | None], dict], *,
                     sizes: dict[int, int], betas: dict[int, float], model_keys: dict[int, str], settings: dict,
                     workers: int, timeout_s: float | None, retry_timeouts: bool) -> dict:
        """The ``iqc-m<m>-<label>`` stages, up to ``workers`` (``iqc.workers``) analyses at once in child
        processes: ``analyse(m, beta)`` without Delta_E (label "nominal", ``beta`` None) and with it
        ("error", ``betas[m]``), each keyed by ``settings``, beta and ``model_keys[m]``.

        The largest Delta starts first (the longest analyses). Cached stages are read; an analysis
        with Delta_E starts once the one without it has ended, and is recorded as infeasible without
        running when that one was (on theta_E = 0 the LMI with Delta_E bounds the one without from
        above). A failed analysis is reported (its entry, the log), not stored: the next run tries it
        again. A timeout is stored with status "timeout", marked ``time_limited``, and analysed again
        by the next run unless ``iqc.retry_timeouts`` is false and its limit was not raised since.
        Neither ``iqc.timeout_s`` nor ``iqc.retry_timeouts`` is part of the key: a finished analysis
        does not depend on them.
        """
        settings = {k: v for k, v in settings.items() if k not in ("timeout_s", "retry_timeouts")}

        def retry(art: Artefact) -> str | None:
            value = art.value
            if value["status"] != "timeout":
                return None
            if retry_timeouts:
                return f"it timed out after {art.seconds:.1f} s (iqc.retry_timeouts is true)"
            if timeout_s is None or timeout_s > value["time_limit"]:
                return f"it timed out under iqc.timeout_s = {value['time_limit']} s, now {timeout_s}"
            return None

        jobs = [(m, label) for m in analysed for label in ("nominal", "error")]
        done: dict = {}
        looked_up: dict = {}                           # job -> (key, artefact or None), once each
        pending = sorted(jobs, key=lambda job: -sizes[job[0]])
        with Children(workers, timeout_s) as children:
            while pending or children:
                for job in list(pending):
                    m, label = job
                    beta = betas[m]
                    name = f"iqc-m{m}-{label}"
                    if label == "error":
                        if (m, "nominal") not in done:
                            continue
                        if done[(m, "nominal")]["status"] == "infeasible":
                            done[job] = {"gamma": None, "verified": False, "status": "infeasible", "lmi_dim": None,
                                         "seconds": 0.0, "beta": beta, "message": "implied by the analysis "
                                         "without Delta_E: adding Delta_E only enlarges the uncertainty set"}
                            log.info("stage %s: infeasible, implied by iqc-m%s-nominal", name, m)
                            pending.remove(job)
                            continue
                    if job not in looked_up:
                        looked_up[job] = self.cache.lookup(
                            name, {**settings, "beta": beta if label == "error" else None},
                            {"model": model_keys[m]}, retry=retry)
                    key, art = looked_up[job]
                    if art is not None:
                        done[job] = art.value
                        self.entries[name] = art.entry()
                        pending.remove(job)
                    elif children.free():
                        log.info("stage %s: started", name)
                        b = beta if label == "error" else None
                        children.start((job, name, key, beta), lambda m=m, b=b: analyse(m, b))
                        pending.remove(job)
                for (job, name, key, beta), out, seconds in children.ended():
                    done[job] = self._analysis_outcome(name, key, beta, out, seconds, timeout_s)
        return {job: done[job] for job in jobs}

    def _analysis_outcome(self, name: str, key: str, beta: float | None, out, seconds: float,
                          timeout_s: float | None) -> dict:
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
                     "message": f"no result within iqc.timeout_s = {timeout_s} s", "seconds": seconds, "beta": beta,
                     "time_limit": timeout_s}
        else:
            value = out[1]
        try:
            art = self.cache.save(name, key, value, seconds=seconds, time_limited=out is None)
        except CacheWriteError as exc:
            raise StageError(f"{exc}; the result of {name}, not stored: status {value['status']}, gamma = "
                             f"{value['gamma']}, verified = {value['verified']}") from exc
        log.info("stage %s: done in %.1f s", name, seconds)
        self.entries[name] = art.entry()
        return value
