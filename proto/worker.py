"""How the worker contract (``proto/nbvh/v1/worker.proto``) travels between server replicas and distributed workers.

Both ends import this module, so the names and encodings below exist once:

* **Task**: Celery task :data:`TASK_NAME` on queue ``gpu`` or ``cpu`` (:data:`QUEUES`), one argument: the
  :class:`RunTask` as its proto3 JSON mapping with the field names of the .proto file (Celery's JSON serializer
  carries a dict; ``nbvh:`` keys and the message stay readable with ``redis-cli``).
* **Run keys** (strings): ``nbvh:run:<job>`` the job's current run id, set by the dispatcher and only ever moved
  to a later run; ``nbvh:claim:<run>`` the worker holding the run (its name, with a TTL refreshed every
  heartbeat), :data:`CLAIM_DONE` once the run ended, kept so that a duplicate delivery is dropped;
  ``nbvh:cancel:<run>`` present when the service asks the worker to stop the run.
* **Events**: the stream :data:`EVENTS_STREAM`, one entry per :class:`RunEvent`: the binary message in field
  ``event``, and its ``job_id``, ``run_id`` and ``worker`` as plain fields for tools that scan the stream without
  decoding it (``bench/service.py``, ``redis-cli XRANGE``). Readers trust only the message.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from google.protobuf import json_format

try:
    from nbvh.proto.nbvh.v1.worker_pb2 import (  # noqa: F401
        STOP_CANCEL,
        STOP_REASON_UNSPECIFIED,
        STOP_SHUTDOWN,
        STOP_SUPERSEDED,
        STOP_TIMEOUT,
        ResultFile,
        RunCrashed,
        RunEvent,
        RunFailed,
        RunStarted,
        RunStopped,
        RunSucceeded,
        RunTask,
        StageEntered,
        StopReason,
        UnpackLimits,
    )
except ImportError as exc:  # pragma: no cover - only on a tree that was never built
    raise ImportError("nbvh.proto was not generated: run `pip install -e .` or `python setup.py protos`") from exc

TASK_NAME = "nbvh.run_job"
QUEUES = ("gpu", "cpu")
"""Celery queues, one per hardware class; a worker consumes the ones its machine serves."""
EVENTS_STREAM = "nbvh:events"
CLAIM_DONE = "done"
"""The value a claim keeps after its run ended."""

BUNDLE_NAME, REPORT_NAME, PREVIEW_NAME = "bundle.nbvh", "metrics.json", "preview.png"
RESULT_NAMES = (BUNDLE_NAME, REPORT_NAME, PREVIEW_NAME)
"""The result files every run may have, by the names the task's ``result_urls`` and the job's report use."""
REPORT_VIEW_PANELS = ("reference", "nbvh", "nbvh_flip", "decimated", "decimated_flip")
"""What each report view is rendered as (``nbvh-worker eval``'s file names: view00_nbvh_flip.png, ...)."""
REPORT_VIEW_WIDTH, REPORT_VIEW_HEIGHT = 480, 270
"""Pixels of a report view when the task does not say."""


def report_view_names(views: int) -> tuple[str, ...]:
    """The result files of ``views`` report views, ``view00_reference.png`` first."""
    return tuple(f"view{i:02d}_{panel}.png" for i in range(views) for panel in REPORT_VIEW_PANELS)


def result_names(report_views: int) -> tuple[str, ...]:
    """Every result file a run with ``report_views`` report views may have."""
    return RESULT_NAMES + report_view_names(report_views)


OUTCOMES = ("done", "failed", "stopped", "crashed")
"""The ``RunEvent.kind`` values that end a run."""


def run_key(job_id: str) -> str:
    return f"nbvh:run:{job_id}"


def claim_key(run_id: str) -> str:
    return f"nbvh:claim:{run_id}"


def cancel_key(run_id: str) -> str:
    return f"nbvh:cancel:{run_id}"


def task_message(task: RunTask) -> dict[str, Any]:
    """The Celery argument of ``task``."""
    return json_format.MessageToDict(task, preserving_proto_field_name=True)


def task_from_message(message: Mapping[str, Any]) -> RunTask:
    """The task a Celery argument carries. Unknown fields are an error: a server newer than this worker would
    otherwise have parts of its task silently dropped."""
    return json_format.ParseDict(message, RunTask())


def event_entry(event: RunEvent) -> dict[str, bytes]:
    """The stream entry of ``event``."""
    return {
        "event": event.SerializeToString(),
        "job_id": event.job_id.encode(),
        "run_id": event.run_id.encode(),
        "worker": event.worker.encode(),
    }


def event_from_entry(fields: Mapping[bytes, bytes]) -> RunEvent:
    """The event of a stream entry; ``google.protobuf.message.DecodeError`` or ``KeyError`` for one that holds none."""
    return RunEvent.FromString(fields[b"event"])


def kind(event: RunEvent) -> str:
    """Which event it is: ``started``, ``stage``, ``progress`` or one of :data:`OUTCOMES` ("" when unset)."""
    return event.WhichOneof("kind") or ""
