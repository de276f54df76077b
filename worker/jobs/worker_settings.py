"""How a distributed worker (``nbvh-worker serve``) runs; each field is also a ``serve`` flag and an
``NBVH_WORKER_<NAME>`` variable."""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nbvh.worker import settings
from nbvh.worker.jobs.sandbox import Sandbox, cpu_budget_s, memory_share_mb

ENV_PREFIX = "NBVH_WORKER_"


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
    job_memory_limit_mb: int = 0
    """Memory (``RLIMIT_DATA``, MiB) of the job process; a job that needs more fails with RESOURCE_EXHAUSTED (0:
    three quarters of the machine's memory)."""
    job_memory_cgroup: bool = True
    """Also hold ``job_memory_limit_mb`` with a memory cgroup of the job's own where this machine lets the worker
    make one (cgroup v2 delegated to it, or a writable v1 memory hierarchy): it counts shared and child-process
    memory too, and the kernel's OOM kill then fails the job RESOURCE_EXHAUSTED instead of reading as a crash."""
    job_cpu_limit_s: int = 0
    """CPU seconds (``RLIMIT_CPU``, all threads together) of the job process (0: the task's timeout times
    ``threads`` (or the cores), plus a minute)."""
    job_file_size_mb: int = 8192
    """Largest file (``RLIMIT_FSIZE``, MiB) the job process may write (0: no limit)."""
    job_open_files: int = 4096
    """Files the job process may hold open at once (``RLIMIT_NOFILE``; 0: the worker's own limit)."""
    job_sandbox_network: bool = True
    """Run the job process in a network namespace of its own: it needs none (this worker downloads the upload
    and uploads the results); where the kernel refuses one, the worker says so once."""
    job_sandbox_user: str = "nobody"
    """User (name or uid) the job process runs as when the worker runs as root; empty: the worker's user."""

    def job_sandbox(self, timeout_s: float) -> Sandbox:
        """What the job process of a task with ``timeout_s`` is confined to, as these settings ask."""
        return Sandbox(
            memory_mb=self.job_memory_limit_mb or memory_share_mb(1),
            cpu_s=self.job_cpu_limit_s or cpu_budget_s(timeout_s, self.threads or os.cpu_count() or 1),
            file_size_mb=self.job_file_size_mb,
            open_files=self.job_open_files,
            network=self.job_sandbox_network,
            user=self.job_sandbox_user,
            memory_cgroup=self.job_memory_cgroup,
        )

    @classmethod
    def from_env(cls, **overrides: Any) -> WorkerSettings:
        """Defaults, then ``NBVH_WORKER_*`` environment variables, then ``overrides`` (the CLI's flags)."""
        config = settings.from_env(cls, ENV_PREFIX, overrides)
        config.scratch_dir = Path(config.scratch_dir)
        return config
