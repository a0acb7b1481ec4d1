"""Run N local CMA-ES worker processes, each on its own island of one study (``lftgym workers``).

Worker ``i`` has index ``I = --first-worker + i``, its own env, seed ``--seed + I`` and its own
study, island ``I`` (``STUDY.wI``: an independent IPOP-CMA-ES run family, see
:mod:`agents.study_records`), of which it is the only writer (a second process on it is refused
before it simulates anything: :mod:`agents.writer_lock`); so it never reads its study after
joining it, and it stores its unsaved batches in one trial (one transaction) once the oldest began
simulating ``--write-interval`` seconds ago, the rest at each restart and at its end. Every batch
is in its spill file ``--out/worker-I.spill`` (:mod:`agents.spill`) as soon as it is simulated:
what a killed worker, or one that stopped because the database stayed away for longer than
``--retry-window``, had not stored is stored by the next run of the same command (same
``--out``). Workers on other machines join the same study through an RDB URL with their own index
range (``--first-worker``). Example::

    lftgym workers --storage journal:///tmp/lti.log --study lti20 --workers 2 \\
        --env lti-20 --budget 200 --seed 0 --out runs/workers

Every setting is checked here before any worker starts (the storage can be shared and opened,
the islands are free, the env can be made, the population and the budget fit the machine's
memory), so the workers never race to create the storage's tables. Each worker writes
``worker-<I>.json`` (its :class:`~agents.base.FalsificationResult`) to ``--out``; the command
prints each worker's simulations (or, for a worker that failed, one line with its cause), then
the study's islands (on every machine), the trials in them, the simulations they hold and the best
value, and exits with 1 if a worker failed (2: a setting refused; 130: Ctrl-C, after which the
workers store what they simulated and stop). Workers end with the command: a worker whose parent
died stores what it can and stops. Running it again continues the same islands.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from pathlib import Path

from agents._cli import ArgumentParser, add_env_arguments, env_from_args
from lftgym._cli import run_command, writable_folder
from lftgym.errors import LftgymError

WRITE_INTERVAL_S = 1.0  # default --write-interval, in seconds
STOP_WAIT_S = 30.0  # how long a worker told to stop may take before it is killed


class _Stopped(BaseException):
    """A worker was told to stop (SIGTERM: Ctrl-C in its parent, or its parent died)."""


def _cause(exc: BaseException) -> str:
    """One line naming an exception: its message, prefixed by its type unless it is ours."""
    if isinstance(exc, _Stopped):
        return str(exc)
    text = (str(exc).strip().splitlines() or [""])[0]
    return text if isinstance(exc, LftgymError) and text else f"{type(exc).__name__}: {text}"


def _stop(signum, frame) -> None:
    raise _Stopped("stopped by its parent before the end of its budget")


def _watch_parent(parent: int) -> None:
    """Stop this worker (SIGTERM to itself) once its parent process is gone (no orphans)."""
    while os.getppid() == parent:
        time.sleep(0.2)
    os.kill(os.getpid(), signal.SIGTERM)


def _worker(index: int, args: argparse.Namespace, parent: int) -> None:
    """Body of worker ``index``: run the agent on its island, save its result, or save the cause of
    its failure."""
    signal.signal(signal.SIGTERM, _stop)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    out = Path(args.out)
    try:
        env, _ = env_from_args(args)
        agent = _agent(args, index)
        result = agent.run(env, args.budget, seed=args.seed + index)
        result.save(out / f"worker-{index}.json")
    except BaseException as exc:  # noqa: BLE001  (the parent reports it in one line)
        (out / f"worker-{index}.error").write_text(_cause(exc))
        sys.exit(1)


def _agent(args: argparse.Namespace, index: int):
    """Worker ``index``'s agent (raises ConfigError for a setting it refuses)."""
    from agents.cmaes import CmaEs, island_name

    return CmaEs(storage=args.storage, study_name=island_name(args.study, index),
                 popsize=args.popsize, restarts=not args.no_restarts,
                 write_interval_s=args.write_interval, retry_s=args.retry_window,
                 spill_file=Path(args.out) / f"worker-{index}.spill")


def parse_args(argv=None) -> argparse.Namespace:
    """Parse the command line of ``lftgym workers``."""
    from agents.storage import RETRY_S

    parser = ArgumentParser(prog="lftgym workers", description=__doc__.split("\n")[0])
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
                             f"began this many seconds ago (default {WRITE_INTERVAL_S:g}; 0: one "
                             "trial per batch)")
    parser.add_argument("--retry-window", type=float, default=RETRY_S,
                        help="how long a worker waits for a database that went away before it "
                             f"stops, its unsaved work kept in --out (default {RETRY_S:g} s)")
    add_env_arguments(parser, "lti-20")
    parser.add_argument("--budget", type=int, default=200, help="simulations per worker")
    parser.add_argument("--seed", type=int, default=0, help="worker I uses seed + I (>= 0)")
    parser.add_argument("--popsize", type=int, default=None, help="CMA-ES population")
    parser.add_argument("--no-restarts", action="store_true", help="disable IPOP restarts")
    parser.add_argument("--out", default="runs/workers", help="folder of the worker results")
    args = parser.parse_args(argv)
    for option, value, low in (("--workers", args.workers, 1), ("--first-worker", args.first_worker, 0),
                               ("--budget", args.budget, 1), ("--seed", args.seed, 0)):
        if value < low:
            parser.error(f"{option} must be at least {low}, got {value}")
    if not args.write_interval >= 0:
        parser.error(f"--write-interval must be at least 0, got {args.write_interval}")
    if not 0 <= args.retry_window < float("inf"):
        parser.error(f"--retry-window must be a number of seconds >= 0, got {args.retry_window}")
    return args


def check(args: argparse.Namespace):
    """Every check before a worker starts; returns the opened storage.

    Raises
    ------
    ConfigError
        For an output folder that cannot be written, a storage that processes cannot share or
        that cannot be opened, an unknown env, settings the agent refuses, runs that do not fit
        in memory, an island that another process writes, or a spill file of another island.
    """
    from agents.base import env_dims
    from agents.spill import Spill
    from agents.storage import check_shared, open_storage
    from agents.writer_lock import WriterLock

    out = writable_folder(args.out)
    check_shared(args.storage)
    env, _ = env_from_args(args)
    param_dim = env_dims(env)[0]
    indices = range(args.first_worker, args.first_worker + args.workers)
    agents = [_agent(args, i) for i in indices]
    agents[0].check_run(param_dim, args.budget, processes=args.workers)
    storage = open_storage(args.storage)  # creates the tables once, before any worker
    for agent in agents:
        agent.check_island(storage, param_dim)
        with WriterLock(storage, agent.study_name, exclusive=args.write_interval > 0,
                        retry_s=args.retry_window):
            Spill(agent.spill_file, agent.study_name).pending()
    for i in indices:  # results of an earlier command must not be taken for these
        for suffix in (".json", ".error"):
            (out / f"worker-{i}{suffix}").unlink(missing_ok=True)
    return storage


def _failure(index: int, exitcode: int | None, out: Path) -> str:
    """Why worker ``index`` failed: the cause it wrote, else how its process ended."""
    error = out / f"worker-{index}.error"
    if error.exists():
        return error.read_text()
    if exitcode is not None and exitcode < 0:
        return f"killed by signal {signal.Signals(-exitcode).name}"
    return f"exited with code {exitcode} without a result"


def _start(args: argparse.Namespace, indices: range) -> list:
    """Start the workers, with Ctrl-C ignored in them (the parent stops them: :func:`_join`)."""
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(i, args, os.getpid())) for i in indices]
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited by the new processes
    try:
        for p in procs:
            p.start()
    finally:
        signal.signal(signal.SIGINT, previous)
    return procs


def _join(procs: list) -> bool:
    """Wait for the workers; on Ctrl-C (or SIGTERM) tell them to stop (SIGTERM: they store what
    they simulated), kill those that take longer than ``STOP_WAIT_S``. Returns whether it was
    interrupted."""
    try:
        for p in procs:
            p.join()
        return False
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut this short
        for p in procs:
            if p.is_alive():
                p.terminate()
        deadline = time.monotonic() + STOP_WAIT_S
        for p in procs:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join()
        return True


def summary(args: argparse.Namespace, storage, indices: range, procs: list) -> int:
    """Print a line per worker and one for the study; returns the number of failed workers.

    The study line reads the storage (waiting ``--retry-window`` for a database that went away);
    when it cannot, it says so and where the unsaved simulations are.
    """
    from agents.base import FalsificationResult
    from agents.cmaes import islands, stored_evaluations
    from agents.spill import Spill
    from agents.storage import describe, retry

    out = Path(args.out)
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
    done = (f"the {args.workers - failed} of {args.workers} workers that finished" if failed
            else "these workers")
    kept = {i: Spill(out / f"worker-{i}.spill", "").simulations() for i in indices}
    spilled = sum(kept.values())
    tail = (f"; {spilled} simulations not stored yet are kept in "
            f"{', '.join(str(out / f'worker-{i}.spill') for i, n in kept.items() if n)} (run the "
            "same command again to store them)" if spilled else "")

    def read():
        return len(islands(storage, args.study)), stored_evaluations(storage, args.study)

    try:
        n_islands, stored = retry(read, args.retry_window, describe(storage))
    except LftgymError as exc:
        print(f"study {args.study}: cannot be read now ({exc}); {total} simulated by {done}{tail}")
        return failed
    n_trials = len({(e.island, e.run, e.trial) for e in stored})  # every trial holds a batch
    best = f"best {max(e.value for e in stored):.6g}" if stored else "nothing stored"
    print(f"study {args.study}: {n_islands} island{'s' * (n_islands != 1)}, {n_trials} trials "
          f"holding {len(stored)} simulations ({total} simulated by {done}), {best}{tail}")
    return failed


def run_workers(args: argparse.Namespace) -> int:
    """Check, run the workers, print their summary; 1 if a worker failed, 130 if interrupted."""
    storage = check(args)
    indices = range(args.first_worker, args.first_worker + args.workers)
    procs = _start(args, indices)
    interrupted = _join(procs)
    failed = summary(args, storage, indices, procs)
    if interrupted:
        raise KeyboardInterrupt
    return 1 if failed else 0


def main(argv=None) -> int:
    """Run ``lftgym workers``; a setting or storage error is one ``error:`` line (exit status 2),
    Ctrl-C one ``interrupted:`` line (exit status 130)."""
    args = parse_args(argv)
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # as Ctrl-C: stop them
    try:
        return run_command(lambda: run_workers(args), interrupted=lambda: (
            f"the workers stored what they simulated in study {args.study}; what a worker had not "
            f"stored is kept in its spill file in {args.out}/; run the same command again to "
            "continue"))
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
