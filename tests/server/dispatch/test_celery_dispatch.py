"""The distributed dispatcher's run protocol with two replicas on one real Redis and one job store: every replica
runs the same watchdog, so two of them can judge the same run lost at the same moment. One new run must come
of it, and the broker's record of the job's run must agree with the job store's."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest
import redis

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.worker import RunCrashed, RunEvent, RunStarted, claim_key, run_key
from nbvh.server import transitions
from nbvh.server.config import ServerConfig
from nbvh.server.dispatch import DispatchContext
from nbvh.server.dispatch.celery import (
    _HOLD_LEASE,
    _MOVE_RUN,
    WATCHDOG_LEASE_KEY,
    CeleryDispatcher,
    check_presign_expiry,
    refresh_after_s,
    sent_key,
)
from nbvh.server.dispatch.runs import next_run_id, run_generation
from nbvh.server.events import EventHub
from nbvh.server.metrics import ServiceMetrics
from nbvh.server.store.blobs import LocalBlobStore
from nbvh.server.store.jobs import JobStore, new_job_id, now_timestamp
from nbvh.worker.intake import PackageLimits
from tests.support.backends import RedisServer


@pytest.fixture(scope="module")
def broker(tmp_path_factory, redis_binary):
    server = RedisServer(tmp_path_factory.mktemp("redis"), redis_binary, appendfsync="always").start()
    try:
        yield server
    finally:
        server.stop()


def replicas(root: Path, broker_url: str, count: int = 2) -> list[CeleryDispatcher]:
    """Dispatchers with stores of their own over the same database and blob folder, as server replicas have."""
    config = ServerConfig(data_dir=root, broker_url=broker_url, max_attempts=2)
    return [
        CeleryDispatcher(
            DispatchContext(
                JobStore(f"sqlite:///{root / 'jobs.sqlite'}"),
                LocalBlobStore(root / "blobs"),
                EventHub(),
                ServiceMetrics(),
                config,
                PackageLimits(),
            )
        )
        for _ in range(count)
    ]


def queued_job(replica: CeleryDispatcher, age_s: float = 0.0) -> str:
    with replica.blobs.writer() as w:
        w.write(b"glTF asset bytes")
        digest = w.commit().digest
    job = pb.Job(
        id=new_job_id(), tenant="t", asset_sha256=digest, asset_filename="a.glb", spec=pb.JobSpec(preset="tiny")
    )
    job.create_time.FromNanoseconds(now_timestamp().ToNanoseconds() - int(age_s * 1e9))
    replica.store.create(job, "", "key", first_event=transitions.queued(job))
    return job.id


def sent_runs(r: redis.Redis, queue: str = "cpu") -> list[str]:
    """Run ids of the task messages waiting in a Celery queue (kombu's Redis list, base64 JSON bodies)."""
    import base64

    runs = []
    for raw in r.lrange(queue, 0, -1):
        body = json.loads(base64.b64decode(json.loads(raw)["body"]))
        runs.append(body[0][0]["run_id"])
    return runs


def test_run_ids_count_generations():
    first = next_run_id("")
    assert run_generation(first) == 1 and run_generation(next_run_id(first)) == 2
    assert run_generation("") == 0 and run_generation("abcdef") == 0 and first != next_run_id("")


def test_two_replicas_give_a_lost_run_one_successor(broker, tmp_path):
    r = redis.Redis.from_url(broker.url)
    r.flushdb()

    async def scenario() -> None:
        a, b = replicas(tmp_path, broker.url)
        for replica in (a, b):
            replica._loop = asyncio.get_running_loop()
        job_id = queued_job(a)
        # Both replicas dispatch the new job at once (one from submit, one from its watchdog): one run.
        await asyncio.gather(a._first_run(job_id), b._first_run(job_id))
        first = a.store.get(job_id).run_id
        assert sent_runs(r) == [first] and r.get(run_key(job_id)).decode() == first
        a._apply(RunEvent(job_id=job_id, run_id=first, started=RunStarted()))
        assert b.store.get(job_id).state == pb.RUNNING

        # The worker vanished; both watchdogs judge the run lost in the same instant.
        await asyncio.gather(
            *(asyncio.to_thread(rep._lost, job_id, first, "WORKER_LOST", "no heartbeat") for rep in (a, b))
        )
        for _ in range(100):
            if len(sent_runs(r)) > 1:
                break
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.2)  # room for a second (wrong) send to show up
        job = a.store.get(job_id)
        assert job.state == pb.QUEUED and run_generation(job.run_id) == 2
        assert sorted(sent_runs(r)) == sorted([first, job.run_id])  # one message per run, no more
        assert r.get(run_key(job_id)).decode() == job.run_id
        retries = [e for e in a.store.events_after(job_id, 0) if e.type == pb.EVENT_RETRY]
        assert len(retries) == 1

        # The old run's late "started" or "crashed" events change nothing now.
        b._apply(RunEvent(job_id=job_id, run_id=first, crashed=RunCrashed()))
        assert a.store.get(job_id).run_id == job.run_id and a.store.get(job_id).state == pb.QUEUED
        # A resend of the superseded run is refused by the store check, and the broker's key never goes back.
        await a._send(job_id, first)
        assert await a.redis.eval(_MOVE_RUN, 1, run_key(job_id), first, 1, 60) == 0
        assert r.get(run_key(job_id)).decode() == job.run_id and len(sent_runs(r)) == 2
        for replica in (a, b):
            await replica.redis.aclose()
            replica.store.close()

    asyncio.run(scenario())


def test_watchdog_waits_for_the_outcome_of_a_run_the_worker_ended(broker, tmp_path):
    """A "done" claim means the run's outcome event is on its way through the stream (replicas may lag behind
    it): no retry. A claim that expired means the worker is gone: retry."""
    r = redis.Redis.from_url(broker.url)
    r.flushdb()

    async def scenario() -> None:
        (replica,) = replicas(tmp_path, broker.url, count=1)
        replica.config.heartbeat_timeout_s = 0.0
        replica._loop = asyncio.get_running_loop()
        ended, vanished = queued_job(replica), queued_job(replica)
        runs = {}
        for job_id in (ended, vanished):
            await replica._first_run(job_id)
            runs[job_id] = replica.store.get(job_id).run_id
            replica._apply(RunEvent(job_id=job_id, run_id=runs[job_id], started=RunStarted()))
        r.set(claim_key(runs[ended]), "done")
        for _ in range(3):
            await replica._check_running()
        await asyncio.sleep(0.2)
        assert replica.store.get(ended).state == pb.RUNNING and replica.store.get(ended).run_id == runs[ended]
        lost = replica.store.get(vanished)
        assert lost.state == pb.QUEUED and run_generation(lost.run_id) == 2 and "heartbeats" in lost.message
        await replica.redis.aclose()
        replica.store.close()

    asyncio.run(scenario())


def test_one_replica_at_a_time_holds_the_watchdog_lease(broker, tmp_path):
    r = redis.Redis.from_url(broker.url)
    r.flushdb()

    async def scenario() -> None:
        a, b = replicas(tmp_path, broker.url)

        async def hold(replica: CeleryDispatcher, lease_ms: int = 400) -> int:
            return await replica.redis.eval(_HOLD_LEASE, 1, WATCHDOG_LEASE_KEY, replica.consumer, lease_ms)

        assert await hold(a) == 1 and await hold(b) == 0
        assert await hold(a) == 1  # renewed by its holder
        await asyncio.sleep(0.6)  # the holder stopped renewing: the lease lapses and the other takes over
        assert await hold(b) == 1 and await hold(a) == 0
        await b._release_lease()  # handed over at once by a replica that stops on purpose
        assert await hold(a) == 1
        await b._release_lease()  # releasing a lease one does not hold leaves it alone
        assert r.get(WATCHDOG_LEASE_KEY).decode() == a.consumer
        for replica in (a, b):
            await replica.redis.aclose()
            replica.store.close()

    asyncio.run(scenario())


def test_watchdog_sends_again_what_was_never_confirmed_sent(broker, tmp_path):
    """Redis went away between recording a run and sending it: the watchdog sends it (once old enough that the
    first send cannot still be in flight), and leaves young jobs alone."""
    r = redis.Redis.from_url(broker.url)
    r.flushdb()

    async def scenario() -> None:
        (replica,) = replicas(tmp_path, broker.url, count=1)
        replica._loop = asyncio.get_running_loop()
        old, young = queued_job(replica, age_s=3600), queued_job(replica)
        for job_id in (old, young):
            await replica._first_run(job_id)
        r.delete("cpu", *(sent_key(replica.store.get(j).run_id) for j in (old, young)))  # as if never sent
        await replica._check_queued()
        assert sent_runs(r) == [replica.store.get(old).run_id]
        assert r.exists(sent_key(replica.store.get(old).run_id))
        # A retry's send and the resend scan meeting on one replica send the message once.
        r.delete("cpu")
        await asyncio.gather(*(replica._send(old, replica.store.get(old).run_id) for _ in range(2)))
        assert sent_runs(r) == [replica.store.get(old).run_id]
        await replica.redis.aclose()
        replica.store.close()

    asyncio.run(scenario())


def test_a_message_that_waited_too_long_is_replaced_by_a_fresh_one(broker, tmp_path):
    """Its presigned URLs must outlive the job a worker starts from it: past the refresh age a queued job gets a
    new run (fresh URLs) unless a worker already claimed the old one; the old message is then stale."""
    r = redis.Redis.from_url(broker.url)
    r.flushdb()

    async def scenario() -> None:
        (replica,) = replicas(tmp_path, broker.url, count=1)
        replica._loop = asyncio.get_running_loop()
        waited, taken, recent = (queued_job(replica, age_s=3600) for _ in range(3))
        for job_id in (waited, taken, recent):
            await replica._first_run(job_id)
        runs = {j: replica.store.get(j).run_id for j in (waited, taken, recent)}
        long_ago = time.time() - refresh_after_s(replica.config) - 60
        for job_id in (waited, taken):
            r.set(sent_key(runs[job_id]), f"{long_ago:.3f} cpu")
        r.set(claim_key(runs[taken]), "worker-7")  # a worker is starting it: leave it be
        await replica._check_queued()
        fresh = replica.store.get(waited).run_id
        assert run_generation(fresh) == 2 and r.get(run_key(waited)).decode() == fresh
        assert sorted(sent_runs(r)) == sorted([*runs.values(), fresh])
        assert replica.store.get(taken).run_id == runs[taken] and replica.store.get(recent).run_id == runs[recent]
        assert [e.type for e in replica.store.events_after(waited, 0)] == [pb.EVENT_QUEUED]  # nothing to tell
        await replica.redis.aclose()
        replica.store.close()

    asyncio.run(scenario())


def test_presigned_urls_must_outlive_the_longest_job(tmp_path):
    for expiry, timeout, what in (
        (3600, 6 * 3600.0, "must exceed job_timeout_s"),
        (8 * 24 * 3600, 3600.0, "at most 604800 s"),
    ):
        with pytest.raises(ValueError, match=what):
            check_presign_expiry(ServerConfig(data_dir=tmp_path, presign_expiry_s=expiry, job_timeout_s=timeout))
    check_presign_expiry(ServerConfig(data_dir=tmp_path))  # the defaults pass


def stage(replica: CeleryDispatcher, job_id: str, run_id: str, name: str = "bundle.nbvh") -> None:
    """What a worker's presigned PUT leaves (the local store's URLs are file paths)."""
    path = Path(replica.blobs.staging_url(f"{job_id}/{run_id}/{name}", 60).removeprefix("file://"))
    path.write_bytes(b"a result nobody will adopt")


def staged(replica: CeleryDispatcher) -> set[tuple[str, str]]:
    """(job, run) of every staged object (the local store's URLs come with their run's folder, so a folder alone
    says nothing: a retry's task made one)."""
    root = replica.blobs.root / "staging"
    return {(f.parent.parent.name, f.parent.name) for f in root.glob("*/*/*") if f.is_file()}


def test_a_lost_or_ended_run_leaves_no_staging_and_the_sweep_keeps_only_current_runs(broker, tmp_path):
    """A worker killed right after its upload: the retry decision deletes that run's staging prefix. The sweep
    deletes what zombies upload later (a superseded run, a job that ended or was deleted) and nothing of a current
    run, however many replicas sweep at once."""
    r = redis.Redis.from_url(broker.url)
    r.flushdb()

    async def scenario() -> None:
        a, b = replicas(tmp_path, broker.url)
        for replica in (a, b):
            replica._loop = asyncio.get_running_loop()
        lost, crashed, running = queued_job(a), queued_job(a), queued_job(a)
        first = {}
        for job_id in (lost, crashed, running):
            await a._first_run(job_id)
            first[job_id] = a.store.get(job_id).run_id
            a._apply(RunEvent(job_id=job_id, run_id=first[job_id], started=RunStarted()))
            stage(a, job_id, first[job_id])
        assert len(list(a.blobs.staging_runs())) == 3 and len(staged(a)) == 3

        a._lost(lost, first[lost], "WORKER_LOST", "no heartbeat")  # the retry is decided: its staging goes
        b._lost(lost, first[lost], "WORKER_LOST", "no heartbeat")  # the other replica's verdict: nothing more
        assert run_generation(a.store.get(lost).run_id) == 2
        a._apply(RunEvent(job_id=crashed, run_id=first[crashed], crashed=RunCrashed(reason="segfault")))
        assert run_generation(a.store.get(crashed).run_id) == 2
        assert staged(a) == {(running, first[running])}

        # Zombies of the superseded runs upload late; a deleted job's worker too; a cancelled job's worker too.
        stage(a, lost, first[lost])
        stage(a, crashed, first[crashed], "report.json")
        stage(a, "0" * 23, "1-gone")
        cancelled = queued_job(a)
        await a._first_run(cancelled)
        a._apply(RunEvent(job_id=cancelled, run_id=a.store.get(cancelled).run_id, started=RunStarted()))
        a.runs.change(cancelled, lambda j: transitions.cancelled(j, "by the client"))
        stage(a, cancelled, a.store.get(cancelled).run_id)
        retried = a.store.get(lost).run_id
        stage(a, lost, retried)  # the retry's own upload, not adopted yet: current, kept
        swept = await asyncio.gather(*(asyncio.to_thread(rep.sweep_staging) for rep in (a, b)))
        assert sum(swept) >= 4
        assert staged(a) == {(running, first[running]), (lost, retried)}
        assert a.sweep_staging() == 0 and (tmp_path / "blobs" / "staging" / ("0" * 23)).exists() is False
        metric = a.metrics.staging_swept._value.get() + b.metrics.staging_swept._value.get()
        assert metric == sum(swept)
        for replica in (a, b):
            await replica.redis.aclose()
            replica.store.close()

    asyncio.run(scenario())
