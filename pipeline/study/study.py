"""The stages of the case study, each cached on disk (:class:`pipeline.study.cache.StageCache`).

Stages, in data-flow order (each keyed by its settings and the refs, key and content digest, of
its inputs, so a changed setting or a recomputed input reruns exactly what depends on it; an
interrupted run resumes from the last stored stage):

``linearize`` (trim, linearisation, ZOH, eq. (4)) -> ``pnlss`` (eqs. (5)-(6)) -> ``lpv`` (eq. (7))
-> ``lft`` (eq. (2)) -> ``coverage`` (falsification for uniform data, Section VI-2) ->
``selection`` (spread threshold L_v, greedy by MD discrepancy) -> ``cfnn-m<m>`` for each
reduced size (eqs. (10)-(13), PCA beside) -> choice of m by Delta size -> ``error-m<m>`` (the
Delta_E bound, eq. (14), agent and Monte Carlo at equal budget) and ``sandwich`` (the nonlinear
system's own gain) -> ``iqc-m<m>-nominal`` / ``iqc-m<m>-error`` (gamma without / with Delta_E;
``iqc.workers`` analyses at a time).

Every artefact records the seconds it took to compute, so a run served from the cache still
reports the original times. A log of what ran is written to ``<out>/study.log``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from lftgym.errors import ConfigError, LftgymError
from lftgym.linearize import linearize
from lftgym.systems.small import SmallSystem
from pipeline.study.cache import Artefact, CacheWriteError, StageCache
from pipeline.study.cases import Case, CoverageData, make_case, state_space_lft
from pipeline.study.config import StudyConfig
from pipeline.study.child import Children, origin
from pipeline.coverage_data import default_min_spread, ranges_and_increments, select_runs, sltv_bounds
from pipeline.study.results import delta_e_bound

log = logging.getLogger("lftgym.pipeline")


class StageError(LftgymError, RuntimeError):
    """A stage of the study failed; the message names the stage and the module that raised."""


class Study:
    """Runs the stages of one configuration into an output folder.

    Parameters
    ----------
    config : StudyConfig
    out : path
        Output folder: ``cache/`` (stage artefacts), ``study.log``, the report files.
    small : SmallSystem, optional
        Run the small-system case on this system instead of ``config.system.name``.

    Attributes
    ----------
    stages : dict
        Per stage run: ``{"key", "from_cache", "seconds"}`` (seconds of the original computation).
    """

    def __init__(self, config: StudyConfig, out: str | Path, *, small: SmallSystem | None = None) -> None:
        self.config = config
        self.out = Path(out)
        self.cache = StageCache(self.out / "cache")          # raises ConfigError if not writable
        self.small = small
        self.stages: dict[str, dict[str, Any]] = {}

    # ------------------------------------------------------------------ plumbing
    def _stage(self, name: str, settings: Any, compute: Callable[[], Any],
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
        self.stages[name] = art.entry()
        return art.value, art.ref

    # ------------------------------------------------------------------ stages
    def run(self) -> dict[str, Any]:
        """Run every stage (from the cache where possible); return the results for the report.

        What ran is appended to ``<out>/study.log`` (stage starts, ends, cache hits, warnings).
        """
        handler = logging.FileHandler(self.out / "study.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        previous = log.level
        log.setLevel(min(previous or logging.INFO, logging.INFO))
        log.addHandler(handler)
        try:
            log.info("study started: %s", self.out)
            results = self._run()
            log.info("study finished")
            return results
        finally:
            log.removeHandler(handler)
            handler.close()
            log.setLevel(previous)

    def _run(self) -> dict[str, Any]:
        cfg = self.config
        case = make_case(cfg, self.small)
        self.case = case
        log.info("system %s, dt = %g s, envelope %s", case.name, case.dt, case.envelope)
        res: dict[str, Any] = {"system": case.name, "dt": case.dt}
        case_key = {"case": case.settings()}

        lin, k_lin = self._stage("linearize", case_key, lambda: self._linearize(case))
        res["linearize"] = lin

        pn, k_pn = self._stage("pnlss", {**case_key, **asdict(cfg.pnlss)}, lambda: self._pnlss(case),
                               {"linearize": k_lin})
        res["pnlss"] = {k: v for k, v in pn.items() if k != "model"}

        order = case.default_order if cfg.lpv.order is None else cfg.lpv.order
        fac, k_lpv = self._stage("lpv", {"order": order}, lambda: self._lpv(pn["model"], order),
                                 {"pnlss": k_pn})
        lpv, W1 = fac["lpv"], fac["W1"]
        res["lpv"] = {"params": list(lpv.param_names), "order": list(fac["order"]), "terms": len(lpv.exponents),
                      "degree": lpv.degree}

        lfts, k_lft = self._stage("lft", {"local_passes": cfg.lpv.local_passes, "dt": case.dt},
                                  lambda: self._lft(pn["model"], lpv, case.dt), {"lpv": k_lpv})
        res["lft"] = {"block_sizes": lfts["full"].block_sizes, "delta_size": lfts["full"].size}
        l = lpv.n_params

        selection_keys = ("L_v", "L_v_fraction", "selection", "bins", "patience", "md_samples",
                          "selection_variables")
        search = {k: v for k, v in asdict(cfg.coverage).items() if k not in selection_keys}
        cov, k_cov = self._stage("coverage", {**case_key, **search}, lambda: case.coverage(cfg.coverage))
        names = case.envelope.names
        variables = cfg.coverage.selection_variables
        if variables is None:
            variables = [p for p in lpv.param_names if p in names] or list(names)
        unknown = [v for v in variables if v not in names]
        if unknown:
            raise ConfigError(f"coverage.selection_variables {unknown} are not envelope variables {list(names)}")
        columns = [names.index(v) for v in variables]
        sel_settings = {**{k: getattr(cfg.coverage, k) for k in selection_keys[:-1]}, "variables": list(variables)}
        sel, k_sel = self._stage("selection", sel_settings, lambda: self._select(cov, columns),
                                 {"coverage": k_cov, "lpv": k_lpv})
        runs = cov.subset(sel.indices)
        res["coverage"] = {**self._coverage_summary(cov, sel, names, variables, case),
                           "selection_variables": list(variables)}
        log.info("coverage: %d of %d runs selected (%d samples, %d rejected with V < L_v = %.4g); "
                 "range fractions %s", len(sel.indices), len(cov.runs), res["coverage"]["n_samples"],
                 len(sel.rejected), sel.min_spread,
                 ", ".join(f"{v} {f:.2f}" for v, f in res["coverage"]["range_fraction"].items()))
        for v, check in res["coverage"]["rate_check"].items():
            log.info("rate check %s: max |increment| per step %.4g, kinematic %s", v, check["rate"],
                     ", ".join(f"{k} {x:.4g}" for k, x in check.items() if k != "rate"))

        # CFNN reductions m = l-1 .. 1 (or the configured ones), PCA beside.
        ms = list(range(l - 1, 0, -1)) if cfg.cfnn.ms is None else sorted(set(cfg.cfnn.ms), reverse=True)
        bad = [m for m in ms if not 1 <= m < l]
        if bad:
            raise ConfigError(f"cfnn.ms {bad} must satisfy 1 <= m < l = {l}")
        reduced: dict[int, dict] = {}
        for m in ms:
            reduced[m], _ = self._stage(f"cfnn-m{m}", {"m": m, **asdict(cfg.cfnn)},
                                        lambda m=m: self._cfnn(lpv, W1, runs, m),
                                        {"lpv": k_lpv, "selection": k_sel})
        res["cfnn"] = [{k: v for k, v in r.items() if k != "reduced"} for r in reduced.values()]
        if not ms:
            log.info("no CFNN reduction: the LPV system has l = %d parameter(s)", l)

        chosen = self._choose(lfts["full"].size, reduced, l)
        res["choice"] = {"full_delta_size": lfts["full"].size, "chosen": chosen,
                         "rule": asdict(cfg.choice)}
        log.info("chosen m: %s", chosen)

        # Models of each chosen m: EOM/system LFT, error-env model, parameter descriptions.
        models = {}
        for m in chosen:
            models[m] = self._model(m, l, lpv, W1, lfts, reduced, runs)

        eg = {k: v for k, v in asdict(cfg.error_gain).items() if k != "workers"}
        eg_settings = {**case_key, **{k: v for k, v in eg.items() if k != "sandwich_budget"}}
        sandwich_settings = {**case_key, **{k: v for k, v in eg.items() if k not in ("budget", "monte_carlo", "pairs")}}
        searches = {f"error-m{m}": ({**eg_settings, "bounds": models[m]["bounds"]},
                                    lambda m=m: self._error_gain(case, models[m]), {"model": models[m]["key"]})
                    for m in chosen}
        searches["sandwich"] = (sandwich_settings, lambda: self._sandwich(case), None)
        found = self._parallel_stages(searches, cfg.error_gain.workers)
        errors = {m: found[f"error-m{m}"] for m in chosen}
        res["error_gain"] = errors
        res["sandwich"] = found["sandwich"]
        disturbance, _ = self._stage("disturbance", case_key, case.disturbance)
        if disturbance is not None:
            res["disturbance"] = disturbance
            log.info("linear loop H-inf norm per input group (normalised d; physical units before): %s",
                     ", ".join(f"{g} {v:.4g} ({disturbance['hinf_by_group_physical'][g]:.4g})"
                               for g, v in disturbance["hinf_by_group"].items()))

        iqc_settings = {**case_key, **{k: v for k, v in asdict(cfg.iqc).items() if k not in ("ms", "workers")}}
        analysed = [m for m in chosen if cfg.iqc.ms is None or m in cfg.iqc.ms]
        iqc = self._iqc_stages(case, models, analysed, errors, iqc_settings)
        res["iqc"] = {f"{m}-{label}": v for (m, label), v in iqc.items()}
        res["models"] = {m: {"delta_size": models[m]["lft"].size, "block_sizes": models[m]["lft"].block_sizes,
                             "bounds": models[m]["bounds"]} for m in chosen}
        res["stages"] = self.stages
        return res

    # ------------------------------------------------------------------ computations
    @staticmethod
    def _linearize(case: Case) -> dict:
        lin = linearize(case.system, case.x0, case.u0).discretize(case.dt)
        poles = lin.poles
        return {"n": case.system.n, "nu": case.system.nu, "spectral_radius": float(np.max(np.abs(poles))),
                "stable": bool(lin.is_stable())}

    def _pnlss(self, case: Case) -> dict:
        from pipeline.pnlss import PNLSS
        c = self.config.pnlss
        est = PNLSS(dt=case.dt, degree=c.degree, n_samples=c.samples, seed=c.seed, sigma=c.sigma,
                    sample=c.sample).fit(case.system, case.envelope, case.x0, case.u0)
        return {"model": est.model_, "report": [asdict(r) for r in est.report_], "timings": dict(est.timings_),
                "substeps": est.substeps_}

    @staticmethod
    def _lpv(model, order) -> dict:
        from pipeline.lpv import LPVFactorization
        fac = LPVFactorization(order=order).fit(model)
        return {"lpv": fac.lpv_, "W1": fac.scheduling_matrix_, "order": fac.order_}

    def _lft(self, model, lpv, dt: float) -> dict:
        from pipeline.lft import naive_size, realize
        full = realize(lpv, dt=dt, local_passes=self.config.lpv.local_passes)
        linear = state_space_lft(model.nominal, model.nx, model.nu, dt)
        return {"full": full, "linear": linear, "naive_size": naive_size(lpv)}

    def _select(self, cov: CoverageData, columns: list[int]):
        c = self.config.coverage
        min_spread = default_min_spread(cov.uniform_spread, c.L_v_fraction) if c.L_v is None else c.L_v
        return select_runs([u[:, columns] for u in cov.unit], cov.spreads, min_spread=min_spread,
                           method=c.selection, bins=c.bins, patience=c.patience, md_samples=c.md_samples)

    @staticmethod
    def _coverage_summary(cov: CoverageData, sel, names, variables, case: Case) -> dict:
        """The ``coverage`` entry of the results: database, selection, spans and the rate check.

        ``range_fraction``: per selection variable, the share of the envelope's range that the
        selected samples span (``max - min`` of the normalised samples). ``rate_check`` (systems
        with states ``p`` and ``phi``, the UAS): the largest increment of ``phi`` per sample over
        consecutive samples of the selected runs beside its kinematic counterparts, ``max |p| dt``
        and ``max |phi_dot| dt`` with ``phi_dot = p + (q sin phi + r cos phi) tan theta``.
        """
        unit = np.concatenate([cov.unit[i] for i in sel.indices]) if sel.indices else np.zeros((0, len(names)))
        span = np.ptp(unit, axis=0) if len(unit) else np.zeros(len(names))
        selected = cov.subset(sel.indices)
        states = list(case.system.state_names)
        rate_check = {}
        if {"p", "q", "r", "phi", "theta"} <= set(states) and selected.runs:
            z = np.concatenate(selected.runs)
            ip, iq, ir, iphi, ith = (states.index(v) for v in ("p", "q", "r", "phi", "theta"))
            x = z + np.concatenate([case.x0, case.u0])
            euler = x[:, ip] + (x[:, iq] * np.sin(x[:, iphi]) + x[:, ir] * np.cos(x[:, iphi])) * np.tan(x[:, ith])
            rate = ranges_and_increments([run[:, [iphi]] for run in selected.runs], selected.steps)[2]
            rate_check["phi"] = {"rate": float(rate[0]),
                                 "p_max_dt": float(np.abs(x[:, ip]).max() * case.dt),
                                 "phi_dot_max_dt": float(np.abs(euler).max() * case.dt)}
        return {"method": cov.method, "n_runs": len(cov.runs), "n_simulations": cov.n_simulations,
                "rejected": len(sel.rejected), "L_v": sel.min_spread, "uniform_spread": cov.uniform_spread,
                "selection": sel.method, "selected": list(sel.indices), "n_runs_selected": len(sel.indices),
                "n_samples": int(sum(len(r) for r in selected.runs)),
                "range_fraction": {v: float(span[names.index(v)]) for v in variables},
                "rate_check": rate_check, "discrepancy": list(sel.discrepancy), "md_stride": sel.stride,
                "occupied_cells": sel.occupied_cells,
                "spreads": cov.spreads.tolist(), "curve": None if cov.curve is None else cov.curve.tolist(),
                "unit_samples": unit, "variables": list(names), **cov.extras}

    def _cfnn(self, lpv, W1, runs: CoverageData, m: int) -> dict:
        """CFNN (trim-exact, early stopping on held-out runs) and PCA reductions to m parameters."""
        import torch
        from pipeline.cfnn import CFNN, PCAReduction
        from pipeline.lft import realize
        c = self.config.cfnn
        torch.set_num_threads(1)
        data = np.concatenate(runs.runs, axis=0)
        groups = np.repeat(np.arange(len(runs.runs)), [len(r) for r in runs.runs])
        net = CFNN(m=m, max_epochs=c.epochs, patience=c.patience, lr=c.lr, sigma_bar=c.sigma_bar,
                   batch_size=min(c.batch_size, max(1, int(data.shape[0] * (1 - c.val_fraction)) - 1)),
                   val_fraction=c.val_fraction, max_seconds=c.max_seconds, seed=c.seed
                   ).fit(lpv, W1, data, groups=groups)
        log.info("cfnn m=%d: stopped %s after %d epochs (best %d), validation on held-out %s", m,
                 net.stopped_, len(net.history_) - 1, net.best_epoch_, net.split_)
        pca = PCAReduction(m=m, val_fraction=c.val_fraction, seed=c.seed).fit(lpv, W1, data, groups=groups)
        red = net.reduce(realize=False)
        lft = realize(red.lpv, dt=self.case.dt)
        pca_lft = realize(pca.reduce().lpv)
        return {"m": m, "train_loss": net.train_loss_, "val_loss": net.val_loss_,
                "pca_train_loss": pca.train_loss_, "pca_val_loss": pca.val_loss_, "delta_size": lft.size,
                "pca_delta_size": pca_lft.size, "epochs": len(net.history_) - 1, "best_epoch": net.best_epoch_,
                "stopped": net.stopped_, "validation": net.split_, "seconds": net.seconds_, "history": net.history_,
                "reduced": {"lpv": red.lpv, "encoder": red.encoder, "lft": lft}}

    def _choose(self, full_size: int, reduced: dict, l: int) -> list[int]:
        c = self.config.choice
        keep = {m for m, r in reduced.items() if r["delta_size"] <= c.max_ratio * full_size}
        keep |= {m for m in c.extra if m in reduced}
        if c.include_linear:
            keep.add(0)
        if c.include_full:
            keep.add(l)
        return sorted(keep)

    def _model(self, m: int, l: int, lpv, W1, lfts, reduced, runs) -> dict:
        """LFT, error-env model and SLTV data bounds of the model with m parameters."""
        if m == 0:
            return {"lft": lfts["linear"], "env_model": "linear", "bounds": {},
                    "key": self.stages["lft"]["ref"] + "-m0"}
        if m == l:
            lft = lfts["full"]
            of_z = lambda z: z @ W1.T  # noqa: E731  (rho = W1 z_bar, eq. (10))
            env_model = (lpv, _scheduling(of_z))
            key = self.stages["lft"]["ref"] + f"-m{m}-" + self.stages["selection"]["ref"]
        else:
            r = reduced[m]["reduced"]
            lft, enc = r["lft"], r["encoder"]
            of_z = enc
            env_model = (r["lpv"], _scheduling(enc))
            key = self.stages[f"cfnn-m{m}"]["ref"]
        bounds = sltv_bounds(runs, of_z, lft.block_names, self.config.iqc.margin)
        return {"lft": lft, "env_model": env_model, "bounds": bounds, "key": key}

    def _run_agent(self, env, name: str, budget: int, seed: int, model=None) -> dict:
        """One falsification run: best (over valid prefixes), curve, and the runs cut short by reason.

        With a linear ``model`` of the env's map, the agent starts from the model's worst case
        (``agents.make("seeded", agent=name, model=model)``)."""
        import agents
        start = time.perf_counter()
        agent = agents.make(name) if model is None else agents.make("seeded", agent=name, model=model)
        result = agent.run(env, budget, seed=seed)
        reasons = [e.info.get("invalid") for e in result.evaluations if e.info.get("kind") != "adjoint"]
        invalid = {r: sum(x == r for x in reasons) for r in ("left_envelope", "scheduling", "diverged")}
        return {"best": result.best_objective, "curve": result.curve.tolist(), "n_simulations": result.n_simulations,
                "seconds": time.perf_counter() - start, "best_params": result.best_params.tolist(),
                "invalid": {"total": sum(invalid.values()), **invalid}}

    def _error_gain(self, case: Case, model: dict) -> dict:
        """The Delta_E bound of each error pair (``error_gain.pairs``): agent and Monte Carlo.

        A run whose model scheduling leaves the SLTV bounds given to the IQC (``model["bounds"]``)
        counts only up to there, as one that leaves the envelope. A case with one pair (the small
        systems: no other subsystems) reports it under every kind asked for.
        """
        c = self.config.error_gain
        bounds = model["bounds"]
        limits = (np.array([b["range"][0] for b in bounds.values()]),
                  np.array([b["range"][1] for b in bounds.values()])) if bounds else None
        out: dict[str, dict] = {}
        seed_model = case.seed_model() if c.model_seed else None
        for kind in [k for k in ("iqc", "eom") if k in c.pairs]:          # iqc first: eom may repeat it
            if kind not in case.pair_kinds:
                out[kind] = {**out[case.pair_kinds[0]], "same_as": case.pair_kinds[0]}
                continue
            env = case.error_env(model["env_model"], c, kind=kind, scheduling_bounds=limits)
            entry = {"agent": c.agent, "model_seed": c.model_seed, "budget": c.budget,
                     "horizon_s": env.horizon * case.dt}
            for prefix, name in (("agent", c.agent), ("mc", "monte-carlo" if c.monte_carlo else None)):
                if name is None:
                    continue
                run = self._run_agent(env, name, c.budget, c.seed, seed_model if prefix == "agent" else None)
                entry.update({f"{prefix}_bound": run["best"], f"{prefix}_curve": run["curve"],
                              f"{prefix}_seconds": run["seconds"], f"{prefix}_simulations": run["n_simulations"],
                              f"{prefix}_invalid": run["invalid"]})
                log.info("error pair %s, %s: bound %.4g (%d of %d runs cut short at the edge of H or of the "
                         "scheduling bounds)", kind, name, run["best"], run["invalid"]["total"], run["n_simulations"])
            out[kind] = entry
        return out

    def _sandwich(self, case: Case) -> dict:
        """The falsified lower bound of the nonlinear loop's own gain from d to its output."""
        c = self.config.error_gain
        env = case.gain_env(c)
        res = self._run_agent(env, c.agent, c.sandwich_budget, c.seed, case.seed_model() if c.model_seed else None)
        return {"gain": res["best"], "curve": res["curve"], "seconds": res["seconds"], "agent": c.agent,
                "model_seed": c.model_seed,
                "n_simulations": res["n_simulations"], "invalid": res["invalid"],
                "horizon_s": env.horizon * case.dt}

    def _parallel_stages(self, stages: dict[str, tuple], workers: int) -> dict[str, Any]:
        """Independent stages ``name -> (settings, compute, inputs)``, up to ``workers`` at once.

        Cached stages are read; the others run in forked child processes (one BLAS thread each
        unless the user set one, see :mod:`pipeline.study.child`) and are stored as they end. A failure stops the
        others and raises :class:`StageError` (the stages stored so far are kept). Returns
        ``name -> value``.
        """
        values: dict[str, Any] = {}
        pending = []
        for name, (settings, compute, inputs) in stages.items():
            key, art = self.cache.lookup(name, settings, inputs)
            if art is not None:
                values[name] = art.value
                self.stages[name] = art.entry()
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
                    self.stages[name] = art.entry()
        return values

    def _iqc_stages(self, case: Case, models: dict, analysed: list[int], errors: dict, settings: dict) -> dict:
        """The ``iqc-m<m>-<label>`` stages, up to ``iqc.workers`` analyses at once in child processes.

        The largest Delta starts first (the longest analyses). Cached stages are read; an analysis
        with Delta_E starts once the one without it has ended, and is recorded as infeasible without
        running when that one was (on theta_E = 0 the LMI with Delta_E bounds the one without from
        above). A failed analysis is reported (its entry, the log), not stored: the next run tries it
        again. A timeout is stored with status "timeout", marked ``time_limited``, and analysed again
        by the next run unless ``iqc.retry_timeouts`` is false and its limit was not raised since.
        Neither ``iqc.timeout_s`` nor ``iqc.retry_timeouts`` is part of the key: a finished analysis
        does not depend on them.
        """
        c = self.config.iqc
        settings = {k: v for k, v in settings.items() if k not in ("timeout_s", "retry_timeouts")}

        def retry(art: Artefact) -> str | None:
            value = art.value
            if value["status"] != "timeout":
                return None
            if c.retry_timeouts:
                return f"it timed out after {art.seconds:.1f} s (iqc.retry_timeouts is true)"
            if c.timeout_s is None or c.timeout_s > value["time_limit"]:
                return f"it timed out under iqc.timeout_s = {value['time_limit']} s, now {c.timeout_s}"
            return None

        jobs = [(m, label) for m in analysed for label in ("nominal", "error")]
        done: dict = {}
        looked_up: dict = {}                           # job -> (key, artefact or None), once each
        pending = sorted(jobs, key=lambda job: -models[job[0]]["lft"].size)
        with Children(c.workers, c.timeout_s) as children:
            while pending or children:
                for job in list(pending):
                    m, label = job
                    beta = delta_e_bound(errors[m])   # the larger of the agent and MC bounds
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
                            {"model": models[m]["key"]}, retry=retry)
                    key, art = looked_up[job]
                    if art is not None:
                        done[job] = art.value
                        self.stages[name] = art.entry()
                        pending.remove(job)
                    elif children.free():
                        log.info("stage %s: started", name)
                        b = beta if label == "error" else None
                        children.start((job, name, key, beta), lambda m=m, b=b: self._iqc(case, models[m], b))
                        pending.remove(job)
                for (job, name, key, beta), out, seconds in children.ended():
                    done[job] = self._iqc_outcome(name, key, beta, out, seconds)
        return {job: done[job] for job in jobs}

    def _iqc_outcome(self, name: str, key: str, beta: float | None, out, seconds: float) -> dict:
        """The entry of an analysis that ended (``out`` from :meth:`pipeline.study.child.Child.poll`) or ran out of time
        (``out`` None); stored unless it failed (a timeout marked ``time_limited``).

        Raises
        ------
        StageError
            The result could not be stored: the message says what is kept, how to resume, and
            gives the result that was not stored.
        """
        c = self.config.iqc
        if out is not None and out[0] == "error":
            message = f"stage {name} failed: the IQC analysis failed: {out[1]}"
            log.error("stage %s: failed: the IQC analysis failed: %s", name, out[1])
            return {"gamma": None, "verified": False, "status": "failed", "lmi_dim": None, "seconds": None,
                    "message": message}
        if out is None:
            log.warning("IQC analysis stopped after the time limit iqc.timeout_s = %s s", c.timeout_s)
            value = {"gamma": None, "verified": False, "status": "timeout", "lmi_dim": None,
                     "message": f"no result within iqc.timeout_s = {c.timeout_s} s", "seconds": seconds, "beta": beta,
                     "time_limit": c.timeout_s}
        else:
            value = out[1]
        try:
            art = self.cache.save(name, key, value, seconds=seconds, time_limited=out is None)
        except CacheWriteError as exc:
            raise StageError(f"{exc}; the result of {name}, not stored: status {value['status']}, gamma = "
                             f"{value['gamma']}, verified = {value['verified']}") from exc
        log.info("stage %s: done in %.1f s", name, seconds)
        self.stages[name] = art.entry()
        return value

    def _iqc(self, case: Case, model: dict, beta: float | None) -> dict:
        """One analysis (run in a child process by :meth:`_iqc_stages`)."""
        from pipeline.interconnect import add_error_block
        from pipeline.iqc import SLTV, BandedWhite, L2Gain, NormBounded, analyze
        c = self.config.iqc
        closed = case.closed_loop(model["lft"])
        unc = {}
        for name, b in model["bounds"].items():
            rate = b["rate"] if c.rate_bounds else None
            unc[name] = SLTV(tuple(b["range"]), rate=rate, basis_length=c.basis_length, pole=c.pole)
        lft = closed
        if beta is not None:
            lft = add_error_block(closed, "E")
            unc["E"] = NormBounded(beta, nonlinear=c.nonlinear_error, shape=(closed.ny, closed.nu))
        signals = [BandedWhite(channels=case.white_channels, omega=c.omega, poles=tuple(c.poles))] \
            if c.banded_white and case.white_channels else []
        start = time.perf_counter()
        outcome = _iqc_summary(analyze(lft, unc, L2Gain(), solver=c.solver, signals=signals, method=c.method,
                                       grid=c.grid, max_rounds=c.max_rounds, eps=c.eps))
        return {**outcome, "seconds": time.perf_counter() - start, "beta": beta, "delta_size": lft.size,
                "n_states": lft.nx}


def _iqc_summary(result) -> dict:
    from pipeline.iqc.whole_circle import BACKOFF_LIMIT
    return {"gamma": result.gamma, "verified": result.verified, "status": result.status,
            "message": result.message, "lmi_dim": result.lmi_dim, "gamma_grid": result.gamma_solver,
            "backoff": result.backoff,
            "above_grid_solution": result.verified and result.backoff > BACKOFF_LIMIT}


def _scheduling(of_z: Callable[[np.ndarray], np.ndarray]):
    """A scheduling map ``(x_bar, u_bar) -> parameters`` from a map of ``z_bar = [x_bar; u_bar]``."""
    return lambda x, u: of_z(np.concatenate([x, u], axis=-1))
