"""What one falsification run costs on the UAS problem: numpy against the compiled path, side by side.

For the study's default UAS error env (60 s horizon, 12 segments of 5 s, every channel of the
normalised d) and each pair kind (``iqc``: the loop the IQC sees, ``eom``: only the EOM differs,
``gain``: the nonlinear loop alone), builds the env twice, on the numpy reference path and on the
compiled (JAX) path, and prints for each: seconds per simulation of ``evaluate`` at batch 1 and
at the Monte Carlo batch (``--batch``), seconds per gradient (one forward run kept for the adjoint
plus its reverse recursion, :func:`lftgym.envs.gradients.evaluate_gradient`, batch 1), that cost
in simulations at batch 1 (``grad/sim``, what ``gradient_cost`` charges) and the adjoint's part
of it (``adjoint/sim``: the gradient less its forward run), with the ratios numpy / compiled. The compiled path's first calls
(tracing and compilation, or loading from JAX's persistent cache) are timed separately and not in
the figures, which are the best of ``--repeats`` calls. Inputs are small random ones (every run
stays in H, so the figures are those of full runs).

Then, on the compiled ``gain`` env, the power iteration (``agents.make("power")``, stopping rule
off: ``tol=0``) over ``--power-budget`` simulations with one iterate and with ``--starts``
iterates advanced together: wall seconds of the search and per simulation (after a warm-up
search that compiles the shapes).

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_falsification.py [--batch 64] [--repeats 3]``
(``--kinds gain`` for one pair; the numpy adjoints take about half a minute each).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import agents
from bench_gradients import best_time
from lftgym.envs import ErrorGain
from lftgym.envs.gradients import evaluate_gradient, simulate


def costs(env: ErrorGain, batch: int, repeats: int, numpy_repeats: int) -> dict[str, float]:
    """Seconds per simulation at batch 1 and ``batch``, per adjoint at batch 1, and the first
    calls' time (compilation) of the compiled path."""
    rng = np.random.default_rng(0)
    one = rng.uniform(-0.05, 0.05, (1, env.param_dim))
    many = rng.uniform(-0.05, 0.05, (batch, env.param_dim))
    compiled = env.pair.reference._scan.compiled
    r = repeats if compiled else numpy_repeats
    start = time.perf_counter()
    if compiled:                       # first calls: trace and compile (or load) every shape
        for p in (one, many):
            env.evaluate(p)
        evaluate_gradient(env, one)
    first = time.perf_counter() - start
    _, infos = env.evaluate(many, return_info=True)
    if any(info["invalid"] for info in infos):
        raise RuntimeError("a benchmark run was cut short; use smaller inputs")
    return {"sim1": best_time(lambda: env.evaluate(one), r),
            "simB": best_time(lambda: env.evaluate(many), r) / batch,
            "forward": best_time(lambda: simulate(env, one), r),
            "grad": best_time(lambda: evaluate_gradient(env, one), r), "first": first}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64, help="the Monte Carlo batch")
    parser.add_argument("--repeats", type=int, default=3, help="calls per figure on the compiled path")
    parser.add_argument("--numpy-repeats", type=int, default=1, help="calls per figure on the numpy path")
    parser.add_argument("--kinds", nargs="+", default=["iqc", "eom", "gain"])
    parser.add_argument("--power-budget", type=int, default=120)
    parser.add_argument("--starts", type=int, default=8)
    args = parser.parse_args(argv)
    print(f"{'pair':5s} {'path':9s} {'s/sim b=1':>10s} {f's/sim b={args.batch}':>11s} {'s/gradient':>11s} "
          f"{'grad/sim':>9s} {'adjoint/sim':>12s} {'first calls s':>14s}")
    for kind in args.kinds:
        rows = {}
        for path in ("numpy", "compiled"):
            env = ErrorGain(kind=kind, n_segments=12, segment_steps=250, compiled=path == "compiled")
            c = rows[path] = costs(env, args.batch, args.repeats, args.numpy_repeats)
            first = f"{c['first']:14.1f}" if path == "compiled" else f"{'':>14s}"
            print(f"{kind:5s} {path:9s} {c['sim1']:10.4f} {c['simB']:11.4f} {c['grad']:11.4f} "
                  f"{c['grad'] / c['sim1']:9.2f} {(c['grad'] - c['forward']) / c['sim1']:12.2f} {first}",
                  flush=True)
        n, f = rows["numpy"], rows["compiled"]
        print(f"{kind:5s} {'ratio':9s} {n['sim1'] / f['sim1']:9.1f}x {n['simB'] / f['simB']:10.1f}x "
              f"{n['grad'] / f['grad']:10.1f}x", flush=True)
    power_search(args.power_budget, args.starts)


def power_search(budget: int, starts: int) -> None:
    """Wall time of a power search of ``budget`` simulations with 1 and ``starts`` iterates."""
    env = ErrorGain(kind="gain", n_segments=12, segment_steps=250)
    print(f"\npower iteration on the compiled gain env, {budget} simulations, stopping rule off")
    print(f"{'starts':>6s} {'wall s':>8s} {'s/sim':>8s} {'simulations':>12s} {'best':>8s}")
    for k in (1, starts):
        agent = agents.make("power", starts=k, tol=0.0)
        agent.run(env, budget, seed=1)                     # warm-up: compiles this block's shapes
        start = time.perf_counter()
        result = agent.run(env, budget, seed=0)
        wall = time.perf_counter() - start
        print(f"{k:6d} {wall:8.2f} {wall / result.n_simulations:8.4f} {result.n_simulations:12d} "
              f"{result.best_objective:8.4f}", flush=True)


if __name__ == "__main__":
    main()
