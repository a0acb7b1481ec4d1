"""The stages of the case study, each cached on disk (:class:`pipeline.cache.StageCache`).

Stages, in data-flow order (each keyed by its settings and the keys of its inputs, so a changed
setting reruns exactly what depends on it; an interrupted run resumes from the last stored stage):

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
from pipeline.cache import StageCache
from pipeline.cases import Case, CoverageData, make_case, state_space_lft
from pipeline.config import StudyConfig
from pipeline.coverage_data import select_runs
from pipeline.report import _beta

log = logging.getLogger("lftgym.pipeline")


class StageError(LftgymError, RuntimeError):
    """A stage of the study failed; the message names the stage and the module that raised."""


def _origin(exc: BaseException) -> str:
    """The project module (file:line) where an exception was raised."""
    tb, where = exc.__traceback__, "unknown code"
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if any(part in name for part in ("/lftgym/", "/pipeline/", "/agents/")):
            where = f"{Path(name).parent.name}/{Path(name).name}:{tb.tb_lineno}"
        tb = tb.tb_next
    return where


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
        def timed():
            start = time.perf_counter()
            log.info("stage %s: started", name)
            value = compute()
            seconds = time.perf_counter() - start
            log.info("stage %s: done in %.1f s", name, seconds)
            return {"value": value, "seconds": seconds}

        try:
            art, key, hit = self.cache.run(name, settings, timed, inputs)
        except LftgymError as exc:
            raise StageError(f"stage {name} failed: {exc}") from exc
        except Exception as exc:  # noqa: BLE001 - name the stage and the piece that failed
            where = _origin(exc)
            raise StageError(f"stage {name} failed in {where}: {type(exc).__name__}: {exc}; the stages "
                             f"before it are stored, rerun to resume once it is fixed") from exc
        self.stages[name] = {"key": key, "from_cache": hit, "seconds": art["seconds"]}
        return art["value"], key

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

        selection_keys = ("L_v", "bins", "patience", "selection_variables")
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
        sel_settings = {"L_v": cfg.coverage.L_v, "bins": cfg.coverage.bins, "patience": cfg.coverage.patience,
                        "variables": list(variables), "order": "discrepancy"}
        sel, k_sel = self._stage("selection", sel_settings, lambda: self._select(cov, columns),
                                 {"coverage": k_cov, "lpv": k_lpv})
        runs = [cov.runs[i] for i in sel.indices]
        res["coverage"] = {**self._coverage_summary(cov, sel, runs, names), "selection_variables": list(variables)}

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

        eg = asdict(cfg.error_gain)
        eg_settings = {**case_key, **{k: v for k, v in eg.items() if k != "sandwich_budget"}}
        sandwich_settings = {**case_key, **{k: v for k, v in eg.items() if k not in ("budget", "monte_carlo")}}
        errors = {}
        for m in chosen:
            errors[m], _ = self._stage(f"error-m{m}", eg_settings,
                                       lambda m=m: self._error_gain(case, models[m]["env_model"]),
                                       {"model": models[m]["key"]})
        res["error_gain"] = errors
        sandwich, _ = self._stage("sandwich", sandwich_settings, lambda: self._sandwich(case))
        res["sandwich"] = sandwich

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
        return select_runs([u[:, columns] for u in cov.unit], cov.spreads, min_spread=c.L_v, bins=c.bins,
                           patience=c.patience)

    @staticmethod
    def _coverage_summary(cov: CoverageData, sel, runs, names) -> dict:
        unit = np.concatenate([cov.unit[i] for i in sel.indices]) if sel.indices else np.zeros((0, 1))
        return {"method": cov.method, "n_runs": len(cov.runs), "n_simulations": cov.n_simulations,
                "rejected": len(sel.rejected), "selected": list(sel.indices), "n_samples": int(sum(len(r) for r in runs)),
                "discrepancy": list(sel.discrepancy), "occupied_cells": sel.occupied_cells,
                "spreads": cov.spreads.tolist(), "curve": None if cov.curve is None else cov.curve.tolist(),
                "unit_samples": unit, "variables": list(names), **cov.extras}

    def _cfnn(self, lpv, W1, runs, m: int) -> dict:
        import torch
        from pipeline.cfnn import CFNN, PCAReduction
        from pipeline.lft import realize
        c = self.config.cfnn
        torch.set_num_threads(1)
        data = np.concatenate(runs, axis=0)
        net = CFNN(m=m, max_epochs=c.epochs, patience=c.patience, lr=c.lr, sigma_bar=c.sigma_bar,
                   batch_size=min(c.batch_size, max(1, int(data.shape[0] * (1 - c.val_fraction)) - 1)),
                   val_fraction=c.val_fraction, max_seconds=c.max_seconds, seed=c.seed).fit(lpv, W1, data)
        pca = PCAReduction(m=m, val_fraction=c.val_fraction, seed=c.seed).fit(lpv, W1, data)
        red = net.reduce(realize=False)
        lft = realize(red.lpv, dt=self.case.dt)
        pca_lft = realize(pca.reduce().lpv)
        return {"m": m, "train_loss": net.train_loss_, "val_loss": net.val_loss_,
                "pca_train_loss": pca.train_loss_, "pca_val_loss": pca.val_loss_, "delta_size": lft.size,
                "pca_delta_size": pca_lft.size, "epochs": len(net.history_) - 1, "best_epoch": net.best_epoch_,
                "seconds": net.seconds_, "history": net.history_,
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
                    "key": self.stages["lft"]["key"] + "-m0"}
        if m == l:
            lft = lfts["full"]
            of_z = lambda z: z @ W1.T  # noqa: E731  (rho = W1 z_bar, eq. (10))
            env_model = (lpv, _scheduling(of_z))
            key = self.stages["lft"]["key"] + f"-m{m}-" + self.stages["selection"]["key"]
        else:
            r = reduced[m]["reduced"]
            lft, enc = r["lft"], r["encoder"]
            of_z = enc
            env_model = (r["lpv"], _scheduling(enc))
            key = self.stages[f"cfnn-m{m}"]["key"]
        bounds = _trajectory_bounds(runs, of_z, lft.block_names, self.config.iqc.margin)
        return {"lft": lft, "env_model": env_model, "bounds": bounds, "key": key}

    def _run_agent(self, env, name: str, budget: int, seed: int) -> dict:
        import agents
        start = time.perf_counter()
        result = agents.make(name).run(env, budget, seed=seed)
        return {"best": result.best_objective, "curve": result.curve.tolist(), "n_simulations": result.n_simulations,
                "seconds": time.perf_counter() - start, "best_params": result.best_params.tolist()}

    def _error_gain(self, case: Case, env_model) -> dict:
        c = self.config.error_gain
        env = case.error_env(env_model, c)
        out = {"agent": c.agent, "budget": c.budget}
        agent = self._run_agent(env, c.agent, c.budget, c.seed)
        out.update(agent_bound=agent["best"], agent_curve=agent["curve"], agent_seconds=agent["seconds"],
                   agent_simulations=agent["n_simulations"])
        if c.monte_carlo:
            mc = self._run_agent(env, "monte-carlo", c.budget, c.seed)
            out.update(mc_bound=mc["best"], mc_curve=mc["curve"], mc_seconds=mc["seconds"],
                       mc_simulations=mc["n_simulations"])
        return out

    def _sandwich(self, case: Case) -> dict:
        c = self.config.error_gain
        res = self._run_agent(case.gain_env(c), c.agent, c.sandwich_budget, c.seed)
        return {"gain": res["best"], "curve": res["curve"], "seconds": res["seconds"], "agent": c.agent,
                "n_simulations": res["n_simulations"]}

    def _iqc_stages(self, case: Case, models: dict, analysed: list[int], errors: dict, settings: dict) -> dict:
        """The ``iqc-m<m>-<label>`` stages, up to ``iqc.workers`` analyses at once in child processes.

        The largest Delta starts first (the longest analyses). Cached stages are read; an analysis
        with Delta_E starts once the one without it has ended, and is recorded as infeasible without
        running when that one was (on theta_E = 0 the LMI with Delta_E bounds the one without from
        above). A failed analysis is reported, not stored.
        """
        c = self.config.iqc
        jobs = [(m, label) for m in analysed for label in ("nominal", "error")]
        done: dict = {}
        looked_up: dict = {}                           # job -> (key, from_cache, artefact), once each
        pending, running = sorted(jobs, key=lambda job: -models[job[0]]["lft"].size), {}
        try:
            while pending or running:
                for job in list(pending):
                    m, label = job
                    beta = _beta(errors[m])            # the larger of the agent and MC bounds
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
                            {"model": models[m]["key"]})
                    key, hit, art = looked_up[job]
                    if hit:
                        done[job] = art["value"]
                        self.stages[name] = {"key": key, "from_cache": True, "seconds": art["seconds"]}
                        pending.remove(job)
                    elif len(running) < c.workers:
                        log.info("stage %s: started", name)
                        b = beta if label == "error" else None
                        running[job] = (name, key, beta, _Child(lambda m=m, b=b: self._iqc(case, models[m], b)))
                        pending.remove(job)
                for job, (name, key, beta, child) in list(running.items()):
                    out = child.poll()
                    seconds = time.perf_counter() - child.start
                    if out is None and (c.timeout_s is None or seconds < c.timeout_s):
                        continue
                    child.stop()
                    del running[job]
                    done[job] = self._iqc_outcome(name, key, beta, out, seconds)
                if running:
                    time.sleep(0.2)
        finally:
            for *_, child in running.values():
                child.stop()
        return {job: done[job] for job in jobs}

    def _iqc_outcome(self, name: str, key: str, beta: float | None, out, seconds: float) -> dict:
        """The entry of an analysis that ended (``out`` from :meth:`_Child.poll`) or ran out of time
        (``out`` None); stored unless it failed."""
        c = self.config.iqc
        if out is not None and out[0] == "error":
            message = f"stage {name} failed: the IQC analysis failed: {out[1]}"
            log.error("%s", message)
            return {"gamma": None, "verified": False, "status": "failed", "lmi_dim": None, "seconds": None,
                    "message": message}
        if out is None:
            log.warning("IQC analysis stopped after the time limit iqc.timeout_s = %s s", c.timeout_s)
            value = {"gamma": None, "verified": False, "status": "timeout", "lmi_dim": None,
                     "message": f"no result within iqc.timeout_s = {c.timeout_s} s", "seconds": seconds, "beta": beta}
        else:
            value = out[1]
        self.cache.save(name, key, {"value": value, "seconds": seconds})
        log.info("stage %s: done in %.1f s", name, seconds)
        self.stages[name] = {"key": key, "from_cache": False, "seconds": seconds}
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
    return {"gamma": result.gamma, "verified": result.verified, "status": result.status,
            "message": result.message, "lmi_dim": result.lmi_dim}


def _child(fn, queue, parent: int) -> None:
    import os
    import threading

    def watchdog() -> None:           # end with the parent, also when it is killed without cleanup
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()
    try:
        queue.put(("ok", fn()))
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, which re-raises
        queue.put(("error", f"{type(exc).__name__} in {_origin(exc)}: {exc}"))


class _Child:
    """``fn()`` in a forked child process, polled without blocking."""

    def __init__(self, fn: Callable[[], dict]) -> None:
        import multiprocessing as mp
        import os
        ctx = mp.get_context("fork")
        self.queue = ctx.Queue()
        self.proc = ctx.Process(target=_child, args=(fn, self.queue, os.getpid()), daemon=True)
        self.start = time.perf_counter()
        self.proc.start()

    def poll(self) -> tuple[str, Any] | None:
        """``("ok", value)`` or ``("error", message)`` once it has ended, else None."""
        import queue as queues
        alive = self.proc.is_alive()
        try:
            return self.queue.get(timeout=0.0 if alive else 1.0)
        except queues.Empty:
            return None if alive else ("error", f"the child process ended without a result "
                                                f"(exit code {self.proc.exitcode}; out of memory?)")

    def stop(self) -> None:
        if self.proc.is_alive():
            self.proc.terminate()
        self.proc.join()


def _scheduling(of_z: Callable[[np.ndarray], np.ndarray]):
    """A scheduling map ``(x_bar, u_bar) -> parameters`` from a map of ``z_bar = [x_bar; u_bar]``."""
    return lambda x, u: of_z(np.concatenate([x, u], axis=-1))


def _trajectory_bounds(runs, of_z, names, margin: float) -> dict:
    """Range and largest increment of each parameter over the selected runs (SLTV descriptions).

    Increments are taken between consecutive in-envelope samples of a run, so a step across
    samples removed outside the envelope counts too (conservative).
    """
    lo = hi = rate = None
    for z in runs:
        if len(z) == 0:
            continue
        values = of_z(z)
        lo = values.min(axis=0) if lo is None else np.minimum(lo, values.min(axis=0))
        hi = values.max(axis=0) if hi is None else np.maximum(hi, values.max(axis=0))
        inc = np.abs(np.diff(values, axis=0)).max(axis=0) if len(values) > 1 else np.zeros(values.shape[1])
        rate = inc if rate is None else np.maximum(rate, inc)
    if lo is None:
        raise ConfigError("no coverage sample was selected; the parameter bounds cannot be taken from data")
    pad = margin * (hi - lo)
    return {n: {"range": [float(lo[i] - pad[i]), float(hi[i] + pad[i])], "rate": float(rate[i])}
            for i, n in enumerate(names)}
