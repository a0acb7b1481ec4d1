"""Opening Optuna storages that survive their faults: in memory, a journal file, SQLite or an RDB URL.

:func:`open_storage` turns a URL into a storage (its errors are one-line :class:`ConfigError`
messages); the journal file gets a lock that a killed process cannot leave held and a repair of a
torn last line; :func:`retry` carries an operation over a database that went away for a while and
raises :class:`StorageUnavailable` when it stays away longer; :func:`check_shared` refuses the
URLs that several processes cannot share (an in-memory database); :func:`describe` names a
storage in messages.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import optuna
from optuna.storages.journal import JournalFileBackend

from lftgym.errors import ConfigError, LftgymError

__all__ = ["RETRY_S", "StorageUnavailable", "check_shared", "describe", "open_storage", "retry"]

RETRY_S = 60.0  # how long a worker waits for a database that went away (its default)
_CREATE_TRIES = 3  # tries to open an RDB storage (the first may lose a race to create its tables)


@contextlib.contextmanager
def _flock(path: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) for the ``with`` block.

    Optuna's journal locks are lock *files*, which a killed holder leaves behind: the other
    workers then wait out a 30 s grace period. The kernel releases a ``flock`` when its holder dies.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the last descriptor releases the lock


class _JournalFile(JournalFileBackend):
    """Optuna's journal file, written under :func:`_flock`, that survives a torn last line.

    A writer killed in the middle of a write leaves a last line without its newline. Optuna's
    reader skips such a line while it is the last one, but the next write would be glued to it
    and the file would no longer parse; so each write first cuts a torn tail off (under the lock,
    where no other writer can be half-way through a line).
    """

    def __init__(self, path: str) -> None:
        super().__init__(path)
        self._file = path

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        """Append ``logs`` after removing a torn last line, if any."""
        data = ("\n".join(json.dumps(log, separators=(",", ":")) for log in logs) + "\n").encode()
        with _flock(self._file + ".flock"), open(self._file, "rb+") as f:
            end = f.seek(0, os.SEEK_END)
            if end:
                f.seek(end - 1)
                if f.read(1) != b"\n":
                    f.truncate(_last_line_end(f, end))
            f.seek(0, os.SEEK_END)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def _last_line_end(f, end: int, chunk: int = 1 << 16) -> int:
    """Offset just after the last newline of the binary file ``f`` of size ``end`` (0 if none)."""
    pos = end
    while pos > 0:
        start = max(0, pos - chunk)
        f.seek(start)
        i = f.read(pos - start).rfind(b"\n")
        if i >= 0:
            return start + i + 1
        pos = start
    return 0


def open_storage(url):
    """An Optuna storage from a URL: ``None`` (in memory), ``journal:PATH``, or an RDB URL.

    ``journal:///abs/path.log`` and ``journal:rel/path.log`` give a journal-file storage (Optuna's
    ``JournalStorage`` on its file backend, with a lock that a killed worker cannot leave held and
    a repair of a torn last line); ``sqlite:///...``, ``postgresql://...`` and other SQLAlchemy URLs
    give an ``RDBStorage`` (behind Optuna's trial cache), whose tables are created on first use.
    A storage object is returned as it is (an ``RDBStorage`` behind the cache).

    Raises
    ------
    ConfigError
        For a URL that cannot be parsed, a missing database driver, or a database that cannot be
        reached; the message names the URL without its password.
    """
    if url is None:
        return optuna.storages.InMemoryStorage()
    if not isinstance(url, str):
        return optuna.storages.get_storage(url)  # an RDBStorage gets Optuna's cache, as below
    if url.startswith("journal:"):
        path = url[len("journal:"):]
        path = path[2:] if path.startswith("///") else path
        if not path:
            raise ConfigError("a journal storage URL needs a file: journal:///path/to/study.log")
        folder = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(folder):
            raise ConfigError(f"the folder of journal file {path} does not exist; create it first")
        if os.path.isdir(path):
            raise ConfigError(f"journal file {path} is a folder; name a file in it, e.g. "
                              f"journal:///{os.path.join(os.path.abspath(path), 'study.log')}")
        try:
            return optuna.storages.JournalStorage(_JournalFile(path))
        except OSError as exc:
            raise ConfigError(f"cannot open journal file {path} ({exc.strerror or exc}); choose "
                              "another file") from None
    if "://" in url:
        # Optuna's cache over an RDB storage (what optuna.create_study puts there too): a read
        # fetches only the trials that are new, and a trial this process wrote is known to it
        return optuna.storages.get_storage(_open_rdb(url))
    raise ConfigError(f"unknown storage URL {url!r}; use journal:///path.log, sqlite:///path.db or "
                      "an RDB URL such as postgresql://user@host/db")


def _open_rdb(url: str):
    """``RDBStorage(url)`` with its failures turned into one-line :class:`ConfigError` messages."""
    from sqlalchemy import exc as sa_exc
    from sqlalchemy.engine import make_url

    try:
        shown = make_url(url).render_as_string(hide_password=True)
    except (sa_exc.ArgumentError, ValueError):
        raise ConfigError(f"cannot parse storage URL {url.split('@')[-1]!r}; write it as "
                          "dialect://user:password@host:port/database") from None
    for attempt in range(_CREATE_TRIES):
        try:
            return optuna.storages.RDBStorage(url, engine_kwargs={"pool_pre_ping": True})
        except sa_exc.NoSuchModuleError:
            raise ConfigError(f"storage URL {shown}: unknown database kind; use sqlite:///path.db "
                              "or postgresql://user@host/db") from None
        except ImportError as exc:
            cause = exc.__cause__ or exc
            hint = " (pip install 'lftgym[postgres]')" if shown.startswith("postgresql") else ""
            raise ConfigError(f"storage URL {shown}: its database driver is missing: {cause}{hint}"
                              ) from None
        except (sa_exc.SQLAlchemyError, optuna.exceptions.StorageInternalError) as exc:
            # two processes (on two machines, say) that create the tables of a new database at
            # once: one of them fails ("already exists", a duplicate key); the tables are there
            # on the next try
            error = getattr(exc, "orig", None) or exc.__cause__ or exc
            if attempt + 1 < _CREATE_TRIES:
                time.sleep(0.5)
    first = (str(error).strip().splitlines() or [type(error).__name__])[0]
    raise ConfigError(f"cannot open storage {shown}: {first}")


class StorageUnavailable(LftgymError, RuntimeError):
    """The database stayed unreachable for longer than the retry window."""


def retry(op: Callable[[], Any], wait_s: float = RETRY_S, where: str = "the database") -> Any:
    """``op()``, tried again for up to ``wait_s`` seconds while the database cannot be reached.

    A database server that restarts (or a network that drops, or a SQLite file locked too long)
    fails the operations in flight with an ``OperationalError`` (Optuna wraps those of a commit in
    a ``StorageInternalError``); the connection pool replaces its dead connections
    (``pool_pre_ping``), so the worker waits and goes on instead of dying. An ``op`` that writes
    must find out itself, when called again, whether its first call was committed (the answer of
    a commit can be lost with its connection; see ``agents.cmaes``).

    Raises
    ------
    StorageUnavailable
        When the connection is still lost after ``wait_s`` seconds: one line naming ``where``,
        the window and the driver's reason (not Optuna's "invalid data in the commit").
    """
    deadline = time.monotonic() + wait_s
    pause = 0.1
    while True:
        try:
            return op()
        except Exception as exc:
            if not _connection_lost(exc):
                raise
            if time.monotonic() + pause > deadline:
                raise StorageUnavailable(f"{where} is unreachable ({_reason(exc)}; retried for "
                                         f"{wait_s:g} s)") from exc
            time.sleep(pause)
            pause = min(2 * pause, 2.0)


def _causes(exc: BaseException) -> list[BaseException]:
    """``exc`` and the exceptions that caused it, newest first (at most 10)."""
    causes = [exc]
    while len(causes) < 10 and (causes[-1].__cause__ or causes[-1].__context__):
        causes.append(causes[-1].__cause__ or causes[-1].__context__)
    return causes


def _reason(exc: BaseException) -> str:
    """The driver's first line about a lost connection (``connection refused``, ...)."""
    for c in _causes(exc):
        orig = getattr(c, "orig", None)
        if orig is not None:
            return (str(orig).strip().splitlines() or [type(orig).__name__])[0]
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def _connection_lost(exc: Exception) -> bool:
    """Whether ``exc`` says that the database connection was lost (or its session still holds the
    transaction that the loss broke)."""
    if "sqlalchemy" not in sys.modules:  # no RDB storage in this process (and 0.2 s not to import)
        return False
    from sqlalchemy.exc import OperationalError, PendingRollbackError

    if not isinstance(exc, (OperationalError, optuna.exceptions.StorageInternalError)):
        return False
    return any(isinstance(c, (OperationalError, PendingRollbackError)) for c in _causes(exc))


def check_shared(url) -> None:
    """Refuse a storage that several processes cannot share: in memory, or an in-memory SQLite
    database (``sqlite://``, ``sqlite:///``, ``sqlite:///:memory:``, ``mode=memory``).

    Raises
    ------
    ConfigError
        Naming the URL and what to use instead.
    """
    hint = ("worker processes cannot share an in-memory database (each would get its own and "
            "its work would be lost); use a file (sqlite:///runs/study.db, "
            "journal:///runs/study.log) or a database server (postgresql://user@host/db)")
    if url is None or not isinstance(url, str):
        if url is None or isinstance(url, optuna.storages.InMemoryStorage):
            raise ConfigError(f"storage in memory: {hint}")
        return
    if url in (":memory:", "memory") or url.startswith(":memory:"):
        raise ConfigError(f"storage {url!r}: {hint}")
    if url.startswith("sqlite:"):
        from sqlalchemy import exc as sa_exc
        from sqlalchemy.engine import make_url

        try:
            parsed = make_url(url)
        except (sa_exc.ArgumentError, ValueError):
            return  # open_storage says what is wrong with it
        database = parsed.database or ""
        if database in ("", ":memory:") or "mode=memory" in url or database.startswith(
                "file::memory:"):
            raise ConfigError(f"storage {url!r}: {hint}")


def describe(storage) -> str:
    """A storage's name for messages: its URL without the password, its journal file, or
    ``in memory``."""
    backend = getattr(storage, "_backend", storage)
    engine = getattr(backend, "engine", None)
    if engine is not None:
        return engine.url.render_as_string(hide_password=True)
    journal = getattr(storage, "_backend", None)
    if isinstance(journal, _JournalFile):
        return f"journal file {journal._file}"
    return "the storage in memory"
