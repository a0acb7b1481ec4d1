"""Pieces shared by the command-line tools ``agents.benchmark``, ``agents.train`` and ``agents.workers``."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

from lftgym.errors import ConfigError


def add_env_arguments(parser: argparse.ArgumentParser, default: str) -> None:
    """Add ``--env`` (a :func:`agents.problems.make_env` spec) and ``--env-kwargs`` (JSON)."""
    parser.add_argument("--env", default=default,
                        help=f"problem name, Gymnasium id or module:callable (default {default})")
    parser.add_argument("--env-kwargs", default="{}", help="JSON keyword arguments of the env")


def env_from_args(args: argparse.Namespace):
    """The env of ``--env`` / ``--env-kwargs``, and those keyword arguments."""
    from agents.problems import make_env

    kwargs = json.loads(args.env_kwargs)
    return make_env(args.env, **kwargs), kwargs


def run_cli(main: Callable[[], int]) -> None:
    """Exit with ``main()``'s status; a :class:`ConfigError` exits with its message."""
    try:
        sys.exit(main())
    except ConfigError as exc:
        sys.exit(f"error: {exc}")
