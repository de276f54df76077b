"""Job records, their event logs and API tokens, in SQL through SQLAlchemy Core: SQLite in WAL mode by default,
PostgreSQL for several server replicas sharing one store. The schema is made and migrated by Alembic
(:mod:`nbvh.server.store.migrate`) when a store opens.

A job is stored as its ``nbvh.v1.Job`` message plus the columns that queries filter on. Every change to a job
and the event announcing it are written in one transaction (:meth:`JobStore.update`), so the event log and the
record never disagree, and a watcher that replays the log sees exactly what happened. The job's row is locked for
the read-modify-write (``SELECT ... FOR UPDATE`` on PostgreSQL; on SQLite, which has no row locks, writing
transactions start with ``BEGIN IMMEDIATE`` and so hold the file's write lock from their first read), so updates
from several threads, processes or replicas queue up instead of overwriting each other.
"""

from __future__ import annotations

import base64
import builtins
import json
import secrets
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import sqlalchemy as sa
from google.protobuf.timestamp_pb2 import Timestamp

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.store.migrate import upgrade
from nbvh.server.store.sqlite_wal import enter_wal_mode

TERMINAL_STATES = frozenset({pb.SUCCEEDED, pb.FAILED, pb.CANCELLED})
ACTIVE_STATES = frozenset({pb.QUEUED, pb.RUNNING})

# Stable constraint names on every backend (PostgreSQL would otherwise pick its own, SQLite none), so that
# migrations can name what they alter. Revision 0001 spells these names out.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}
metadata = sa.MetaData(naming_convention=NAMING_CONVENTION)
jobs_table = sa.Table(
    "jobs",
    metadata,
    sa.Column("id", sa.String(40), primary_key=True),
    sa.Column("tenant", sa.String(128), nullable=False, index=True),
    sa.Column("state", sa.Integer, nullable=False, index=True),
    sa.Column("create_time", sa.Float, nullable=False, index=True),
    sa.Column("end_time", sa.Float, nullable=True),
    sa.Column("cache_key", sa.String(140), nullable=False, index=True),
    sa.Column("asset_sha", sa.String(64), nullable=False, index=True),
    sa.Column("bundle_sha", sa.String(64), nullable=True, index=True),
    sa.Column("root_file", sa.Text, nullable=False, default=""),
    sa.Column("last_seq", sa.Integer, nullable=False, default=0),
    sa.Column("data", sa.LargeBinary, nullable=False),
    sa.Column("request_id", sa.String(128), nullable=True),
    sa.Column("follows", sa.String(40), nullable=True, index=True),
    # A tenant's request ids are unique (NULLs, the submissions without one, are not compared).
    sa.Index("ix_jobs_tenant_request_id", "tenant", "request_id", unique=True),
)
labels_table = sa.Table(
    "job_labels",
    metadata,
    sa.Column("job_id", sa.String(40), sa.ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("key", sa.String(256), primary_key=True),
    sa.Column("value", sa.String(256), nullable=False),
    sa.Index("ix_job_labels_key_value", "key", "value"),
)
events_table = sa.Table(
    "job_events",
    metadata,
    sa.Column("job_id", sa.String(40), sa.ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("seq", sa.Integer, primary_key=True),
    sa.Column("data", sa.LargeBinary, nullable=False),
)
tokens_table = sa.Table(
    "api_tokens",
    metadata,
    sa.Column("id", sa.String(16), primary_key=True),
    sa.Column("tenant", sa.String(128), nullable=False),
    sa.Column("token_hash", sa.String(64), nullable=False, unique=True),
    sa.Column("description", sa.Text, nullable=False, default=""),
    sa.Column("created", sa.Float, nullable=False),
    sa.Column("revoked", sa.Float, nullable=True),
)

# Webhook subscriptions and their deliveries (server/store/webhooks.py): one delivery per subscription and job
# event, its id "<webhook>:<job>:<sequence>", so whoever records it twice records it once.
webhooks_table = sa.Table(
    "webhooks",
    metadata,
    sa.Column("id", sa.String(16), primary_key=True),
    sa.Column("tenant", sa.String(128), nullable=False, index=True),
    sa.Column("url", sa.Text, nullable=False),
    sa.Column("secret", sa.String(64), nullable=False),
    sa.Column("events", sa.String(256), nullable=False),
    sa.Column("description", sa.Text, nullable=False),
    sa.Column("created", sa.Float, nullable=False),
)
deliveries_table = sa.Table(
    "webhook_deliveries",
    metadata,
    sa.Column("id", sa.String(96), primary_key=True),
    sa.Column(
        "webhook_id", sa.String(16), sa.ForeignKey("webhooks.id", ondelete="CASCADE"), nullable=False, index=True
    ),
    sa.Column("tenant", sa.String(128), nullable=False, index=True),
    sa.Column("job_id", sa.String(40), nullable=False),
    sa.Column("msg_id", sa.String(80), nullable=False),
    sa.Column("event_type", sa.String(32), nullable=False),
    sa.Column("payload", sa.LargeBinary, nullable=False),
    sa.Column("state", sa.String(16), nullable=False),
    sa.Column("attempts", sa.Integer, nullable=False),
    sa.Column("next_time", sa.Float, nullable=True, index=True),
    sa.Column("lease_owner", sa.String(64), nullable=True),
    sa.Column("lease_until", sa.Float, nullable=False),
    sa.Column("log", sa.Text, nullable=False),
    sa.Column("created", sa.Float, nullable=False),
)


def new_job_id() -> str:
    """Sortable by creation time (millisecond hex prefix), unguessable (random suffix)."""
    return f"{int(time.time() * 1000):011x}{secrets.token_hex(6)}"


def now_timestamp() -> Timestamp:
    ts = Timestamp()
    ts.GetCurrentTime()
    return ts


@dataclass
class JobRow:
    job: pb.Job
    root_file: str
    cache_key: str


@dataclass
class TokenRow:
    id: str
    tenant: str
    description: str
    created: float
    revoked: float | None


class DuplicateRequest(Exception):
    """Another job of the tenant holds this request id (two submissions with it raced)."""


class NotFound(KeyError):
    pass


def _encode_page(create_time: float, job_id: str) -> str:
    return base64.urlsafe_b64encode(json.dumps([create_time, job_id]).encode()).decode()


def decode_page_token(token: str) -> tuple[float, str]:
    try:
        create_time, job_id = json.loads(base64.urlsafe_b64decode(token.encode()))
        return float(create_time), str(job_id)
    except Exception:
        raise ValueError("page_token is not one this server issued") from None


class JobStore:
    def __init__(self, url: str):
        self.url = url
        parsed = sa.make_url(url)
        sqlite = parsed.get_backend_name() == "sqlite"
        self._lock: AbstractContextManager[object]
        if sqlite:
            self.engine = sa.create_engine(url, connect_args={"timeout": 30, "check_same_thread": False})
            sa.event.listen(self.engine, "connect", _sqlite_pragmas)
            sa.event.listen(self.engine, "begin", _sqlite_begin)
            # One writer at a time inside this process: SQLite has one write lock per file anyway, and waiting here
            # is cheaper than spinning on its busy handler.
            self._lock = threading.RLock()
        else:
            # A server runs store calls on the event loop and on asyncio's default executor (at most 32 threads):
            # 8 connections kept open, up to 32 under load. Pre-ping replaces connections the server dropped (a
            # restart, a failover, an idle timeout in a pooler between us and it) before a request trips on them.
            self.engine = sa.create_engine(url, pool_size=8, max_overflow=24, pool_pre_ping=True)
            # Row locks (SELECT ... FOR UPDATE in update()) serialise what must be serialised across processes and
            # replicas alike; a process-wide lock on top would only keep unrelated jobs waiting.
            self._lock = nullcontext()
        # Transactions that write begin through this: on SQLite they take the write lock up front (_sqlite_begin).
        self._writer = self.engine.execution_options(**{_WRITE_OPTION: True})
        # An in-memory SQLite database exists only inside this engine, so it is migrated through it.
        upgrade(self.engine if sqlite and parsed.database in (None, "", ":memory:") else url)
        self.event_hooks: builtins.list[Callable[[sa.Connection, pb.Job, pb.JobEvent], object]] = []
        """Called with every job event inside the transaction that writes it (webhook deliveries are recorded
        this way: with their event, or not at all)."""

    def close(self) -> None:
        self.engine.dispose()

    # -- jobs --------------------------------------------------------------------------------------------------
    def create(self, job: pb.Job, root_file: str, cache_key: str, first_event: pb.JobEvent | None = None) -> None:
        """Insert the job (and its first event); raises :class:`DuplicateRequest` when its request id is taken."""
        try:
            self._insert(job, root_file, cache_key, first_event)
        except sa.exc.IntegrityError:
            if job.request_id and self.find_by_request(job.tenant, job.request_id) is not None:
                raise DuplicateRequest(job.request_id) from None
            raise

    def find_by_request(self, tenant: str, request_id: str) -> pb.Job | None:
        with self.engine.connect() as db:
            row = db.execute(
                sa.select(jobs_table.c.data).where(jobs_table.c.tenant == tenant, jobs_table.c.request_id == request_id)
            ).first()
        return pb.Job.FromString(row.data) if row else None

    def _insert(self, job: pb.Job, root_file: str, cache_key: str, first_event: pb.JobEvent | None) -> None:
        with self._lock, self._writer.begin() as db:
            seq = 0
            if first_event is not None:
                seq = 1
                first_event.sequence = 1
                first_event.job_id = job.id
            db.execute(
                jobs_table.insert().values(
                    id=job.id,
                    tenant=job.tenant,
                    state=job.state,
                    create_time=job.create_time.ToNanoseconds() / 1e9,
                    end_time=job.end_time.ToNanoseconds() / 1e9 if job.HasField("end_time") else None,
                    cache_key=cache_key,
                    asset_sha=job.asset_sha256,
                    bundle_sha=job.bundle.sha256 or None,
                    root_file=root_file,
                    last_seq=seq,
                    data=job.SerializeToString(),
                    request_id=job.request_id or None,
                    follows=job.follows or None,
                )
            )
            if job.spec.labels:
                db.execute(
                    labels_table.insert(),
                    [{"job_id": job.id, "key": k, "value": v} for k, v in job.spec.labels.items()],
                )
            if first_event is not None:
                db.execute(events_table.insert().values(job_id=job.id, seq=1, data=first_event.SerializeToString()))
                for hook in self.event_hooks:
                    hook(db, job, first_event)

    def get(self, job_id: str) -> pb.Job:
        return self.get_row(job_id).job

    def get_row(self, job_id: str) -> JobRow:
        with self.engine.connect() as db:
            row = db.execute(
                sa.select(jobs_table.c.data, jobs_table.c.root_file, jobs_table.c.cache_key).where(
                    jobs_table.c.id == job_id
                )
            ).first()
        if row is None:
            raise NotFound(job_id)
        return JobRow(pb.Job.FromString(row.data), row.root_file, row.cache_key)

    def update(self, job_id: str, mutate: Callable[[pb.Job], pb.JobEvent | None]) -> tuple[pb.Job, pb.JobEvent | None]:
        """Read the job, let ``mutate`` change it in place and return the event announcing the change (or None),
        then write both in one transaction. ``mutate`` may raise to abort without writing."""
        with self._lock, self._writer.begin() as db:
            row = db.execute(
                sa.select(jobs_table.c.data, jobs_table.c.last_seq).where(jobs_table.c.id == job_id).with_for_update()
            ).first()
            if row is None:
                raise NotFound(job_id)
            job = pb.Job.FromString(row.data)
            event = mutate(job)
            seq = row.last_seq
            values = dict(
                state=job.state,
                bundle_sha=job.bundle.sha256 or None,
                data=job.SerializeToString(),
                follows=job.follows or None,
                end_time=job.end_time.ToNanoseconds() / 1e9 if job.HasField("end_time") else None,
            )
            if event is not None:
                seq += 1
                event.job_id, event.sequence = job_id, seq
                event.state = job.state
                if not event.HasField("time"):
                    event.time.CopyFrom(now_timestamp())
                db.execute(events_table.insert().values(job_id=job_id, seq=seq, data=event.SerializeToString()))
                for hook in self.event_hooks:
                    hook(db, job, event)
            db.execute(jobs_table.update().where(jobs_table.c.id == job_id).values(last_seq=seq, **values))
        return job, event

    def list(
        self,
        tenant: str,
        page_size: int,
        page_token: str = "",
        states: Sequence[int] = (),
        labels: dict[str, str] | None = None,
    ) -> tuple[list[pb.Job], str]:
        q = sa.select(jobs_table.c.data, jobs_table.c.create_time, jobs_table.c.id).where(jobs_table.c.tenant == tenant)
        if states:
            q = q.where(jobs_table.c.state.in_(list(states)))
        for key, value in (labels or {}).items():
            q = q.where(
                sa.exists().where(
                    labels_table.c.job_id == jobs_table.c.id, labels_table.c.key == key, labels_table.c.value == value
                )
            )
        if page_token:
            t, last_id = decode_page_token(page_token)
            q = q.where(
                sa.or_(jobs_table.c.create_time < t, sa.and_(jobs_table.c.create_time == t, jobs_table.c.id < last_id))
            )
        q = q.order_by(jobs_table.c.create_time.desc(), jobs_table.c.id.desc()).limit(page_size + 1)
        with self.engine.connect() as db:
            rows = db.execute(q).all()
        more = len(rows) > page_size
        rows = rows[:page_size]
        token = _encode_page(rows[-1].create_time, rows[-1].id) if more and rows else ""
        return [pb.Job.FromString(r.data) for r in rows], token

    def ids_in_states(self, states: Iterable[int]) -> builtins.list[str]:
        """Oldest first: the order queued jobs are run in."""
        with self.engine.connect() as db:
            rows = db.execute(
                sa.select(jobs_table.c.id)
                .where(jobs_table.c.state.in_(list(states)))
                .order_by(jobs_table.c.create_time, jobs_table.c.id)
            ).all()
        return [r.id for r in rows]

    def jobs_in_states(self, states: Iterable[int], created_before: float | None = None) -> builtins.list[pb.Job]:
        """The jobs themselves, oldest first, in one query (the distributed watchdog's scan)."""
        q = sa.select(jobs_table.c.data).where(jobs_table.c.state.in_(list(states)))
        if created_before is not None:
            q = q.where(jobs_table.c.create_time < created_before)
        with self.engine.connect() as db:
            rows = db.execute(q.order_by(jobs_table.c.create_time, jobs_table.c.id)).all()
        return [pb.Job.FromString(r.data) for r in rows]

    def find_in_flight(self, tenant: str, cache_key: str) -> pb.Job | None:
        """The oldest queued or running job of the tenant with this cache key that trains itself (follows none)."""
        with self.engine.connect() as db:
            row = db.execute(
                sa.select(jobs_table.c.data)
                .where(
                    jobs_table.c.tenant == tenant,
                    jobs_table.c.cache_key == cache_key,
                    jobs_table.c.state.in_(list(ACTIVE_STATES)),
                    jobs_table.c.follows.is_(None),
                )
                .order_by(jobs_table.c.create_time, jobs_table.c.id)
                .limit(1)
            ).first()
        return pb.Job.FromString(row.data) if row else None

    def queued_followers(self) -> builtins.list[pb.Job]:
        """Queued jobs waiting for an identical job, oldest first (an indexed query: cheap to poll)."""
        with self.engine.connect() as db:
            rows = db.execute(
                sa.select(jobs_table.c.data)
                .where(jobs_table.c.follows.is_not(None), jobs_table.c.state == pb.QUEUED)
                .order_by(jobs_table.c.create_time, jobs_table.c.id)
            ).all()
        return [pb.Job.FromString(r.data) for r in rows]

    def count_active(self, tenant: str) -> int:
        with self.engine.connect() as db:
            return db.execute(
                sa.select(sa.func.count())
                .select_from(jobs_table)
                .where(jobs_table.c.tenant == tenant, jobs_table.c.state.in_(list(ACTIVE_STATES)))
            ).scalar_one()

    def find_succeeded(self, tenant: str, cache_key: str) -> pb.Job | None:
        with self.engine.connect() as db:
            row = db.execute(
                sa.select(jobs_table.c.data)
                .where(
                    jobs_table.c.tenant == tenant,
                    jobs_table.c.cache_key == cache_key,
                    jobs_table.c.state == pb.SUCCEEDED,
                    jobs_table.c.bundle_sha.is_not(None),
                )
                .order_by(jobs_table.c.create_time.desc())
                .limit(1)
            ).first()
        return pb.Job.FromString(row.data) if row else None

    def events_after(self, job_id: str, after: int, limit: int = 1000) -> builtins.list[pb.JobEvent]:
        with self.engine.connect() as db:
            rows = db.execute(
                sa.select(events_table.c.data)
                .where(events_table.c.job_id == job_id, events_table.c.seq > after)
                .order_by(events_table.c.seq)
                .limit(limit)
            ).all()
        return [pb.JobEvent.FromString(r.data) for r in rows]

    def delete(self, job_id: str) -> None:
        with self._lock, self._writer.begin() as db:
            for table in (events_table, labels_table):
                db.execute(table.delete().where(table.c.job_id == job_id))
            db.execute(jobs_table.delete().where(jobs_table.c.id == job_id))

    def ended_before(self, cutoff: float) -> builtins.list[str]:
        with self.engine.connect() as db:
            rows = db.execute(
                sa.select(jobs_table.c.id).where(
                    jobs_table.c.state.in_(list(TERMINAL_STATES)), jobs_table.c.end_time < cutoff
                )
            ).all()
        return [r.id for r in rows]

    def blob_in_use(self, digest: str) -> bool:
        with self.engine.connect() as db:
            return (
                db.execute(
                    sa.select(jobs_table.c.id)
                    .where(sa.or_(jobs_table.c.asset_sha == digest, jobs_table.c.bundle_sha == digest))
                    .limit(1)
                ).first()
                is not None
            )

    def referenced_blobs(self) -> set[str]:
        """Every blob some job needs: its upload, its bundle and its report files (kept in the record itself)."""
        with self.engine.connect() as db:
            rows = db.execute(sa.select(jobs_table.c.asset_sha, jobs_table.c.bundle_sha, jobs_table.c.data)).all()
        digests = {d for r in rows for d in (r.asset_sha, r.bundle_sha) if d}
        for r in rows:
            digests.update(f.sha256 for f in pb.Job.FromString(r.data).report_files)
        return digests

    # -- API tokens ----------------------------------------------------------------------------------------------
    def add_token(self, token_id: str, tenant: str, token_hash: str, description: str) -> None:
        with self._lock, self._writer.begin() as db:
            db.execute(
                tokens_table.insert().values(
                    id=token_id,
                    tenant=tenant,
                    token_hash=token_hash,
                    description=description,
                    created=time.time(),
                    revoked=None,
                )
            )

    def token_tenant(self, token_hash: str) -> str | None:
        with self.engine.connect() as db:
            row = db.execute(
                sa.select(tokens_table.c.tenant).where(
                    tokens_table.c.token_hash == token_hash, tokens_table.c.revoked.is_(None)
                )
            ).first()
        return row.tenant if row else None

    def has_tokens(self) -> bool:
        with self.engine.connect() as db:
            return (
                db.execute(sa.select(tokens_table.c.id).where(tokens_table.c.revoked.is_(None)).limit(1)).first()
                is not None
            )

    def tokens(self) -> builtins.list[TokenRow]:
        with self.engine.connect() as db:
            rows = db.execute(sa.select(tokens_table).order_by(tokens_table.c.created)).all()
        return [TokenRow(r.id, r.tenant, r.description, r.created, r.revoked) for r in rows]

    def revoke_token(self, token_id: str) -> bool:
        with self._lock, self._writer.begin() as db:
            result = db.execute(
                tokens_table.update()
                .where(tokens_table.c.id == token_id, tokens_table.c.revoked.is_(None))
                .values(revoked=time.time())
            )
        return result.rowcount > 0


_WRITE_OPTION = "nbvh_writes"


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    # Transactions are begun by _sqlite_begin, not by the sqlite3 module, which would begin them only at the first
    # INSERT or UPDATE: too late for update(), which must not let another process write between its read and write.
    dbapi_connection.isolation_level = None
    enter_wal_mode(dbapi_connection)  # readers never block the writer, and the reverse
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA synchronous=FULL")  # an acknowledged job survives power loss
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.close()


def _sqlite_begin(connection: sa.Connection) -> None:
    # Writers take the write lock before their first read (other processes' writers wait on busy_timeout); readers
    # begin deferred and, in WAL mode, read a snapshot without blocking anyone.
    writes = connection.get_execution_options().get(_WRITE_OPTION, False)
    connection.exec_driver_sql("BEGIN IMMEDIATE" if writes else "BEGIN")
