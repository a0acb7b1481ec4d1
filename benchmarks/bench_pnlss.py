"""Benchmark: PNLSS regression for the 12 UAS states with 5,000 samples, and LFT realisation.

Run ``python benchmarks/bench_pnlss.py [--samples 5000] [--degree 3] [--repeat 3]``. Prints the
time of each PNLSS stage (structure detection, discrepancy data, regression of all 12 states),
the priority-order search and the LFT realisation of the chosen LPV model (best of
``--repeat``), against the target of under 60 s for the regression on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import time

from pipeline.study.threads import single_threaded_blas

single_threaded_blas(openmp=True)  # before numpy loads: small dense matrices (pipeline.study.threads)

from lftgym.systems.uas import eom, trim
from lftgym.systems.uas.envelope import default_envelope
from pipeline.lft import naive_size, realize
from pipeline.lpv import LPVFactorization
from pipeline.pnlss import PNLSS


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=5000)
    parser.add_argument("--degree", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--dt", type=float, default=0.02)
    args = parser.parse_args(argv)
    condition = trim(airspeed=25.0)
    system, envelope = eom(), default_envelope()
    print(f"UAS EOM, default envelope, tau = {args.dt} s, degree {args.degree}, "
          f"{args.samples} samples, {os.cpu_count()} CPUs visible, best of {args.repeat}")
    best: dict[str, float] = {}
    for _ in range(args.repeat):
        est = PNLSS(dt=args.dt, degree=args.degree, n_samples=args.samples, seed=0).fit(
            system, envelope, condition.x, condition.u)
        start = time.perf_counter()
        fact = LPVFactorization().fit(est.model_)
        search = time.perf_counter() - start
        start = time.perf_counter()
        lft = realize(fact.lpv_, dt=args.dt)
        times = {**est.timings_, "order search": search, "realisation": time.perf_counter() - start}
        best = {k: min(v, best.get(k, float("inf"))) for k, v in times.items()}
    n_states = sum(r.kind == "state" for r in est.report_)
    print(f"PNLSS regression, {n_states} states, {sum(r.library_size for r in est.report_)} library "
          f"columns: {best['regression']:.2f} s (target < 60 s)")
    print(f"  structure detection {best['structure']:.3f} s, discrepancy data "
          f"{best['data']:.3f} s ({est.substeps_} RK4 substeps)")
    print(f"priority-order search ({len(fact.candidates_)} orders scored): {best['order search']:.3f} s")
    print(f"LFT realisation: {best['realisation']:.3f} s, Delta {lft.size} (naive {naive_size(fact.lpv_)}), "
          f"r_i = {lft.block_sizes}")


if __name__ == "__main__":
    main()
