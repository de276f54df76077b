"""How a job changes: each function mutates a Job in place and returns the event that announces the change.

Used with ``JobStore.update`` so the record and its event are written together. Both the API (cancel) and the
dispatcher (everything a worker reports) go through these, which keeps the state machine in one place:

    QUEUED -> RUNNING -> SUCCEEDED | FAILED | CANCELLED;  RUNNING -> QUEUED (retry);  QUEUED -> CANCELLED
"""
from __future__ import annotations

from typing import Any, Optional

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.store.jobs import TERMINAL_STATES, now_timestamp

STAGES = {"importing": pb.STAGE_IMPORTING, "building_bvh": pb.STAGE_BUILDING_BVH, "training": pb.STAGE_TRAINING,
          "exporting": pb.STAGE_EXPORTING, "evaluating": pb.STAGE_EVALUATING}


class InvalidTransition(Exception):
    pass


def _event(kind: int, job: pb.Job, message: str = "") -> pb.JobEvent:
    event = pb.JobEvent(type=kind, stage=job.stage, message=message)
    event.time.CopyFrom(now_timestamp())
    return event


def queued(job: pb.Job) -> pb.JobEvent:
    job.state, job.stage = pb.QUEUED, pb.STAGE_QUEUED
    job.message = (f"queued: waiting for job {job.follows}, which compresses the same asset with the same spec"
                   if job.follows else "queued")
    return _event(pb.EVENT_QUEUED, job, job.message)


def follow(job: pb.Job, leader_id: str, message: str) -> Optional[pb.JobEvent]:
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


def stage(job: pb.Job, name: str, message: str = "") -> Optional[pb.JobEvent]:
    """Stages only move forward within a run: with several server replicas applying a worker's events, a late
    one must not send the job back (a retry starts over from STAGE_QUEUED)."""
    if job.state != pb.RUNNING:
        return None
    new = STAGES.get(name, job.stage)
    if new < job.stage:
        return None
    job.stage = new
    job.message = message or name
    return _event(pb.EVENT_STAGE, job, job.message)


def progress(job: pb.Job, report: dict[str, Any]) -> Optional[pb.JobEvent]:
    if job.state != pb.RUNNING or job.stage > pb.STAGE_TRAINING:
        return None  # a late report (another replica applied "exporting" first) changes nothing
    if int(report.get("step", 0)) < job.progress.step:
        return None
    p = job.progress
    p.Clear()
    p.step, p.total_steps = int(report.get("step", 0)), int(report.get("steps", 0))
    p.nodes, p.lod = int(report.get("nodes", 0)), int(report.get("lod", 0))
    p.elapsed_seconds, p.eta_seconds = float(report.get("elapsed_s", 0.0)), float(report.get("eta_s", 0.0))
    for name, value in (report.get("losses") or {}).items():
        p.losses[name] = float(value)
    job.stage = pb.STAGE_TRAINING
    event = _event(pb.EVENT_PROGRESS, job)
    event.progress.CopyFrom(p)
    return event


def succeeded(job: pb.Job, bundle: pb.BundleInfo, cached: bool = False,
              report_files: list[pb.ReportFile] | tuple = ()) -> pb.JobEvent:
    job.state, job.stage, job.done = pb.SUCCEEDED, pb.STAGE_DONE, True
    job.bundle.CopyFrom(bundle)
    del job.report_files[:]
    job.report_files.extend(report_files)
    job.cached = cached
    job.end_time.CopyFrom(now_timestamp())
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
