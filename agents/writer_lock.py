"""One writer per island: a lock that a second process cannot take and a killed one cannot keep.

A CMA-ES run that buffers its writes (``write_interval_s > 0``, as every worker of
``lftgym workers`` does) tells its batches before it stores them, so it must be its island's only
writer. :class:`WriterLock` makes that a fact before anything is simulated: the buffered writer
holds the island's lock exclusively, a writer that stores each batch at once holds it shared (so
several of those may share an island, but not with a buffered one), and a process that cannot
take it is refused with one line. The lock lives where the storage lives, and dies with its
holder:

- PostgreSQL: a session-level advisory lock (``pg_try_advisory_lock``) on a connection of its
  own, which the server drops when the holder's connection closes (a kill closes it). A server
  restart drops it too, so :meth:`WriterLock.check` (called before each write) takes it again on
  a new connection, and refuses to go on if another process took it meanwhile;
- SQLite and journal files: a ``flock`` on ``FILE.locks/ISLAND``, released by the kernel when
  the holder dies;
- in memory (and any other storage object): a table of this process;
- other databases: no lock (the trial-number check of ``agents.cmaes`` remains).
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import threading

from agents.storage import RETRY_S, _JournalFile, describe, retry
from lftgym.errors import ConfigError

__all__ = ["WriterLock"]

_HELD: dict[tuple[int, str], int] = {}  # in-memory storages: (id, island) -> -1 or shared count
_HELD_LOCK = threading.Lock()


def _key(name: str) -> int:
    """A signed 64-bit advisory-lock key for island ``name``."""
    digest = hashlib.blake2b(f"lftgym-island:{name}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big", signed=True)


def _file_name(name: str) -> str:
    """A file name for island ``name``: its safe characters and a hash that keeps names apart."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", name)[:80]
    return f"{safe}-{hashlib.blake2b(name.encode(), digest_size=4).hexdigest()}.lock"


class WriterLock:
    """The lock of island ``name`` in ``storage``; a context manager.

    Parameters
    ----------
    storage : optuna.storages.BaseStorage
        The storage (from :func:`agents.storage.open_storage`).
    name : str
        The island (the base name of its study-runs).
    exclusive : bool
        True for a buffered writer (the island's only writer), False for one that stores each
        batch at once.
    retry_s : float
        How long :meth:`check` waits for a PostgreSQL server that went away.
    """

    def __init__(self, storage, name: str, *, exclusive: bool, retry_s: float = RETRY_S) -> None:
        self.storage, self.name, self.exclusive, self.retry_s = storage, name, exclusive, retry_s
        backend = getattr(storage, "_backend", storage)
        engine = getattr(backend, "engine", None)
        self._engine = engine if engine is not None and engine.dialect.name == "postgresql" else None
        self._file = None
        if isinstance(backend, _JournalFile):
            self._file = backend._file
        elif engine is not None and engine.dialect.name == "sqlite" and engine.url.database:
            self._file = engine.url.database
        self._conn = None
        self._fd: int | None = None
        self._memory = engine is None and self._file is None  # in memory, or a storage object
        self._held_key: tuple[int, str] | None = None

    def _refused(self) -> ConfigError:
        if self.exclusive:
            return ConfigError(
                f"island {self.name!r} in {describe(self.storage)} is being written by another "
                "process, and a buffered writer (lftgym workers; write_interval_s > 0) must be "
                "its only one: give each process its own islands (lftgym workers: its own "
                "--first-worker range on each machine) or wait until the other one ends")
        return ConfigError(
            f"island {self.name!r} in {describe(self.storage)} has a buffered writer (lftgym "
            "workers; write_interval_s > 0), which must be its only one; use another study name "
            "or wait until it ends")

    # -- PostgreSQL -------------------------------------------------------------------------------
    def _pg_take(self) -> bool:
        from sqlalchemy import text

        conn = self._engine.connect().execution_options(isolation_level="AUTOCOMMIT")
        fn = "pg_try_advisory_lock" if self.exclusive else "pg_try_advisory_lock_shared"
        if conn.execute(text(f"SELECT {fn}(:k)"), {"k": _key(self.name)}).scalar():
            self._conn = conn
            return True
        conn.close()
        return False

    def _pg_alive(self) -> bool:
        from sqlalchemy import exc, text

        try:
            self._conn.execute(text("SELECT 1"))
            return True
        except exc.DBAPIError:
            return False

    # -- the lock ---------------------------------------------------------------------------------
    def acquire(self) -> WriterLock:
        """Take the lock (not waiting for it).

        Raises
        ------
        ConfigError
            If another process holds it (exclusively, or at all for an exclusive lock).
        """
        if self._engine is not None:
            if not retry(self._pg_take, self.retry_s, describe(self.storage)):
                raise self._refused()
        elif self._file is not None:
            folder = f"{self._file}.locks"
            os.makedirs(folder, exist_ok=True)
            fd = os.open(os.path.join(folder, _file_name(self.name)), os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, (fcntl.LOCK_EX if self.exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise self._refused() from None
            self._fd = fd
        elif self._memory:
            key = (id(self.storage), self.name)
            with _HELD_LOCK:
                held = _HELD.get(key, 0)
                if held < 0 or (held > 0 and self.exclusive):
                    raise self._refused()
                _HELD[key] = -1 if self.exclusive else held + 1
            self._held_key = key
        return self

    def check(self, wait_s: float | None = None) -> None:
        """Before a write: make sure the lock is still held (PostgreSQL: after a server restart,
        take it again on a new connection, waiting up to ``wait_s``, default ``retry_s``).

        Raises
        ------
        ConfigError
            If another process took the island while the server was away.
        StorageUnavailable
            If the server stays away longer than that.
        """
        if self._conn is None or self._pg_alive():
            return
        self._conn.invalidate()
        self._conn.close()
        self._conn = None
        wait_s = self.retry_s if wait_s is None else wait_s
        if not retry(self._pg_take, wait_s, describe(self.storage)):
            raise self._refused()

    def release(self) -> None:
        """Give the lock back (closing its connection or file)."""
        if self._conn is not None:
            conn, self._conn = self._conn, None
            # closed, not given back to the pool: the session ends, and the server releases its
            # advisory locks (a dead connection's went with it)
            conn.invalidate()
            conn.close()
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._held_key is not None:
            key, self._held_key = self._held_key, None
            with _HELD_LOCK:
                held = _HELD.pop(key)
                if held > 1:
                    _HELD[key] = held - 1

    def __enter__(self) -> WriterLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
