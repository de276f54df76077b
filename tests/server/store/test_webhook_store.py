"""Webhook subscriptions and deliveries in the job store, on SQLite and PostgreSQL: one delivery per subscription
and event however often it is recorded, one replica at a time holding a delivery, attempts logged and settled, a
lapsed lease taken over, and a real delivery to a loopback receiver through the leases."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from standardwebhooks import Webhook

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.store.jobs import JobStore
from nbvh.server.store.webhooks import DELIVERED, FAILED, PENDING, WebhookStore
from nbvh.server.webhooks import Attempt, RetryPolicy, deliver
from tests.support.webhook_receiver import Receiver


def ended(job_id: str = "1a2b3c4d5e6f708192a3b4c", sequence: int = 5, tenant: str = "studio"):
    job = pb.Job(id=job_id, tenant=tenant, state=pb.SUCCEEDED, done=True)
    event = pb.JobEvent(job_id=job_id, sequence=sequence, type=pb.EVENT_DONE, state=pb.SUCCEEDED)
    event.time.FromSeconds(1_800_000_000)
    return job, event


def test_subscriptions_belong_to_their_tenant(store: JobStore):
    hooks = WebhookStore(store)
    made, secret = hooks.add("studio", "https://ci.example/hook", ("job.succeeded", "job.failed"), "CI")
    assert secret.startswith("whsec_") and hooks.secret(made.id) == secret
    assert [s.id for s in hooks.subscriptions("studio")] == [made.id] and hooks.subscriptions("other") == []
    assert hooks.subscriptions("studio")[0].events == ("job.failed", "job.succeeded")
    with pytest.raises(ValueError, match="unknown"):
        hooks.add("studio", "https://ci.example/hook", ("job.exploded",))
    assert not hooks.remove("other", made.id)  # another tenant's: not found
    assert hooks.remove("studio", made.id) and hooks.subscriptions("studio") == []


def test_an_event_makes_one_delivery_per_subscription_however_often_it_is_recorded(store: JobStore):
    hooks = WebhookStore(store)
    wanted, _ = hooks.add("studio", "https://a.example/hook", ("job.succeeded",))
    hooks.add("studio", "https://b.example/hook", ("job.failed",))  # another type: no delivery
    hooks.add("other", "https://c.example/hook", ("job.succeeded",))  # another tenant: none
    job, event = ended()
    with ThreadPoolExecutor(4) as pool:  # replicas recording the same event at once
        made = list(pool.map(lambda _: hooks.enqueue(job, event), range(4)))
    assert sum(made) == 1
    (row,) = hooks.deliveries("studio")
    assert row.webhook_id == wanted.id and row.state == PENDING and row.msg_id == f"msg_{job.id}_5"
    assert row.event_type == "job.succeeded" and b'"type":"job.succeeded"' in row.payload
    assert hooks.enqueue(job, pb.JobEvent(job_id=job.id, sequence=6, type=pb.EVENT_STAGE)) == 0  # not a hook type


def test_one_replica_at_a_time_holds_a_delivery_and_a_lapsed_lease_passes_on(store: JobStore):
    hooks = WebhookStore(store)
    hooks.add("studio", "https://a.example/hook", ("job.succeeded",))
    for sequence in range(1, 7):
        hooks.enqueue(*ended(sequence=sequence))
    barrier = threading.Barrier(3)

    def replica(name: str) -> list[str]:
        barrier.wait()
        return [d.id for d in hooks.claim(name, lease_s=60)]

    with ThreadPoolExecutor(3) as pool:
        held = list(pool.map(replica, ["r1", "r2", "r3"]))
    ids = [i for ids in held for i in ids]
    assert len(ids) == 6 == len(set(ids))  # each delivery held by one replica
    assert hooks.claim("r4", lease_s=60) == []  # all leased
    later = hooks.claim("r4", lease_s=60, now=10**10)  # every lease lapsed (its holder died): taken over
    assert len(later) == 6

    policy = RetryPolicy(max_attempts=2, first_delay_s=30)
    first = later[0].id
    assert hooks.record(first, "r1", Attempt(1, 0.0, 500, "HTTP 500"), policy) == ""  # r1 lost the lease: ignored
    assert hooks.record(first, "r4", Attempt(1, 0.0, 500, "HTTP 500"), policy) == PENDING  # retried in 30 s
    assert hooks.claim("r5", lease_s=60) == []  # not due yet
    (again,) = hooks.claim("r5", lease_s=60, now=time.time() + 31)  # due; the rest still leased to r4
    assert again.id == first
    assert hooks.record(first, "r5", Attempt(2, 0.0, 502, "HTTP 502"), policy) == FAILED  # attempts spent
    assert hooks.record(later[1].id, "r4", Attempt(1, 0.0, 204), policy) == DELIVERED
    log = {d.id: d for d in hooks.deliveries("studio")}
    assert [entry["status"] for entry in log[first].log] == [500, 502] and log[first].attempts == 2
    assert log[later[1].id].state == DELIVERED and log[first].next_time is None
    assert again.attempts == 1


def test_a_claimed_delivery_reaches_a_loopback_receiver_signed(store: JobStore):
    receiver = Receiver([503])
    try:
        hooks = WebhookStore(store)
        hook, secret = hooks.add("studio", receiver.url, ("job.succeeded",))
        hooks.enqueue(*ended())
        (due,) = hooks.claim("r1", lease_s=60)
        policy = RetryPolicy(max_attempts=3, first_delay_s=0.01)
        delivery = deliver(
            hooks.url(hook.id), hooks.secret(hook.id), due.msg_id, due.payload, policy, True, lambda _: None
        )
        for attempt in delivery.attempts:  # a sender records each attempt as it goes
            (held,) = hooks.claim("r1", lease_s=60, now=10**10) if attempt.number > 1 else (due,)
            hooks.record(held.id, "r1", attempt, policy)
        (row,) = hooks.deliveries("studio")
        assert row.state == DELIVERED and [e["status"] for e in row.log] == [503, 200]
        headers, body = receiver.requests[-1]
        assert Webhook(secret).verify(body, headers)["data"]["job"]["id"] == "1a2b3c4d5e6f708192a3b4c"
    finally:
        receiver.close()


def test_settled_deliveries_are_pruned_with_the_retention_and_pending_ones_kept(store: JobStore):
    hooks = WebhookStore(store)
    hooks.add("studio", "https://a.example/hook", ("job.succeeded",))
    for sequence in (1, 2, 3):
        hooks.enqueue(*ended(sequence=sequence), now=1000.0)
    policy = RetryPolicy(max_attempts=1)
    first, second, _ = hooks.claim("r1", lease_s=60, now=2000.0)
    hooks.record(first.id, "r1", Attempt(1, 0.0, 200), policy)
    hooks.record(second.id, "r1", Attempt(1, 0.0, 500, "HTTP 500"), policy)  # failed: its one attempt spent
    assert hooks.prune(settled_before=500.0) == 0  # made after the horizon
    assert hooks.prune(settled_before=1500.0) == 2
    assert [d.state for d in hooks.deliveries("studio")] == [PENDING]  # never a delivery still to make
