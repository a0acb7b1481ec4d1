"""Run N local CMA-ES worker processes on one Optuna study (``lftgym workers``).

Each worker is a separate process with its own env and seed (``seed + index``) that asks, simulates
and stores whole generations on the shared study, one trial per generation; Optuna's storage
serialises their trials, so workers on other machines can join the same study through an RDB URL.
Example::

    lftgym workers --storage journal:///tmp/lti.log --study lti20 --workers 2 \\
        --env lti-20 --budget 200 --seed 0 --out runs/workers

The storage (its tables, for an RDB URL) is opened once here before any worker starts, so the
workers never race to create it; the first worker to open the study creates it (Optuna makes that
atomic) and the others join. Each worker writes ``worker-<i>.json`` (its
:class:`~agents.base.FalsificationResult`) to ``--out``; the command prints each worker's
simulations (or, for a worker that failed, one line with its cause), the trials in the study, the
simulations they hold and the best value, and exits with 1 if a worker failed. Running it again
continues the same study.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import signal
import sys
from pathlib import Path

from agents._cli import add_env_arguments, env_from_args
from lftgym.errors import ConfigError


def _cause(exc: BaseException) -> str:
    """One line naming an exception: its message, prefixed by its type unless it is ours."""
    from lftgym.errors import LftgymError

    text = (str(exc).strip().splitlines() or [""])[0]
    return text if isinstance(exc, LftgymError) and text else f"{type(exc).__name__}: {text}"


def _worker(index: int, args: argparse.Namespace) -> None:
    """Body of worker ``index``: run the agent, save its result, or save the cause of its failure."""
    out = Path(args.out)
    try:
        from agents.cmaes import CmaEs

        env, _ = env_from_args(args)
        agent = CmaEs(storage=args.storage, study_name=args.study, popsize=args.popsize,
                      restarts=not args.no_restarts)
        result = agent.run(env, args.budget, seed=args.seed + index)
        result.save(out / f"worker-{index}.json")
    except BaseException as exc:  # noqa: BLE001  (the parent reports it in one line)
        (out / f"worker-{index}.error").write_text(_cause(exc))
        sys.exit(1)


def parse_args(argv=None) -> argparse.Namespace:
    """Parse the command line of ``lftgym workers``."""
    parser = argparse.ArgumentParser(prog="lftgym workers", description=__doc__.split("\n")[0])
    parser.add_argument("--storage", required=True,
                        help="journal:///path.log, sqlite:///path.db or an RDB URL such as "
                             "postgresql://user@host/db")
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


def _failure(index: int, exitcode: int | None, out: Path) -> str:
    """Why worker ``index`` failed: the cause it wrote, else how its process ended."""
    error = out / f"worker-{index}.error"
    if error.exists():
        return error.read_text()
    if exitcode is not None and exitcode < 0:
        return f"killed by signal {signal.Signals(-exitcode).name}"
    return f"exited with code {exitcode} without a result"


def run_workers(args: argparse.Namespace) -> int:
    """Open the storage, run the workers, print their summary; 1 if a worker failed, else 0."""
    from agents.base import FalsificationResult
    from agents.cmaes import open_storage, stored_evaluations, study_trials

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i in range(args.workers):  # results of an earlier command must not be taken for these
        for suffix in (".json", ".error"):
            (out / f"worker-{i}{suffix}").unlink(missing_ok=True)
    storage = open_storage(args.storage)  # creates the tables once, before any worker
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(i, args)) for i in range(args.workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    total, failed = 0, 0
    for i, p in enumerate(procs):
        path = out / f"worker-{i}.json"
        if p.exitcode == 0 and path.exists():
            r = FalsificationResult.load(path)
            total += r.n_simulations
            print(f"worker {i}: {r.n_simulations} simulations, best {r.best_objective:.6g}")
        else:
            failed += 1
            print(f"worker {i} failed: {_failure(i, p.exitcode, out)}")
    n_trials = len(study_trials(storage, args.study))
    stored = stored_evaluations(storage, args.study)
    best = max((e.value for e in stored), default=float("nan"))
    done = f"{args.workers - failed} of {args.workers} workers" if failed else "these workers"
    print(f"study {args.study}: {n_trials} trials holding {len(stored)} simulations ({total} "
          f"simulated by {done}), best {best:.6g}")
    return 1 if failed else 0


def main(argv=None) -> int:
    """Run ``lftgym workers``; a setting or storage error is one line on stderr (exit code 2)."""
    args = parse_args(argv)
    try:
        return run_workers(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
