"""Every setting of ``nbvh-server``; each field is also a ``serve`` flag and an ``NBVH_SERVER_<NAME>`` variable."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nbvh.worker import settings
from nbvh.worker.jobs.sandbox import Sandbox, cpu_budget_s, memory_share_mb

ENV_PREFIX = "NBVH_SERVER_"


@dataclass
class ServerConfig:
    """How one server process runs. The embedded default needs nothing but a data folder."""

    data_dir: Path = Path("nbvh-data")
    """Where the job database (SQLite), the blob store and job scratch folders live."""
    host: str = "127.0.0.1"
    """Interface to bind. Anything but loopback requires at least one API token (``nbvh-server token create``)."""
    grpc_port: int = 50051
    """gRPC port (0: pick a free one)."""
    http_port: int = 8080
    """REST port (0: pick a free one; -1: no REST server)."""
    database_url: str = ""
    """SQLAlchemy URL of the job store (empty: SQLite in ``data_dir/jobs.sqlite``; e.g.
    ``postgresql+psycopg://user:password@host/nbvh`` for several replicas)."""
    blob_url: str = ""
    """Where uploads, bundles and reports live (empty: ``data_dir/blobs`` on local disk; ``s3://bucket/prefix``:
    S3-compatible object storage, credentials from the usual AWS_* variables)."""
    s3_endpoint_url: str = ""
    """S3 endpoint for non-AWS object stores (e.g. ``http://minio:9000``)."""
    s3_public_endpoint_url: str = ""
    """Endpoint written into presigned URLs, when workers and clients reach the store at another address."""
    s3_region: str = ""
    """S3 region (default: AWS_DEFAULT_REGION, else us-east-1)."""
    broker_url: str = ""
    """Redis URL of the Celery broker and event bus (empty: the embedded dispatcher runs jobs on this machine).
    With a broker, jobs go to ``nbvh-worker serve`` processes and this server keeps no state of its own."""
    default_queue: str = "cpu"
    """Queue ("gpu" or "cpu") of jobs whose spec names no device (distributed mode)."""
    heartbeat_timeout_s: float = 30.0
    """A running job whose worker sent no heartbeat for this long is considered lost (distributed mode)."""
    staging_sweep_interval_s: float = 300.0
    """How often the watchdog replica deletes the staging objects (``staging/<job>/<run>/``) of runs that are no
    longer their job's current, unfinished run, which a worker may have uploaded after its run was judged lost
    (distributed mode; 0: never, leaving them to the deletions when a run ends or is retried)."""
    presign_expiry_s: int = 24 * 3600
    """Lifetime of presigned URLs handed to workers (asset download, result upload) and REST clients; at most
    7 days (S3's limit), and more than ``job_timeout_s`` + 30 min in distributed mode. A task message that waits
    in its queue until its URLs have less than ``job_timeout_s`` + 30 min left is replaced by a fresh one."""
    blob_grace_s: float = 3600.0
    """The retention sweep never deletes a blob younger than this (an upload may be about to be registered)."""
    workers: int = 1
    """Jobs trained at the same time, each in a process of its own."""
    worker_threads: int = 0
    """CPU threads per job (0: the machine's cores divided by ``workers``)."""
    warm_runner: bool = True
    """Fork each job from a process that imported torch and the engine once (a fork server started with the
    server) instead of starting a fresh ``nbvh-worker run-job`` interpreter per job, which spends 1.5 to 2.5 s
    importing before it does any work (embedded mode; ``nbvh-worker serve`` has its own ``--warm-runner``)."""
    max_upload_bytes: int = 2 << 30
    """Largest accepted upload (single file or zip)."""
    max_unpacked_bytes: int = 8 << 30
    """Largest total size of an uploaded zip once extracted."""
    max_archive_files: int = 10_000
    """Most files in an uploaded zip."""
    max_active_jobs_per_tenant: int = 20
    """Queued plus running jobs one tenant may have; more are refused (RESOURCE_EXHAUSTED / HTTP 429)."""
    rate_limit_requests_per_s: float = 0.0
    """API calls one token (or tenant, ``rate_limit_scope``) may make per second, on average (0: unlimited).
    Every REST ``/v1/...`` request and gRPC CompressionService call counts, submissions included; health,
    readiness, metrics and the OpenAPI document do not. A token bucket per token, shared with ``broker_url`` by
    every replica (in Redis); a call over it is refused with RESOURCE_EXHAUSTED / HTTP 429 ``TOO_MANY_REQUESTS``
    and the time until the next one would pass (``Retry-After``, gRPC ``google.rpc.RetryInfo``)."""
    rate_limit_requests_burst: int = 0
    """API calls a token may make at once before ``rate_limit_requests_per_s`` paces it (the bucket's size;
    0: one second's worth, at least 1)."""
    rate_limit_submissions_per_min: float = 0.0
    """Submissions (CreateJob, ``POST /v1/jobs``) one token may make per minute, on average (0: unlimited), a
    token bucket like the one on calls; over it: RESOURCE_EXHAUSTED / HTTP 429 ``TOO_MANY_SUBMISSIONS``. Refused
    before a byte of the upload is read."""
    rate_limit_submissions_burst: int = 0
    """Submissions a token may make at once (the bucket's size; 0: one minute's worth, at least 1)."""
    rate_limit_scope: str = "token"
    """Whose buckets a call draws on: "token" (each API token its own, so one runaway script does not starve the
    tenant's other tokens) or "tenant" (all of a tenant's tokens share, so issuing more tokens buys no more)."""
    webhook_allow_private: bool = False
    """Let webhooks call loopback, private, link-local and other non-public addresses (a closed network, tests);
    by default a subscription to one is refused, and so is every attempt whose host resolves to one."""
    webhook_allowed_hosts: str = ""
    """Comma-separated host names or addresses that webhooks may go to, checked before any DNS lookup (empty: any
    host that resolves to public addresses, or any at all with ``webhook_allow_private``): an egress allowlist."""
    webhook_max_attempts: int = 8
    """Attempts per webhook delivery, the first included; without a 2xx answer by then it is marked failed."""
    webhook_first_retry_s: float = 5.0
    """Wait after a delivery's first failed attempt; each later wait is 4 times longer (at most 6 h)."""
    job_timeout_s: float = 6 * 3600.0
    """A job running longer is killed and failed with TIMEOUT."""
    job_memory_limit_mb: int = 0
    """Memory (``RLIMIT_DATA``, MiB) of one job process; a job that needs more fails with RESOURCE_EXHAUSTED
    (0: three quarters of the machine's memory divided among ``workers``). See docs/security.md."""
    job_memory_cgroup: bool = True
    """Also hold ``job_memory_limit_mb`` with a memory cgroup of each job's own where this machine lets the
    server make one (cgroup v2 delegated to it, or a writable v1 memory hierarchy): it counts shared and
    child-process memory too, and the kernel's OOM kill then fails the job RESOURCE_EXHAUSTED instead of reading
    as a crash. Where it cannot, the server says why once at start. See docs/security.md."""
    job_cpu_limit_s: int = 0
    """CPU seconds (``RLIMIT_CPU``, all threads together) of one job process; past it the job fails with
    RESOURCE_EXHAUSTED (0: ``job_timeout_s`` times the job's threads, plus a minute)."""
    job_file_size_mb: int = 8192
    """Largest file (``RLIMIT_FSIZE``, MiB) a job process may write (0: no limit)."""
    job_open_files: int = 4096
    """Files a job process may hold open at once (``RLIMIT_NOFILE``; 0: the server's own limit)."""
    job_sandbox_network: bool = True
    """Run each job process in a network namespace of its own (no network); where the kernel refuses one, the
    server says so once and jobs run with the network."""
    job_sandbox_user: str = "nobody"
    """User (name or uid) job processes run as when the server runs as root; empty: the server's user."""
    max_attempts: int = 2
    """Worker runs per job: a job whose worker crashed or was lost (server restart) runs again until this."""
    retention_s: float = 7 * 24 * 3600.0
    """Finished jobs, their events and unshared blobs are deleted this long after they end (0: keep forever)."""
    cleanup_interval_s: float = 600.0
    """How often the retention sweep runs."""
    preview: bool = True
    """Render a reference | neural | error preview image into each job's report."""
    report_views: int = 2
    """Frame-filling views each job's quality report renders after training (0: none): per view the reference,
    the bundle, its FLIP map, the original decimated to the bundle's bytes and its FLIP map, with the views' mean
    FLIP of both in metrics.json (``report_views``). Seconds for a small asset; about the time of an ``eval``
    at this size for a large one."""
    report_width: int = 480
    """Pixels across each report view."""
    report_height: int = 270
    """Pixels down each report view."""
    tls_cert: str = ""
    """PEM certificate chain; with ``tls_key``, gRPC and REST serve TLS only."""
    tls_key: str = ""
    """PEM private key for ``tls_cert``."""
    require_auth: bool = False
    """Require a bearer token even when none exists yet (otherwise a server with no tokens is open on loopback)."""
    grpc_max_message_bytes: int = 8 << 20
    """Largest single gRPC message (upload chunks are 1 MiB)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Settings for pluggable stores and dispatchers that this build does not know about."""

    @property
    def database(self) -> str:
        return self.database_url or f"sqlite:///{Path(self.data_dir).resolve() / 'jobs.sqlite'}"

    @property
    def tls(self) -> bool:
        return bool(self.tls_cert and self.tls_key)

    def job_sandbox(self) -> Sandbox:
        """What each job process is confined to, as these settings ask (``sandbox.effective`` trims it to what
        the machine allows)."""
        return Sandbox(
            memory_mb=self.job_memory_limit_mb or memory_share_mb(self.workers),
            cpu_s=self.job_cpu_limit_s or cpu_budget_s(self.job_timeout_s, self.threads_per_job()),
            file_size_mb=self.job_file_size_mb,
            open_files=self.job_open_files,
            network=self.job_sandbox_network,
            user=self.job_sandbox_user,
            memory_cgroup=self.job_memory_cgroup,
        )

    def threads_per_job(self) -> int:
        return self.worker_threads or max(1, (os.cpu_count() or 1) // max(1, self.workers))

    @classmethod
    def from_env(cls, **overrides: Any) -> ServerConfig:
        """Defaults, then ``NBVH_SERVER_*`` environment variables, then ``overrides`` (the CLI's flags)."""
        config = settings.from_env(cls, ENV_PREFIX, overrides)
        config.data_dir = Path(config.data_dir)
        return config
