"""The stages of the case study, each cached on disk (:class:`pipeline.study.cache.StageCache`).

Stages, in data-flow order (each keyed by its settings and the refs, key and content digest, of
its inputs, so a changed setting or a recomputed input reruns exactly what depends on it; an
interrupted run resumes from the last stored stage):

``linearize`` (trim, linearisation, ZOH, eq. (4)) -> ``pnlss`` (eqs. (5)-(6)) -> ``lpv`` (eq. (7))
-> ``lft`` (eq. (2)) -> ``coverage`` (falsification for uniform data, Section VI-2) ->
``selection`` (spread threshold L_v, greedy by MD discrepancy) -> ``cfnn-m<m>`` for each
reduced size (eqs. (10)-(13), PCA beside) -> choice of m by Delta size -> ``error-m<m>`` (the
Delta_E bound, eq. (14), agent and Monte Carlo at equal budget) and ``sandwich`` (the nonlinear
system's own gain) -> the IQC stage: ``iqc-m<m>-nominal`` (gamma without Delta_E), ``iqc-m<m>-eom``
and ``iqc-m<m>-iqc`` (with the eom and the iqc pair's bound, ``iqc.delta_e``), ``frozen-m<m>`` (the
frozen-parameter lower bound beside them) and, with ``iqc.box_scales``, ``iqc-m<m>-nominal-box<s>`` and
``frozen-m<m>-box<s>`` on the scaled SLTV boxes; ``iqc.workers`` jobs at a time.

The study wires the steps of :mod:`pipeline` into those stages (:meth:`Study._run`, top to bottom
in the paper's order); what a stage computes lives with its step, how stages are cached and run
side by side in :mod:`pipeline.study.stages`.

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

from lftgym.backend import array_namespace
from lftgym.errors import ConfigError
from lftgym.linearize import linearize
from lftgym.systems.small import SmallSystem
from pipeline.coverage_data import (CoverageData, coverage_summary, default_min_spread, scale_bounds, select_runs,
                                    sltv_bounds)
from pipeline.error_gain import error_bounds, sandwich_gain, scheduling_limits
from pipeline.study.cache import StageCache
from pipeline.study.cases import Case, make_case, state_space_lft
from pipeline.study.config import StudyConfig
from pipeline.study.results import bound, with_lower_bound
from pipeline.study.stages import Analysis, Stages
from pipeline.study.validation import validate

log = logging.getLogger("lftgym.pipeline")


#: what the CFNN stage computes, part of its cache key: a stage stored before the CFNN started
#: exactly at PCA (the linear path, pipeline.cfnn.network) is recomputed, not served
CFNN_METHOD = "linear path, exact PCA start"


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
    runner : Stages
        Runs the stages on the cache folder (:mod:`pipeline.study.stages`).
    stages : dict
        Per stage run: ``{"key", "from_cache", "seconds"}`` (seconds of the original computation).
    """

    def __init__(self, config: StudyConfig, out: str | Path, *, small: SmallSystem | None = None) -> None:
        validate(config)                                     # every setting, before anything runs
        self.config = config
        self.out = Path(out)
        self.cache = StageCache(self.out / "cache")          # raises ConfigError if not writable
        self.small = small
        self.runner = Stages(self.cache)
        self.stages: dict[str, dict[str, Any]] = self.runner.entries

    # ------------------------------------------------------------------ the data flow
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

        lin, k_lin = self.runner.run("linearize", case_key, lambda: self._linearize(case))
        res["linearize"] = lin

        pn, k_pn = self.runner.run("pnlss", {**case_key, **asdict(cfg.pnlss)}, lambda: self._pnlss(case),
                                   {"linearize": k_lin})
        res["pnlss"] = {k: v for k, v in pn.items() if k != "model"}

        order = case.default_order if cfg.lpv.order is None else cfg.lpv.order
        fac, k_lpv = self.runner.run("lpv", {"order": order}, lambda: self._lpv(pn["model"], order),
                                     {"pnlss": k_pn})
        lpv, W1 = fac["lpv"], fac["W1"]
        res["lpv"] = {"params": list(lpv.param_names), "order": list(fac["order"]), "terms": len(lpv.exponents),
                      "degree": lpv.degree}

        lfts, k_lft = self.runner.run("lft", {"local_passes": cfg.lpv.local_passes, "dt": case.dt},
                                      lambda: self._lft(pn["model"], lpv, case.dt), {"lpv": k_lpv})
        res["lft"] = {"block_sizes": lfts["full"].block_sizes, "delta_size": lfts["full"].size}
        l = lpv.n_params

        selection_keys = ("L_v", "L_v_fraction", "selection", "bins", "patience", "md_samples",
                          "selection_variables")
        search = {k: v for k, v in asdict(cfg.coverage).items() if k not in selection_keys}
        cov, k_cov = self.runner.run("coverage", {**case_key, **search}, lambda: case.coverage(cfg.coverage))
        names = case.envelope.names
        variables = cfg.coverage.selection_variables
        if variables is None:
            variables = [p for p in lpv.param_names if p in names] or list(names)
        unknown = [v for v in variables if v not in names]
        if unknown:
            raise ConfigError(f"coverage.selection_variables {unknown} are not envelope variables {list(names)}")
        columns = [names.index(v) for v in variables]
        sel_settings = {**{k: getattr(cfg.coverage, k) for k in selection_keys[:-1]}, "variables": list(variables)}
        sel, k_sel = self.runner.run("selection", sel_settings, lambda: self._select(cov, columns),
                                     {"coverage": k_cov, "lpv": k_lpv})
        runs = cov.subset(sel.indices)
        res["coverage"] = {**coverage_summary(cov, sel, names, variables, state_names=case.system.state_names,
                                              z0=np.concatenate([case.x0, case.u0]), dt=case.dt),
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
            reduced[m], _ = self.runner.run(f"cfnn-m{m}", {"m": m, **asdict(cfg.cfnn), "method": CFNN_METHOD},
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
        found = self.runner.run_side_by_side(searches, cfg.error_gain.workers)
        errors = {m: found[f"error-m{m}"] for m in chosen}
        res["error_gain"] = errors
        res["sandwich"] = found["sandwich"]
        disturbance, _ = self.runner.run("disturbance", case_key, case.disturbance)
        if disturbance is not None:
            res["disturbance"] = disturbance
            log.info("linear loop H-inf norm per input group (normalised d; physical units before): %s",
                     ", ".join(f"{g} {v:.4g} ({disturbance['hinf_by_group_physical'][g]:.4g})"
                               for g, v in disturbance["hinf_by_group"].items()))

        analysed = [m for m in chosen if cfg.iqc.ms is None or m in cfg.iqc.ms]
        res.update(self._analyses(case, analysed, models, errors))
        res["models"] = {m: {"delta_size": models[m]["lft"].size, "block_sizes": models[m]["lft"].block_sizes,
                             "bounds": models[m]["bounds"]} for m in chosen}
        res["stages"] = self.stages
        return res

    def _analyses(self, case: Case, analysed: list[int], models: dict, errors: dict) -> dict:
        """The IQC stage: for each m the analysis without Delta_E and with each bound of
        ``iqc.delta_e``, the frozen lower bound beside them and, with ``iqc.box_scales``, both on
        the scaled boxes; ``{"iqc": {"<m>-<label>": entry}, "box_curve": {m: [entry, ...]}, "iqc_stage":
        {"seconds", "jobs", "computed", "workers"}}`` (:func:`pipeline.study.results.with_lower_bound`; the
        stage's wall time in this run)."""
        from pipeline.iqc.frozen import MAX_POINTS
        c = self.config.iqc
        for m in analysed:          # before any analysis starts: the frozen grid of each m must fit
            n, p = len(models[m]["bounds"]), c.frozen_points_per_axis
            if max(p, 2) ** n > MAX_POINTS:
                raise ConfigError(f"iqc.frozen_points_per_axis = {p} makes a frozen grid of {p}^{n} = {p ** n} points "
                                  f"over m = {m}'s {n} parameters, above the {MAX_POINTS} pipeline.iqc.frozen "
                                  "evaluates; lower it (3: the ends and the centre of each range)")
        case_key = {"case": case.settings()}
        schedule = ("ms", "workers", "timeout_s", "retry_timeouts", "delta_e", "box_scales", "frozen_points_per_axis")
        analysis_key = {**case_key, **{k: v for k, v in asdict(c).items() if k not in schedule}}
        frozen_key = {**case_key, "margin": c.margin, "banded_white": c.banded_white, "omega": c.omega,
                      "poles": c.poles, "points_per_axis": c.frozen_points_per_axis}
        scales = [1.0] + sorted({s for s in c.box_scales if s != 1.0}, reverse=True)
        betas = {m: {s: bound(errors[m][s]) for s in c.delta_e} for m in analysed}
        jobs = []
        for m in analysed:
            model, size, inputs = models[m], models[m]["lft"].size, {"model": models[m]["key"]}
            for scale in scales if model["bounds"] else [1.0]:       # m = 0: no parameters, one box
                tag, box = _box_tag(scale), scale_bounds(model["bounds"], scale)
                jobs += [Analysis(f"iqc-m{m}-nominal{tag}", {**analysis_key, "beta": None, "box_scale": scale},
                                  inputs, lambda m=m, box=box: self._iqc(case, models[m], box, None), size,
                                  rank=0 if scale == 1.0 else 3),
                         Analysis(f"frozen-m{m}{tag}", {**frozen_key, "box_scale": scale}, inputs,
                                  lambda m=m, box=box: self._frozen(case, models[m], box), size, rank=2)]
            jobs += [Analysis(f"iqc-m{m}-{s}", {**analysis_key, "beta": beta, "box_scale": 1.0}, inputs,
                              lambda m=m, beta=beta: self._iqc(case, models[m], models[m]["bounds"], beta), size,
                              rank=1, after=f"iqc-m{m}-nominal") for s, beta in betas[m].items()]
        start = time.perf_counter()
        done = self.runner.run_analyses(jobs, workers=c.workers, timeout_s=c.timeout_s,
                                        retry_timeouts=c.retry_timeouts)
        stage = {"seconds": time.perf_counter() - start, "jobs": len(jobs), "workers": c.workers,
                 "computed": sum(not self.runner.entries[j.name]["from_cache"] for j in jobs
                                 if j.name in self.runner.entries)}
        iqc = {}
        for m in analysed:
            for label, beta in [("nominal", None), *betas[m].items()]:
                iqc[f"{m}-{label}"] = with_lower_bound(done[f"iqc-m{m}-{label}"], done[f"frozen-m{m}"],
                                                       delta_e=None if beta is None else label, beta=beta, box_scale=1.0)
        def tag(m: int, scale: float) -> str:          # m = 0's one box stands for every scale
            return _box_tag(scale) if models[m]["bounds"] else ""
        curve = {m: [with_lower_bound(done[f"iqc-m{m}-nominal{tag(m, s)}"], done[f"frozen-m{m}{tag(m, s)}"],
                                      delta_e=None, beta=None, box_scale=s) for s in sorted(scales)]
                 for m in analysed} if c.box_scales else {}
        return {"iqc": iqc, "box_curve": curve, "iqc_stage": stage}

    # ------------------------------------------------------------------ the stages' settings to their steps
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

    def _cfnn(self, lpv, W1, runs: CoverageData, m: int) -> dict:
        from pipeline.cfnn.study import reduce_on_runs
        c = self.config.cfnn
        return reduce_on_runs(lpv, W1, runs.runs, m=m, dt=self.case.dt, epochs=c.epochs, patience=c.patience,
                              lr=c.lr, sigma_bar=c.sigma_bar, batch_size=c.batch_size,
                              val_fraction=c.val_fraction, max_seconds=c.max_seconds, seed=c.seed)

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

    def _error_gain(self, case: Case, model: dict) -> dict:
        """The Delta_E bound of each error pair (:func:`pipeline.error_gain.error_bounds`); a run whose
        model scheduling leaves the SLTV bounds given to the IQC counts only up to there."""
        c = self.config.error_gain
        limits = scheduling_limits(model["bounds"])
        return error_bounds(lambda kind: case.error_env(model["env_model"], c, kind=kind, scheduling_bounds=limits),
                            pairs=c.pairs, available=case.pair_kinds, agent=c.agent, budget=c.budget, seed=c.seed,
                            monte_carlo=c.monte_carlo, seed_model=case.seed_model() if c.model_seed else None,
                            dt=case.dt)

    def _sandwich(self, case: Case) -> dict:
        """The falsified lower bound of the nonlinear loop's own gain (:func:`pipeline.error_gain.sandwich_gain`)."""
        c = self.config.error_gain
        return sandwich_gain(case.gain_env(c), agent=c.agent, budget=c.sandwich_budget, seed=c.seed,
                             seed_model=case.seed_model() if c.model_seed else None, dt=case.dt)

    def _iqc(self, case: Case, model: dict, bounds: dict, beta: float | None) -> dict:
        """One analysis of the closed loop of ``model`` over the SLTV ``bounds``
        (:func:`pipeline.iqc.closed_loop.analyze_closed_loop`; run in a child process by
        :meth:`pipeline.study.stages.Stages.run_analyses`)."""
        from pipeline.iqc.closed_loop import analyze_closed_loop
        c = self.config.iqc
        return analyze_closed_loop(case.closed_loop(model["lft"]), bounds, beta,
                                   white_channels=case.white_channels if c.banded_white else (),
                                   rate_bounds=c.rate_bounds, basis_length=c.basis_length, pole=c.pole,
                                   nonlinear_error=c.nonlinear_error, omega=c.omega, poles=c.poles, solver=c.solver,
                                   method=c.method, grid=c.grid, max_rounds=c.max_rounds, eps=c.eps,
                                   coupled=c.coupled)

    def _frozen(self, case: Case, model: dict, bounds: dict) -> dict:
        """The frozen lower bound over the box of ``bounds`` (:func:`pipeline.iqc.closed_loop.frozen_closed_loop`)."""
        from pipeline.iqc.closed_loop import frozen_closed_loop
        c = self.config.iqc
        return frozen_closed_loop(case.closed_loop(model["lft"]), bounds,
                                  white_channels=case.white_channels if c.banded_white else (), omega=c.omega,
                                  poles=c.poles, points_per_axis=c.frozen_points_per_axis)


def _box_tag(scale: float) -> str:
    """The stage-name suffix of an SLTV box scaled by ``scale`` ("" for the data's box)."""
    return "" if scale == 1.0 else f"-box{scale:g}"


def _scheduling(of_z: Callable[[np.ndarray], np.ndarray]):
    """A scheduling map ``(x_bar, u_bar) -> parameters`` from a map of ``z_bar = [x_bar; u_bar]``,
    backend-generic (:func:`~lftgym.backend.array_namespace`) where ``of_z`` is, so the compiled
    error loops trace it instead of calling it on the host."""
    return lambda x, u: of_z(array_namespace(x, u).concatenate([x, u], axis=-1))
