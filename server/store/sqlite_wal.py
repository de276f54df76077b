"""Switching a SQLite file to write-ahead logging when several processes may open it for the first time at once.

A database in WAL mode stays in it (the mode is written into the file), so only the very first opens race. That
race is real: replicas of the server, or a server and ``nbvh-server`` admin commands, started together on a fresh
file. The switch reads the file (a shared lock) and then needs it exclusively; while another connection holds the
write lock (``BEGIN IMMEDIATE``, as a migration does), SQLite cannot wait on its busy handler without risking a
deadlock, so the switch fails with "database is locked" at once, whatever the connection's ``timeout``. Trying
again after the statement has let go of its shared lock is what works.
"""

from __future__ import annotations

import sqlite3
import time

# As long as the busy timeout the stores give every other statement.
SWITCH_TIMEOUT_S = 30.0


def enter_wal_mode(connection: sqlite3.Connection, timeout_s: float = SWITCH_TIMEOUT_S) -> str:
    """Run ``PRAGMA journal_mode=WAL`` on ``connection``, retrying while another connection holds the file's lock.

    Returns the journal mode SQLite reports afterwards ("wal"; "memory" for an in-memory database). Raises the last
    ``sqlite3.OperationalError`` when the lock is still held after ``timeout_s``, or at once for any other error."""
    deadline = time.monotonic() + timeout_s
    delay = 0.002
    while True:
        cursor = connection.cursor()
        try:
            row = cursor.execute("PRAGMA journal_mode=WAL").fetchone()
            return str(row[0]) if row else ""
        except sqlite3.OperationalError as exc:
            if not _is_lock_contention(exc) or time.monotonic() + delay > deadline:
                raise
        finally:
            cursor.close()
        time.sleep(delay)
        delay = min(delay * 2, 0.1)


def _is_lock_contention(exc: sqlite3.OperationalError) -> bool:
    message = str(exc).lower()
    return "locked" in message or "busy" in message
