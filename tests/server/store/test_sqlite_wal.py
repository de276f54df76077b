"""The switch to WAL waits for a writer instead of failing at once (the race of replicas opening a fresh file)."""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from nbvh.server.store.sqlite_wal import enter_wal_mode


@pytest.fixture
def writer_holding_the_lock(tmp_path: Path) -> Iterator[tuple[Path, sqlite3.Connection]]:
    path = tmp_path / "jobs.db"
    writer = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    writer.execute("CREATE TABLE t (a)")
    writer.execute("BEGIN IMMEDIATE")
    yield path, writer
    writer.close()


def test_plain_switch_fails_at_once_while_a_writer_holds_the_lock(writer_holding_the_lock):
    # The behaviour enter_wal_mode exists for: no wait on the busy timeout.
    path, _writer = writer_holding_the_lock
    opener = sqlite3.connect(path, timeout=5, isolation_level=None)
    started = time.monotonic()
    with pytest.raises(sqlite3.OperationalError, match="locked"):
        opener.execute("PRAGMA journal_mode=WAL")
    assert time.monotonic() - started < 1
    opener.close()


def test_switch_waits_for_the_writer_to_commit(writer_holding_the_lock):
    path, writer = writer_holding_the_lock
    release = threading.Timer(0.3, lambda: writer.execute("COMMIT"))
    release.start()
    opener = sqlite3.connect(path, timeout=5, isolation_level=None)
    started = time.monotonic()
    assert enter_wal_mode(opener) == "wal"
    assert time.monotonic() - started >= 0.25
    release.join()
    assert opener.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    opener.close()


def test_switch_gives_up_after_its_timeout(writer_holding_the_lock):
    path, _writer = writer_holding_the_lock
    opener = sqlite3.connect(path, timeout=5, isolation_level=None)
    started = time.monotonic()
    with pytest.raises(sqlite3.OperationalError, match="locked"):
        enter_wal_mode(opener, timeout_s=0.2)
    assert 0.1 <= time.monotonic() - started < 1
    opener.close()


def test_in_memory_database_reports_its_own_mode():
    assert enter_wal_mode(sqlite3.connect(":memory:")) == "memory"
