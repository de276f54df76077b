"""Webhook subscriptions and the delivery log, in the job store's database (tables in ``store/jobs.py``,
revision 0003): the part of webhooks that makes a delivery happen once per event across replicas.

* A delivery is one row per subscription and job event, id ``<webhook>:<job>:<sequence>``, inserted with "on
  conflict do nothing": replicas that record the same event's deliveries at once make one row each.
* A replica sends a delivery only while it holds the row's lease: :meth:`WebhookStore.claim` takes due rows whose
  lease lapsed with a conditional UPDATE (a row lock on PostgreSQL, the file's write lock on SQLite), so two
  replicas never hold one row at once; a replica that dies mid-attempt lets the lease lapse and another sends it
  again (at least once: receivers drop repeats by ``webhook-id``).
* :meth:`WebhookStore.record` appends the attempt to the row's log and settles it (delivered, or failed once the
  retry policy's attempts are spent) or schedules the next attempt, releasing the lease.
"""

from __future__ import annotations

import json
import secrets
import time
from dataclasses import dataclass

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.webhooks import EVENT_TYPES
from nbvh.server.store.jobs import JobStore, deliveries_table, webhooks_table
from nbvh.server.webhooks import Attempt, RetryPolicy, event_payload, message_id, new_secret

PENDING, DELIVERED, FAILED = "pending", "delivered", "failed"


@dataclass(frozen=True)
class Subscription:
    id: str
    tenant: str
    url: str
    events: tuple[str, ...]
    description: str
    created: float


@dataclass(frozen=True)
class DeliveryRow:
    id: str
    webhook_id: str
    tenant: str
    job_id: str
    msg_id: str
    event_type: str
    payload: bytes
    state: str
    attempts: int
    next_time: float | None
    log: tuple[dict, ...]


def _subscription(row) -> Subscription:
    return Subscription(row.id, row.tenant, row.url, tuple(row.events.split()), row.description, row.created)


def _delivery(row) -> DeliveryRow:
    return DeliveryRow(
        row.id,
        row.webhook_id,
        row.tenant,
        row.job_id,
        row.msg_id,
        row.event_type,
        row.payload,
        row.state,
        row.attempts,
        row.next_time,
        tuple(json.loads(row.log)),
    )


class WebhookStore:
    """Over a :class:`JobStore`'s database (its engine and its write discipline)."""

    def __init__(self, store: JobStore):
        self.store = store
        self._postgres = store.engine.dialect.name == "postgresql"

    # -- subscriptions -----------------------------------------------------------------------------------------------
    def add(self, tenant: str, url: str, events: tuple[str, ...], description: str = "") -> tuple[Subscription, str]:
        """A new subscription and its signing secret (shown once, like a token)."""
        unknown = set(events) - set(EVENT_TYPES.values())
        if not events or unknown:
            raise ValueError(f"events: some of {', '.join(sorted(EVENT_TYPES.values()))} (unknown: {sorted(unknown)})")
        secret = new_secret()
        made = Subscription(secrets.token_hex(6), tenant, url, tuple(sorted(set(events))), description, time.time())
        with self.store._lock, self.store._writer.begin() as db:
            db.execute(
                webhooks_table.insert().values(
                    id=made.id,
                    tenant=tenant,
                    url=url,
                    secret=secret,
                    events=" ".join(made.events),
                    description=description,
                    created=made.created,
                )
            )
        return made, secret

    def subscriptions(self, tenant: str) -> list[Subscription]:
        with self.store.engine.connect() as db:
            rows = db.execute(
                sa.select(webhooks_table).where(webhooks_table.c.tenant == tenant).order_by(webhooks_table.c.created)
            ).all()
        return [_subscription(r) for r in rows]

    def secret(self, webhook_id: str) -> str | None:
        with self.store.engine.connect() as db:
            return db.execute(sa.select(webhooks_table.c.secret).where(webhooks_table.c.id == webhook_id)).scalar()

    def url(self, webhook_id: str) -> str | None:
        with self.store.engine.connect() as db:
            return db.execute(sa.select(webhooks_table.c.url).where(webhooks_table.c.id == webhook_id)).scalar()

    def remove(self, tenant: str, webhook_id: str) -> bool:
        """Delete a subscription and its deliveries (False: the tenant has no such subscription)."""
        with self.store._lock, self.store._writer.begin() as db:
            db.execute(
                deliveries_table.delete().where(
                    deliveries_table.c.webhook_id == webhook_id, deliveries_table.c.tenant == tenant
                )
            )
            gone = db.execute(
                webhooks_table.delete().where(webhooks_table.c.id == webhook_id, webhooks_table.c.tenant == tenant)
            )
        return gone.rowcount == 1

    # -- deliveries --------------------------------------------------------------------------------------------------
    def enqueue(self, job: pb.Job, event: pb.JobEvent, now: float | None = None) -> int:
        """One pending delivery per subscription of the job's tenant that asks for this event's type (none twice,
        whoever calls this and however often); returns how many rows were new."""
        if event.type not in EVENT_TYPES:
            return 0
        with self.store._lock, self.store._writer.begin() as db:
            return self.enqueue_in(db, job, event, now)

    def enqueue_in(self, db: sa.Connection, job: pb.Job, event: pb.JobEvent, now: float | None = None) -> int:
        """:meth:`enqueue` inside the caller's transaction (``JobStore.event_hooks``: the event's own)."""
        kind = EVENT_TYPES.get(event.type)
        if kind is None:
            return 0
        hooks = db.execute(
            sa.select(webhooks_table.c.id, webhooks_table.c.events).where(webhooks_table.c.tenant == job.tenant)
        ).all()
        hooks = [h for h in hooks if kind in h.events.split()]
        if not hooks:
            return 0
        now = time.time() if now is None else now
        payload = event_payload(job, event)
        inserted = 0
        for hook in hooks:
            values = dict(
                id=f"{hook.id}:{job.id}:{event.sequence}",
                webhook_id=hook.id,
                tenant=job.tenant,
                job_id=job.id,
                msg_id=message_id(job.id, event.sequence),
                event_type=kind,
                payload=payload,
                state=PENDING,
                attempts=0,
                next_time=now,
                lease_owner=None,
                lease_until=0.0,
                log="[]",
                created=now,
            )
            insert = (postgresql.insert if self._postgres else sqlite.insert)(deliveries_table)
            statement = insert.values(**values).on_conflict_do_nothing(index_elements=["id"])
            inserted += db.execute(statement.returning(deliveries_table.c.id)).first() is not None
        return inserted

    def claim(self, owner: str, lease_s: float, limit: int = 20, now: float | None = None) -> list[DeliveryRow]:
        """Due pending deliveries whose lease lapsed, now leased to ``owner`` for ``lease_s`` (none that another
        replica holds)."""
        now = time.time() if now is None else now
        c = deliveries_table.c
        with self.store.engine.connect() as db:
            due = db.execute(
                sa.select(c.id)
                .where(c.state == PENDING, c.next_time <= now, c.lease_until < now)
                .order_by(c.next_time)
                .limit(limit)
            ).all()
        claimed = []
        for (delivery_id,) in due:
            with self.store._lock, self.store._writer.begin() as db:
                taken = db.execute(
                    deliveries_table.update()
                    .where(c.id == delivery_id, c.state == PENDING, c.lease_until < now)
                    .values(lease_owner=owner, lease_until=now + lease_s)
                )
                if taken.rowcount == 1:
                    claimed.append(_delivery(db.execute(sa.select(deliveries_table).where(c.id == delivery_id)).one()))
        return claimed

    def record(self, delivery_id: str, owner: str, attempt: Attempt, policy: RetryPolicy) -> str:
        """Log ``attempt`` of a delivery ``owner`` holds and settle or reschedule it; returns the new state ("" when
        the lease had passed to another replica meanwhile: its attempt is the one that counts)."""
        c = deliveries_table.c
        with self.store._lock, self.store._writer.begin() as db:
            row = db.execute(
                sa.select(c.attempts, c.log, c.lease_owner).where(c.id == delivery_id).with_for_update()
            ).first()
            if row is None or row.lease_owner != owner:
                return ""
            entry = {
                "attempt": attempt.number,
                "time": attempt.time,
                "status": attempt.status,
                "error": attempt.error,
                "duration_s": round(attempt.duration_s, 3),
                "address": attempt.address,
            }
            log = [*json.loads(row.log), entry]
            attempts = row.attempts + 1
            wait = None if attempt.ok else policy.delay_after(attempts)
            state = DELIVERED if attempt.ok else (PENDING if wait is not None else FAILED)
            db.execute(
                deliveries_table.update()
                .where(c.id == delivery_id)
                .values(
                    state=state,
                    attempts=attempts,
                    log=json.dumps(log),
                    next_time=time.time() + wait if wait is not None else None,
                    lease_owner=None,
                    lease_until=0.0,
                )
            )
        return state

    def prune(self, settled_before: float) -> int:
        """Delete delivered and failed deliveries made before ``settled_before`` (the job retention's horizon);
        returns how many."""
        c = deliveries_table.c
        with self.store._lock, self.store._writer.begin() as db:
            gone = db.execute(
                deliveries_table.delete().where(c.state.in_((DELIVERED, FAILED)), c.created < settled_before)
            )
        return gone.rowcount or 0

    def deliveries(self, tenant: str, webhook_id: str = "", limit: int = 100) -> list[DeliveryRow]:
        """The tenant's delivery log, newest first."""
        c = deliveries_table.c
        query = sa.select(deliveries_table).where(c.tenant == tenant)
        if webhook_id:
            query = query.where(c.webhook_id == webhook_id)
        with self.store.engine.connect() as db:
            rows = db.execute(query.order_by(c.created.desc(), c.id).limit(limit)).all()
        return [_delivery(r) for r in rows]
