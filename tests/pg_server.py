"""A throwaway PostgreSQL server for the tests and the storage benchmark.

:class:`PostgresServer` runs the system's ``initdb`` and ``pg_ctl`` (Debian's ``postgresql``
package: ``apt-get install -y postgresql``) on a data folder of its own, listening on a free port
of 127.0.0.1 only, with trust authentication, and stops it (and deletes the folder) on
:meth:`~PostgresServer.stop`. PostgreSQL refuses to run as root; as root the server runs as the
``postgres`` user, which then owns the folder.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path


class PostgresUnavailable(RuntimeError):
    """No PostgreSQL server can be started here (the message says why)."""


def find_bin() -> Path:
    """The folder of the newest installed PostgreSQL server binaries."""
    for folder in sorted(glob.glob("/usr/lib/postgresql/*/bin"),
                         key=lambda p: int(Path(p).parent.name) if Path(p).parent.name.isdigit()
                         else 0, reverse=True):
        if (Path(folder) / "initdb").exists() and (Path(folder) / "pg_ctl").exists():
            return Path(folder)
    initdb = shutil.which("initdb")
    if initdb and shutil.which("pg_ctl"):
        return Path(initdb).resolve().parent
    raise PostgresUnavailable("PostgreSQL server binaries (initdb, pg_ctl) not found; install them "
                              "with `apt-get install -y postgresql`")


def free_port() -> int:
    """A TCP port of 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PostgresServer:
    """A PostgreSQL server on its own data folder and port; :meth:`start`, then :meth:`stop`.

    Parameters
    ----------
    folder : str or Path, optional
        Parent of the data folder; default a new temporary folder.
    """

    def __init__(self, folder: str | Path | None = None) -> None:
        self.bin = find_bin()
        self.root = Path(tempfile.mkdtemp(prefix="lftgym-pg-", dir=folder))
        self.data = self.root / "data"
        self.port = free_port()
        self._user = None
        if os.geteuid() == 0:
            try:
                self._user = pwd.getpwnam("postgres")
            except KeyError:
                raise PostgresUnavailable("running as root and there is no `postgres` user to run "
                                          "the server as (the postgresql package creates it)"
                                          ) from None
            self.root.chmod(0o755)
            os.chown(self.root, self._user.pw_uid, self._user.pw_gid)

    def _run(self, *args: str) -> subprocess.CompletedProcess:
        cmd = [str(a) for a in args]
        if self._user is not None:
            cmd = ["runuser", "-u", self._user.pw_name, "--", *cmd]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=self.root,
                              check=False)

    def _check(self, proc: subprocess.CompletedProcess, what: str) -> None:
        if proc.returncode != 0:
            lines = (proc.stderr or proc.stdout).strip().splitlines() or ["no output"]
            raise PostgresUnavailable(f"{what} failed: {lines[-1]}")

    def start(self) -> PostgresServer:
        """Create the cluster and start the server (waits until it accepts connections)."""
        try:
            self._check(self._run(self.bin / "initdb", "-D", self.data, "--auth=trust",
                                  "-U", "postgres", "-E", "UTF8"), "initdb")
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        options = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.root}"
        self._check(self._run(self.bin / "pg_ctl", "-D", self.data, "-l", self.root / "server.log",
                              "-o", options, "-w", "-t", "60", "start"), "pg_ctl start")

    def pause(self) -> None:
        """Stop the server (fast shutdown: open connections are cut) until :meth:`resume`."""
        self._check(self._run(self.bin / "pg_ctl", "-D", self.data, "-m", "fast", "-w", "stop"),
                    "pg_ctl stop")

    def resume(self) -> None:
        """Start the server again after :meth:`pause`, on the same port and data."""
        self._start()

    def restart(self, down_s: float = 0.0) -> None:
        """Stop the server, wait ``down_s``, start it."""
        self.pause()
        time.sleep(down_s)
        self.resume()

    def stop(self) -> None:
        """Stop the server (fast shutdown) and delete its folder."""
        if (self.data / "postmaster.pid").exists():
            self._run(self.bin / "pg_ctl", "-D", self.data, "-m", "fast", "-w", "stop")
        shutil.rmtree(self.root, ignore_errors=True)

    def url(self, database: str = "postgres") -> str:
        """The SQLAlchemy URL of ``database`` on this server (user ``postgres``, no password)."""
        return f"postgresql://postgres@127.0.0.1:{self.port}/{database}"

    def create_database(self, name: str) -> str:
        """Create database ``name`` and return its URL."""
        import psycopg

        with psycopg.connect(f"host=127.0.0.1 port={self.port} user=postgres dbname=postgres",
                             autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)
