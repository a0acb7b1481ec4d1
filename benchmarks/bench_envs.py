"""Environment steps per second, single environment versus the native batched vector version.

Prints, side by side, for ErrorGain on the UAS closed loop (nonlinear vs linearised-EOM model) and
on an LTI pair: steps/s of one ``gymnasium.make`` environment stepped in a loop, steps/s of the
``vector_entry_point`` version with ``--batch`` sub-environments (counting every sub-environment's
step), and runs/s of the black-box ``evaluate`` on a batch of that size.

Usage: ``python benchmarks/bench_envs.py [--batch 64] [--seconds 3]``
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import lftgym  # noqa: F401  (registers the environments)

UAS = dict(pair="uas", n_segments=10, segment_steps=25)


def lti_kwargs() -> dict:
    rng = np.random.default_rng(0)

    def system(n, radius):
        A = rng.standard_normal((n, n))
        A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
        return A, rng.standard_normal((n, 2)), rng.standard_normal((2, n)), rng.standard_normal((2, 2))

    return dict(pair="lti", reference=system(4, 0.9), model=system(3, 0.8), n_segments=10, segment_steps=25)


def _time_loop(step, seconds: float) -> tuple[int, float]:
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        n += 1
    return n, time.perf_counter() - start


def bench(name: str, kwargs: dict, batch: int, seconds: float) -> tuple[str, float, float, float]:
    rng = np.random.default_rng(1)
    env = gym.make("lftgym/ErrorGain-v0", **kwargs)
    env.reset(seed=0)
    state = {"done": False}

    def single():
        if state["done"]:
            env.reset()
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        state["done"] = terminated or truncated

    n1, t1 = _time_loop(single, seconds)
    venv = gym.make_vec("lftgym/ErrorGain-v0", num_envs=batch, vectorization_mode="vector_entry_point", **kwargs)
    venv.reset(seed=0)
    nb, tb = _time_loop(lambda: venv.step(rng.uniform(-1, 1, venv.action_space.shape)), seconds)
    params = rng.uniform(-1, 1, (batch, env.unwrapped.param_dim))
    ne, te = _time_loop(lambda: env.unwrapped.evaluate(params), seconds)
    return name, n1 / t1, nb * batch / tb, ne * batch / te


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args(argv)
    rows = [bench("ErrorGain UAS (25 samples/step)", UAS, args.batch, args.seconds),
            bench("ErrorGain LTI (25 samples/step)", lti_kwargs(), args.batch, args.seconds)]
    print(f"{'environment':34s} {'single steps/s':>15s} {f'batch {args.batch} steps/s':>18s} "
          f"{'speed-up':>9s} {'evaluate runs/s':>16s}")
    for name, single, batched, runs in rows:
        print(f"{name:34s} {single:15.1f} {batched:18.1f} {batched / single:8.1f}x {runs:16.1f}")


if __name__ == "__main__":
    main()
