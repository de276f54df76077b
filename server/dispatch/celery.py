"""The distributed dispatcher: jobs go to ``nbvh-worker serve`` processes through Celery on Redis.

Every server replica runs this same code and keeps no state of its own: the job store (PostgreSQL) is the
truth, Redis carries the queue, run ids, worker claims and the event stream (the worker contract: worker.proto,
with its keys and encodings in ``nbvh.proto.worker``).

* **Dispatch**: a job gets a fresh run id (in its record and in ``nbvh:run:<job>``), then a ``RunTask`` with
  presigned URLs for its asset and results goes to the queue of the hardware its spec asks for. A run id is
  created only in the transaction that decides the job needs one (first dispatch, or the retry of a lost run),
  so replicas that reach the same verdict at once create one run, not one each. Run ids carry a generation,
  and ``nbvh:run:<job>`` only ever moves to a later one, so a late or repeated send can never point it back.
* **Events**: workers append their ``RunEvent``s to the ``nbvh:events`` stream; replicas read it as one consumer
  group, so each event is applied once (``transitions.apply_run_event``, as the embedded dispatcher applies its
  own runs'), in a transaction with its job change, by whichever replica got it. Events of a run that is no
  longer the job's current run are ignored, so a retried job never records two outcomes or two bundles.
* **Results**: on "done" the replica downloads each staged result, checks it against the digest the worker
  reported, and adopts it as a blob; only then does the job become SUCCEEDED.
* **Lost workers**: a RUNNING job whose worker claim expired (no heartbeat for ``heartbeat_timeout_s``) is
  dispatched again with a new run id, until ``max_attempts``; then it fails with WORKER_LOST.
* **Lost sends**: a QUEUED job whose message was never confirmed sent (Redis down at that moment) is sent again.
* **Staging**: ``staging/<job>/<run>/`` holds a run's uploaded results only while that run is its job's current,
  unfinished run. It is deleted when the run's results are adopted ("done"), when the run ends any other way
  (failed, stopped, crashed), when it is judged lost or superseded (in the same step that decides the retry), and
  when its job is deleted; a worker that uploads after that (a zombie that lost its claim but not its network)
  leaves objects that the watchdog's staging sweep removes (every ``staging_sweep_interval_s``).
"""

from __future__ import annotations

import asyncio
import logging
import os
import secrets
import socket
import time
from collections.abc import Mapping
from typing import Any

import redis.asyncio as aioredis

from nbvh.proto import worker as wire
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.config import ServerConfig
from nbvh.server.dispatch.protocol import DispatchContext
from nbvh.server.dispatch.runs import RunRecorder, next_run_id, run_generation
from nbvh.server.store.jobs import NotFound
from nbvh.worker.jobs.celery_app import make_app
from nbvh.worker.jobs.limits import limits_message

log = logging.getLogger("nbvh.server.dispatch.celery")
GROUP = "nbvh-servers"
SENT_TTL_S = 14 * 24 * 3600
RESEND_AFTER_S = 20.0
DONE_OUTCOME_GRACE_S = 300.0
WATCHDOG_LEASE_KEY = "nbvh:watchdog"
# KEYS[1] = the lease; ARGV = this replica's name, lease in ms. Takes the lease when free, extends it when held.
_HOLD_LEASE = """
local holder = redis.call('GET', KEYS[1])
if holder == ARGV[1] then
  redis.call('PEXPIRE', KEYS[1], tonumber(ARGV[2]))
  return 1
end
if not holder then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', tonumber(ARGV[2]))
  return 1
end
return 0
"""
_RELEASE_LEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  return redis.call('DEL', KEYS[1])
end
return 0
"""
# KEYS[1] = nbvh:run:<job>; ARGV = run id, its generation, ttl. Sets the key unless it already names a later run
# (or another run of the same generation, which the job store's serialised assignments rule out); 1 when set.
_MOVE_RUN = """
local current = redis.call('GET', KEYS[1])
if current and current ~= ARGV[1] then
  local generation = tonumber(string.match(current, '^(%d+)-')) or 0
  if generation >= tonumber(ARGV[2]) then
    return 0
  end
end
redis.call('SET', KEYS[1], ARGV[1], 'EX', tonumber(ARGV[3]))
return 1
"""


def sent_key(run_id: str) -> str:
    """Set once the run's task message is in its queue: "<unix time sent> <queue>"."""
    return f"nbvh:sent:{run_id}"


def sent_time(confirmation: bytes) -> float:
    head = confirmation.split(b" ", 1)[0]
    try:
        return float(head)
    except ValueError:
        return 0.0  # a confirmation without a time: treat its message as old (it is refreshed once)


MAX_PRESIGN_EXPIRY_S = 7 * 24 * 3600
"""S3's limit on a presigned URL's lifetime (SigV4)."""
REFRESH_MARGIN_S = 1800.0


def refresh_after_s(config: ServerConfig) -> float:
    """How long a task message may wait in its queue: its presigned URLs must still outlive a job that starts
    then and runs to the time limit (uploads included)."""
    return config.presign_expiry_s - config.job_timeout_s - REFRESH_MARGIN_S


def check_presign_expiry(config: ServerConfig) -> None:
    if config.presign_expiry_s > MAX_PRESIGN_EXPIRY_S:
        raise ValueError(
            f"presign_expiry_s is {config.presign_expiry_s} s; S3 accepts at most {MAX_PRESIGN_EXPIRY_S} s (7 days)"
        )
    if refresh_after_s(config) < RESEND_AFTER_S:
        raise ValueError(
            f"presign_expiry_s ({config.presign_expiry_s} s) must exceed job_timeout_s ({config.job_timeout_s:.0f} s) "
            f"by more than {REFRESH_MARGIN_S + RESEND_AFTER_S:.0f} s: the URLs a worker gets must outlive the longest "
            "job it may run"
        )


class CeleryDispatcher:
    def __init__(self, context: DispatchContext):
        self.context = context
        self.store, self.blobs, self.metrics = context.store, context.blobs, context.metrics
        self.config = context.config
        self.runs = RunRecorder(context)
        config = self.config
        check_presign_expiry(config)
        self.redis = aioredis.Redis.from_url(config.broker_url, socket_timeout=10, socket_connect_timeout=5)
        self.celery = make_app(config.broker_url)
        self.consumer = f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"
        self._tasks: list[asyncio.Task] = []
        self._missing_since: dict[str, float] = {}  # run id -> when its claim was first seen missing
        self._sending: set[str] = set()  # run ids whose message this replica is sending now
        self._redis_ok = False
        self._next_sweep = 0.0  # the first scan as the lease holder sweeps the staging prefix

    @property
    def has_gpu(self) -> bool:
        return True  # GPU jobs wait in the gpu queue until a GPU worker takes them

    def ready(self) -> bool:
        return self._redis_ok

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            await self.redis.xgroup_create(wire.EVENTS_STREAM, GROUP, id="0", mkstream=True)
        except aioredis.ResponseError as exc:
            if "BUSYGROUP" not in str(exc):
                raise
        self._redis_ok = True
        self._tasks = [
            asyncio.create_task(self._consume(), name="nbvh-consume"),
            asyncio.create_task(self._watchdog(), name="nbvh-watchdog"),
        ]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self._release_lease()  # a replica stopping on purpose hands the watchdog over at once
        await self.redis.aclose()

    # -- dispatch ----------------------------------------------------------------------------------------------------
    def submit(self, job_id: str) -> None:
        asyncio.get_running_loop().create_task(self._first_run(job_id))

    async def _first_run(self, job_id: str) -> None:
        await self._next_run(job_id, current="")

    async def _next_run(self, job_id: str, current: str) -> None:
        """Give a queued job that is still on run ``current`` ("" for none yet: its first) a new run and send it.
        Whoever loses the race to assign it (another replica's watchdog) leaves the send to the winner."""
        new_run = next_run_id(current)

        def assign(job: pb.Job) -> None:
            if job.state == pb.QUEUED and job.run_id == current and not job.follows:  # followers wait
                job.run_id = new_run

        try:
            job, _ = await asyncio.to_thread(self.store.update, job_id, assign)
        except NotFound:
            return
        if job.run_id == new_run:
            if current:
                log.info(
                    "job %s: run %s replaces %s (its message waited past the URL refresh age)", job_id, new_run, current
                )
            await self._send(job_id, new_run)

    async def _send(self, job_id: str, run_id: str) -> None:
        """Send the task message of run ``run_id`` if it is still the job's run (and not being sent right now by
        this replica: a retry's send and the watchdog's resend scan can meet)."""
        if run_id in self._sending:
            return
        self._sending.add(run_id)
        try:
            await self._send_now(job_id, run_id)
        finally:
            self._sending.discard(run_id)

    async def _send_now(self, job_id: str, run_id: str) -> None:
        try:
            job = await asyncio.to_thread(self.store.get, job_id)
            if job.state != pb.QUEUED or job.run_id != run_id:
                return
            task = await asyncio.to_thread(self._task, job)
            moved = await self.redis.eval(
                _MOVE_RUN, 1, wire.run_key(job_id), run_id, run_generation(run_id), SENT_TTL_S
            )
            if not moved:
                log.warning("job %s: run %s is no longer the broker's run for it; not sent", job_id, run_id)
                return
            queue = self._queue(job.spec)
            await asyncio.to_thread(self.celery.send_task, wire.TASK_NAME, args=[wire.task_message(task)], queue=queue)
            await self.redis.set(sent_key(run_id), f"{time.time():.3f} {queue}", ex=SENT_TTL_S)
            self.metrics.queue_depth.set(await self.redis.llen(queue))
        except NotFound:
            return
        except Exception:  # Redis away: the watchdog sends it again once it is back
            log.warning("dispatching job %s failed; it stays queued and is sent again later", job_id, exc_info=True)

    def _queue(self, spec: pb.JobSpec) -> str:
        if spec.device == pb.DEVICE_GPU:
            return "gpu"
        if spec.device == pb.DEVICE_CPU:
            return "cpu"
        return self.config.default_queue

    def _task(self, job: pb.Job) -> wire.RunTask:
        row = self.store.get_row(job.id)
        expiry = self.config.presign_expiry_s
        names = wire.result_names(self.config.report_views)
        results = {name: self.blobs.staging_url(f"{job.id}/{job.run_id}/{name}", expiry) for name in names}
        return wire.RunTask(
            job_id=job.id,
            run_id=job.run_id,
            spec=job.spec,
            filename=job.asset_filename,
            asset_url=self.blobs.asset_url(job.asset_sha256, expiry),
            asset_sha256=job.asset_sha256,
            result_urls=results,
            root_file=row.root_file,
            limits=limits_message(self.context.limits),
            preview=self.config.preview,
            timeout_s=self.config.job_timeout_s,
            report_views=self.config.report_views,
            report_width=self.config.report_width,
            report_height=self.config.report_height,
        )

    # -- cancel ------------------------------------------------------------------------------------------------------
    def cancel(self, job_id: str, message: str) -> bool:
        """Ask the worker to stop; the API records CANCELLED itself at once (returns False), and the worker's
        late events for that run are then ignored."""
        try:
            job = self.store.get(job_id)
        except NotFound:
            return False
        if job.run_id:
            asyncio.get_running_loop().create_task(self._request_stop(job.run_id))
        return False

    async def _request_stop(self, run_id: str) -> None:
        try:
            await self.redis.set(wire.cancel_key(run_id), "1", ex=SENT_TTL_S)
        except Exception:
            log.warning("could not post the cancel request of run %s", run_id, exc_info=True)

    def forget(self, job_id: str) -> None:
        try:
            self.blobs.delete_staging(job_id)
        except Exception:
            log.warning("could not delete the staging objects of job %s", job_id, exc_info=True)

    def _drop_staging(self, job_id: str, run_id: str) -> None:
        """Delete run ``run_id``'s staging prefix: the run is over and nothing of it will be adopted. A failure is
        only logged: the staging sweep deletes what is left."""
        try:
            self.blobs.delete_staging(f"{job_id}/{run_id}")
        except Exception:
            log.warning("could not delete the staging objects of job %s run %s", job_id, run_id, exc_info=True)

    # -- events ------------------------------------------------------------------------------------------------------
    async def _consume(self) -> None:
        backlog = True  # first this consumer's own unacknowledged entries (a crash mid-apply), then new ones
        while True:
            try:
                reply: Any = await self.redis.xreadgroup(
                    GROUP, self.consumer, {wire.EVENTS_STREAM: "0" if backlog else ">"}, count=100, block=1000
                )
                self._redis_ok = True
                entries = reply[0][1] if reply else []
                if backlog and not entries:
                    backlog = False
                    continue
                for entry_id, fields in entries:
                    await asyncio.to_thread(self._apply_entry, entry_id, fields)
                    await self.redis.xack(wire.EVENTS_STREAM, GROUP, entry_id)
                await self._claim_abandoned()
            except asyncio.CancelledError:
                raise
            except (aioredis.ConnectionError, aioredis.TimeoutError, OSError):
                self._redis_ok = False
                await asyncio.sleep(1.0)
            except Exception:
                log.exception("applying job events")
                await asyncio.sleep(1.0)

    async def _claim_abandoned(self) -> None:
        """Entries a dead replica read but never acknowledged go to this one after 30 s."""
        reply = await self.redis.xautoclaim(wire.EVENTS_STREAM, GROUP, self.consumer, min_idle_time=30_000, count=100)
        for entry_id, fields in reply[1]:
            if fields:
                await asyncio.to_thread(self._apply_entry, entry_id, fields)
            await self.redis.xack(wire.EVENTS_STREAM, GROUP, entry_id)

    def _apply_entry(self, entry_id: bytes, fields: Mapping[bytes, bytes]) -> None:
        try:
            event = wire.event_from_entry(fields)
        except Exception:  # not a RunEvent (a worker of another version?): applying it again would not help
            log.error(
                "stream entry %s holds no RunEvent; dropped (are all workers on this server's version?)",
                entry_id.decode(errors="replace"),
            )
            return
        self._apply(event)

    def _apply(self, event: wire.RunEvent) -> None:
        """Apply one worker event; ``done`` only once its results are verified and adopted, ``crashed`` with a
        new run id for the retry in the same transaction."""
        try:
            kind = wire.kind(event)
            if kind == "done":
                self._done(event)
            elif kind == "crashed":
                self._retry_or_fail(event)
            else:
                self.runs.apply(event)
            if kind in wire.OUTCOMES and kind != "done":
                # Failed, stopped or crashed: the run is over without results (a worker may have uploaded some
                # before it failed); a retry is a new run with a prefix of its own.
                self._drop_staging(event.job_id, event.run_id)
        except NotFound:
            self.forget(event.job_id)  # deleted meanwhile

    def _done(self, event: wire.RunEvent) -> None:
        job_id, run_id = event.job_id, event.run_id
        job = self.store.get(job_id)
        if job.run_id != run_id or job.done:
            self.blobs.delete_staging(f"{job_id}/{run_id}")  # a superseded run's results: never visible
            return
        stored = wire.RunEvent()
        stored.CopyFrom(event)
        try:
            if not event.done.files:
                raise ValueError("the worker's done event lists no result files")
            if not job.spec.dry_run and event.done.files[0].name != wire.BUNDLE_NAME:
                raise ValueError(f"the worker's done event lists no {wire.BUNDLE_NAME}")
            for result in stored.done.files:
                result.size = self.blobs.adopt_staging(f"{job_id}/{run_id}/{result.name}", result.sha256)
        except Exception as exc:
            log.warning("job %s: results of run %s failed verification", job_id, run_id, exc_info=True)
            self._lost(job_id, run_id, "RESULT_CORRUPT", f"the worker's results failed verification: {exc}")
            return
        if not job.spec.dry_run:
            stored.done.bundle.size = stored.done.files[0].size
        self.runs.apply(stored)
        self.blobs.delete_staging(f"{job_id}/{run_id}")

    def _retry_or_fail(self, event: wire.RunEvent) -> None:
        """A crashed run: ``apply_run_event`` retries it or fails the job, and a retry gets its new run id in the
        same transaction, then its task."""
        new_run = next_run_id(event.run_id)
        job, change = self.runs.apply(event, retry_run=new_run)
        if change is not None and change.type == pb.EVENT_RETRY:
            asyncio.run_coroutine_threadsafe(self._send(job.id, new_run), self._loop)

    def _lost(self, job_id: str, run_id: str, code: str, reason: str) -> None:
        """Run ``run_id`` ended without a result the service can use (its worker vanished, its results failed
        verification): run the job again or fail it when out of attempts. The retry and its new run id are one
        transaction, so a second replica judging the same run lost finds the job on another run and does
        nothing."""
        new_run = next_run_id(run_id)

        def decide(job: pb.Job):
            if job.run_id != run_id or job.done or job.state != pb.RUNNING:
                return None
            change = transitions.lose_run(job, code, reason, self.config.max_attempts)
            if change.type == pb.EVENT_RETRY:
                job.run_id = new_run
            return change

        try:
            job, change = self.runs.change(job_id, decide)
        except NotFound:
            self.forget(job_id)
            return
        if job.run_id != run_id or job.done:
            # Decided (a retry on a new run, or the job failed), or decided already elsewhere: whatever the run
            # staged (a worker killed right after an upload) will never be adopted.
            self._drop_staging(job_id, run_id)
        if change is not None and change.type == pb.EVENT_RETRY:
            asyncio.run_coroutine_threadsafe(self._send(job_id, new_run), self._loop)

    # -- watchdog: lost workers, lost sends, timeouts ------------------------------------------------------------------
    async def _watchdog(self) -> None:
        """One replica at a time scans (it holds the lease); the others stand by to take over when it lapses. The
        lease saves work, not correctness: two replicas scanning at once reach one outcome (see ``_lost``)."""
        self._loop = asyncio.get_running_loop()
        interval = max(1.0, self.config.heartbeat_timeout_s / 6)
        lease_ms = int(max(3 * interval, 5.0) * 1000)
        while True:
            await asyncio.sleep(interval)
            try:
                leader = await self.redis.eval(_HOLD_LEASE, 1, WATCHDOG_LEASE_KEY, self.consumer, lease_ms)
                self._redis_ok = True
                if not leader:
                    self._missing_since.clear()  # a new leader starts its own count
                    continue
                await self._check_running()
                await self._check_queued()
                await self._sweep_staging_when_due()
            except asyncio.CancelledError:
                raise
            except (aioredis.ConnectionError, aioredis.TimeoutError, OSError):
                self._redis_ok = False  # no verdicts while Redis is away: claims cannot be read
                self._missing_since.clear()
            except Exception:
                log.exception("watchdog")

    async def _release_lease(self) -> None:
        try:
            await self.redis.eval(_RELEASE_LEASE, 1, WATCHDOG_LEASE_KEY, self.consumer)
        except Exception:
            pass  # it lapses on its own

    async def _check_running(self) -> None:
        """A run whose claim expired is lost. A claim that says "done" means the worker ended the run and its
        outcome event is in the stream, so that run only counts as lost when no outcome was applied for a long
        while (an event that could not be published before the worker exited)."""
        now = time.monotonic()
        jobs = [j for j in await asyncio.to_thread(self.store.jobs_in_states, [pb.RUNNING]) if j.run_id]
        claims = await self.redis.mget([wire.claim_key(j.run_id) for j in jobs]) if jobs else []
        seen: set[str] = set()
        for job, claim in zip(jobs, claims):
            if claim is not None and claim != wire.CLAIM_DONE.encode():
                continue
            seen.add(job.run_id)
            first = self._missing_since.setdefault(job.run_id, now)
            patience = self.config.heartbeat_timeout_s if claim is None else DONE_OUTCOME_GRACE_S
            if now - first >= patience:
                del self._missing_since[job.run_id]
                await asyncio.to_thread(
                    self._lost,
                    job.id,
                    job.run_id,
                    "WORKER_LOST",
                    "the worker stopped sending heartbeats (lost or killed)"
                    if claim is None
                    else "the worker ended the run but its outcome never arrived",
                )
        for run_id in list(self._missing_since):
            if run_id not in seen:
                del self._missing_since[run_id]

    async def _sweep_staging_when_due(self) -> None:
        interval = self.config.staging_sweep_interval_s
        if interval <= 0 or time.monotonic() < self._next_sweep:
            return
        self._next_sweep = time.monotonic() + interval
        swept = await asyncio.to_thread(self.sweep_staging)
        if swept:
            log.info("staging sweep: deleted the staged objects of %d runs that are no longer current", swept)

    def sweep_staging(self) -> int:
        """Delete the staging prefix of every run that is not its job's current, unfinished run (a job that is
        gone, done, or on a later run); returns how many. Safe beside other replicas and live workers: a run is
        current exactly when the job store says so, run ids only move forward, so a prefix judged stale here
        stays stale, and the results of the current run, which only its "done" event adopts, are never touched."""
        stale = 0
        jobs: dict[str, pb.Job | None] = {}
        for job_id, run_id in list(self.blobs.staging_runs()):
            if job_id not in jobs:
                try:
                    jobs[job_id] = self.store.get(job_id)
                except NotFound:
                    jobs[job_id] = None
            job = jobs[job_id]
            if job is not None and job.run_id == run_id and not job.done:
                continue
            self._drop_staging(job_id, run_id)
            stale += 1
        self.metrics.staging_swept.inc(stale)
        return stale

    async def _check_queued(self) -> None:
        """Queued jobs whose send was never confirmed (Redis was away) are sent again; a message that waited so
        long that its presigned URLs could expire during the job is replaced by a fresh one (a new run, so the
        old message is dropped as stale when a worker takes it)."""
        jobs = await asyncio.to_thread(self.store.jobs_in_states, [pb.QUEUED], time.time() - RESEND_AFTER_S)
        unassigned = [j for j in jobs if not j.run_id and not j.follows]
        assigned = [j for j in jobs if j.run_id]
        keys = [sent_key(j.run_id) for j in assigned] + [wire.claim_key(j.run_id) for j in assigned]
        replies: list[Any] = await self.redis.mget(keys) if assigned else []
        sent, claims = replies[: len(assigned)], replies[len(assigned) :]
        for job in unassigned:
            await self._first_run(job.id)
        stale_before = time.time() - refresh_after_s(self.config)
        for job, confirmation, claim in zip(assigned, sent, claims):
            if confirmation is None:
                await self._send(job.id, job.run_id)
            elif claim is None and sent_time(confirmation) < stale_before:
                await self._next_run(job.id, current=job.run_id)
