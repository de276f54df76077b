"""The job store on SQLite and on PostgreSQL (``database_url``): updates racing from several processes, and the
Alembic migrations (schema equals the model, several replicas migrating at once, a pre-migration database
adopted)."""

from __future__ import annotations

import multiprocessing

import pytest
import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.store import migrate
from nbvh.server.store.jobs import JobStore, metadata, new_job_id, now_timestamp

# Spawned, not forked: each writer is a fresh interpreter with its own engine and connections, as a replica is.
# The spawned processes import this module, so it keeps to the store's own imports (test_store.py pulls in the
# whole server and worker).
MP = multiprocessing.get_context("spawn")
UPDATES_PER_WRITER = 200


def _make_job(tenant: str = "t", labels: dict[str, str] | None = None) -> pb.Job:
    job = pb.Job(id=new_job_id(), tenant=tenant, asset_sha256="a" * 64, spec=pb.JobSpec(labels=labels or {}))
    job.create_time.CopyFrom(now_timestamp())
    return job


# -- several processes updating one job --------------------------------------------------------------------------
def _append_events(url: str, job_id: str, writer: str, count: int, start: multiprocessing.synchronize.Barrier) -> None:
    store = JobStore(url)

    def bump(job: pb.Job) -> pb.JobEvent:
        job.attempts += 1  # read-modify-write of the record: a lost update shows as a lower final count
        return pb.JobEvent(type=pb.EVENT_PROGRESS, message=f"{writer} {job.attempts}")

    start.wait(timeout=60)  # both engines are connected and migrated: race from here
    for _ in range(count):
        store.update(job_id, bump)
    store.close()


@pytest.mark.slow  # two interpreters start: a few seconds
def test_updates_from_two_processes_are_serialised(database_url):
    store = JobStore(database_url)
    job = _make_job()
    store.create(job, "", "key", first_event=transitions.queued(job))
    start = MP.Barrier(2)
    writers = [
        MP.Process(target=_append_events, args=(database_url, job.id, name, UPDATES_PER_WRITER, start))
        for name in ("A", "B")
    ]
    for w in writers:
        w.start()
    for w in writers:
        w.join(timeout=120)
    assert [w.exitcode for w in writers] == [0, 0]

    total = 2 * UPDATES_PER_WRITER
    assert store.get(job.id).attempts == total  # no update was lost
    events = store.events_after(job.id, 0, limit=10 * total)
    assert [e.sequence for e in events] == list(range(1, total + 2))  # contiguous, none skipped or doubled
    # Each event saw the record exactly as the previous event left it: the updates ran one after another.
    bumps = [e.message.split() for e in events[1:]]
    assert [int(n) for _, n in bumps] == list(range(1, total + 1))
    order = "".join(w for w, _ in bumps)
    assert order.count("A") == order.count("B") == UPDATES_PER_WRITER
    if database_url.startswith("postgresql"):
        # They did race: each got in while the other still had updates to make. (PostgreSQL queues lock waiters in
        # order; SQLite's busy handler sleeps and retries, so there one writer usually runs to the end first.)
        assert order.index("B") < order.rindex("A") and order.index("A") < order.rindex("B")
    store.close()


# -- migrations ------------------------------------------------------------------------------------------------
def _schema_diffs(url: str, target: sa.MetaData) -> list:
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            return compare_metadata(MigrationContext.configure(conn), target)
    finally:
        engine.dispose()


def test_migrated_schema_equals_the_model(database_url):
    JobStore(database_url).close()
    assert migrate.current_revision(database_url) == migrate.head_revision()
    assert _schema_diffs(database_url, metadata) == []
    # The comparison does see differences: an index the migrations never made.
    changed = sa.MetaData(naming_convention=metadata.naming_convention)
    for table in metadata.tables.values():
        table.to_metadata(changed)
    sa.Index("ix_jobs_root_file", changed.tables["jobs"].c.root_file)
    assert [d[0] for d in _schema_diffs(database_url, changed)] == ["add_index"]


def test_downgrade_to_base_and_back(database_url):
    JobStore(database_url).close()
    engine = sa.create_engine(database_url)
    try:
        with engine.begin() as conn:
            command.downgrade(migrate.alembic_config(connection=conn), "base")
        assert set(sa.inspect(engine).get_table_names()) == {"alembic_version"}
    finally:
        engine.dispose()
    assert migrate.current_revision(database_url) is None
    migrate.upgrade(database_url)
    assert _schema_diffs(database_url, metadata) == []


def _open_store(url: str, start: multiprocessing.synchronize.Barrier) -> None:
    start.wait(timeout=60)
    JobStore(url).close()


@pytest.mark.slow  # three interpreters start: a few seconds
def test_replicas_starting_together_migrate_once(database_url):
    start = MP.Barrier(3)
    replicas = [MP.Process(target=_open_store, args=(database_url, start)) for _ in range(3)]
    for r in replicas:
        r.start()
    for r in replicas:
        r.join(timeout=120)
    assert [r.exitcode for r in replicas] == [0] * 3
    engine = sa.create_engine(database_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(sa.text("SELECT version_num FROM alembic_version")).scalars().all() == [
                migrate.head_revision()
            ]
    finally:
        engine.dispose()
    assert _schema_diffs(database_url, metadata) == []


def test_database_made_before_migrations_is_adopted(database_url):
    # What JobStore did before it had migrations: create_all of the schema of then (revision 0001's), and no
    # version table.
    migrate.upgrade(database_url, migrate.INITIAL_REVISION)
    engine = sa.create_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("DROP TABLE alembic_version"))
            conn.execute(
                sa.text(
                    "INSERT INTO api_tokens (id, tenant, token_hash, description, created) "
                    "VALUES ('old', 'studio', :h, '', 1.0)"
                ),
                {"h": "f" * 64},
            )
    finally:
        engine.dispose()
    store = JobStore(database_url)
    assert store.token_tenant("f" * 64) == "studio"  # the data is kept
    assert migrate.current_revision(database_url) == migrate.head_revision()
    store.close()


def test_unknown_newer_revision_is_refused(database_url):
    JobStore(database_url).close()
    engine = sa.create_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE alembic_version SET version_num = '9999'"))
    finally:
        engine.dispose()
    with pytest.raises(RuntimeError, match="9999"):
        JobStore(database_url)


def test_upgrade_to_request_ids_keeps_existing_jobs(database_url):
    """A database at revision 0001 with jobs in it: opening the store adds the request ids (0002); old jobs have
    none, and new ones can use them."""
    migrate.upgrade(database_url, "0001")
    old = pb.Job(id=new_job_id(), tenant="studio", state=pb.SUCCEEDED, asset_sha256="a" * 64)
    old.create_time.CopyFrom(now_timestamp())
    engine = sa.create_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                sa.text(
                    "INSERT INTO jobs (id, tenant, state, create_time, cache_key, asset_sha, root_file, "
                    "last_seq, data) VALUES (:id, 'studio', :state, 1.0, 'k', :sha, '', 0, :data)"
                ),
                {"id": old.id, "state": pb.SUCCEEDED, "sha": "a" * 64, "data": old.SerializeToString()},
            )
    finally:
        engine.dispose()
    store = JobStore(database_url)
    try:
        assert migrate.current_revision(database_url) == migrate.head_revision() >= "0002"
        assert store.get(old.id).asset_sha256 == "a" * 64 and store.find_by_request("studio", "") is None
        new = pb.Job(id=new_job_id(), tenant="studio", asset_sha256="b" * 64, request_id="r-1")
        new.create_time.CopyFrom(now_timestamp())
        store.create(new, "", "k2")
        assert store.find_by_request("studio", "r-1").id == new.id
    finally:
        store.close()
