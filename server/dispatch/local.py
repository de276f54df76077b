"""The embedded dispatcher: a fixed number of slots, each running one job at a time in a process of its own.

A job's run is a ``JobProcess`` (``worker/jobs/process.py``): forked from the warm fork server (``warm_runner``,
the default, which saves each job the 1.5 to 2.5 s of importing torch and the engine) or a fresh
``nbvh-worker run-job`` interpreter, in a session of its own either way. Cancel, timeout and server shutdown
kill that process group only. The run's events and its outcome are applied with ``transitions.apply_run_event``,
as the distributed dispatcher applies a remote worker's: a run that ends without an outcome (the process died)
runs again until ``max_attempts``, then the job fails with the tail of its log. On start, jobs left RUNNING by
a previous server process (killed, machine rebooted) are retried the same way.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import shutil
import time
from pathlib import Path

from nbvh.proto import worker as wire
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.dispatch.protocol import DispatchContext
from nbvh.server.dispatch.runs import RunRecorder
from nbvh.server.store.jobs import NotFound
from nbvh.worker.jobs import sandbox
from nbvh.worker.jobs.devices import cuda_available
from nbvh.worker.jobs.process import JobProcess, Launcher, RunIdentity, launcher
from nbvh.worker.jobs.runner import JobFiles

log = logging.getLogger("nbvh.server.dispatch")
STOP_TIMEOUT_S = 30.0
"""How long ``stop`` waits for the slots to record their killed runs before it gives up on them."""


class LocalDispatcher:
    def __init__(self, context: DispatchContext):
        self.context = context
        config = context.config
        self.work_dir = Path(config.data_dir) / "jobs"
        self.runs = RunRecorder(context)
        self._launcher: Launcher | None = None
        self._queue: asyncio.Queue[str] = asyncio.Queue()
        self._running: dict[str, JobProcess] = {}
        # Jobs whose process is being started on a worker thread: a shutdown must wait for them, since cancelling
        # the slot there would leave the thread to start a process nobody stops (it would outlive the server).
        self._launching: set[str] = set()
        """Jobs whose run is in a slot, from the start of its process until its outcome is recorded."""
        self._tasks: list[asyncio.Task] = []
        self._stopping = False

    @property
    def has_gpu(self) -> bool:
        return cuda_available()  # only asked when a job requests a GPU

    async def start(self) -> None:
        c = self.context
        self.work_dir.mkdir(parents=True, exist_ok=True)
        if c.config.workers > 0:  # a server without slots runs no job: no fork server either
            # The fork server starts importing now, so the first job starts warm too.
            self._launcher = await asyncio.to_thread(launcher, c.config.warm_runner)
            # What the machine refuses of the job sandbox is logged now, at start, rather than at the first job.
            await asyncio.to_thread(sandbox.effective, c.config.job_sandbox(), self.work_dir)
        await asyncio.to_thread(self._recover)
        for job in c.store.jobs_in_states([pb.QUEUED]):
            if not job.follows:  # a follower waits for its leader's outcome (followers.py), not for a slot
                self._queue.put_nowait(job.id)
        c.metrics.queue_depth.set(self._queue.qsize())
        self._tasks = [asyncio.create_task(self._slot(i), name=f"nbvh-slot-{i}") for i in range(c.config.workers)]

    def _recover(self) -> None:
        """Runs a previous server process left behind: that process and its job processes are gone."""
        for job_id in self.context.store.ids_in_states([pb.RUNNING]):
            self.runs.change(
                job_id,
                lambda j: (
                    transitions.lose_run(
                        j, "WORKER_LOST", "the server stopped while the job ran", self.runs.rules.max_attempts
                    )
                    if j.state == pb.RUNNING
                    else None
                ),
            )

    def submit(self, job_id: str) -> None:
        self._queue.put_nowait(job_id)
        self.context.metrics.queue_depth.set(self._queue.qsize())

    def ready(self) -> bool:
        return not self._stopping

    def forget(self, job_id: str) -> None:
        """The job was deleted: drop its scratch folder (a running job was cancelled first)."""
        shutil.rmtree(self.work_dir / job_id, ignore_errors=True)

    def cancel(self, job_id: str, message: str) -> bool:
        """Kill a running job's process; False when it is not running here (or its run just ended)."""
        process = self._running.get(job_id)
        return process is not None and process.stop(wire.STOP_CANCEL, message)

    async def stop(self) -> None:
        """Kill running jobs and let their slots record them as queued again, then end the slots."""
        self._stopping = True
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while (self._running or self._launching) and time.monotonic() < deadline:
            for process in list(self._running.values()):  # again each round: a launch may have just finished
                process.stop(wire.STOP_SHUTDOWN)
            await asyncio.sleep(0.02)
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    # -- one slot --------------------------------------------------------------------------------------------------
    async def _slot(self, index: int) -> None:
        while not self._stopping:
            job_id = await self._queue.get()
            self.context.metrics.queue_depth.set(self._queue.qsize())
            try:
                await self._run(job_id)
            except asyncio.CancelledError:
                raise
            except Exception:  # a bug here must not stop the slot; the job fails with the reason
                log.exception("dispatching job %s", job_id)
                try:
                    self.runs.change(
                        job_id,
                        lambda j: (
                            None
                            if j.done
                            else transitions.failed(
                                j, "INTERNAL", "the dispatcher failed while running this job; see the server log"
                            )
                        ),
                    )
                except NotFound:
                    pass

    async def _run(self, job_id: str) -> None:
        c = self.context
        try:
            job, started = await asyncio.to_thread(self.runs.begin, job_id)
        except NotFound:
            return  # deleted while queued
        if started is None:
            return  # cancelled while queued
        run = RunIdentity(job_id, job.run_id)
        job_dir = self.work_dir / job_id
        job_dir.mkdir(parents=True, exist_ok=True)
        upload = job_dir / "upload"
        try:
            await asyncio.to_thread(c.blobs.fetch, job.asset_sha256, upload)
        except Exception as exc:  # the upload vanished or the store is down: nothing a retry here would change
            log.exception("fetching the upload of job %s", job_id)
            await self._finish(
                job_dir,
                run.event(
                    failed=wire.RunFailed(
                        code="UPLOAD_UNAVAILABLE", message=f"the uploaded asset cannot be read: {exc}"
                    )
                ),
            )
            return
        row = await asyncio.to_thread(c.store.get_row, job_id)
        JobFiles(
            job_id=job_id,
            upload=str(Path(upload).resolve()),  # the job process works from its own folder (sandbox.enter)
            filename=job.asset_filename,
            spec_json=_spec_json(job.spec),
            root_file=row.root_file,
            threads=c.config.threads_per_job(),
            preview=c.config.preview,
            report_views=c.config.report_views,
            report_width=c.config.report_width,
            report_height=c.config.report_height,
            limits=dataclasses.asdict(c.limits),
            sandbox=sandbox.effective(c.config.job_sandbox(), self.work_dir).to_json(),
        ).save(job_dir)
        assert self._launcher is not None  # slots exist only when start() chose one
        self._launching.add(job_id)
        try:
            process = await asyncio.to_thread(
                JobProcess, self._launcher, job_dir, run, self._on_event, time.monotonic() + c.config.job_timeout_s
            )
            self._running[job_id] = process
        finally:
            self._launching.discard(job_id)
        c.metrics.running.set(len(self._running))
        try:
            current = self._safe_get(job_id)
            if current is None or current.done:  # cancelled or deleted while the process was being started
                process.stop(wire.STOP_CANCEL, "cancelled by the client")
            elif self._stopping:  # the server began to stop while it was being started
                process.stop(wire.STOP_SHUTDOWN)
            await self._finish(job_dir, await asyncio.wrap_future(process.outcome))
        finally:
            self._running.pop(job_id, None)
            c.metrics.running.set(len(self._running))

    def _on_event(self, event: wire.RunEvent) -> None:
        """A stage or progress report, on the job process's reader thread."""
        try:
            self.runs.apply(event)
        except NotFound:
            pass  # deleted while running: its process is being killed

    async def _finish(self, job_dir: Path, outcome: wire.RunEvent) -> None:
        job = await asyncio.to_thread(self._record, job_dir, outcome)
        if job is not None and job.state == pb.QUEUED and not self._stopping:
            self.submit(job.id)  # retried: back in line (a shutdown's retry waits for the next server start)

    def _record(self, job_dir: Path, outcome: wire.RunEvent) -> pb.Job | None:
        """Apply the run's outcome; tidy the job's scratch folder. The job as it is now (None: deleted)."""
        try:
            if wire.kind(outcome) == "done":
                outcome = self._store_results(outcome)
            job: pb.Job | None = self.runs.apply(outcome)[0]
        except NotFound:
            job = None
        if job is None or (job.done and job.state != pb.FAILED):
            shutil.rmtree(job_dir, ignore_errors=True)
        elif job.done:  # keep only what explains the failure (job.json, worker.log) until retention removes the job
            for bulky in ("asset", "out", "upload"):
                path = job_dir / bulky
                shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
        return job

    def _store_results(self, outcome: wire.RunEvent) -> wire.RunEvent:
        """The ``done`` event as applied: every result file moved into the blob store (the scratch folder is
        removed next anyway), under the digest the blob store recorded."""
        stored = wire.RunEvent()
        stored.CopyFrom(outcome)
        del stored.done.files[:]
        for result in outcome.done.files:
            digest = self.context.blobs.put_file(Path(result.path), result.sha256, move=True)
            stored.done.files.add(name=result.name, sha256=digest, size=result.size)
        if stored.done.files and stored.done.files[0].name == wire.BUNDLE_NAME:  # a dry run has no bundle
            stored.done.bundle.sha256 = stored.done.files[0].sha256
        return stored

    def _safe_get(self, job_id: str) -> pb.Job | None:
        try:
            return self.context.store.get(job_id)
        except NotFound:
            return None


def _spec_json(spec: pb.JobSpec) -> str:
    from google.protobuf import json_format

    return json_format.MessageToJson(spec)
