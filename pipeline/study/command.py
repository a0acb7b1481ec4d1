"""``python -m pipeline``: the seed paper's whole case study, end to end, with its report.

Runs the stages of :mod:`pipeline.study.study` (each cached under ``<out>/cache``) and writes
``<out>/report.md``, ``<out>/report.json`` and PNG plots (:mod:`pipeline.study.report`); the effective
settings go to ``<out>/settings.toml`` and what ran is logged to ``<out>/study.log``. A second run
with nothing changed is served from the cache; a run stopped with Ctrl-C resumes from the last
completed stage. Settings out of range, an output folder that cannot be written and a flight
condition without a trim are reported before the first stage.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

from pipeline.study.threads import single_threaded_blas

single_threaded_blas()  # before numpy loads (pipeline.study.threads)

from lftgym._cli import INTERRUPTED, USER_ERROR, writable_folder  # noqa: E402
from lftgym.errors import LftgymError  # noqa: E402
from pipeline.study.config import SYSTEMS, StudyConfig, config_toml, load_config  # noqa: E402
from pipeline.study.validation import check_against_system  # noqa: E402

log = logging.getLogger("lftgym.pipeline")

#: seconds without a progress line after which a "still working" line is logged
HEARTBEAT_S = 30.0


class _Progress(logging.Handler):
    """Progress lines (stage starts, ends, cache hits, warnings) on stderr, and a heartbeat.

    While a stage runs longer than :data:`HEARTBEAT_S` without a line, a line every
    :data:`HEARTBEAT_S` seconds names the stages running and for how long.
    """

    def __init__(self) -> None:
        super().__init__()
        self.stream = logging.StreamHandler(sys.stderr)
        self.stream.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
        self.running: dict[str, float] = {}
        self.last = time.monotonic()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def emit(self, record: logging.LogRecord) -> None:
        if record.msg == "stage %s: started":
            self.running[str(record.args[0])] = time.monotonic()
        elif isinstance(record.msg, str) and record.msg.startswith("stage %s: ") and record.args:
            self.running.pop(str(record.args[0]), None)
        self.last = time.monotonic()
        self.stream.emit(record)

    def _beat(self) -> None:
        while not self.stop.wait(1.0):
            now = time.monotonic()
            if self.running and now - self.last >= HEARTBEAT_S:
                busy = ", ".join(f"{name} ({now - t0:.0f} s)" for name, t0 in self.running.items())
                log.info("... still working: %s", busy)

    def __enter__(self) -> _Progress:
        log.setLevel(logging.INFO)
        log.addHandler(self)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()
        log.removeHandler(self)


def check_before_run(config: StudyConfig) -> None:
    """What can be checked once the system is built, before the first stage.

    Builds the case (for the UAS: the trim, which fails on a condition without one), bounds the
    number l of LPV parameters by the variables that enter f or h nonlinearly, and checks the
    settings that need the system against it (:func:`pipeline.study.validation.check_against_system`:
    the sizes m, the names of variables and channels, the memory).

    Raises
    ------
    LftgymError
        A ConfigError, TrimError or EnvelopeError naming what to change.
    """
    from pipeline.structure import detect_structure
    from pipeline.study.cases import make_case
    case = make_case(config)
    nonlinear = detect_structure(case.system, case.envelope, case.x0, case.u0,
                                 seed=config.pnlss.seed).nonlinear_variables()
    check_against_system(config, nonlinear=nonlinear, variables=case.system.variable_names,
                         envelope=case.envelope.names,
                         channels=case.search_channels() if config.error_gain.signals is not None else ())


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, help="TOML file of settings (see pipeline.study.config)")
    parser.add_argument("--quick", action="store_true",
                        help="the reduced configuration: every stage at small budgets (about a minute on "
                             "the UAS), to try the chain; too coarse to judge the findings by")
    parser.add_argument("--out", type=Path, default=Path("runs/study"), help="output folder (default runs/study)")
    parser.add_argument("--system", choices=SYSTEMS, help="override system.name")
    parser.add_argument("--print-config", action="store_true", help="print the effective settings and exit")
    args = parser.parse_args(argv)
    try:
        overrides = {"system": {"name": args.system}} if args.system else {}
        config = load_config(args.config, quick=args.quick, overrides=overrides)
        text = config_toml(config)
        if args.print_config:
            print(text, end="")
            return 0
        writable_folder(args.out)
        check_before_run(config)
        settings_file = args.out / "settings.toml"
        settings_file.write_text(f"# effective settings of this run{' (--quick)' if args.quick else ''}\n{text}")
    except OSError as exc:
        print(f"error: cannot write {exc.filename or args.out} ({exc.strerror or exc}); choose another --out",
              file=sys.stderr)
        return USER_ERROR
    except LftgymError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USER_ERROR
    except KeyboardInterrupt:
        print("\ninterrupted before the first stage: nothing was computed", file=sys.stderr)
        return INTERRUPTED
    from pipeline.study.report import write_report
    from pipeline.study.study import Study
    start = time.perf_counter()
    with _Progress():
        log.info("%s configuration of %s; settings in %s (python -m pipeline --print-config prints them)",
                 "quick" if args.quick else "full", config.system.name, settings_file)
        try:
            results = Study(config, args.out).run()
            paths = write_report(results, config, args.out, quick=args.quick, config_file=args.config)
        except KeyboardInterrupt:
            print(f"\ninterrupted: the completed stages are stored in {args.out / 'cache'}; "
                  "run the same command again to resume", file=sys.stderr)
            return INTERRUPTED
        except LftgymError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return USER_ERROR
        except OSError as exc:         # the folder made read-only, the disk full, while the study ran
            print(f"error: cannot write {exc.filename or args.out} ({exc.strerror or exc}); the completed "
                  f"stages are stored in {args.out / 'cache'}: make {args.out} writable and run the same "
                  "command again to resume", file=sys.stderr)
            return USER_ERROR
        missing = sorted(set(config.iqc.ms or ()) - set(results["choice"]["chosen"]))
        if missing:
            log.warning("iqc.ms %s were not analysed: not among the chosen m %s", missing,
                        results["choice"]["chosen"])
    computed = sum(not v["from_cache"] for v in results["stages"].values())
    cached = len(results["stages"]) - computed
    print(f"report: {paths['md']} and {paths['json']} ({time.perf_counter() - start:.1f} s; "
          f"{computed} stage(s) computed, {cached} loaded from the cache)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
