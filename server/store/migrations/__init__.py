"""Alembic migration scripts of the job store; run them through :func:`nbvh.server.store.migrate.upgrade`."""
