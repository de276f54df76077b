"""The job store on a real PostgreSQL server: test_store.py's behaviours, updates racing from several processes,
and the Alembic migrations (schema equals the model, several replicas migrating at once, a pre-migration database
adopted) on PostgreSQL and SQLite."""
from __future__ import annotations

import multiprocessing
import secrets
from typing import Iterator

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
# The spawned processes import this module, so it keeps to the store's own imports; test_store (which pulls in
# the whole server and worker) is imported by the tests that use it.
MP = multiprocessing.get_context("spawn")
UPDATES_PER_WRITER = 200


@pytest.fixture
def pg_database(postgres) -> Iterator[str]:
    """A fresh, empty database per test: the store tests count jobs and expect only their own."""
    name = f"t_{secrets.token_hex(6)}"
    url = postgres.create_database(name)
    yield url
    postgres.drop_database(name)


@pytest.fixture(params=["sqlite", "postgresql"])
def any_database(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'jobs.sqlite'}"
    return request.getfixturevalue("pg_database")


@pytest.fixture
def store(pg_database) -> Iterator[JobStore]:
    store = JobStore(pg_database)
    yield store
    store.close()


def _make_job(tenant: str = "t", labels: dict[str, str] | None = None) -> pb.Job:
    job = pb.Job(id=new_job_id(), tenant=tenant, asset_sha256="a" * 64, spec=pb.JobSpec(labels=labels or {}))
    job.create_time.CopyFrom(now_timestamp())
    return job


# -- test_store.py's behaviours, on PostgreSQL ------------------------------------------------------------------
def test_job_and_its_events_are_written_together(store):
    import test_store

    test_store.test_job_and_its_events_are_written_together(store)


def test_list_filters_pages_and_tenants(store):
    import test_store

    test_store.test_list_filters_pages_and_tenants(store)


def test_tokens_labels_retention_and_delete(store):
    job = _make_job("a", {"shot": "s1"})
    job.asset_sha256 = "d" * 64
    store.create(job, "scene/root.usda", "key-1", first_event=transitions.queued(job))
    row = store.get_row(job.id)
    assert (row.root_file, row.cache_key, row.job.spec.labels["shot"]) == ("scene/root.usda", "key-1", "s1")
    store.update(job.id, transitions.started)
    done, _ = store.update(job.id, lambda j: transitions.succeeded(j, pb.BundleInfo(sha256="e" * 64, size=9)))
    assert store.find_succeeded("a", "key-1").id == job.id and store.find_succeeded("b", "key-1") is None
    assert store.referenced_blobs() == {"d" * 64, "e" * 64}
    end = done.end_time.ToNanoseconds() / 1e9
    assert store.ended_before(end + 1) == [job.id] and store.ended_before(end - 1) == []
    store.delete(job.id)  # takes its labels and events with it
    assert store.events_after(job.id, 0) == [] and store.list("a", 10, labels={"shot": "s1"})[0] == []
    assert not store.blob_in_use("d" * 64)

    assert not store.has_tokens()
    store.add_token("tok1", "studio", "h" * 64, "ci")
    assert store.has_tokens() and store.token_tenant("h" * 64) == "studio"
    with pytest.raises(sa.exc.IntegrityError):  # a digest names one token
        store.add_token("tok2", "other", "h" * 64, "")
    assert store.revoke_token("tok1") and not store.revoke_token("tok1")
    assert store.token_tenant("h" * 64) is None and not store.has_tokens()
    assert [(t.id, t.tenant, t.revoked is not None) for t in store.tokens()] == [("tok1", "studio", True)]


# -- several processes updating one job --------------------------------------------------------------------------
def _append_events(url: str, job_id: str, writer: str, count: int, start: "multiprocessing.synchronize.Barrier") -> None:
    store = JobStore(url)

    def bump(job: pb.Job) -> pb.JobEvent:
        job.attempts += 1  # read-modify-write of the record: a lost update shows as a lower final count
        return pb.JobEvent(type=pb.EVENT_PROGRESS, message=f"{writer} {job.attempts}")

    start.wait(timeout=60)  # both engines are connected and migrated: race from here
    for _ in range(count):
        store.update(job_id, bump)
    store.close()


@pytest.mark.slow  # two interpreters start: a few seconds
@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_updates_from_two_processes_are_serialised(backend, request, tmp_path):
    url = request.getfixturevalue("pg_database") if backend == "postgresql" else f"sqlite:///{tmp_path / 'j.sqlite'}"
    store = JobStore(url)
    job = _make_job()
    store.create(job, "", "key", first_event=transitions.queued(job))
    start = MP.Barrier(2)
    writers = [MP.Process(target=_append_events, args=(url, job.id, name, UPDATES_PER_WRITER, start))
               for name in ("A", "B")]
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
    if backend == "postgresql":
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


def test_migrated_schema_equals_the_model(any_database):
    JobStore(any_database).close()
    assert migrate.current_revision(any_database) == migrate.head_revision()
    assert _schema_diffs(any_database, metadata) == []
    # The comparison does see differences: an index the migrations never made.
    changed = sa.MetaData(naming_convention=metadata.naming_convention)
    for table in metadata.tables.values():
        table.to_metadata(changed)
    sa.Index("ix_jobs_root_file", changed.tables["jobs"].c.root_file)
    assert [d[0] for d in _schema_diffs(any_database, changed)] == ["add_index"]


def test_downgrade_to_base_and_back(any_database):
    JobStore(any_database).close()
    engine = sa.create_engine(any_database)
    try:
        with engine.begin() as conn:
            command.downgrade(migrate.alembic_config(connection=conn), "base")
        assert set(sa.inspect(engine).get_table_names()) == {"alembic_version"}
    finally:
        engine.dispose()
    assert migrate.current_revision(any_database) is None
    migrate.upgrade(any_database)
    assert _schema_diffs(any_database, metadata) == []


def _open_store(url: str, start: "multiprocessing.synchronize.Barrier") -> None:
    start.wait(timeout=60)
    JobStore(url).close()


@pytest.mark.slow  # three interpreters start: a few seconds
def test_replicas_starting_together_migrate_once(any_database):
    start = MP.Barrier(3)
    replicas = [MP.Process(target=_open_store, args=(any_database, start)) for _ in range(3)]
    for r in replicas:
        r.start()
    for r in replicas:
        r.join(timeout=120)
    assert [r.exitcode for r in replicas] == [0] * 3
    engine = sa.create_engine(any_database)
    try:
        with engine.connect() as conn:
            assert conn.execute(sa.text("SELECT version_num FROM alembic_version")).scalars().all() == \
                [migrate.head_revision()]
    finally:
        engine.dispose()
    assert _schema_diffs(any_database, metadata) == []


def test_database_made_before_migrations_is_adopted(any_database):
    # What JobStore did before it had migrations: create_all of the schema of then (revision 0001's), and no
    # version table.
    migrate.upgrade(any_database, migrate.INITIAL_REVISION)
    engine = sa.create_engine(any_database)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("DROP TABLE alembic_version"))
            conn.execute(sa.text("INSERT INTO api_tokens (id, tenant, token_hash, description, created) "
                                 "VALUES ('old', 'studio', :h, '', 1.0)"), {"h": "f" * 64})
    finally:
        engine.dispose()
    store = JobStore(any_database)
    assert store.token_tenant("f" * 64) == "studio"  # the data is kept
    assert migrate.current_revision(any_database) == migrate.head_revision()
    store.close()


def test_unknown_newer_revision_is_refused(any_database):
    JobStore(any_database).close()
    engine = sa.create_engine(any_database)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE alembic_version SET version_num = '9999'"))
    finally:
        engine.dispose()
    with pytest.raises(RuntimeError, match="9999"):
        JobStore(any_database)


def test_upgrade_to_request_ids_keeps_existing_jobs(any_database):
    """A database at revision 0001 with jobs in it: opening the store adds the request ids (0002); old jobs have
    none, and new ones can use them."""
    migrate.upgrade(any_database, "0001")
    old = pb.Job(id=new_job_id(), tenant="studio", state=pb.SUCCEEDED, asset_sha256="a" * 64)
    old.create_time.CopyFrom(now_timestamp())
    engine = sa.create_engine(any_database)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("INSERT INTO jobs (id, tenant, state, create_time, cache_key, asset_sha, root_file, "
                                 "last_seq, data) VALUES (:id, 'studio', :state, 1.0, 'k', :sha, '', 0, :data)"),
                         {"id": old.id, "state": pb.SUCCEEDED, "sha": "a" * 64, "data": old.SerializeToString()})
    finally:
        engine.dispose()
    store = JobStore(any_database)
    try:
        assert migrate.current_revision(any_database) == migrate.head_revision() == "0002"
        assert store.get(old.id).asset_sha256 == "a" * 64 and store.find_by_request("studio", "") is None
        new = pb.Job(id=new_job_id(), tenant="studio", asset_sha256="b" * 64, request_id="r-1")
        new.create_time.CopyFrom(now_timestamp())
        store.create(new, "", "k2")
        assert store.find_by_request("studio", "r-1").id == new.id
    finally:
        store.close()
