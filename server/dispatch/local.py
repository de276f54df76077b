"""The embedded dispatcher: a fixed number of slots, each running one job at a time in its own process.

A job's process is ``nbvh-worker run-job`` in a new session (process group), reporting JSON-line events on a
pipe. Cancel, timeout and server shutdown kill that group only. A worker that dies without saying why is a
crash: the job runs again until ``max_attempts``, then fails with the tail of the worker's log. On start,
jobs left RUNNING by a previous server process (killed, machine rebooted) are retried the same way.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server import transitions
from nbvh.server.events import EventHub, record_change
from nbvh.server.metrics import ServiceMetrics
from nbvh.server.reports import store_report_files
from nbvh.server.store.blobs import BlobStore
from nbvh.server.store.jobs import JobStore, NotFound
from nbvh.worker.assets.package import PackageLimits
from nbvh.worker.jobs.events import DONE, FAILED, PROGRESS, STAGE, parse_event_line
from nbvh.worker.jobs.runner import EXIT_JOB_FAILED, PARENT_PID_VARIABLE, JobFiles, log_tail

log = logging.getLogger("nbvh.server.dispatch")


@dataclass
class _Running:
    process: asyncio.subprocess.Process
    stop_reason: Optional[str] = None
    """Why the server killed it: "cancel", "timeout" or "shutdown"."""
    cancel_message: str = ""


@dataclass
class LocalDispatcher:
    store: JobStore
    blobs: BlobStore
    hub: EventHub
    metrics: ServiceMetrics
    work_dir: Path
    slots: int = 1
    threads_per_job: int = 0
    job_timeout_s: float = 6 * 3600.0
    max_attempts: int = 2
    preview: bool = True
    package_limits: Optional[PackageLimits] = None
    _queue: asyncio.Queue = field(default_factory=asyncio.Queue)
    _running: dict[str, _Running] = field(default_factory=dict)
    _tasks: list[asyncio.Task] = field(default_factory=list)
    _stopping: bool = False

    @property
    def has_gpu(self) -> bool:
        import torch  # only asked when a job requests a GPU

        return torch.cuda.is_available()

    async def start(self) -> None:
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self._recover()
        for job in self.store.jobs_in_states([pb.QUEUED]):
            if not job.follows:  # a follower waits for its leader's outcome (followers.py), not for a slot
                self._queue.put_nowait(job.id)
        self.metrics.queue_depth.set(self._queue.qsize())
        self._tasks = [asyncio.create_task(self._slot(i), name=f"nbvh-slot-{i}") for i in range(self.slots)]

    def _recover(self) -> None:
        for job_id in self.store.ids_in_states([pb.RUNNING]):
            job = self.store.get(job_id)
            if job.attempts < self.max_attempts:
                self._update(job_id, lambda j: transitions.retry(j, "the server stopped while the job ran"))
            else:
                self._update(job_id, lambda j: transitions.failed(
                    j, "WORKER_LOST", f"the worker was lost {j.attempts} times (server restarts mid-job)"))

    def submit(self, job_id: str) -> None:
        self._queue.put_nowait(job_id)
        self.metrics.queue_depth.set(self._queue.qsize())

    def running(self) -> int:
        return len(self._running)

    def ready(self) -> bool:
        return not self._stopping

    def forget(self, job_id: str) -> None:
        """The job was deleted: drop its scratch folder (a running job was cancelled first)."""
        shutil.rmtree(self.work_dir / job_id, ignore_errors=True)

    def cancel(self, job_id: str, message: str) -> bool:
        """Kill a running job's process; False when it is not running here."""
        run = self._running.get(job_id)
        if run is None:
            return False
        run.stop_reason, run.cancel_message = "cancel", message
        _kill_group(run.process)
        return True

    async def stop(self, timeout_s: float = 30.0) -> None:
        """Kill running workers and let their slots record the jobs as queued again, then end the slots."""
        self._stopping = True
        for run in list(self._running.values()):
            run.stop_reason = "shutdown"
            _kill_group(run.process)
        deadline = time.monotonic() + timeout_s
        while self._running and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        await asyncio.sleep(0)  # the slots' _finish runs right after their process is reaped
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    # -- one slot --------------------------------------------------------------------------------------------------
    async def _slot(self, index: int) -> None:
        while not self._stopping:
            job_id = await self._queue.get()
            self.metrics.queue_depth.set(self._queue.qsize())
            try:
                await self._run(job_id)
            except asyncio.CancelledError:
                raise
            except Exception:  # a bug here must not stop the slot; the job fails with the reason
                log.exception("dispatching job %s", job_id)
                try:
                    self._update(job_id, lambda j: None if j.done else transitions.failed(
                        j, "INTERNAL", "the dispatcher failed while running this job; see the server log"))
                except NotFound:
                    pass

    def _update(self, job_id: str, mutate) -> pb.Job:
        return record_change(self.store, self.hub, self.metrics, job_id, mutate)[0]

    async def _run(self, job_id: str) -> None:
        try:
            row = self.store.get_row(job_id)
        except NotFound:
            return  # deleted while queued
        if row.job.state != pb.QUEUED:
            return  # cancelled while queued
        job = self._update(job_id, transitions.started)
        self.metrics.submit_to_start.observe(time.time() - job.create_time.ToNanoseconds() / 1e9)
        job_dir = self.work_dir / job_id
        job_dir.mkdir(parents=True, exist_ok=True)
        upload = job_dir / "upload"
        try:
            await asyncio.to_thread(self.blobs.fetch, job.asset_sha256, upload)
        except Exception as exc:  # the upload vanished or the store is down: nothing a retry here would change
            log.exception("fetching the upload of job %s", job_id)
            reason = f"the uploaded asset cannot be read: {exc}"
            self._update(job_id, lambda j: transitions.failed(j, "UPLOAD_UNAVAILABLE", reason))
            return
        JobFiles(job_id=job_id, upload=str(upload), filename=job.asset_filename,
                 spec_json=_spec_json(job.spec), root_file=row.root_file, threads=self.threads_per_job,
                 preview=self.preview,
                 limits=dataclasses.asdict(self.package_limits) if self.package_limits else {}).save(job_dir)
        read_fd, write_fd = os.pipe()
        log_file = open(job_dir / "worker.log", "ab")
        try:
            process = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "nbvh.worker.cli", "-q", "run-job", str(job_dir), "--events-fd", str(write_fd),
                stdin=asyncio.subprocess.DEVNULL, stdout=log_file, stderr=log_file, pass_fds=(write_fd,),
                start_new_session=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1", PARENT_PID_VARIABLE: str(os.getpid())})
        finally:
            os.close(write_fd)
            log_file.close()
        run = _Running(process)
        self._running[job_id] = run
        self.metrics.running.set(len(self._running))
        if self._safe_get(job_id) is None or self._safe_get(job_id).done:  # cancelled or deleted before the spawn
            run.stop_reason, run.cancel_message = "cancel", "cancelled by the client"
            _kill_group(process)
        outcome: dict = {}
        try:
            await asyncio.wait_for(self._pump(job_id, read_fd, outcome), timeout=self.job_timeout_s)
        except asyncio.TimeoutError:
            run.stop_reason = "timeout"
            _kill_group(process)
        finally:
            rc = await process.wait()
            self._running.pop(job_id, None)
            self.metrics.running.set(len(self._running))
        self._finish(job_id, job_dir, run, rc, outcome)

    async def _pump(self, job_id: str, read_fd: int, outcome: dict) -> None:
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader(limit=16 << 20)
        transport, _ = await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader),
                                                    os.fdopen(read_fd, "rb"))
        try:
            while line := await reader.readline():
                event = parse_event_line(line.decode("utf-8", "replace"))
                if event is None:
                    continue
                kind = event["type"]
                if kind == STAGE:
                    self._update(job_id, lambda j: transitions.stage(j, event.get("stage", ""), event.get("message", "")))
                elif kind == PROGRESS:
                    self._update(job_id, lambda j: transitions.progress(j, event))
                elif kind in (DONE, FAILED):
                    outcome.update(event)
        finally:
            transport.close()

    def _finish(self, job_id: str, job_dir: Path, run: _Running, rc: int, outcome: dict) -> None:
        try:
            if run.stop_reason == "cancel":
                self._update(job_id, lambda j: None if j.done else transitions.cancelled(j, run.cancel_message))
            elif run.stop_reason == "shutdown":
                self._update(job_id, lambda j: None if j.done else transitions.retry(
                    j, "the server shut down; the job runs again when it is back", count_attempt=False))
            elif run.stop_reason == "timeout":
                self._update(job_id, lambda j: None if j.done else transitions.failed(
                    j, "TIMEOUT", f"the job ran longer than the server's limit of {self.job_timeout_s:.0f} s"))
            elif rc == 0 and outcome.get("type") == DONE:
                info, files = self._store_results(job_id, outcome)
                self._update(job_id, lambda j: None if j.done else transitions.succeeded(j, info, report_files=files))
            elif outcome.get("type") == FAILED or rc == EXIT_JOB_FAILED:
                code = outcome.get("code", "JOB_FAILED")
                message = outcome.get("message") or log_tail(job_dir)
                self._update(job_id, lambda j: None if j.done else transitions.failed(j, code, message))
            else:
                self._crashed(job_id, job_dir, rc)
        except NotFound:
            pass  # deleted while running
        job = self._safe_get(job_id)
        if job is not None and job.done:
            if job.state != pb.FAILED:
                shutil.rmtree(job_dir, ignore_errors=True)
            else:  # keep only what explains the failure (job.json, worker.log) until retention removes the job
                for bulky in ("asset", "out", "upload"):
                    path = job_dir / bulky
                    shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
        elif job is not None and job.state == pb.QUEUED and not self._stopping:
            self.submit(job_id)

    def _crashed(self, job_id: str, job_dir: Path, rc: int) -> None:
        how = f"killed by signal {signal.Signals(-rc).name}" if rc < 0 else f"exited with status {rc}"
        job = self.store.get(job_id)
        if job.done:
            return
        if job.attempts < self.max_attempts:
            self._update(job_id, lambda j: transitions.retry(j, f"the worker {how}"))
        else:
            tail = log_tail(job_dir)
            self._update(job_id, lambda j: transitions.failed(
                j, "WORKER_CRASHED", f"the worker {how} on all {j.attempts} attempts; last log lines:\n{tail}"))

    def _store_results(self, job_id: str, outcome: dict) -> tuple[pb.BundleInfo, list[pb.ReportFile]]:
        bundle_path = Path(outcome["bundle"])
        digest = self.blobs.put_file(bundle_path)
        files = store_report_files(self.blobs, [Path(outcome["report"]), *(Path(p) for p in outcome.get("images", []))])
        return bundle_info(digest, bundle_path.stat().st_size, outcome.get("summary") or {}), files

    def _safe_get(self, job_id: str) -> Optional[pb.Job]:
        try:
            return self.store.get(job_id)
        except NotFound:
            return None


def bundle_info(digest: str, size: int, summary: dict) -> pb.BundleInfo:
    """What the job record says of its bundle, from the worker's summary (the finest LoD's accuracy)."""
    accuracy = summary.get("accuracy") or [{}]
    return pb.BundleInfo(size=size, sha256=digest, original_bytes=int(summary.get("original_bytes", 0)),
                         ratio=float(summary.get("ratio", 0.0)), triangles=int(summary.get("triangles", 0)),
                         cut_nodes=int(summary.get("cut_nodes", 0)),
                         hit_agreement=float(accuracy[-1].get("hit_agreement", 0.0)))


def _spec_json(spec: pb.JobSpec) -> str:
    from google.protobuf import json_format

    return json_format.MessageToJson(spec)


def _kill_group(process: asyncio.subprocess.Process) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass

