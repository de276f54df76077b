"""One run of a job on a distributed worker (``nbvh-worker serve``): the Celery task body.

The task (``RunTask`` in worker.proto) carries everything the worker needs: presigned URLs for the asset and for
each result file, and the spec. The worker never touches the job database. It talks to the service only through
Redis, with the keys and encodings of ``nbvh.proto.worker``:

* ``nbvh:run:<job>`` holds the job's current run id (set by the dispatcher). A task for any other run is a
  stale redelivery and is dropped, so a retried job never runs twice.
* ``nbvh:claim:<run>`` is this worker's claim, refreshed every heartbeat; when it expires the service considers
  the worker lost and runs the job elsewhere. After the run it stays (as "done") so a duplicate task for the
  same run is dropped too.
* ``nbvh:cancel:<run>`` asks the worker to stop the run.
* the run's ``RunEvent``s go to the ``nbvh:events`` stream, which the server replicas consume.

The compression itself runs in a job process of its own (``process.JobProcess``, forked warm by default),
exactly as in the embedded server.
"""

from __future__ import annotations

import functools
import logging
import queue
import shutil
import threading
import time
from pathlib import Path
from typing import cast

import redis
from google.protobuf import json_format

from nbvh.proto.worker import (
    CLAIM_DONE,
    EVENTS_STREAM,
    REPORT_VIEW_HEIGHT,
    REPORT_VIEW_WIDTH,
    STOP_CANCEL,
    STOP_SUPERSEDED,
    ResultFile,
    RunCrashed,
    RunEvent,
    RunFailed,
    RunStarted,
    RunSucceeded,
    RunTask,
    cancel_key,
    claim_key,
    event_entry,
    kind,
    run_key,
)
from nbvh.worker.jobs import sandbox, transport
from nbvh.worker.jobs.limits import limits_fields
from nbvh.worker.jobs.process import JobProcess, RunIdentity, launcher
from nbvh.worker.jobs.runner import JobFiles
from nbvh.worker.jobs.worker_settings import WorkerSettings

log = logging.getLogger("nbvh.worker.remote")
EVENTS_MAXLEN = 1_000_000
CLAIM_DONE_TTL_S = 7 * 24 * 3600
"""How long a claim says "done" after its run: a duplicate delivery within that time is dropped."""


def _redis_retry(action, what: str, give_up_s: float = 600.0):
    """Redis may be restarting: keep trying (jobs are delayed, never lost) up to ``give_up_s``."""
    deadline = time.monotonic() + give_up_s
    delay = 0.2
    while True:
        try:
            return action()
        except (redis.ConnectionError, redis.TimeoutError) as exc:
            if time.monotonic() > deadline:
                raise RuntimeError(f"Redis unreachable for {give_up_s:.0f} s while {what}") from exc
            time.sleep(delay)
            delay = min(2.0, delay * 2)


class EventPublisher:
    """Sends this run's events to the stream in order, from a thread that rides out Redis outages."""

    def __init__(self, client: redis.Redis):
        self.client = client
        self._queue: queue.Queue[RunEvent | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="nbvh-events", daemon=True)
        self._thread.start()

    def emit(self, event: RunEvent) -> None:
        self._queue.put(event)

    def _run(self) -> None:
        while (event := self._queue.get()) is not None:
            entry = event_entry(event)
            publish = functools.partial(
                self.client.xadd, EVENTS_STREAM, cast(dict, entry), maxlen=EVENTS_MAXLEN, approximate=True
            )
            _redis_retry(publish, "publishing an event")

    def close(self, timeout_s: float = 600.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout_s)


class Heartbeat:
    """Refreshes the claim and watches for a cancel request or a newer run, stopping the job process for either.
    (The run's time limit is the job process's own deadline.)"""

    def __init__(self, client: redis.Redis, task: RunTask, settings: WorkerSettings):
        self.client, self.task, self.settings = client, task, settings
        self.process: JobProcess | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="nbvh-heartbeat", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.settings.heartbeat_s):
            try:
                pipe = self.client.pipeline()
                pipe.set(claim_key(self.task.run_id), self.settings.name, ex=int(self.settings.claim_ttl_s))
                pipe.exists(cancel_key(self.task.run_id))
                pipe.get(run_key(self.task.job_id))
                _, cancelled, current = pipe.execute()
            except (redis.ConnectionError, redis.TimeoutError):
                continue  # the claim outlives a short outage; keep training
            process = self.process
            if process is None:
                continue  # still downloading: the next beat sees the process
            if cancelled:
                process.stop(STOP_CANCEL)
            elif current is not None and current.decode() != self.task.run_id:
                process.stop(STOP_SUPERSEDED)  # the service gave up on this run and started another

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)


def execute(task: RunTask, settings: WorkerSettings) -> str:
    """Run one task; returns what became of it: an outcome kind ("done", "failed", "stopped", "crashed"), or
    "stale" / "claimed" for a task this worker dropped."""
    client = redis.Redis.from_url(settings.broker_url, socket_timeout=10, socket_connect_timeout=5)
    current = _redis_retry(lambda: client.get(run_key(task.job_id)), "checking the run")
    if current is None or current.decode() != task.run_id:
        log.info("job %s run %s: stale task (current run %s), dropped", task.job_id, task.run_id, current)
        return "stale"
    claimed = _redis_retry(
        lambda: client.set(claim_key(task.run_id), settings.name, nx=True, ex=int(settings.claim_ttl_s)),
        "claiming the run",
    )
    if not claimed:
        return "claimed"
    deadline = time.monotonic() + task.timeout_s  # the limit counts from the claim: downloads included
    run = RunIdentity(task.job_id, task.run_id, settings.name)
    events = EventPublisher(client)
    heartbeat = Heartbeat(client, task, settings)
    job_dir = settings.scratch_dir / f"{task.job_id}-{task.run_id}"
    outcome: RunEvent = run.event(crashed=RunCrashed(reason="the worker failed before the job process ran"))
    try:
        events.emit(run.event(started=RunStarted()))
        outcome = _run(task, settings, run, job_dir, events, heartbeat, deadline)
    except transport.TransferError as exc:
        outcome = run.event(failed=RunFailed(code="TRANSFER_FAILED", message=str(exc)))
    except Exception as exc:  # a bug or an environment failure here: the service decides whether to retry
        log.exception("job %s run %s", task.job_id, task.run_id)
        outcome = run.event(crashed=RunCrashed(reason=f"the worker failed: {type(exc).__name__}: {exc}"))
    finally:
        events.emit(outcome)
        heartbeat.stop()
        events.close()
        _redis_retry(lambda: client.set(claim_key(task.run_id), CLAIM_DONE, ex=CLAIM_DONE_TTL_S), "releasing the claim")
        shutil.rmtree(job_dir, ignore_errors=True)
        client.close()
    return kind(outcome)


def _run(
    task: RunTask,
    settings: WorkerSettings,
    run: RunIdentity,
    job_dir: Path,
    events: EventPublisher,
    heartbeat: Heartbeat,
    deadline: float,
) -> RunEvent:
    shutil.rmtree(job_dir, ignore_errors=True)
    job_dir.mkdir(parents=True)
    upload = job_dir / "upload"
    transport.fetch(task.asset_url, upload, task.asset_sha256)
    JobFiles(
        job_id=task.job_id,
        upload=str(upload.resolve()),  # the job process works from its own folder (sandbox.enter)
        filename=task.filename,
        spec_json=json_format.MessageToJson(task.spec),
        root_file=task.root_file,
        threads=settings.threads,
        preview=task.preview,
        report_views=task.report_views,
        report_width=task.report_width or REPORT_VIEW_WIDTH,
        report_height=task.report_height or REPORT_VIEW_HEIGHT,
        limits=limits_fields(task.limits),
        sandbox=sandbox.effective(settings.job_sandbox(task.timeout_s), settings.scratch_dir).to_json(),
    ).save(job_dir)
    process = JobProcess(launcher(settings.warm_runner), job_dir, run, events.emit, deadline)
    heartbeat.process = process
    outcome = process.wait()
    if kind(outcome) == "done":
        return _upload_results(task, run, outcome.done)
    return outcome


def _upload_results(task: RunTask, run: RunIdentity, done: RunSucceeded) -> RunEvent:
    """PUT every result file the task has a URL for; the published event lists them without local paths."""
    uploaded = []
    for result in done.files:
        url = task.result_urls.get(result.name)
        if url is None:
            continue
        transport.put(Path(result.path), url)
        uploaded.append(ResultFile(name=result.name, sha256=result.sha256, size=result.size))
    if not uploaded or uploaded[0].name != done.files[0].name:
        raise RuntimeError(f"the task has no URL for {done.files[0].name}")
    return run.event(done=RunSucceeded(bundle=done.bundle, files=uploaded))
