"""Prometheus metrics of one server (its own registry, so several servers can live in one test process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 300, 1800)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.submitted = Counter(
            "nbvh_jobs_submitted",
            "Jobs accepted, by whether the bundle came from the cache "
            "(true), will come from an identical job in flight (following) or is trained (false)",
            ["cached"],
            registry=r,
        )
        self.rejected = Counter("nbvh_uploads_rejected", "Uploads refused, by reason code", ["code"], registry=r)
        self.finished = Counter("nbvh_jobs_finished", "Jobs that reached a terminal state", ["state"], registry=r)
        self.running = Gauge("nbvh_jobs_running", "Jobs whose worker process is running", registry=r)
        self.queue_depth = Gauge("nbvh_queue_depth", "Jobs waiting for a worker slot", registry=r)
        self.upload_bytes = Counter("nbvh_upload_bytes", "Asset bytes received", registry=r)
        self.download_bytes = Counter("nbvh_download_bytes", "Bundle bytes sent", registry=r)
        self.submit_to_start = Histogram(
            "nbvh_submit_to_start_seconds", "From acknowledgement to worker start", buckets=LATENCY_BUCKETS, registry=r
        )
        self.requests = Counter(
            "nbvh_requests", "API calls, by surface, method and outcome", ["surface", "method", "code"], registry=r
        )
        self.rate_limited = Counter(
            "nbvh_rate_limited",
            "API calls refused by a tenant's rate limit, by limit (requests, submissions) and surface",
            ["limit", "surface"],
            registry=r,
        )
        self.rate_limit_fallbacks = Counter(
            "nbvh_rate_limit_fallbacks",
            "Times Redis was unreachable for a rate-limit check, so this replica limited on its own for a while",
            registry=r,
        )
        self.webhook_attempts = Counter(
            "nbvh_webhook_attempts",
            "Webhook delivery attempts, by outcome (delivered, retry: failed and rescheduled, failed: out of attempts)",
            ["outcome"],
            registry=r,
        )
        self.staging_swept = Counter(
            "nbvh_staging_runs_swept",
            "Runs whose leftover staging objects the staging sweep deleted (distributed mode)",
            registry=r,
        )

    def observe_event(self, event) -> None:
        """Count a job's terminal event (every path that ends a job writes exactly one)."""
        from nbvh.proto.nbvh.v1 import service_pb2 as pb

        state = {pb.EVENT_DONE: "SUCCEEDED", pb.EVENT_FAILED: "FAILED", pb.EVENT_CANCELLED: "CANCELLED"}
        if event is not None and event.type in state:
            self.finished.labels(state=state[event.type]).inc()

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
