"""What the command-line tools share: early checks of where they write, one-line errors, Ctrl-C.

Every command checks its output path before it computes (:func:`writable_folder`,
:func:`writable_file`) and runs its work through :func:`run_command`, which turns a mistake of
the user (an :class:`~lftgym.errors.LftgymError`) into one ``error: ...`` line and Ctrl-C into
one ``interrupted: ...`` line that says what was saved.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from lftgym.errors import ConfigError, LftgymError

#: exit status of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it)
INTERRUPTED = 130
#: exit status of a command stopped by a mistake in its arguments or settings
USER_ERROR = 2


def writable_folder(path: str | os.PathLike, option: str = "--out") -> Path:
    """Create ``path`` if it is missing and check that a file can be written in it.

    Parameters
    ----------
    path : path
        The output folder.
    option : str
        The option that set it, named in the message.

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        If the folder cannot be created or written.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{option} {folder} is a file, not a folder; choose another {option}")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise ConfigError(f"cannot write to the folder {folder} ({exc.strerror or exc}); "
                          f"choose another {option}") from exc
    return folder


def writable_file(path: str | os.PathLike, option: str = "--out") -> Path:
    """Check that the file ``path`` can be written (its folder created if missing), before any work.

    Raises
    ------
    ConfigError
        If ``path`` is a folder or its folder cannot be written.
    """
    file = Path(path)
    if file.is_dir():
        raise ConfigError(f"{option} {file} is a folder; give a file name, e.g. {file / 'out.json'}")
    writable_folder(file.parent if str(file.parent) else Path("."), option)
    return file


@contextmanager
def heartbeat(label: str, every: float = 10.0) -> Iterator[None]:
    """While the block runs, a line ``label: still working (N s)`` on stderr every ``every`` seconds.

    For work that reports nothing while it runs (one batched simulation, a solver call).
    """
    stop = threading.Event()
    start = time.monotonic()

    def beat() -> None:
        while not stop.wait(every):
            print(f"{label}: still working ({time.monotonic() - start:.0f} s)", file=sys.stderr, flush=True)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def run_command(body: Callable[[], int | None], *, interrupted: str | Callable[[], str]) -> int:
    """Run a command's work; return its exit status.

    Parameters
    ----------
    body : callable
        The work; returns the exit status (None: 0).
    interrupted : str or callable
        What was saved when Ctrl-C stops the work (a callable is asked at that moment).

    Returns
    -------
    int
        ``body``'s status, :data:`USER_ERROR` after an :class:`LftgymError` (its message on one
        line of stderr) or :data:`INTERRUPTED` after Ctrl-C.
    """
    try:
        return int(body() or 0)
    except KeyboardInterrupt:
        saved = interrupted() if callable(interrupted) else interrupted
        print(f"\ninterrupted: {saved}", file=sys.stderr)
        return INTERRUPTED
    except LftgymError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USER_ERROR
