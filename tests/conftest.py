"""Shared fixtures: a throwaway PostgreSQL server (see ``pg_server.py``), a new database on it."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest
from pg_server import PostgresServer, PostgresUnavailable

_names = itertools.count()


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresServer]:
    """A PostgreSQL server for the whole session, stopped at its end; skips where none can run.

    Its folder is a new one under the system's temporary folder, not pytest's: the ``postgres``
    user that runs the server when the tests run as root cannot enter pytest's (mode 700).
    """
    try:
        import psycopg  # noqa: F401  (the driver SQLAlchemy uses for postgresql:// URLs)
    except ImportError:
        pytest.skip("the PostgreSQL driver is missing: pip install -e '.[test]' installs psycopg")
    try:
        server = PostgresServer().start()
    except PostgresUnavailable as exc:
        pytest.skip(f"no PostgreSQL server here: {exc}")
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def pg_url(postgres: PostgresServer) -> str:
    """The URL of a new, empty database on the session's PostgreSQL server."""
    return postgres.create_database(f"test_{next(_names)}")
