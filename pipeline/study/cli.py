"""The ``lftgym`` console command: one entry point for the project's commands.

Each subcommand forwards its remaining arguments to the module that implements it, so
``lftgym cfnn --quick`` is the same as ``python -m pipeline.cfnn --quick``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from pipeline.study.threads import single_threaded_blas

COMMANDS = {
    "trim": ("lftgym.systems.uas.trim", "print the trim of the UAS at an airspeed and flight-path angle"),
    "flight": ("lftgym.systems.uas.flight", "fly the 60 s case-study flight and save its plot"),
    "run": ("pipeline.study.command", "run the whole case study end to end and write its report"),
    "lpv": ("pipeline.study.lpv_study", "PNLSS -> LPV -> LFT on the UAS EOM or a small system"),
    "cfnn": ("pipeline.cfnn.__main__", "the CFNN parameter-reduction study (Table I)"),
    "train": ("agents.train", "train an RL falsification agent"),
    "benchmark": ("agents.benchmark", "benchmark the falsification agents"),
    "workers": ("agents.workers", "run CMA-ES worker processes on one shared Optuna study"),
}


def main(argv: list[str] | None = None) -> int:
    """Run ``lftgym <command> [arguments]``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="lftgym", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="command")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    args, rest = parser.parse_known_args(argv[:1])
    if args.command is None:
        parser.print_help()
        return 2
    single_threaded_blas()  # before numpy loads (pipeline.study.threads)
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
