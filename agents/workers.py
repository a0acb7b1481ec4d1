"""Run N local CMA-ES worker processes, each on its own island of one study (``lftgym workers``).

Worker ``i`` has index ``I = --first-worker + i``, its own env, seed ``--seed + I`` and its own
study, island ``I`` (``STUDY.wI``: an independent IPOP-CMA-ES run family, see
:func:`agents.cmaes.islands`), of which it is the only writer; so it never reads its study after
joining it, and it stores its unsaved batches in one trial (one transaction) once the oldest began
simulating ``--write-interval`` seconds ago, the rest at each restart and at its end: a killed
worker loses at most the batches begun in that time and the one in flight, and leaves nothing
RUNNING or half-written. Workers on other machines join the same
study through an RDB URL with their own index range (``--first-worker``). Example::

    lftgym workers --storage journal:///tmp/lti.log --study lti20 --workers 2 \\
        --env lti-20 --budget 200 --seed 0 --out runs/workers

The storage (its tables, for an RDB URL) is opened once here before any worker starts, so the
workers never race to create it. Each worker writes ``worker-<I>.json`` (its
:class:`~agents.base.FalsificationResult`) to ``--out``; the command prints each worker's
simulations (or, for a worker that failed, one line with its cause), then the study's islands (on
every machine), the trials in them, the simulations they hold and the best value, and exits with 1
if a worker failed. Running it again continues the same islands.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import signal
import sys
from pathlib import Path

from agents._cli import add_env_arguments, env_from_args
from lftgym.errors import ConfigError

WRITE_INTERVAL_S = 1.0  # default --write-interval: what a killed worker may lose, in seconds


def _cause(exc: BaseException) -> str:
    """One line naming an exception: its message, prefixed by its type unless it is ours."""
    from lftgym.errors import LftgymError

    text = (str(exc).strip().splitlines() or [""])[0]
    return text if isinstance(exc, LftgymError) and text else f"{type(exc).__name__}: {text}"


def _worker(index: int, args: argparse.Namespace) -> None:
    """Body of worker ``index``: run the agent on its island, save its result, or save the cause of
    its failure."""
    out = Path(args.out)
    try:
        from agents.cmaes import CmaEs, island_name

        env, _ = env_from_args(args)
        agent = CmaEs(storage=args.storage, study_name=island_name(args.study, index),
                      popsize=args.popsize, restarts=not args.no_restarts,
                      write_interval_s=args.write_interval)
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
    parser.add_argument("--study", required=True,
                        help="study name; worker I writes its island STUDY.wI")
    parser.add_argument("--workers", type=int, default=2, help="number of local worker processes")
    parser.add_argument("--first-worker", type=int, default=0,
                        help="index of the first worker here (another machine: the next free one)")
    parser.add_argument("--write-interval", type=float, default=WRITE_INTERVAL_S,
                        help="a worker stores its simulated batches in one trial once the oldest "
                             "began this many seconds ago: what a kill may lose (default "
                             f"{WRITE_INTERVAL_S:g}; 0: one trial per batch)")
    add_env_arguments(parser, "lti-20")
    parser.add_argument("--budget", type=int, default=200, help="simulations per worker")
    parser.add_argument("--seed", type=int, default=0, help="worker I uses seed + I")
    parser.add_argument("--popsize", type=int, default=None, help="CMA-ES population")
    parser.add_argument("--no-restarts", action="store_true", help="disable IPOP restarts")
    parser.add_argument("--out", default="runs/workers", help="folder of the worker results")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be at least 1, got {args.workers}")
    if args.first_worker < 0:
        parser.error(f"--first-worker must be at least 0, got {args.first_worker}")
    if args.budget < 1:
        parser.error(f"--budget must be at least 1, got {args.budget}")
    if not args.write_interval >= 0:
        parser.error(f"--write-interval must be at least 0, got {args.write_interval}")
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
    from agents.cmaes import islands, stored_evaluations
    from agents.storage import open_storage

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    indices = range(args.first_worker, args.first_worker + args.workers)
    for i in indices:  # results of an earlier command must not be taken for these
        for suffix in (".json", ".error"):
            (out / f"worker-{i}{suffix}").unlink(missing_ok=True)
    storage = open_storage(args.storage)  # creates the tables once, before any worker
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(i, args)) for i in indices]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    total, failed = 0, 0
    for i, p in zip(indices, procs):
        path = out / f"worker-{i}.json"
        if p.exitcode == 0 and path.exists():
            r = FalsificationResult.load(path)
            total += r.n_simulations
            print(f"worker {i}: {r.n_simulations} simulations, best {r.best_objective:.6g}")
        else:
            failed += 1
            print(f"worker {i} failed: {_failure(i, p.exitcode, out)}")
    n_islands = len(islands(storage, args.study))
    stored = stored_evaluations(storage, args.study)
    n_trials = len({(e.island, e.run, e.trial) for e in stored})  # every trial holds a batch
    best = max((e.value for e in stored), default=float("nan"))
    done = f"{args.workers - failed} of {args.workers} workers" if failed else "these workers"
    print(f"study {args.study}: {n_islands} island{'s' * (n_islands != 1)}, {n_trials} trials "
          f"holding {len(stored)} simulations ({total} simulated by {done}), best {best:.6g}")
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
