"""``python -m pipeline``: the seed paper's whole case study, end to end, with its report.

Runs the stages of :mod:`pipeline.study` (each cached under ``<out>/cache``) and writes
``<out>/report.md``, ``<out>/report.json`` and PNG plots (:mod:`pipeline.report`); what ran is
logged to ``<out>/study.log``. A second run with nothing changed is served from the cache; a run
stopped with Ctrl-C resumes from the last completed stage.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from pipeline.threads import single_threaded_blas

single_threaded_blas()  # before numpy loads (pipeline.threads)

from lftgym.errors import LftgymError  # noqa: E402
from pipeline import settings  # noqa: E402
from pipeline.config import SYSTEMS, load_config  # noqa: E402

log = logging.getLogger("lftgym.pipeline")


def _progress() -> logging.Handler:
    """Progress lines (stage starts, ends, cache hits, warnings) on stderr."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
    log.setLevel(logging.INFO)
    log.addHandler(handler)
    return handler


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, help="TOML file of settings (see pipeline.config)")
    parser.add_argument("--quick", action="store_true", help="the reduced configuration (under a minute on the UAS)")
    parser.add_argument("--out", type=Path, default=Path("runs/study"), help="output folder (default runs/study)")
    parser.add_argument("--system", choices=SYSTEMS, help="override system.name")
    parser.add_argument("--print-config", action="store_true", help="print the effective settings and exit")
    args = parser.parse_args(argv)
    try:
        overrides = {"system": {"name": args.system}} if args.system else {}
        config = load_config(args.config, quick=args.quick, overrides=overrides)
    except LftgymError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = settings.to_toml(config)
    if args.print_config:
        print(text, end="")
        return 0
    print(f"# settings{' (quick)' if args.quick else ''}\n{text}", flush=True)
    from pipeline.report import write_report
    from pipeline.study import Study
    start = time.perf_counter()
    handler = _progress()
    try:
        results = Study(config, args.out).run()
        paths = write_report(results, config, args.out)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the completed stages are stored in {args.out / 'cache'}; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    except LftgymError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        log.removeHandler(handler)
    computed = [s for s, v in results["stages"].items() if not v["from_cache"]]
    print(f"report: {paths['md']} and {paths['json']} ({time.perf_counter() - start:.1f} s; "
          f"{len(computed)} of {len(results['stages'])} stages computed, the rest from the cache)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
