"""Storage cost of CMA-ES falsification: in memory, SQLite, journal file and PostgreSQL side by side.

For one budget (total simulations) on one problem it measures, each on a fresh storage:

- ``1 process``: ``CmaEs(storage=...).run(env, budget)`` in this process, after a warm-up run, and
  its overhead: its wall time less the time spent simulating (the result's evaluation times), per
  simulation and per stored trial (one per batch: a generation, a start point or a tail);
- ``2 workers``: two spawned processes on one study, ``budget / 2`` each, each on its own island
  and with its spill file as ``lftgym workers`` runs them, with the workers' default write interval
  (``agents.workers.WRITE_INTERVAL_S``, printed; in memory: each on a storage of its own, the
  floor of every shared storage on this machine): ``search`` is the wall time from a common start
  signal (both imported, env built, storage connection open: process start-up) to the last
  worker's end, every study and trial read and write included; ``interval 0`` is the same search
  with one trial per batch (``--write-interval 0``: the cost of per-batch writes); ``command`` is
  the wall time of the whole ``lftgym workers`` command (process starts, imports, connections and
  the summary included);

and prints each time with its ratio to the single-process in-memory wall time (the target of
issue 17: at most 2 for 2 workers on PostgreSQL). Every time but ``command`` is the best of
``--repeats`` runs (default 3), each on a fresh study: on a shared machine one run of a tenth of a
second moves 2x. PostgreSQL is a throwaway server started here
(``tests/pg_server.py``) unless ``--postgres URL`` names a database (the benchmark writes the
studies ``oneR``, ``searchR``, ``search0-R`` (R the repeat) and ``command`` there: give it an
empty one).
``--fresh-starts N`` also runs the workers command N times in a row on fresh SQLite files, after
the timings, and counts the failures.

Usage: ``python benchmarks/bench_storage.py [--env lti-20] [--budget 400] [--fresh-starts 20]``
"""

from __future__ import annotations

import argparse
import contextlib
import io
import multiprocessing as mp
import shutil
import sys
import tempfile
import time
from pathlib import Path

from pipeline.study.threads import single_threaded_blas

TESTS = Path(__file__).resolve().parent.parent / "tests"
KINDS = ("memory", "journal", "sqlite", "postgresql")


def _search_worker(url: str, study: str, env: str, budget: int, index: int, popsize,
                   interval: float, spill: str, ready, go, done) -> None:
    """Worker ``index``, on its island and with its spill file as ``lftgym workers`` runs it:
    import and build everything and open the storage, wait for ``go``, time the search."""
    import cmaes  # noqa: F401  (imported by the first study-run otherwise: process start-up)

    import agents
    from agents.cmaes import island_name
    from agents.storage import open_storage
    from agents.problems import make_env

    e = make_env(env)
    agent = agents.make("cmaes", storage=open_storage(url), study_name=island_name(study, index),
                        popsize=popsize, write_interval_s=interval, spill_file=spill)
    ready.put(index)
    go.wait()
    agent.run(e, budget, seed=index)
    done.put(time.perf_counter())


def two_worker_search(url: str, args, study: str, interval: float) -> float:
    """Seconds from the common start to the last of two workers' end (``budget / 2`` each, write
    interval ``interval``)."""
    from agents.storage import open_storage

    open_storage(url)  # the tables, once, as `lftgym workers` does
    ctx = mp.get_context("spawn")
    ready, done, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    spills = Path(tempfile.mkdtemp(prefix="bench-spill-"))
    procs = [ctx.Process(target=_search_worker, args=(url, study, args.env, args.budget // 2, i,
                                                     args.popsize, interval,
                                                     str(spills / f"worker-{i}.spill"), ready, go,
                                                     done))
             for i in range(2)]
    for p in procs:
        p.start()
    for _ in procs:
        ready.get(timeout=300)
    start = time.perf_counter()
    go.set()
    ends = [done.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    shutil.rmtree(spills, ignore_errors=True)
    if any(p.exitcode for p in procs):
        raise RuntimeError(f"a worker failed on {url}")
    return max(ends) - start


def two_worker_command(url: str, args, study: str, out: Path) -> float:
    """Seconds of the whole ``lftgym workers`` command with 2 workers, ``budget / 2`` each (its
    default write interval)."""
    from agents import workers

    argv = ["--storage", url, "--study", study, "--workers", "2", "--env", args.env,
            "--budget", str(args.budget // 2), "--out", str(out)]
    if args.popsize:
        argv += ["--popsize", str(args.popsize)]
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = workers.main(argv)
    if rc != 0:
        raise RuntimeError(f"lftgym workers failed on {url}")
    return time.perf_counter() - start


def one_process(url, args, env, study: str) -> tuple[float, float, float]:
    """Seconds of one in-process CMA-ES run of the whole budget on storage ``url``, and its
    overhead (wall time less simulation time) in milliseconds per simulation and per stored trial
    (one per batch)."""
    import agents
    from agents.cmaes import study_trials
    from agents.storage import open_storage

    storage = open_storage(url)
    agent = agents.make("cmaes", storage=storage, study_name=study, popsize=args.popsize)
    start = time.perf_counter()
    result = agent.run(env, args.budget, seed=0)
    wall = time.perf_counter() - start
    overhead = 1e3 * (wall - sum(e.wall_time for e in result.evaluations))
    return wall, overhead / args.budget, overhead / len(study_trials(storage, study))


def fresh_starts(n: int, folder: Path) -> int:
    """Run ``lftgym workers`` (2 workers, 8 simulations each) on ``n`` fresh SQLite files."""
    from agents import workers

    failed = 0
    for i in range(n):
        url = f"sqlite:///{folder}/fresh-{i}.db"
        with contextlib.redirect_stdout(io.StringIO()) as out:
            rc = workers.main(["--storage", url, "--study", "s", "--workers", "2", "--budget", "8",
                               "--env", "lti-8", "--out", str(folder / f"fresh-{i}")])
        if rc != 0:
            failed += 1
            print(f"  start {i} failed:\n{out.getvalue()}")
    return failed


def main(argv=None) -> int:
    """Run the benchmark and print its table."""
    single_threaded_blas()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="lti-20", help="problem (agents.problems.make_env spec)")
    parser.add_argument("--budget", type=int, default=400, help="total simulations (even)")
    parser.add_argument("--popsize", type=int, default=None, help="CMA-ES population")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--postgres", default=None, help="URL of an empty PostgreSQL database "
                        "(default: a throwaway server)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per time (the best is shown)")
    parser.add_argument("--fresh-starts", type=int, default=0, help="fresh SQLite starts to run")
    args = parser.parse_args(argv)

    import agents
    from agents.problems import make_env
    from agents.workers import WRITE_INTERVAL_S

    env = make_env(args.env)
    agents.make("cmaes", popsize=args.popsize).run(env, min(args.budget, 50), seed=1)  # warm up
    folder = Path(tempfile.mkdtemp(prefix="bench-storage-"))
    server = None
    try:
        memory, per_sim, per_trial = _best(args.repeats, lambda r: one_process(None, args, env, f"m{r}"))
        print(f"{args.env}, {args.budget} simulations; ratios to 1 process in memory "
              f"({memory:.3f} s); overhead: ms not spent simulating, per simulation and per "
              "stored trial (one per batch)")
        print(f"2 workers: one island each, write interval {WRITE_INTERVAL_S:g} s (the workers' "
              "default); interval 0: the same search with one trial per batch")
        print(f"{'storage':<11} {'1 process':>10} {'ratio':>6} {'ms/sim':>6} {'ms/trial':>8} "
              f"{'2 workers: search':>18} {'ratio':>6} {'interval 0':>10} {'ratio':>6} "
              f"{'command':>8} {'ratio':>6}")
        # 2 workers in memory: each its own storage, the floor of any shared one on this machine
        floor = _best(args.repeats, lambda r: two_worker_search(None, args, f"search{r}", WRITE_INTERVAL_S))
        print(f"{'memory':<11} {memory:>9.3f}s {1.0:>6.2f} {per_sim:>6.2f} {per_trial:>8.2f} "
              f"{floor:>17.3f}s {floor / memory:>6.2f}")
        for kind in args.kinds:
            if kind == "memory":
                continue
            if kind == "postgresql" and args.postgres is None:
                sys.path.insert(0, str(TESTS))
                from pg_server import PostgresServer

                server = PostgresServer().start()
            url = _url(kind, folder, args.postgres, server)
            one, per_sim, per_trial = _best(args.repeats, lambda r: one_process(url, args, env, f"one{r}"))
            search = _best(args.repeats, lambda r: two_worker_search(url, args, f"search{r}", WRITE_INTERVAL_S))
            search0 = _best(args.repeats, lambda r: two_worker_search(url, args, f"search0-{r}", 0.0))
            command = two_worker_command(url, args, "command", folder / f"out-{kind}")
            print(f"{kind:<11} {one:>9.3f}s {one / memory:>6.2f} {per_sim:>6.2f} {per_trial:>8.2f} "
                  f"{search:>17.3f}s {search / memory:>6.2f} {search0:>9.3f}s "
                  f"{search0 / memory:>6.2f} {command:>7.2f}s {command / memory:>6.1f}")
            if kind == "postgresql":
                verdict = "met" if search <= 2 * memory else "missed"
                print(f"target: 2 workers on PostgreSQL within 2x of 1 process in memory: {verdict} "
                      f"(search {search / memory:.2f}x; interval 0: {search0 / memory:.2f}x; "
                      f"whole command {command / memory:.1f}x)")
        if args.fresh_starts:  # after the timings, which they slowed down when run first
            failed = fresh_starts(args.fresh_starts, folder)
            print(f"fresh SQLite starts with 2 workers: {args.fresh_starts}, failed: {failed}")
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(folder, ignore_errors=True)
    return 0


def _best(n: int, run):
    """The fastest of ``run(0) .. run(n - 1)``: a time, or a tuple whose first entry is one."""
    return min((run(r) for r in range(max(1, n))), key=lambda out: out[0] if isinstance(out, tuple) else out)


def _url(kind: str, folder: Path, postgres: str | None, server) -> str:
    """A new storage of ``kind``: a new file, ``postgres``, or a new database on ``server``."""
    if kind == "journal":
        return f"journal:///{folder}/bench.log"
    if kind == "sqlite":
        return f"sqlite:///{folder}/bench.db"
    return postgres or server.create_database("bench")


if __name__ == "__main__":
    sys.exit(main())
