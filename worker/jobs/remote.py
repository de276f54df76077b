"""One job on a distributed worker (``nbvh-worker serve``): the Celery task body.

The task message (:class:`RemoteJob`) carries everything the worker needs: presigned URLs for the asset and for
each result file, and the spec. The worker never touches the job database. It talks to the service only through
Redis:

* ``nbvh:run:<job>`` holds the job's current run id (set by the dispatcher). A message for any other run is a
  stale redelivery and is dropped, so a retried job never runs twice.
* ``nbvh:claim:<run>`` is this worker's claim, refreshed every heartbeat; when it expires the service considers
  the worker lost and runs the job elsewhere. After the run it stays (as "done") so a duplicate message for the
  same run is dropped too.
* ``nbvh:cancel:<run>`` asks the worker to stop (cancel, timeout, superseded).
* events go to the ``nbvh:events`` stream, which the server replicas consume.

The compression itself runs in ``nbvh-worker run-job`` in a process of its own, exactly as in the embedded mode.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import redis

from nbvh.client.digest import file_sha256
from nbvh.worker.jobs import transport
from nbvh.worker.jobs.events import DONE, FAILED, parse_event_line
from nbvh.worker.jobs.runner import BUNDLE_NAME, EXIT_JOB_FAILED, PARENT_PID_VARIABLE, JobFiles, log_tail

if TYPE_CHECKING:
    from nbvh.worker.jobs.warm import WarmRunner

log = logging.getLogger("nbvh.worker.remote")
EVENTS_STREAM = "nbvh:events"
EVENTS_MAXLEN = 1_000_000


def run_key(job_id: str) -> str:
    return f"nbvh:run:{job_id}"


def claim_key(run_id: str) -> str:
    return f"nbvh:claim:{run_id}"


def cancel_key(run_id: str) -> str:
    return f"nbvh:cancel:{run_id}"


@dataclass
class RemoteJob:
    """The Celery task's argument (JSON)."""

    job_id: str
    run_id: str
    spec_json: str
    filename: str
    asset_url: str
    asset_sha256: str
    result_urls: dict[str, str]
    """Result file name (bundle.nbvh, metrics.json, preview.png) -> URL to PUT it to."""
    root_file: str = ""
    limits: dict = field(default_factory=dict)
    preview: bool = True
    timeout_s: float = 6 * 3600.0


@dataclass
class WorkerSettings:
    """How ``nbvh-worker serve`` runs; every field is also an ``NBVH_WORKER_<NAME>`` variable."""

    broker_url: str = "redis://localhost:6379/0"
    """Redis URL of the Celery broker and the event stream."""
    queues: str = "cpu"
    """Comma-separated queues to consume ("gpu", "cpu"): the hardware class of this worker."""
    threads: int = 0
    """CPU threads per job (0: all cores)."""
    scratch_dir: Path = Path("/tmp/nbvh-worker")
    """Where a job's asset is unpacked and its results written (deleted after each job)."""
    heartbeat_s: float = 3.0
    """Seconds between claim refreshes (and cancel checks)."""
    claim_ttl_s: float = 15.0
    """A claim not refreshed for this long expires: the service then treats this worker as lost."""
    name: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}")
    """Worker name in claims and events."""
    warm_runner: bool = True
    """Fork each job from a process that imported torch and the engine once (``warm.py``) instead of starting a
    fresh ``nbvh-worker run-job`` interpreter (1.5 to 2.5 s of imports per job)."""

    @classmethod
    def from_env(cls, **overrides: Any) -> "WorkerSettings":
        settings = cls()
        for f in ("broker_url", "queues", "threads", "scratch_dir", "heartbeat_s", "claim_ttl_s", "name",
                  "warm_runner"):
            raw = os.environ.get(f"NBVH_WORKER_{f.upper()}")
            if raw is not None:
                current = getattr(settings, f)
                if isinstance(current, bool):
                    value: Any = raw.strip().lower() in ("1", "true", "yes", "on")
                elif isinstance(current, Path):
                    value = Path(raw)
                else:
                    value = type(current)(raw)
                setattr(settings, f, value)
        for key, value in overrides.items():
            if value is not None:
                setattr(settings, key, value)
        settings.scratch_dir = Path(settings.scratch_dir)
        return settings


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

    def __init__(self, client: redis.Redis, job: RemoteJob, worker: str):
        self.client, self.job, self.worker = client, job, worker
        self._queue: "queue.Queue[Optional[dict]]" = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="nbvh-events", daemon=True)
        self._thread.start()

    def emit(self, kind: str, **fields: Any) -> None:
        self._queue.put({"type": kind, "time": time.time(), **fields})

    def _run(self) -> None:
        while (event := self._queue.get()) is not None:
            entry = {"job_id": self.job.job_id, "run_id": self.job.run_id, "worker": self.worker,
                     "event": json.dumps(event, separators=(",", ":"), default=str)}
            _redis_retry(lambda: self.client.xadd(EVENTS_STREAM, entry, maxlen=EVENTS_MAXLEN, approximate=True),
                         "publishing an event")

    def close(self, timeout_s: float = 600.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout_s)


class Heartbeat:
    """Refreshes the claim and watches for a cancel request; ``stop_reason`` says why the runner was killed."""

    def __init__(self, client: redis.Redis, job: RemoteJob, settings: WorkerSettings):
        self.client, self.job, self.settings = client, job, settings
        self.process: Optional[subprocess.Popen] = None
        self.stop_reason: Optional[str] = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="nbvh-heartbeat", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        started = time.monotonic()
        while not self._stop.wait(self.settings.heartbeat_s):
            try:
                pipe = self.client.pipeline()
                pipe.set(claim_key(self.job.run_id), self.settings.name, ex=int(self.settings.claim_ttl_s))
                pipe.exists(cancel_key(self.job.run_id))
                pipe.get(run_key(self.job.job_id))
                _, cancelled, current = pipe.execute()
            except (redis.ConnectionError, redis.TimeoutError):
                continue  # the claim outlives a short outage; keep training
            if cancelled:
                self._kill("cancel")
            elif current is not None and current.decode() != self.job.run_id:
                self._kill("superseded")  # the service gave up on this run and started another
            elif time.monotonic() - started > self.job.timeout_s:
                self._kill("timeout")

    def _kill(self, reason: str) -> None:
        if self.process is not None and self.process.poll() is None and self.stop_reason is None:
            self.stop_reason = reason
            try:
                os.killpg(self.process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)


def execute(job: RemoteJob, settings: WorkerSettings) -> str:
    """Run one job; returns what happened ("done", "failed", "cancelled", "crashed", "stale", "claimed")."""
    client = redis.Redis.from_url(settings.broker_url, socket_timeout=10, socket_connect_timeout=5)
    current = _redis_retry(lambda: client.get(run_key(job.job_id)), "checking the run")
    if current is None or current.decode() != job.run_id:
        log.info("job %s run %s: stale message (current run %s), dropped", job.job_id, job.run_id, current)
        return "stale"
    claimed = _redis_retry(lambda: client.set(claim_key(job.run_id), settings.name, nx=True,
                                              ex=int(settings.claim_ttl_s)), "claiming the run")
    if not claimed:
        return "claimed"
    events = EventPublisher(client, job, settings.name)
    heartbeat = Heartbeat(client, job, settings)
    job_dir = settings.scratch_dir / f"{job.job_id}-{job.run_id}"
    outcome = "crashed"
    try:
        events.emit("started", worker=settings.name)
        outcome = _run(job, settings, job_dir, events, heartbeat)
    except transport.TransferError as exc:
        events.emit("failed", code="TRANSFER_FAILED", message=str(exc))
        outcome = "failed"
    except Exception as exc:  # a bug or an environment failure here: the service decides whether to retry
        log.exception("job %s run %s", job.job_id, job.run_id)
        events.emit("crashed", message=f"{type(exc).__name__}: {exc}")
    finally:
        heartbeat.stop()
        events.close()
        # "done" stays a while: a duplicate delivery of this run must not train it again.
        _redis_retry(lambda: client.set(claim_key(job.run_id), "done", ex=7 * 24 * 3600), "releasing the claim")
        shutil.rmtree(job_dir, ignore_errors=True)
        client.close()
    return outcome


def _run(job: RemoteJob, settings: WorkerSettings, job_dir: Path, events: EventPublisher,
         heartbeat: Heartbeat) -> str:
    shutil.rmtree(job_dir, ignore_errors=True)
    job_dir.mkdir(parents=True)
    upload = job_dir / "upload"
    transport.fetch(job.asset_url, upload, job.asset_sha256)
    JobFiles(job_id=job.job_id, upload=str(upload), filename=job.filename, spec_json=job.spec_json,
             root_file=job.root_file, threads=settings.threads, preview=job.preview, limits=job.limits).save(job_dir)
    process, read_fd = _start_job_process(job_dir, settings)
    heartbeat.process = process
    final: dict = {}
    with os.fdopen(read_fd, "r", encoding="utf-8", errors="replace") as lines:
        for line in lines:
            event = parse_event_line(line)
            if event is None:
                continue
            if event["type"] in (DONE, FAILED):
                final = event
            else:
                events.emit(event.pop("type"), **event)
    rc = process.wait()
    if heartbeat.stop_reason is not None:
        events.emit("stopped", reason=heartbeat.stop_reason)
        return "cancelled"
    if rc == 0 and final.get("type") == DONE:
        return _upload_results(job, job_dir, final, events)
    if final.get("type") == FAILED or rc == EXIT_JOB_FAILED:
        events.emit("failed", code=final.get("code", "JOB_FAILED"),
                    message=final.get("message") or log_tail(job_dir))
        return "failed"
    how = f"killed by signal {signal.Signals(-rc).name}" if rc < 0 else f"exited with status {rc}"
    events.emit("crashed", message=f"the job process {how}; last log lines:\n{log_tail(job_dir)}")
    return "crashed"


_warm: Optional["WarmRunner"] = None


def warm_runner() -> "WarmRunner":
    """The worker's fork server (started, with its imports, on first use; ``serve`` starts it up front)."""
    global _warm
    if _warm is None:
        from nbvh.worker.jobs.warm import WarmRunner

        _warm = WarmRunner()
        _warm.warm_up()
    return _warm


def _start_job_process(job_dir: Path, settings: WorkerSettings):
    """The job's process (forked warm, or a fresh ``run-job`` interpreter) and the read end of its events."""
    if settings.warm_runner:
        job = warm_runner().start(job_dir, job_dir / "worker.log")
        return job, job.events_fd
    read_fd, write_fd = os.pipe()
    with open(job_dir / "worker.log", "ab") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "nbvh.worker.cli", "-q", "run-job", str(job_dir), "--events-fd", str(write_fd)],
            stdin=subprocess.DEVNULL, stdout=log_file, stderr=log_file, pass_fds=(write_fd,),
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1", PARENT_PID_VARIABLE: str(os.getpid())})
    os.close(write_fd)
    return process, read_fd


def _upload_results(job: RemoteJob, job_dir: Path, final: dict, events: EventPublisher) -> str:
    out = job_dir / "out"
    files = {BUNDLE_NAME: Path(final["bundle"]), Path(final["report"]).name: Path(final["report"]),
             **{Path(p).name: Path(p) for p in final.get("images", [])}}
    uploaded = {}
    for name, path in files.items():
        url = job.result_urls.get(name)
        if url is None or not path.is_file():
            continue
        transport.put(path, url)
        uploaded[name] = {"sha256": file_sha256(path), "size": path.stat().st_size}
    if BUNDLE_NAME not in uploaded:
        raise RuntimeError(f"the job produced no {BUNDLE_NAME} in {out}")
    events.emit("done", files=uploaded, summary=final.get("summary") or {})
    return "done"



def message_of(job: RemoteJob) -> dict:
    return asdict(job)
