"""Schema migrations of the job store: Alembic, with its scripts inside the package (``migrations/``).

Every :class:`~nbvh.server.store.jobs.JobStore` runs :func:`upgrade` when it opens, so a new release migrates its
database on first start and nobody has to remember a separate step. Replicas that start together against one
PostgreSQL queue on an advisory lock held for the whole upgrade transaction; on SQLite the upgrade runs inside
``BEGIN IMMEDIATE``, so the database's own write lock queues them. Whoever comes second finds the schema at head
and does nothing. The Alembic config is built here, not read from an ``alembic.ini``, so an installed server needs
no file beside it.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util import CommandError

from nbvh.server.store.sqlite_wal import enter_wal_mode

MIGRATIONS_DIR = Path(__file__).resolve().with_name("migrations")
# The revision whose schema equals what ``metadata.create_all`` made before the store had migrations.
INITIAL_REVISION = "0001"
# Every replica must take the same key, and nothing else in a shared database should: the ASCII of "nbvhmig".
PG_LOCK_KEY = int.from_bytes(b"nbvhmig", "big")
_VERSION_TABLE = "alembic_version"


def alembic_config(url: str = "", connection: sa.Connection | None = None) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url:
        # Config options go through configparser interpolation: a '%' in a password must be doubled.
        config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    if connection is not None:
        config.attributes["connection"] = connection  # picked up by migrations/env.py
    return config


@lru_cache(maxsize=1)
def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise RuntimeError(f"no migration scripts in {MIGRATIONS_DIR}")
    return head


def current_revision(target: str | sa.Engine) -> str | None:
    """The revision the database is at (None: never migrated)."""
    engine, owned = _engine_for(target)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        if owned:
            engine.dispose()


def upgrade(target: str | sa.Engine, revision: str = "head") -> None:
    """Bring the database at ``target`` (a SQLAlchemy URL, or an engine for in-memory SQLite) to ``revision``.

    Safe to call from several processes at once, and cheap when the schema is already there."""
    engine, owned = _engine_for(target)
    try:
        if revision == "head" and _revision_of(engine) == head_revision():
            return  # the common case, every start after the first: no lock, no Alembic environment
        url = engine.url.render_as_string(hide_password=False)
        with engine.begin() as conn:
            if conn.dialect.name == "postgresql":
                # Transaction-scoped: released by the commit (or rollback) that ends this upgrade, crash included.
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": PG_LOCK_KEY})
            config = alembic_config(url, conn)
            inspector = sa.inspect(conn)
            if not inspector.has_table(_VERSION_TABLE) and inspector.has_table("jobs"):
                # Made by create_all before migrations existed: the same tables as the initial revision, so adopt
                # it instead of failing on CREATE TABLE. (On PostgreSQL its constraint names are the server's
                # own, not the naming convention's; a later revision that drops one by name must allow for that.)
                command.stamp(config, INITIAL_REVISION)
            current = MigrationContext.configure(conn).get_current_revision()
            if current is not None:
                try:
                    ScriptDirectory.from_config(config).get_revision(current)
                except CommandError:
                    raise RuntimeError(
                        f"the job store's schema is at revision {current}, which this nbvh does not know (its newest "
                        f"is {head_revision()}): a newer release migrated it; run that release"
                    ) from None
            command.upgrade(config, revision)
    finally:
        if owned:
            engine.dispose()


def _revision_of(engine: sa.Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def _engine_for(target: str | sa.Engine) -> tuple[sa.Engine, bool]:
    """The engine to migrate through, and whether it is ours to dispose of."""
    if isinstance(target, sa.Engine):
        return target, False
    url = sa.make_url(target)
    if url.get_backend_name() != "sqlite":
        return sa.create_engine(url, poolclass=sa.pool.NullPool), True
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool, connect_args={"timeout": 30})
    sa.event.listen(engine, "connect", _sqlite_manual_transactions)
    sa.event.listen(engine, "begin", _sqlite_begin_immediate)
    return engine, True


def _sqlite_manual_transactions(dbapi_connection: Any, _record: Any) -> None:
    # The sqlite3 module would otherwise start transactions lazily (at the first INSERT, after the version check)
    # and run DDL outside them: two processes could both find no schema and both create it.
    dbapi_connection.isolation_level = None
    enter_wal_mode(dbapi_connection)  # the mode JobStore runs the file in, from its very first write


def _sqlite_begin_immediate(connection: sa.Connection) -> None:
    # Takes the write lock at once, so the version check and the DDL after it are one atomic step.
    connection.exec_driver_sql("BEGIN IMMEDIATE")
