"""What one falsification run costs on the UAS problem: seconds per simulation, per pair and batch.

Prints, for the study's default UAS error env (60 s horizon, 12 segments of 5 s, every channel
of the normalised d) and each pair kind (``iqc``: the loop the IQC sees, ``eom``: only the EOM
differs, ``gain``: the nonlinear loop alone), the wall time of one ``evaluate`` call at batch 1,
at the CMA-ES population of the study (``4 + 3 ln(param_dim)``) and at the Monte Carlo batch
(the whole budget at once), as seconds per simulation, and the resulting cost of one search of
``--budget`` simulations with each agent. Inputs are small random ones (every run stays in H for
the whole horizon, so no run is cut short and the figures are those of full runs).

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_falsification.py [--budget 256]``
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from lftgym.envs import ErrorGain


def seconds_per_run(env: ErrorGain, batch: int, rng: np.random.Generator) -> float:
    params = rng.uniform(-0.05, 0.05, (batch, env.param_dim))
    start = time.perf_counter()
    _, infos = env.evaluate(params, return_info=True)
    elapsed = time.perf_counter() - start
    if any(info["invalid"] for info in infos):
        raise RuntimeError("a benchmark run was cut short; use smaller inputs")
    return elapsed / batch


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=256)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"{'pair':6s} {'s/sim batch 1':>14s} {'s/sim CMA pop':>14s} {'s/sim MC batch':>15s} "
          f"{'cmaes search s':>15s} {'MC search s':>12s}")
    for kind in ("iqc", "eom", "gain"):
        env = ErrorGain(kind=kind, n_segments=12, segment_steps=250)
        pop = 4 + int(3 * math.log(env.param_dim))
        one, cma, mc = (seconds_per_run(env, b, rng) for b in (1, pop, args.budget))
        print(f"{kind:6s} {one:14.3f} {cma:14.3f} {mc:15.4f} {cma * args.budget:15.1f} {mc * args.budget:12.1f}")


if __name__ == "__main__":
    main()
