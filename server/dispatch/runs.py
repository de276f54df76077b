"""Runs of a job, as both dispatchers record them: run ids, and applying a run's events to the job store.

A job runs as a series of runs (a retry is a new run), each with an id ``<generation>-<random>``: the
generation counts the job's runs, so whoever holds two ids of one job can tell the later one (the distributed
dispatcher relies on it to never point the workers back at a superseded run).
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable

from nbvh.proto import worker as wire
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.dispatch.protocol import DispatchContext
from nbvh.server.events import record_change

Mutate = Callable[[pb.Job], pb.JobEvent | None]


def run_generation(run_id: str) -> int:
    """Run ids are ``<generation>-<random>``; the generation counts the job's runs (0: none, or an older id)."""
    head, sep, _ = run_id.partition("-")
    return int(head) if sep and head.isdigit() else 0


def next_run_id(current: str) -> str:
    return f"{run_generation(current) + 1}-{secrets.token_hex(8)}"


class RunRecorder:
    """Writes job changes for a dispatcher: each with its event, waking the job's watchers and counting it."""

    def __init__(self, context: DispatchContext):
        self.context = context
        self.rules = transitions.RunRules(
            max_attempts=context.config.max_attempts, job_timeout_s=context.config.job_timeout_s
        )

    def change(self, job_id: str, mutate: Mutate) -> tuple[pb.Job, pb.JobEvent | None]:
        """``mutate`` the job in one transaction (``events.record_change``); raises ``NotFound``."""
        c = self.context
        return record_change(c.store, c.hub, c.metrics, job_id, mutate)

    def begin(self, job_id: str) -> tuple[pb.Job, pb.JobEvent | None]:
        """Start a QUEUED job on a new run, in one transaction: for the embedded dispatcher, which starts its
        runs itself (no event None: the job was no longer queued)."""

        def mutate(job: pb.Job) -> pb.JobEvent | None:
            if job.state != pb.QUEUED:
                return None
            job.run_id = next_run_id(job.run_id)
            start = wire.RunEvent(job_id=job.id, run_id=job.run_id, started=wire.RunStarted())
            return transitions.apply_run_event(job, start, self.rules)

        return self._observe_start(*self.change(job_id, mutate))

    def apply(self, event: wire.RunEvent, retry_run: str = "") -> tuple[pb.Job, pb.JobEvent | None]:
        """Apply one run event to its job (``transitions.apply_run_event``). ``retry_run``: the run id a retry
        moves the job to, in the same transaction (so that replicas judging the same run at once make one).

        A run's events may be applied out of order (several replicas consume one stream), so an event that is
        not ``started`` first records the start when the run's ``started`` has not been applied yet: the run
        began regardless, and a late ``started`` then finds the job RUNNING and changes nothing."""
        if wire.kind(event) == "started":
            return self._start(event)
        if self._not_started(event):
            self._start(_started(event))

        def mutate(job: pb.Job) -> pb.JobEvent | None:
            change = transitions.apply_run_event(job, event, self.rules)
            if change is not None and change.type == pb.EVENT_RETRY and retry_run:
                job.run_id = retry_run
            return change

        return self.change(event.job_id, mutate)

    def _not_started(self, event: wire.RunEvent) -> bool:
        """Whether the event's run is its job's current run and still waits for its start. A read, not a write:
        almost always the job is RUNNING already, and a write transaction per event would double the fsyncs
        (``_start`` checks again under the row lock)."""
        job = self.context.store.get(event.job_id)
        return job.state == pb.QUEUED and job.run_id == event.run_id

    def _start(self, event: wire.RunEvent) -> tuple[pb.Job, pb.JobEvent | None]:
        return self._observe_start(
            *self.change(event.job_id, lambda j: transitions.apply_run_event(j, event, self.rules))
        )

    def _observe_start(self, job: pb.Job, change: pb.JobEvent | None) -> tuple[pb.Job, pb.JobEvent | None]:
        if change is not None:
            self.context.metrics.submit_to_start.observe(time.time() - job.create_time.ToNanoseconds() / 1e9)
        return job, change


def _started(event: wire.RunEvent) -> wire.RunEvent:
    started = wire.RunEvent(job_id=event.job_id, run_id=event.run_id, worker=event.worker, started=wire.RunStarted())
    started.time.CopyFrom(event.time)
    return started
