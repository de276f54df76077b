"""The job store's databases: every store test runs on SQLite and on PostgreSQL (which skips, saying why, without
PostgreSQL's server binaries)."""

from __future__ import annotations

import secrets
from collections.abc import Iterator

import pytest

from nbvh.server.store.jobs import JobStore


@pytest.fixture
def pg_database(postgres) -> Iterator[str]:
    """A fresh, empty database per test on the session's server: the store tests count jobs and expect only
    their own."""
    name = f"t_{secrets.token_hex(6)}"
    url = postgres.create_database(name)
    yield url
    postgres.drop_database(name)


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    """An empty database: a SQLite file, then a PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'jobs.sqlite'}"
    return request.getfixturevalue("pg_database")


@pytest.fixture
def store(database_url) -> Iterator[JobStore]:
    store = JobStore(database_url)
    yield store
    store.close()
