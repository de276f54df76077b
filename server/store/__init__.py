"""nbvh.server.store: where the service keeps state. ``jobs`` (job records, events, API tokens: SQLAlchemy,
SQLite by default) and ``blobs`` (uploads and bundles, content-addressed)."""
