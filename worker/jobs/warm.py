"""Job processes forked from a warm parent, for long-lived job runners: the embedded server's slots and
``nbvh-worker serve`` (both through ``process.JobProcess``).

A fresh ``nbvh-worker run-job`` interpreter spends 1.5 to 2.5 s importing torch and the engine before it does any
work: a third of a tiny job (``bench/service.py``). Here a ``multiprocessing`` fork server imports them once, when
the server or worker starts, and every job is forked from it. Each job still runs in a process of its own, with
the same guarantees as the subprocess path:

* its own session, so the worker kills the job and anything it started as one process group;
* JSON-line events on a pipe of its own (the same ``runner.main`` as ``run-job``), stdout and stderr to the job's
  log file;
* it dies with the process that started it (the server or the worker): its parent is the fork server, so besides
  the parent-death signal (which covers the fork server) it watches its starter's pid through a pidfd and kills its
  own group the moment that process is gone. A SIGKILLed server or worker therefore leaves no job training on.

The fork server never touches CUDA (importing torch does not initialise it), so each job initialises its GPU
context itself after the fork.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import multiprocessing.forkserver
import os
import select
import signal
import sys
import threading
import time
from multiprocessing.process import BaseProcess
from pathlib import Path

PRELOAD = (
    "torch",
    "nbvh.worker.jobs.runner",
    "nbvh.worker.engine.pipeline",
    "nbvh.worker.assets",
    "nbvh.worker.oracle",
    "nbvh.worker.fidelity.preview",
    "nbvh.worker.fidelity.report",
    "nbvh.client.query",
)
"""Imported once by the fork server: what every job needs and what takes long to import."""


class WarmJob:
    """A running job process; the subset of ``subprocess.Popen`` the worker uses."""

    def __init__(self, process: BaseProcess, events_fd: int):
        self._process = process
        self.events_fd = events_fd
        """Read end of the job's event pipe (the caller owns it)."""

    @property
    def pid(self) -> int:
        assert self._process.pid is not None
        return self._process.pid

    def poll(self) -> int | None:
        return self._process.exitcode

    def wait(self) -> int:
        self._process.join()
        code = self._process.exitcode
        assert code is not None
        return code


class WarmRunner:
    """Starts the fork server (importing ``preload``) and forks job processes from it. A process has one fork
    server (``multiprocessing`` keeps it per process), so use :func:`shared_runner` rather than several of these."""

    def __init__(self, preload: tuple[str, ...] = PRELOAD):
        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload(list(preload))

    def warm_up(self) -> None:
        """Start the fork server now (it imports ``preload``), so that the first job starts warm too."""
        multiprocessing.forkserver.ensure_running()

    def start(self, job_dir: Path, log_path: Path) -> WarmJob:
        read_fd, write_fd = os.pipe()
        events = multiprocessing.connection.Connection(write_fd, readable=False)
        try:
            process = self._context.Process(
                target=_job_main,
                name=f"nbvh-job-{job_dir.name}",
                args=(str(job_dir), events, str(log_path), os.getpid()),
                # Daemonic: an interpreter that exits with a job still running (a stop that raced a launch) ends
                # it instead of joining it, which would hang the exit for as long as the job trains.
                daemon=True,
            )
            process.start()
        except BaseException:
            os.close(read_fd)
            raise
        finally:
            events.close()  # the child has its own copy; EOF on read_fd then means the job process ended
        _wait_for_own_session(process)
        return WarmJob(process, read_fd)


_shared: WarmRunner | None = None
_shared_lock = threading.Lock()


def shared_runner() -> WarmRunner:
    """This process's warm runner, its fork server started (and importing ``PRELOAD``) on first use."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = WarmRunner()
            _shared.warm_up()
        return _shared


def _wait_for_own_session(process: BaseProcess, timeout_s: float = 30.0) -> None:
    """Return once the child leads a session of its own (its first act), so that killing its process group works
    from the moment ``start`` returns, as it does for a subprocess started with ``start_new_session``."""
    assert process.pid is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and process.exitcode is None:
        try:
            if os.getsid(process.pid) == process.pid:
                return
        except ProcessLookupError:
            return
        time.sleep(0.001)


def _job_main(job_dir: str, events: multiprocessing.connection.Connection, log_path: str, owner_pid: int) -> None:
    os.setsid()
    _die_with(owner_pid)
    log_fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    for std in (1, 2):
        os.dup2(log_fd, std)
    os.close(log_fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    from nbvh.worker.jobs.runner import main

    events_fd = os.dup(events.fileno())  # runner.main owns a plain fd, as with run-job --events-fd
    events.close()
    sys.exit(main(Path(job_dir), events_fd))


def _die_with(owner_pid: int) -> None:
    """Kill this job's process group when ``owner_pid`` (the worker) exits, whoever our parent is."""
    try:
        owner = os.pidfd_open(owner_pid)
    except ProcessLookupError:  # gone before we got here
        os.killpg(0, signal.SIGKILL)
        return

    def watch() -> None:
        select.select([owner], [], [])
        os.killpg(0, signal.SIGKILL)

    threading.Thread(target=watch, name="nbvh-owner-watch", daemon=True).start()
