"""One job process, from its start to its typed outcome: the one place that runs a job for either dispatcher.

The embedded server's slots and a distributed worker (``remote``) both hand a prepared job folder (``job.json``,
the upload) to :class:`JobProcess`, which

* starts the job's process, a fresh ``nbvh-worker run-job`` interpreter (:class:`FreshLauncher`) or a fork of the
  warm fork server (``warm.WarmRunner``), in a session of its own;
* reads its event pipe (``events``) and passes each stage and progress report on as a ``RunEvent`` as it comes;
* stops it on request (cancel, shutdown, superseded) or at its deadline, by killing its whole process group;
* and ends with exactly one outcome event: ``done`` (with each result file's sha256, and the bundle's
  ``BundleInfo`` taken from the engine's summary), ``failed``, ``stopped`` or ``crashed``.

What an outcome means for the job (retry, fail, store the results) is the server's business
(``server/transitions.py``); this module only reports faithfully what happened to the process.
"""

from __future__ import annotations

import concurrent.futures
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from google.protobuf.timestamp_pb2 import Timestamp

from nbvh.client.digest import file_sha256
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.worker import (
    BUNDLE_NAME,
    STOP_TIMEOUT,
    ResultFile,
    RunCrashed,
    RunEvent,
    RunFailed,
    RunStopped,
    RunSucceeded,
    StopReason,
)
from nbvh.worker.jobs import cgroup_leaf, sandbox
from nbvh.worker.jobs.events import DONE, FAILED, PROGRESS, STAGE, parse_event_line, progress_of, stage_of
from nbvh.worker.jobs.runner import EXIT_JOB_FAILED, LOG_NAME, PARENT_PID_VARIABLE, JobFiles, log_tail

log = logging.getLogger("nbvh.worker.process")


class JobHandle(Protocol):
    """A started job process, leading a process group of its own."""

    events_fd: int
    """Read end of the job's event pipe; :class:`JobProcess` owns and closes it."""

    @property
    def pid(self) -> int: ...

    def poll(self) -> int | None: ...

    def wait(self) -> int: ...


class Launcher(Protocol):
    """Starts the process of one prepared job folder, its stdout and stderr going to ``log_path``."""

    def start(self, job_dir: Path, log_path: Path) -> JobHandle: ...


class FreshJob:
    """A ``run-job`` subprocess."""

    def __init__(self, process: subprocess.Popen, events_fd: int):
        self._process = process
        self.events_fd = events_fd

    @property
    def pid(self) -> int:
        return self._process.pid

    def poll(self) -> int | None:
        return self._process.poll()

    def wait(self) -> int:
        return self._process.wait()


class FreshLauncher:
    """A new ``nbvh-worker run-job`` interpreter per job: 1.5 to 2.5 s of imports before the job does any work,
    and nothing shared with any earlier job."""

    def start(self, job_dir: Path, log_path: Path) -> FreshJob:
        read_fd, write_fd = os.pipe()
        try:
            with open(log_path, "ab") as log_file:
                process = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "nbvh.worker.cli",
                        "-q",
                        "run-job",
                        str(job_dir),
                        "--events-fd",
                        str(write_fd),
                    ],
                    stdin=subprocess.DEVNULL,
                    stdout=log_file,
                    stderr=log_file,
                    pass_fds=(write_fd,),
                    start_new_session=True,
                    env={**os.environ, "PYTHONUNBUFFERED": "1", PARENT_PID_VARIABLE: str(os.getpid())},
                )
        except BaseException:
            os.close(read_fd)
            raise
        finally:
            os.close(write_fd)  # the child has its own copy: EOF on read_fd then means the job process ended
        return FreshJob(process, read_fd)


def launcher(warm: bool) -> Launcher:
    """The fork server of this process (started on first use) when ``warm``, else a fresh interpreter per job."""
    if warm:
        from nbvh.worker.jobs.warm import shared_runner

        return shared_runner()
    return FreshLauncher()


@dataclass(frozen=True)
class RunIdentity:
    """What every event of one run carries."""

    job_id: str
    run_id: str
    worker: str = ""
    """The distributed worker's name; empty in the embedded server."""

    def event(self, **kind: Any) -> RunEvent:
        """A new event of this run, stamped now; ``kind`` is its one ``oneof kind`` field."""
        stamp = Timestamp()
        stamp.GetCurrentTime()
        return RunEvent(job_id=self.job_id, run_id=self.run_id, worker=self.worker, time=stamp, **kind)


class JobProcess:
    """A running job process. ``on_event`` gets its stage and progress events, in order, on a reader thread of
    this object (it must not block for long: the job's pipe waits meanwhile); :meth:`wait` (or the future
    :attr:`outcome`) gives the one outcome event once the process is gone and its pipe drained."""

    def __init__(
        self,
        launcher: Launcher,
        job_dir: Path,
        run: RunIdentity,
        on_event: Callable[[RunEvent], None],
        deadline: float | None = None,
    ):
        """Start the job in ``job_dir`` (``job.json`` written) now. ``deadline``: ``time.monotonic()`` value at
        which the run is stopped with ``STOP_TIMEOUT`` (immediately when it already passed)."""
        self.job_dir, self.run, self._on_event = job_dir, run, on_event
        self.outcome: concurrent.futures.Future[RunEvent] = concurrent.futures.Future()
        self._lock = threading.Lock()
        self._stop: tuple[StopReason, str] | None = None
        self._ended = False
        self._sandbox = _sandbox_of(job_dir)
        self.process: JobHandle = launcher.start(job_dir, job_dir / LOG_NAME)
        self._timer: threading.Timer | None = None
        if deadline is not None:
            self._timer = threading.Timer(max(0.0, deadline - time.monotonic()), self.stop, args=(STOP_TIMEOUT,))
            self._timer.daemon = True
            self._timer.start()
        self._reader = threading.Thread(target=self._read, name=f"nbvh-job-{run.job_id}", daemon=True)
        self._reader.start()

    def stop(self, reason: StopReason, message: str = "") -> bool:
        """Kill the job's process group, to end the run as ``stopped`` with ``reason``. False when it already
        ended or was stopped before (the first reason stands)."""
        with self._lock:
            # Only the reader thread reaps the process (a forked job's exit status can be read once), so "ended"
            # is its flag rather than a poll() from here.
            if self._stop is not None or self._ended:
                return False
            self._stop = (reason, message)
        try:
            os.killpg(self.process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        return True

    def wait(self, timeout: float | None = None) -> RunEvent:
        return self.outcome.result(timeout)

    # -- the reader thread ------------------------------------------------------------------------------------------
    def _read(self) -> None:
        try:
            final = self._drain()
            code = self.process.wait()
            with self._lock:
                self._ended = True
            if self._timer is not None:
                self._timer.cancel()
            self.outcome.set_result(self._outcome(code, final, self._collect_leaf()))
        except BaseException as exc:  # a bug here must still end the run for whoever waits on it
            log.exception("reading job %s", self.run.job_id)
            self._kill_quietly()
            self.outcome.set_exception(exc)

    def _drain(self) -> dict[str, Any]:
        """Pass every stage and progress line on until the pipe closes; the last done/failed line."""
        final: dict[str, Any] = {}
        with os.fdopen(self.process.events_fd, "r", encoding="utf-8", errors="replace") as lines:
            for raw in lines:
                line = parse_event_line(raw)
                if line is None:
                    continue  # a partial line from a process killed while writing it
                if line["type"] in (DONE, FAILED):
                    final = line
                elif line["type"] == STAGE:
                    self._deliver(self.run.event(stage=stage_of(line)))
                elif line["type"] == PROGRESS:
                    self._deliver(self.run.event(progress=progress_of(line)))
        return final

    def _deliver(self, event: RunEvent) -> None:
        try:
            self._on_event(event)
        except Exception:  # the receiver's trouble (a database hiccup) must not leave the job unread
            log.warning("job %s: an event could not be delivered", self.run.job_id, exc_info=True)

    def _collect_leaf(self) -> cgroup_leaf.LeafUsage | None:
        """The job's memory cgroup leaf, read and removed (None without one)."""
        if not self._sandbox.cgroup:
            return None
        parent = cgroup_leaf.LeafParent(self._sandbox.cgroup, self._sandbox.cgroup_version)
        try:
            return cgroup_leaf.collect_leaf(parent, self.process.pid)
        except OSError:  # still busy: the starter's next sweep removes it
            log.warning("job %s: its memory cgroup could not be removed", self.run.job_id, exc_info=True)
            return cgroup_leaf.read_usage(cgroup_leaf.leaf_of(parent, self.process.pid), parent.version)

    def _outcome(self, code: int, final: dict[str, Any], leaf: cgroup_leaf.LeafUsage | None = None) -> RunEvent:
        if code == 0 and final.get("type") == DONE:
            return self._done(final)  # finished before a stop could take effect: the results are whole
        if self._stop is not None:
            reason, message = self._stop
            return self.run.event(stopped=RunStopped(reason=reason, message=message))
        killed = sandbox.limit_of_leaf(leaf, self._sandbox) if code != 0 else None
        if killed:  # the kernel's OOM killer, inside the job's own cgroup: the job's memory, not the worker
            return self.run.event(failed=RunFailed(code=sandbox.RESOURCE_EXHAUSTED, message=killed))
        if final.get("type") == FAILED or code == EXIT_JOB_FAILED:
            return self.run.event(
                failed=RunFailed(
                    code=str(final.get("code") or "JOB_FAILED"),
                    message=str(final.get("message") or log_tail(self.job_dir)),
                )
            )
        tail = log_tail(self.job_dir)
        exhausted = sandbox.limit_of_exit(code, self._sandbox, tail)
        if exhausted:  # the kernel enforced a limit of the job's sandbox: the job, not the worker, is at fault
            return self.run.event(failed=RunFailed(code=sandbox.RESOURCE_EXHAUSTED, message=exhausted))
        how = f"was killed by signal {signal.Signals(-code).name}" if code < 0 else f"exited with status {code}"
        return self.run.event(crashed=RunCrashed(reason=f"the job process {how}", log_tail=tail))

    def _done(self, final: dict[str, Any]) -> RunEvent:
        dry_run = bool(final.get("dry_run"))
        paths = [] if dry_run else [(BUNDLE_NAME, Path(final["bundle"]))]
        if final.get("report"):
            paths.append((Path(final["report"]).name, Path(final["report"])))
        paths += [(Path(p).name, Path(p)) for p in final.get("images", [])]
        files = [
            ResultFile(name=name, sha256=file_sha256(path), size=path.stat().st_size, path=str(path))
            for name, path in paths
            if path.is_file()
        ]
        if dry_run and files:
            return self.run.event(done=RunSucceeded(bundle=pb.BundleInfo(), files=files))
        if not files or files[0].name != BUNDLE_NAME:
            wanted = "its import report" if dry_run else BUNDLE_NAME
            return self.run.event(
                crashed=RunCrashed(
                    reason=f"the job process reported done but wrote no {wanted}", log_tail=log_tail(self.job_dir)
                )
            )
        bundle = bundle_info(files[0].sha256, files[0].size, final.get("summary") or {})
        return self.run.event(done=RunSucceeded(bundle=bundle, files=files))

    def _kill_quietly(self) -> None:
        try:
            os.killpg(self.process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _sandbox_of(job_dir: Path) -> sandbox.Sandbox:
    """The sandbox the job's ``job.json`` asks for (none when it cannot be read: the job process says why)."""
    try:
        return sandbox.Sandbox.from_json(JobFiles.load(job_dir).sandbox)
    except (OSError, ValueError, TypeError):
        return sandbox.Sandbox()


def bundle_info(digest: str, size: int, summary: dict[str, Any]) -> pb.BundleInfo:
    """What the job record says of its bundle, from the engine's summary (the finest LoD's accuracy), or of its
    scene package (SceneMode PER_PROTOTYPE: the summary of worker/scene/job.py)."""
    if summary.get("scene_mode") == "per-prototype":
        budget = summary.get("budget") or {}
        flattened, total = int(budget.get("flattened_triangle_bytes", 0)), int(budget.get("total_bytes", 0))
        return pb.BundleInfo(
            size=size,
            sha256=digest,
            original_bytes=flattened,
            ratio=flattened / total if total else 0.0,
            triangles=int(summary.get("triangles", 0)),
            scene_package=True,
            prototypes=int(summary.get("prototypes", 0)),
            instances=int(summary.get("instances", 0)),
        )
    accuracy = summary.get("accuracy") or [{}]
    return pb.BundleInfo(
        size=size,
        sha256=digest,
        original_bytes=int(summary.get("original_bytes", 0)),
        ratio=float(summary.get("ratio", 0.0)),
        triangles=int(summary.get("triangles", 0)),
        cut_nodes=int(summary.get("cut_nodes", 0)),
        hit_agreement=float(accuracy[-1].get("hit_agreement", 0.0)),
    )
