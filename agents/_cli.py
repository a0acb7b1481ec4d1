"""Pieces shared by the command-line tools ``agents.benchmark``, ``agents.train`` and ``agents.workers``.

Each command parses its arguments with :class:`ArgumentParser` (a mistake is one ``error: ...``
line and exit status 2, like every setting refused later), checks every setting before it
computes, and runs its work through :func:`lftgym._cli.run_command`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

from lftgym._cli import USER_ERROR
from lftgym.errors import ConfigError


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose mistakes are one line, ``error: ...`` (exit status 2), not a usage
    block."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(USER_ERROR, f"error: {message} (see {self.prog} --help)\n")


def add_env_arguments(parser: argparse.ArgumentParser, default: str) -> None:
    """Add ``--env`` (a :func:`agents.problems.make_env` spec) and ``--env-kwargs`` (JSON)."""
    parser.add_argument("--env", default=default,
                        help=f"problem name, Gymnasium id or module:callable (default {default})")
    parser.add_argument("--env-kwargs", default="{}", help="JSON keyword arguments of the env")


def json_object(text: str, option: str) -> dict:
    """The JSON object ``text`` given to ``option``.

    Raises
    ------
    ConfigError
        If it is not valid JSON or not an object.
    """
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{option} is not valid JSON ({exc.msg} at character {exc.pos}): "
                          f"{text}") from None
    if not isinstance(value, dict):
        raise ConfigError(f"{option} must be a JSON object such as '{{\"n_segments\": 4}}', "
                          f"got {text}")
    return value


def env_from_args(args: argparse.Namespace):
    """The env of ``--env`` / ``--env-kwargs``, and those keyword arguments.

    Raises
    ------
    ConfigError
        For an unknown env, bad keyword arguments, or an env its factory refuses.
    """
    from agents.problems import make_env

    kwargs = json_object(args.env_kwargs, "--env-kwargs")
    return make_env(args.env, **kwargs), kwargs


def run_cli(main: Callable[[], int]) -> None:
    """Exit with ``main()``'s status; a :class:`ConfigError` exits with its message."""
    try:
        sys.exit(main())
    except ConfigError as exc:
        sys.exit(f"error: {exc}")
