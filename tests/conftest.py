"""Shared fixtures: a throwaway PostgreSQL server (see ``pg_server.py``), a new database on it;
the simulators' backend per test module."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator

import pytest
from pg_server import PostgresServer, PostgresUnavailable

from lftgym.backend import BACKEND_VARIABLE

_names = itertools.count()

#: the test modules that run the compiled path (the users' default): the tests that hold it to
#: the numpy reference, and the quick study end to end. The others run the numpy reference: their
#: runs are short, and compiling each loop shape costs more than they take (on a cold JAX cache,
#: e.g. tests/test_envs_uas.py 32.5 s compiled against 17.9 s numpy)
COMPILED_MODULES = frozenset({"test_compiled", "test_pipeline"})
#: a backend the caller asked for (``LFTGYM_BACKEND``), which every module then keeps
_CALLER_BACKEND = os.environ.get(BACKEND_VARIABLE)


@pytest.fixture(autouse=True, scope="module")
def simulator_backend(request) -> Iterator[None]:
    """``LFTGYM_BACKEND=numpy`` while a module outside :data:`COMPILED_MODULES` runs (also for its
    module fixtures and the processes it starts), unless the caller set ``LFTGYM_BACKEND``."""
    if _CALLER_BACKEND is not None or request.module.__name__.rpartition(".")[2] in COMPILED_MODULES:
        yield
        return
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(BACKEND_VARIABLE, "numpy")
        yield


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
