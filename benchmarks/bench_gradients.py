"""The cost of one exact gradient relative to one simulation, per env kind.

For each problem (default: the benchmark's ``lti-24``, ``lti-40``, ``pendulum``, ``duffing`` and
``uas``, the 60 s UAS ErrorGain problem) and batch size, :func:`gradient_timing` times, on the
same random parameters (runs that stay valid over the whole horizon), best of ``--repeats``:

- a simulation: ``env.evaluate`` (one run per row, segment by segment);
- the forward run the gradient uses (:func:`lftgym.envs.gradients.simulate`);
- a gradient: :func:`lftgym.envs.gradients.evaluate_gradient` (that forward run, the adjoint and
  the parametrisation's transpose);

and prints the gradient's cost in simulations, ``grad/evaluate`` (what the pair's
``gradient_cost`` charges, printed beside it, must not be below) and ``adjoint/evaluate`` (the
gradient less its forward run: the adjoint's own cost), and ``grad/forward``.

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


def gradient_timing(env, params: np.ndarray, repeats: int, *, warm: bool = True) -> dict[str, float]:
    """Seconds per call (the batch ``params`` at once) of a simulation (``evaluate``), of the
    gradient's forward run and of a gradient, best of ``repeats`` (``warm``: after one untimed
    call of each, which compiles the compiled path's shapes). Raises if a run was cut short (left
    the envelope or diverged): a shorter simulation is no unit of cost."""
    last = {}
    calls = {"evaluate": lambda: env.evaluate(params),
             "forward": lambda: last.update(run=simulate(env, params)),
             "gradient": lambda: evaluate_gradient(env, params)}
    for call in calls.values() if warm else ():
        call()
    times = {name: best_time(call, repeats) for name, call in calls.items()}
    if np.any(last["run"].ended | last["run"].diverged):
        raise RuntimeError("a benchmark run was cut short (it left the envelope or diverged); use smaller inputs")
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--problems", nargs="+", default=["lti-24", "lti-40", "pendulum", "duffing", "uas"])
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 8])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"{'problem':10s} {'batch':>5s} {'evaluate (ms)':>14s} {'forward (ms)':>13s} "
          f"{'gradient (ms)':>14s} {'grad/evaluate':>14s} {'adjoint/evaluate':>17s} {'grad/forward':>13s} "
          f"{'charged':>8s}")
    for name in args.problems:
        env = problem(name).make()
        for batch in args.batch:
            p = np.random.default_rng(0).uniform(-1.0, 1.0, (batch, env.param_dim))
            t = gradient_timing(env, p, args.repeats)
            print(f"{name:10s} {batch:5d} {1e3 * t['evaluate']:14.3f} {1e3 * t['forward']:13.3f} "
                  f"{1e3 * t['gradient']:14.3f} {t['gradient'] / t['evaluate']:14.2f} "
                  f"{(t['gradient'] - t['forward']) / t['evaluate']:17.2f} {t['gradient'] / t['forward']:13.2f} "
                  f"{gradient_cost(env):8d}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
