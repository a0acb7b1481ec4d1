"""The cost of one exact gradient relative to one simulation, per env kind.

For each problem (default: the benchmark's ``lti-24``, ``lti-40``, ``pendulum``, ``duffing`` and
``uas``, the 60 s UAS ErrorGain problem) and batch size, times ``env.evaluate`` (one simulation per row, segment by segment), the forward run
the gradient uses (:func:`lftgym.envs.gradients.simulate`, the whole horizon at once) and
:func:`lftgym.envs.gradients.evaluate_gradient` (forward run, adjoint and parametrisation
transpose) on the same random parameters, best of ``--repeats``, and prints the gradient's cost
in simulations (relative to ``evaluate`` and to the forward run) next to the factor the agents
are charged (the pair's ``gradient_cost``), so a reader can check that the charge is not below
the measured cost.

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_gradients.py [--problems ...] [--batch 1 8]
[--repeats 3]`` (the UAS rows take a few minutes).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from agents.problems import problem
from lftgym.envs.gradients import evaluate_gradient, gradient_cost, simulate


def best_time(fn, repeats: int) -> float:
    """Fastest of ``repeats`` calls of ``fn`` (seconds)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--problems", nargs="+", default=["lti-24", "lti-40", "pendulum", "duffing", "uas"])
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 8])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"{'problem':10s} {'batch':>5s} {'evaluate (ms)':>14s} {'forward (ms)':>13s} "
          f"{'gradient (ms)':>14s} {'grad/evaluate':>14s} {'grad/forward':>13s} {'charged':>8s}")
    for name in args.problems:
        env = problem(name).make()
        for batch in args.batch:
            p = np.random.default_rng(0).uniform(-1.0, 1.0, (batch, env.param_dim))
            t_sim = best_time(lambda e=env, x=p: e.evaluate(x), args.repeats)
            t_fwd = best_time(lambda e=env, x=p: simulate(e, x), args.repeats)
            t_grad = best_time(lambda e=env, x=p: evaluate_gradient(e, x), args.repeats)
            print(f"{name:10s} {batch:5d} {1e3 * t_sim:14.3f} {1e3 * t_fwd:13.3f} {1e3 * t_grad:14.3f} "
                  f"{t_grad / t_sim:14.2f} {t_grad / t_fwd:13.2f} {gradient_cost(env):8d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
