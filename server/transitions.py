"""How a job changes: each function mutates a Job in place and returns the event that announces the change.

Used with ``JobStore.update`` so the record and its event are written together. Both the API (cancel) and the
dispatchers (everything a run reports, through :func:`apply_run_event`) go through these, which keeps the state
machine in one place:

    QUEUED -> RUNNING -> SUCCEEDED | FAILED | CANCELLED;  RUNNING -> QUEUED (retry);  QUEUED -> CANCELLED
"""

from __future__ import annotations

from dataclasses import dataclass

from nbvh.proto import worker as wire
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.reports import media_type
from nbvh.server.store.jobs import TERMINAL_STATES, now_timestamp


class InvalidTransition(Exception):
    pass


def _event(kind: pb.EventType, job: pb.Job, message: str = "") -> pb.JobEvent:
    event = pb.JobEvent(type=kind, stage=job.stage, message=message)
    event.time.CopyFrom(now_timestamp())
    return event


def queued(job: pb.Job) -> pb.JobEvent:
    job.state, job.stage = pb.QUEUED, pb.STAGE_QUEUED
    job.message = (
        f"queued: waiting for job {job.follows}, which compresses the same asset with the same spec"
        if job.follows
        else "queued"
    )
    return _event(pb.EVENT_QUEUED, job, job.message)


def follow(job: pb.Job, leader_id: str, message: str) -> pb.JobEvent | None:
    """A follower whose job ended without a bundle: wait for ``leader_id`` instead, or ("") train itself."""
    if job.state != pb.QUEUED or job.done:
        return None
    job.follows = leader_id
    job.message = message
    return _event(pb.EVENT_STAGE, job, message)


def started(job: pb.Job) -> pb.JobEvent:
    if job.state != pb.QUEUED:
        raise InvalidTransition(f"job {job.id} is {pb.JobState.Name(job.state)}, not QUEUED")
    job.state, job.stage = pb.RUNNING, pb.STAGE_IMPORTING
    job.attempts += 1
    job.start_time.CopyFrom(now_timestamp())
    job.message = f"worker started (attempt {job.attempts})"
    return _event(pb.EVENT_STAGE, job, job.message)


def stage(job: pb.Job, new: pb.Stage, message: str = "") -> pb.JobEvent | None:
    """Enter stage ``new`` (``STAGE_UNSPECIFIED``: a step inside the current one). Stages only move forward within
    a run: with several server replicas applying a worker's events, a late one must not send the job back (a
    retry starts over from STAGE_QUEUED)."""
    if job.state != pb.RUNNING:
        return None
    new = new or job.stage
    if new < job.stage:
        return None
    job.stage = new
    job.message = message or pb.Stage.Name(new).removeprefix("STAGE_").lower()
    return _event(pb.EVENT_STAGE, job, job.message)


def progress(job: pb.Job, report: pb.TrainingProgress) -> pb.JobEvent | None:
    if job.state != pb.RUNNING or job.stage > pb.STAGE_TRAINING:
        return None  # a late report (another replica applied "exporting" first) changes nothing
    if report.step < job.progress.step:
        return None
    job.progress.CopyFrom(report)
    job.stage = pb.STAGE_TRAINING
    event = _event(pb.EVENT_PROGRESS, job)
    event.progress.CopyFrom(report)
    return event


def succeeded(
    job: pb.Job, bundle: pb.BundleInfo, cached: bool = False, report_files: list[pb.ReportFile] | tuple = ()
) -> pb.JobEvent:
    job.state, job.stage, job.done = pb.SUCCEEDED, pb.STAGE_DONE, True
    job.bundle.CopyFrom(bundle)
    del job.report_files[:]
    job.report_files.extend(report_files)
    job.cached = cached
    job.end_time.CopyFrom(now_timestamp())
    if job.spec.dry_run:
        job.message = "done: a dry run, so an import report (GetReport) and no bundle"
    else:
        job.message = "done (bundle from an identical earlier job)" if cached else "done"
    return _event(pb.EVENT_DONE, job, job.message)


def failed(job: pb.Job, code: str, message: str) -> pb.JobEvent:
    job.state, job.stage, job.done = pb.FAILED, pb.STAGE_FAILED, True
    job.error.code, job.error.message = code, message
    job.end_time.CopyFrom(now_timestamp())
    job.message = f"failed: {message}"
    event = _event(pb.EVENT_FAILED, job, job.message)
    event.error.CopyFrom(job.error)
    return event


def cancelled(job: pb.Job, reason: str) -> pb.JobEvent:
    if job.state in TERMINAL_STATES:
        raise InvalidTransition(f"job {job.id} already ended ({pb.JobState.Name(job.state)})")
    job.state, job.stage, job.done = pb.CANCELLED, pb.STAGE_CANCELLED, True
    job.error.code, job.error.message = "CANCELLED", reason
    job.end_time.CopyFrom(now_timestamp())
    job.message = f"cancelled: {reason}"
    event = _event(pb.EVENT_CANCELLED, job, job.message)
    event.error.CopyFrom(job.error)
    return event


def retry(job: pb.Job, reason: str, count_attempt: bool = True) -> pb.JobEvent:
    """Back to QUEUED after a lost worker; ``count_attempt=False`` when the server itself stopped the worker."""
    if not count_attempt:
        job.attempts = max(0, job.attempts - 1)
    job.state, job.stage = pb.QUEUED, pb.STAGE_QUEUED
    job.ClearField("progress")
    job.message = f"retrying: {reason}"
    return _event(pb.EVENT_RETRY, job, job.message)


def lose_run(job: pb.Job, code: str, reason: str, max_attempts: int, log_tail: str = "") -> pb.JobEvent:
    """The running job's run ended without an outcome (its process crashed, its worker or server vanished): run it
    again, or fail it with ``code`` once ``max_attempts`` runs started."""
    if job.attempts < max_attempts:
        return retry(job, reason)
    message = f"{reason} ({job.attempts} times, no attempts left)"
    return failed(job, code, f"{message}; last log lines:\n{log_tail}" if log_tail else message)


@dataclass(frozen=True)
class RunRules:
    """The server settings that decide what a run's outcome does to its job."""

    max_attempts: int
    """Runs a job may start: a crashed or lost run is retried until this many started, then the job fails."""
    job_timeout_s: float
    """The limit a run that was stopped for running too long went past (named in its TIMEOUT failure)."""


def apply_run_event(job: pb.Job, event: wire.RunEvent, rules: RunRules) -> pb.JobEvent | None:
    """What ``event`` (worker.proto) does to ``job``, for both dispatchers; None when it changes nothing.

    Only the job's current run counts: events of an earlier run (a retried job, a worker that was given up on)
    and events after the job ended change nothing, so a job never records two outcomes. ``done`` must describe
    results already stored as blobs (each file's sha256 checked), since the job then points at them. The caller
    records an event that is not ``started`` only once the run is RUNNING (see ``dispatch.runs``)."""
    if job.run_id != event.run_id or job.done:
        return None
    kind = wire.kind(event)
    if kind == "started":
        return started(job) if job.state == pb.QUEUED else None
    if job.state != pb.RUNNING:
        return None
    if kind == "stage":
        return stage(job, event.stage.stage, event.stage.message)
    if kind == "progress":
        return progress(job, event.progress)
    if kind == "done":
        reports = [
            pb.ReportFile(name=f.name, media_type=media_type(f.name), sha256=f.sha256, size=f.size)
            for f in event.done.files
            if f.name != wire.BUNDLE_NAME
        ]
        return succeeded(job, event.done.bundle, report_files=reports)
    if kind == "failed":
        return failed(job, event.failed.code or "JOB_FAILED", event.failed.message)
    if kind == "stopped":
        return _stopped(job, event.stopped, rules)
    if kind == "crashed":
        return lose_run(job, "WORKER_CRASHED", event.crashed.reason, rules.max_attempts, event.crashed.log_tail)
    return None  # an event kind this server does not know (a newer worker): nothing to record


def _stopped(job: pb.Job, stop: wire.RunStopped, rules: RunRules) -> pb.JobEvent | None:
    if stop.reason == wire.STOP_CANCEL:
        return cancelled(job, stop.message or "cancelled by the client")
    if stop.reason == wire.STOP_TIMEOUT:
        return failed(job, "TIMEOUT", f"the job ran longer than the server's limit of {rules.job_timeout_s:.0f} s")
    if stop.reason == wire.STOP_SHUTDOWN:
        return retry(job, "the server shut down; the job runs again when it is back", count_attempt=False)
    return None  # superseded: the job is on another run already
