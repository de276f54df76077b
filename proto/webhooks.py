"""The webhook event types: the names a subscription asks for and a delivery's ``type`` carries (part of the API,
so here beside the protos), and the job events each stands for."""

from __future__ import annotations

from nbvh.proto.nbvh.v1 import service_pb2 as pb

EVENT_TYPES = {
    pb.EVENT_DONE: "job.succeeded",
    pb.EVENT_FAILED: "job.failed",
    pb.EVENT_CANCELLED: "job.cancelled",
    pb.EVENT_PROGRESS: "job.progress",
}
"""Job events a subscription can ask for, by their webhook type."""

WEBHOOK_EVENT_NAMES = tuple(EVENT_TYPES.values())
"""Every webhook type, in the order above (the CLIs' choices)."""

DEFAULT_EVENTS = ("job.cancelled", "job.failed", "job.succeeded")
"""What a subscription that names no events gets: every ending, no progress."""
