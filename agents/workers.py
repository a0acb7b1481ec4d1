"""Run N local CMA-ES worker processes on one Optuna study (``python -m agents.workers``).

Each worker is a separate process with its own env and seed (``seed + index``) that asks, simulates
and tells whole generations on the shared study; Optuna's storage serialises their trials, so
workers on other machines can join the same study through an RDB URL. Example::

    python -m agents.workers --storage journal:///tmp/lti.log --study lti20 --workers 2 \\
        --env lti-20 --budget 200 --seed 0 --out runs/workers

Each worker writes ``worker-<i>.json`` (its :class:`~agents.base.FalsificationResult`) to
``--out``; the command prints each worker's simulations, the trials in the study and the best value.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from pathlib import Path

from agents._cli import add_env_arguments, env_from_args, run_cli


def _worker(index: int, args: argparse.Namespace) -> None:
    from agents.cmaes import CmaEs

    env, _ = env_from_args(args)
    agent = CmaEs(storage=args.storage, study_name=args.study, popsize=args.popsize,
                  restarts=not args.no_restarts)
    result = agent.run(env, args.budget, seed=args.seed + index)
    result.save(Path(args.out) / f"worker-{index}.json")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m agents.workers", description=__doc__.split("\n")[0])
    parser.add_argument("--storage", required=True,
                        help="journal:///path.log, sqlite:///path.db or an RDB URL")
    parser.add_argument("--study", required=True, help="study name (shared by the workers)")
    parser.add_argument("--workers", type=int, default=2, help="number of local worker processes")
    add_env_arguments(parser, "lti-20")
    parser.add_argument("--budget", type=int, default=200, help="simulations per worker")
    parser.add_argument("--seed", type=int, default=0, help="worker i uses seed + i")
    parser.add_argument("--popsize", type=int, default=None, help="CMA-ES population")
    parser.add_argument("--no-restarts", action="store_true", help="disable IPOP restarts")
    parser.add_argument("--out", default="runs/workers", help="folder of the worker results")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be at least 1, got {args.workers}")
    if args.budget < 1:
        parser.error(f"--budget must be at least 1, got {args.budget}")
    if args.storage.startswith(":memory:") or args.storage == "memory":
        parser.error("worker processes cannot share an in-memory study; use a journal or RDB URL")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(i, args)) for i in range(args.workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    failed = [i for i, p in enumerate(procs) if p.exitcode != 0]
    if failed:
        print(f"workers {failed} failed (exit codes {[procs[i].exitcode for i in failed]})",
              file=sys.stderr)
        return 1
    from agents.base import FalsificationResult
    from agents.cmaes import open_storage, study_trials

    results = [FalsificationResult.load(Path(args.out) / f"worker-{i}.json")
               for i in range(args.workers)]
    trials = study_trials(open_storage(args.storage), args.study)
    for i, r in enumerate(results):
        print(f"worker {i}: {r.n_simulations} simulations, best {r.best_objective:.6g}")
    total = sum(r.n_simulations for r in results)
    best = max((t.value for t in trials), default=float("nan"))
    print(f"study {args.study}: {len(trials)} complete trials ({total} simulated by these workers), "
          f"best {best:.6g}")
    return 0


if __name__ == "__main__":
    run_cli(main)
