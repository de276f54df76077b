"""The Celery application shared by the dispatcher (which sends ``nbvh.run_job``) and ``nbvh-worker serve``.

The task's name, queues and argument (a ``RunTask``) are the worker contract's (``nbvh.proto.worker``).
Delivery guarantees come from the broker settings and from the run/claim protocol in ``remote``: late
acknowledgement (a message is acked only after its job ended), one message prefetched per worker, requeue when
the worker process is lost, and a visibility timeout above the longest job so Redis never redelivers a message
whose job is still running. A redelivery that arrives anyway is dropped by the run check.
"""

from __future__ import annotations

from celery import Celery

from nbvh.proto.worker import QUEUES, TASK_NAME

VISIBILITY_TIMEOUT_S = 8 * 3600
"""Above the service's default job timeout (6 h)."""

_settings = None


def make_app(broker_url: str) -> Celery:
    app = Celery("nbvh", broker=broker_url)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        task_default_queue="cpu",
        broker_transport_options={"visibility_timeout": VISIBILITY_TIMEOUT_S},
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,  # ride out Redis restarts
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
    )

    @app.task(name=TASK_NAME)
    def run_job(message: dict) -> str:
        from nbvh.proto.worker import task_from_message
        from nbvh.worker.jobs.remote import execute

        assert _settings is not None, "serve() sets the settings before the worker takes a task"
        return execute(task_from_message(message), _settings)

    return app


def serve(settings) -> None:
    """Consume the queues until SIGTERM (warm shutdown: the running job finishes first)."""
    global _settings
    _settings = settings
    import logging

    # httpx logs every request URL at INFO, and presigned URLs are credentials: keep them out of worker logs.
    for noisy in ("httpx", "httpcore"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    settings.scratch_dir.mkdir(parents=True, exist_ok=True)
    from nbvh.worker.jobs.sandbox import effective

    effective(settings.job_sandbox(3600.0), settings.scratch_dir)  # what the machine refuses is logged now
    if settings.warm_runner:
        from nbvh.worker.jobs.warm import shared_runner

        shared_runner()  # the fork server imports torch and the engine now, not during the first job
    app = make_app(settings.broker_url)
    queues = [q.strip() for q in settings.queues.split(",") if q.strip()]
    unknown = set(queues) - set(QUEUES)
    if unknown:
        raise ValueError(f"unknown queue(s) {', '.join(sorted(unknown))}; use {', '.join(QUEUES)}")
    app.worker_main(
        [
            "worker",
            "--pool=solo",
            "--concurrency=1",
            "-Q",
            ",".join(queues),
            "-n",
            f"nbvh@{settings.name}",
            "--loglevel=INFO",
            "--without-gossip",
            "--without-mingle",
        ]
    )
