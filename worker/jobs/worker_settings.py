"""How a distributed worker (``nbvh-worker serve``) runs; each field is also a ``serve`` flag and an
``NBVH_WORKER_<NAME>`` variable."""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nbvh.worker import settings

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

    @classmethod
    def from_env(cls, **overrides: Any) -> WorkerSettings:
        """Defaults, then ``NBVH_WORKER_*`` environment variables, then ``overrides`` (the CLI's flags)."""
        config = settings.from_env(cls, ENV_PREFIX, overrides)
        config.scratch_dir = Path(config.scratch_dir)
        return config
