"""What one falsification run costs on the UAS problem: numpy against the compiled path, side by side.

For the study's default UAS error env (60 s horizon, 12 segments of 5 s, every channel of the
normalised d) and each pair kind (``iqc``: the loop the IQC sees, ``eom``: only the EOM differs,
``gain``: the nonlinear loop alone), builds the env twice, on the numpy reference path and on the
compiled (JAX) path, and prints, in one run:

1. per pair and path: seconds per simulation (``evaluate``) at batch 1 and at the Monte Carlo
   batch (``--batch``); seconds per gradient at batch 1; the gradient's cost in simulations at
   batch 1 and at ``--grad-batch`` (``grad/sim``: what the pair's ``gradient_cost``, printed as
   ``charged``, must cover) and the adjoint's own part (``adj/sim``: the gradient less its forward
   run), all from :func:`bench_gradients.gradient_timing` (the definitions of
   ``benchmarks/bench_gradients.py``); the compiled path's first calls (tracing and compiling
   against an empty persistent cache: the first simulation at batch 1, then at the batch, then
   the first gradient) separately; then the ratios numpy / compiled. Figures are the best of
   ``--repeats`` calls (``--numpy-repeats`` on the numpy path); inputs are small random ones
   (every run stays in H over the whole horizon: a run cut short is no unit of cost);
2. per compiled function (the forward loop of each kind of closed loop at the rows buckets 1 and
   ``--batch``, the reverse loop at 1), compiled cold (in-memory and persistent caches off): the
   seconds to trace and lower, to compile, the lowered StableHLO's lines, and one call's seconds
   per row and sample;
3. the power iteration (``agents.make("power")``, stopping rule off: ``tol=0``) on the compiled
   ``gain`` env, ``--power-budget`` simulations with one iterate and with ``--starts`` iterates
   advanced together: wall seconds of the search and per simulation (after a warm-up search
   that compiles the shapes).

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_falsification.py [--batch 64] [--repeats 5]``
(``--kinds gain`` for one pair; the numpy gradients take up to a minute each). The first calls
compile against a fresh persistent cache; with ``LFTGYM_JAX_CACHE=DIR`` they use ``DIR``, so a
second run with the same ``DIR`` prints the first calls on a warm cache.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from lftgym.backend import CACHE_VARIABLE

# first calls compile cold: against a fresh persistent cache unless LFTGYM_JAX_CACHE names one
os.environ.setdefault(CACHE_VARIABLE, tempfile.mkdtemp(prefix="bench-jax-cache-"))
CACHE_ENTRIES = len(os.listdir(os.environ[CACHE_VARIABLE])) if os.path.isdir(os.environ[CACHE_VARIABLE]) else 0

import numpy as np  # noqa: E402

import agents  # noqa: E402
from bench_gradients import best_time, gradient_timing  # noqa: E402
from lftgym.backend import jax_module  # noqa: E402
from lftgym.envs import ErrorGain  # noqa: E402
from lftgym.envs.gradients import evaluate_gradient, gradient_cost  # noqa: E402
from lftgym.envs.uas_gradients import _loop_adjoint, _reference  # noqa: E402

STEPS = 250


def make_env(kind: str, compiled: bool) -> ErrorGain:
    return ErrorGain(kind=kind, n_segments=12, segment_steps=STEPS, compiled=compiled)


def costs(env: ErrorGain, batch: int, grad_batch: int, repeats: int, compiled: bool) -> dict:
    """The figures of part 1 for one env (module docstring)."""
    rng = np.random.default_rng(0)
    one, many = (rng.uniform(-0.05, 0.05, (b, env.param_dim)) for b in (1, batch))
    first = {}
    for name, call in ((("sim 1", lambda: env.evaluate(one)), (f"sim {batch}", lambda: env.evaluate(many)),
                        ("grad 1", lambda: evaluate_gradient(env, one))) if compiled else ()):
        first[name] = best_time(call, 1)                   # trace and compile every shape, cold
    t = gradient_timing(env, one, repeats, warm=compiled)
    out = {"sim1": t["evaluate"], "grad1": t["gradient"], "g/s 1": t["gradient"] / t["evaluate"],
           "a/s 1": (t["gradient"] - t["forward"]) / t["evaluate"], "first": first,
           "simB": best_time(lambda: env.evaluate(many), repeats) / batch}
    if compiled:                        # the numpy gradients at a batch take minutes
        t = gradient_timing(env, rng.uniform(-0.05, 0.05, (grad_batch, env.param_dim)), repeats)
        out["g/s B"] = t["gradient"] / t["evaluate"]
        out["a/s B"] = (t["gradient"] - t["forward"]) / t["evaluate"]
    return out


def part_costs(args) -> None:
    gb = args.grad_batch
    warmth = "cold" if CACHE_ENTRIES == 0 else f"warm, {CACHE_ENTRIES} entries"
    print(f"1. seconds per simulation and per gradient, numpy against compiled (first calls: trace and "
          f"compile, persistent cache {warmth})\n{'pair':5s} {'path':9s} {'s/sim b=1':>10s} {f's/sim b={args.batch}':>11s} "
          f"{'s/grad b=1':>11s} {'grad/sim b=1':>13s} {'adj/sim b=1':>12s} {f'grad/sim b={gb}':>13s} "
          f"{f'adj/sim b={gb}':>12s} {'charged':>8s}  first calls s")
    for kind in args.kinds:
        rows = {}
        for path in ("numpy", "compiled"):
            env = make_env(kind, path == "compiled")
            c = rows[path] = costs(env, args.batch, gb, args.repeats if path == "compiled" else args.numpy_repeats,
                                   path == "compiled")
            batched = f"{c['g/s B']:13.2f} {c['a/s B']:12.2f}" if "g/s B" in c else f"{'-':>13s} {'-':>12s}"
            first = "  ".join(f"{k} {v:.2f}" for k, v in c["first"].items())
            print(f"{kind:5s} {path:9s} {c['sim1']:10.4f} {c['simB']:11.4f} {c['grad1']:11.4f} {c['g/s 1']:13.2f} "
                  f"{c['a/s 1']:12.2f} {batched} {gradient_cost(env):8d}  {first}", flush=True)
        n, f = rows["numpy"], rows["compiled"]
        print(f"{kind:5s} {'ratio':9s} {n['sim1'] / f['sim1']:9.1f}x {n['simB'] / f['simB']:10.1f}x "
              f"{n['grad1'] / f['grad1']:10.1f}x", flush=True)


def loop_arguments(loop, batch: int):
    """Example carry and inputs of a loop's forward time loop (trim, zero inputs) over STEPS."""
    state = loop.initial_state(batch)
    carry = (state.x_bar, state.actuators, state.controller, state.dryden, state.diverged)
    ref_bar, cos_h, sin_h = _reference(loop, batch, STEPS)
    return carry, (ref_bar, cos_h, sin_h, np.zeros((batch, STEPS, loop.n_meas)), np.zeros((batch, STEPS, 3)),
                   np.zeros((batch, STEPS, loop._Aw.shape[0])))


def reverse_arguments(loop, batch: int):
    """Example carry and inputs of a loop's reverse time loop (at trim) over STEPS."""
    carry, _ = loop_arguments(loop, batch)
    states = np.repeat(np.concatenate(carry[:4], axis=1)[:, None], STEPS, axis=1)
    return (np.zeros(states[:, 0].shape),), (states, np.zeros((batch, STEPS, 18)), *_reference(loop, batch, STEPS),
                                             np.ones((batch, STEPS, 12)), np.ones((batch, STEPS), dtype=bool))


def part_compile(args) -> None:
    from jax._src import compilation_cache           # is_cache_used() is memoised: reset it
    jax = jax_module()
    jax.clear_caches()
    jax.config.update("jax_enable_compilation_cache", False)
    compilation_cache.reset_cache()
    print(f"\n2. compiled functions, compiled cold ({STEPS} samples, rows bucket = the batch's)\n"
          f"{'function':34s} {'rows':>5s} {'lower s':>8s} {'compile s':>10s} {'HLO lines':>10s} {'us/row/sample':>14s}")
    loops = {"nonlinear loop": make_env("gain", True).pair.reference,
             "iqc model loop (m = 0)": make_env("iqc", True).pair.model,
             "eom model loop (m = 0)": make_env("eom", True).pair.model}
    for name, loop in loops.items():
        for what, scan, arguments, batches in (
                ("forward", loop._scan, loop_arguments, (1, args.batch)),
                ("reverse", _loop_adjoint(loop).reverse, reverse_arguments, (1,))):
            for batch in batches:
                carry, inputs = arguments(loop, batch)
                start = time.perf_counter()
                lowered = scan.lower(carry, inputs)
                lower = time.perf_counter() - start
                start = time.perf_counter()
                lowered.compile()
                compile_s = time.perf_counter() - start
                scan(carry, inputs)
                best = best_time(lambda: scan(carry, inputs), args.repeats)
                print(f"{name + ' ' + what:34s} {batch:5d} {lower:8.2f} {compile_s:10.2f} "
                      f"{len(lowered.as_text().splitlines()):10d} {1e6 * best / (batch * STEPS):14.3f}", flush=True)
    jax.config.update("jax_enable_compilation_cache", True)
    compilation_cache.reset_cache()


def part_power(budget: int, starts: int) -> None:
    """Wall time of a power search of ``budget`` simulations with 1 and ``starts`` iterates."""
    env = make_env("gain", True)
    print(f"\n3. power iteration on the compiled gain env, {budget} simulations, stopping rule off")
    print(f"{'starts':>6s} {'wall s':>8s} {'s/sim':>8s} {'simulations':>12s} {'best':>8s}")
    for k in (1, starts):
        agent = agents.make("power", starts=k, tol=0.0)
        agent.run(env, budget, seed=1)                     # warm-up: compiles this block's shapes
        start = time.perf_counter()
        result = agent.run(env, budget, seed=0)
        wall = time.perf_counter() - start
        print(f"{k:6d} {wall:8.2f} {wall / result.n_simulations:8.4f} {result.n_simulations:12d} "
              f"{result.best_objective:8.4f}", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64, help="the Monte Carlo batch")
    parser.add_argument("--grad-batch", type=int, default=8, help="the batch of the batched gradient")
    parser.add_argument("--repeats", type=int, default=5, help="calls per figure on the compiled path")
    parser.add_argument("--numpy-repeats", type=int, default=1, help="calls per figure on the numpy path")
    parser.add_argument("--kinds", nargs="+", default=["iqc", "eom", "gain"])
    parser.add_argument("--power-budget", type=int, default=120)
    parser.add_argument("--starts", type=int, default=8)
    args = parser.parse_args(argv)
    part_costs(args)
    part_compile(args)
    part_power(args.power_budget, args.starts)


if __name__ == "__main__":
    main()
