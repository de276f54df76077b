"""Alembic environment of the job store.

:func:`nbvh.server.store.migrate.upgrade` hands in an open connection that already holds the migration lock (and
its transaction), through ``config.attributes["connection"]``; migrations then run inside that transaction, so a
replica that waited on the lock sees the finished schema and does nothing. Without a connection (the ``alembic``
command line, e.g. ``alembic revision --autogenerate`` while writing a new revision) the URL in the config is used.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import context

from nbvh.server.store.jobs import metadata

config = context.config


def _run(connection: sa.Connection) -> None:
    # SQLite cannot ALTER most things in place: batch mode lets later revisions rewrite a table instead.
    context.configure(
        connection=connection, target_metadata=metadata, render_as_batch=connection.dialect.name == "sqlite"
    )
    with context.begin_transaction():
        context.run_migrations()


def run_offline() -> None:
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = sa.create_engine(config.get_main_option("sqlalchemy.url") or "", poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as connection:
            _run(connection)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
