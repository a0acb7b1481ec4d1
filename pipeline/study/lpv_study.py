"""Command ``python -m pipeline.study.lpv_study``: PNLSS -> LPV -> LFT on the UAS EOM or a small system.

Prints the per-equation library sizes, non-zeros and held-out errors, the scheduling
parameters rho, the Delta block sizes r_i with their total and the naive size, and the time of
each stage. For the UAS EOM (default envelope :func:`lftgym.systems.uas.envelope.default_envelope`,
trim at 25 m/s straight and level) it reports both the automatic priority order and the
paper's order (body velocity v first).
"""

from __future__ import annotations

import argparse
import time

from pipeline.study.threads import single_threaded_blas

single_threaded_blas(openmp=True)  # before numpy loads: small dense matrices (pipeline.study.threads)

from lftgym._cli import run_command  # noqa: E402
from lftgym.systems import small  # noqa: E402
from lftgym.systems.uas import eom, trim  # noqa: E402
from lftgym.systems.uas.envelope import default_envelope  # noqa: E402
from pipeline.lft import block_lower_bounds, naive_size, realize, verify  # noqa: E402
from pipeline.lpv import LPVFactorization  # noqa: E402
from pipeline.pnlss import PNLSS  # noqa: E402
from pipeline.structure import detect_structure  # noqa: E402
from pipeline.study import settings  # noqa: E402
from pipeline.study.config import StudyConfig  # noqa: E402
from pipeline.study.resources import check_memory  # noqa: E402
from pipeline.study.validation import check_setting  # noqa: E402

SYSTEMS = ("uas", "pendulum", "duffing", "academic")


def load(name: str):
    """``(system, envelope, x0, u0, paper_order)`` of a study system."""
    if name == "uas":
        condition = trim(airspeed=25.0)
        return eom(), default_envelope(), condition.x, condition.u, ["u", "v", "w"]
    made = getattr(small, name)()
    return made.system, made.envelope, made.x0, made.u0, None


def run(name: str = "uas", *, samples: int = 5000, degree: int = 3, seed: int = 0, dt: float = 0.02,
        sample: str = "envelope") -> dict:
    """Run the three stages and return the fitted objects, LFTs and timings."""
    system, envelope, x0, u0, paper_order = load(name)
    est = PNLSS(dt=dt, degree=degree, n_samples=samples, seed=seed, sample=sample).fit(
        system, envelope, x0, u0)
    timings = dict(est.timings_)
    start = time.perf_counter()
    auto = LPVFactorization().fit(est.model_)
    timings["order search"] = time.perf_counter() - start
    results = {"auto": auto}
    if paper_order is not None:
        results["paper (v first)"] = LPVFactorization(order=paper_order).fit(est.model_)
    lfts = {}
    for label, fact in results.items():
        start = time.perf_counter()
        lfts[label] = realize(fact.lpv_, dt=dt)
        timings[f"realisation, {label}"] = time.perf_counter() - start
    return {"system": system, "envelope": envelope, "pnlss": est, "factorizations": results,
            "lfts": lfts, "timings": timings}


#: the options that are study settings: option -> (its setting in pipeline.study.config, its name)
OPTIONS = {"samples": ("pnlss.samples", "--samples"), "degree": ("pnlss.degree", "--degree"),
           "seed": ("pnlss.seed", "--seed"), "dt": ("system.dt", "--dt")}


def check_arguments(args: argparse.Namespace) -> None:
    """The options checked as the study's settings are (:func:`pipeline.study.validation.check_setting`),
    and the PNLSS fit's memory (:func:`pipeline.study.resources.check_memory`), before any work.

    Raises
    ------
    ConfigError
        Naming the option and its allowed range.
    """
    for attr, (key, option) in OPTIONS.items():
        check_setting(key, getattr(args, attr), name=option)
    system, envelope, x0, u0, _ = load(args.system)
    nonlinear = detect_structure(system, envelope, x0, u0, seed=args.seed).nonlinear_variables()
    config = settings.merge(StudyConfig(), {"pnlss": {"samples": args.samples, "degree": args.degree}})
    check_memory(config, n_nonlinear=len(nonlinear), n_variables=len(system.variable_names),
                 labels={"pnlss.samples": "--samples", "pnlss.degree": "--degree"})


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; a mistake in the options is one ``error:`` line (exit status 2)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", choices=SYSTEMS, default="uas")
    parser.add_argument("--samples", type=int, default=5000, help="training samples (default 5000)")
    parser.add_argument("--degree", type=int, default=3, help="largest monomial degree p (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="Halton scrambling seed (default 0)")
    parser.add_argument("--dt", type=float, default=0.02, help="sample time tau in s (default 0.02)")
    parser.add_argument("--sample", choices=("envelope", "nonlinear"), default="envelope",
                        help="vary every envelope variable (default) or only those entering f "
                             "nonlinearly, the others at trim (as the paper's case study)")
    args = parser.parse_args(argv)
    return run_command(lambda: _report(args), interrupted="nothing was saved (the command writes no files)")


def _report(args: argparse.Namespace) -> int:
    """Check the options, run the three stages and print what they found."""
    check_arguments(args)
    out = run(args.system, samples=args.samples, degree=args.degree, seed=args.seed, dt=args.dt,
              sample=args.sample)
    est = out["pnlss"]
    print(f"system {out['system'].name}: n = {out['system'].n}, nu = {out['system'].nu}, "
          f"tau = {args.dt} s, degree {args.degree}, {args.samples} training samples "
          f"(+{est.n_holdout_} held out), seed {args.seed}, sampling: {args.sample}")
    print(f"envelope: {out['envelope']}")
    print(f"RK4 substeps per step: {est.substeps_}")
    print("per equation: library size (lib) vs full library, non-zeros, held-out one-step error "
          "relative to ||x(k+1)|| for PNLSS and for the linear model, and the unexplained fraction "
          "of the discrepancy")
    print(est.format_report())
    total_lib = sum(r.library_size for r in est.report_)
    total_nnz = sum(r.nonzeros for r in est.report_)
    print(f"total: library {total_lib}, non-zeros {total_nnz}")
    for label, fact in out["factorizations"].items():
        lft = out["lfts"][label]
        print(f"\norder {label}: {list(fact.order_)}")
        print(f"  rho = {list(fact.lpv_.param_names)} ({fact.lpv_.n_params} parameters, "
              f"{len(fact.lpv_.exponents)} terms, degree {fact.lpv_.degree})")
        print(f"  r_i = {lft.block_sizes}")
        bounds = block_lower_bounds(fact.lpv_)
        print(f"  lower bounds on r_i (univariate Hankel ranks) = {bounds}, sum {sum(bounds.values())}"
              f"{': the realisation is minimal' if bounds == lft.block_sizes else ''}")
        print(f"  Delta size {lft.size} x {lft.size} (naive: {naive_size(fact.lpv_)} with a rank "
              f"factor per term, {naive_size(fact.lpv_, by='entry')} with one per scalar entry)")
        print(f"  LFT vs LPV max relative error at 16 random rho: "
              f"{verify(fact.lpv_, lft, n_points=16, seed=0):.2e}")
    print("\ntimings (s):")
    for stage, seconds in out["timings"].items():
        print(f"  {stage:>28}: {seconds:8.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
