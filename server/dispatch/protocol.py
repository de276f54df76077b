"""What the service core needs of a dispatcher, and what it gives one: every kind is built from one
:class:`DispatchContext` and offers the same :class:`Dispatcher` methods, so ``ServiceCore`` never asks which
kind it has (``dispatch.make_dispatcher`` picks it from the configuration)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from nbvh.server.config import ServerConfig
from nbvh.server.events import EventHub
from nbvh.server.metrics import ServiceMetrics
from nbvh.server.store.blobs import BlobStore
from nbvh.server.store.jobs import JobStore
from nbvh.worker.intake import PackageLimits


@dataclass(frozen=True)
class DispatchContext:
    """The server's parts a dispatcher works with (shared with the API), and its settings."""

    store: JobStore
    """The job records: the truth. A dispatcher changes them only through ``transitions``."""
    blobs: BlobStore
    """Uploads in, bundles and report files out."""
    hub: EventHub
    """Wakes the watchers of a job whose record changed (``RedisEventHub`` across replicas)."""
    metrics: ServiceMetrics
    config: ServerConfig
    """Slots, threads, timeouts, attempts, broker: every setting a dispatcher reads."""
    limits: PackageLimits
    """The unpacking bounds each job's process applies to its upload."""


class Dispatcher(Protocol):
    """Runs queued jobs, each as a series of runs, and records what their runs report."""

    @property
    def has_gpu(self) -> bool:
        """Whether a job that asks for a GPU can be run (else the API refuses it up front)."""
        ...

    async def start(self) -> None:
        """Begin dispatching: pick up what a previous server process left queued or running."""
        ...

    async def stop(self) -> None:
        """Stop dispatching. Runs this server owns are ended and their jobs left to run again later."""
        ...

    def ready(self) -> bool:
        """Whether new jobs would be dispatched now (readiness probe)."""
        ...

    def submit(self, job_id: str) -> None:
        """Dispatch this QUEUED job (returns at once; the run starts when a worker is free)."""
        ...

    def cancel(self, job_id: str, message: str) -> bool:
        """Stop the job's run. True: the dispatcher records CANCELLED itself once the run stopped (the caller
        waits for it); False: the caller records it now (the job was not running here)."""
        ...

    def forget(self, job_id: str) -> None:
        """The job was deleted: drop what the dispatcher keeps of it (scratch folders, staged results)."""
        ...
