"""Identical submissions in flight train once.

A submission whose asset bytes, root file and spec equal those of a job of the same tenant that is still queued
or running does not train again: it is recorded QUEUED with ``Job.follows`` naming that job (the leader) and is
never handed to a dispatcher. :func:`resolve_followers` settles the followers of leaders that ended:

* the leader SUCCEEDED: each follower succeeds with its bundle and report (``cached``), as a cache hit would;
* it ended without a bundle (FAILED, CANCELLED, deleted): the oldest follower trains itself, and the others now
  follow that one, so a cancelled or broken leader costs its followers nothing but the wait.

Every change is a row-locked transaction conditioned on the follower still being QUEUED behind the same leader,
so server replicas that resolve at the same moment reach one outcome and dispatch a job once.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.store.blobs import BlobStore
from nbvh.server.store.jobs import JobStore, NotFound

log = logging.getLogger("nbvh.server.followers")
RESOLVE_INTERVAL_S = 1.0

Update = Callable[[str, Callable[[pb.Job], pb.JobEvent | None]], pb.JobEvent | None]


def resolve_followers(store: JobStore, blobs: BlobStore, update: Update) -> list[str]:
    """Settle the followers of every leader that ended; returns the jobs that must now be dispatched."""
    waiting: dict[str, list[pb.Job]] = defaultdict(list)
    for job in store.queued_followers():
        waiting[job.follows].append(job)
    dispatch = []
    for leader_id, followers in waiting.items():
        try:
            leader: pb.Job | None = store.get(leader_id)
        except NotFound:
            leader = None  # deleted
        if leader is not None and not leader.done:
            continue
        if leader is not None and leader.state == pb.SUCCEEDED and blobs.exists(leader.bundle.sha256):
            for follower in followers:
                update(follower.id, _take_bundle(leader))
            continue
        if leader is None:
            how = "was deleted"
        elif leader.state == pb.SUCCEEDED:
            how = "succeeded but its bundle is gone (retention)"
        else:
            how = f"ended {pb.JobState.Name(leader.state)} without a bundle"
        first, rest = followers[0], followers[1:]
        if update(first.id, _follow(leader_id, "", f"job {leader_id} {how}; this job trains itself")) is not None:
            dispatch.append(first.id)
        for follower in rest:
            update(
                follower.id, _follow(leader_id, first.id, f"job {leader_id} {how}; waiting for job {first.id} instead")
            )
    return dispatch


def _still_behind(job: pb.Job, leader_id: str) -> bool:
    return job.state == pb.QUEUED and not job.done and job.follows == leader_id


def _take_bundle(leader: pb.Job) -> Callable[[pb.Job], pb.JobEvent | None]:
    def mutate(job: pb.Job) -> pb.JobEvent | None:
        if not _still_behind(job, leader.id):
            return None
        job.progress.CopyFrom(leader.progress)
        event = transitions.succeeded(job, leader.bundle, cached=True, report_files=leader.report_files)
        job.message = f"done (bundle from job {leader.id}, which compressed the same asset with the same spec)"
        event.message = job.message
        return event

    return mutate


def _follow(leader_id: str, new_leader: str, message: str) -> Callable[[pb.Job], pb.JobEvent | None]:
    def mutate(job: pb.Job) -> pb.JobEvent | None:
        if not _still_behind(job, leader_id):
            return None
        return transitions.follow(job, new_leader, message)

    return mutate
