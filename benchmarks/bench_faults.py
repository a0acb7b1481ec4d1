"""Fault campaign: the faults of ``tests/test_faults.py`` injected many times, on SQLite, a journal
file and a throwaway PostgreSQL server; prints tried / held / failed for each, and the kill-loss
bound measured.

The checks are the tests' own (``check_kill``, ``check_half_created``, ``check_second_writer``,
``check_outage``, ``check_short_outage``, ``check_parent_end``): a trial *held* when its check
passed, *failed* when an assertion did not (the first line of each failure is printed). The kills
(``--kills`` per storage, at uniform random times within two write intervals after the searcher's
third batch, all on one island that each rerun continues) are measured too: how many would lose
simulated batches without the spill file, and how old the oldest of those was at the kill
(against ``--interval``), and how many lost a batch with it (only the batch in flight may be).

Usage: ``python benchmarks/bench_faults.py [--kills 40] [--repeats 3] [--interval 1.0]
[--delay 0.05] [--kinds sqlite journal postgresql] [--only NAME]``
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"
KINDS = ("sqlite", "journal", "postgresql")


def _trial(results: dict, only: str, key: tuple, check, *args):
    """Run one check (unless ``only`` is not in its name); count it held or failed under ``key``;
    return its value (None if failed or not run)."""
    if only not in key[0]:
        return None
    tried, held, failed = results.get(key, (0, 0, []))
    try:
        value = check(*args)
    except AssertionError as exc:
        first = (str(exc).strip().splitlines() or ["assertion"])[0]
        results[key] = (tried + 1, held, failed + [first[:150]])
        return None
    results[key] = (tried + 1, held + 1, failed)
    return value


def main(argv=None) -> int:
    """Run the campaign and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=40, help="random kills per storage")
    parser.add_argument("--repeats", type=int, default=3, help="trials of each other fault")
    parser.add_argument("--interval", type=float, default=1.0, help="write interval of the kills (s)")
    parser.add_argument("--delay", type=float, default=0.05, help="seconds per simulated batch")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--only", default="", help="run only the faults whose name contains this")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(TESTS))
    import numpy as np
    import test_faults as tf
    from pg_server import PostgresServer

    root = Path(tempfile.mkdtemp(prefix="bench-faults-"))
    server = PostgresServer().start() if "postgresql" in args.kinds else None
    names = iter(range(10**6))
    results: dict[tuple, tuple] = {}
    kills: dict[str, list[dict]] = {}

    def place(kind: str) -> tuple[str, Path]:
        folder = root / f"{kind}-{next(names)}"
        folder.mkdir()
        url = (server.create_database(folder.name.replace("-", "_")) if kind == "postgresql" else
               {"sqlite": f"sqlite:///{folder}/s.db", "journal": f"journal:///{folder}/s.log"}[kind])
        return url, folder

    start = time.monotonic()
    try:
        rng = np.random.default_rng(0)
        for kind in args.kinds:
            url, folder = place(kind)
            kills[kind] = [k for i in range(args.kills) if (k := _trial(
                results, args.only, ("kill at a random time", kind), tf.check_kill, url, folder, i,
                args.interval, rng, args.delay)) is not None]
            for step in tf.STEPS:
                for _ in range(args.repeats):
                    _trial(results, args.only, (f"kill creating a restart: {step}", kind),
                           tf.check_half_created, *place(kind), step)
            for _ in range(args.repeats):
                _trial(results, args.only, ("second writer on a buffered island", kind),
                       tf.check_second_writer, *place(kind))
            if kind == "postgresql":
                for _ in range(args.repeats):
                    url, folder = place(kind)
                    _trial(results, args.only, ("outage past the 2 s retry window", kind),
                           tf.check_outage, server, url, folder)
                    url, folder = place(kind)
                    _trial(results, args.only, ("outage of 1.5 s, within the window", kind),
                           tf.check_short_outage, server, url, folder)
            if kind == "sqlite":
                for how in tf.PARENT_ENDS:
                    for _ in range(args.repeats):
                        _trial(results, args.only, (f"workers command: {how}", kind),
                               tf.check_parent_end, place(kind)[1], how)
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(root, ignore_errors=True)
    print(f"{'fault':<42} {'storage':<11} {'tried':>5} {'held':>5} {'failed':>6}")
    for (fault, kind), (tried, held, failed) in results.items():
        print(f"{fault:<42} {kind:<11} {tried:>5} {held:>5} {len(failed):>6}")
        for line in failed:
            print(f"    failed: {line}")
    if any(kills.values()):
        print(f"kills: write interval {args.interval:g} s, batches of {args.delay:g} s "
              "(4 simulations)")
    for kind, records in kills.items():
        if not records:
            continue
        lost = [k for k in records if k["lost"]]
        oldest = max((k["oldest_s"] for k in lost), default=0.0)
        print(f"  {kind:<11} {len(records)} kills: without the spill file {len(lost)} of them lost "
              f"batches (at most {max((k['lost'] for k in records), default=0)}, the oldest begun "
              f"{oldest:.2f} s = {oldest / args.interval:.2f} intervals before the kill); with "
              f"it {sum(k['missing'] for k in records)} lost a batch simulated but not yet in the "
              "spill file (killed between the two), none more")
    print(f"campaign: {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
