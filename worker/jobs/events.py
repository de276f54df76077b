"""The job process -> parent channel: one JSON object per line on a file descriptor of its own.

stdout/stderr stay free for libraries that print; the parent reads only this descriptor, so nothing a
dependency writes can be mistaken for an event. The channel is private to ``runner`` (which writes it) and
``process`` (which reads it and speaks the typed ``RunEvent`` of worker.proto from there on). Line kinds
(``"type"``):

* ``stage``    ``{"stage": "importing" | "building_bvh" | "training" | "exporting" | "evaluating", "message"}``
* ``progress`` ``{"step", "steps", "losses", "nodes", "lod", "elapsed_s", "eta_s"}``
* ``done``     ``{"bundle": path, "summary": {...}, "report": path, "images": [paths]}``
* ``failed``   ``{"code", "message"}``: the job cannot succeed (bad input, bad spec); not retried.
"""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any

from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.worker import StageEntered

STAGE, PROGRESS, DONE, FAILED = "stage", "progress", "done", "failed"
STAGES = {
    "importing": pb.STAGE_IMPORTING,
    "building_bvh": pb.STAGE_BUILDING_BVH,
    "training": pb.STAGE_TRAINING,
    "exporting": pb.STAGE_EXPORTING,
    "evaluating": pb.STAGE_EVALUATING,
}
"""The pipeline's stage names -> the API's stages. Any other name is a step inside the current stage."""


class EventWriter:
    """Writes event lines to ``fd``; progress lines are rate-limited so a fast job does not flood the store."""

    def __init__(self, fd: int, min_progress_interval_s: float = 0.5):
        self._file = os.fdopen(fd, "w", buffering=1, encoding="utf-8", closefd=True)
        self._lock = threading.Lock()
        self._interval = min_progress_interval_s
        self._last_progress = 0.0

    def emit(self, kind: str, **fields: Any) -> None:
        if kind == PROGRESS:
            now = time.monotonic()
            final = fields.get("step", 0) >= fields.get("steps", 1)
            if now - self._last_progress < self._interval and not final:
                return
            self._last_progress = now
        with self._lock:
            self._file.write(json.dumps({"type": kind, **fields}, separators=(",", ":")) + "\n")
            self._file.flush()

    def close(self) -> None:
        self._file.close()


def parse_event_line(line: str) -> dict[str, Any] | None:
    """The event on one line, or None for a line that is not one (a partial line from a killed process)."""
    try:
        event = json.loads(line)
    except ValueError:
        return None
    return event if isinstance(event, dict) and isinstance(event.get("type"), str) else None


def stage_of(line: dict[str, Any]) -> StageEntered:
    """A ``stage`` line as the contract's event."""
    name = str(line.get("stage", ""))
    return StageEntered(stage=STAGES.get(name, pb.STAGE_UNSPECIFIED), message=str(line.get("message") or name))


def progress_of(line: dict[str, Any]) -> pb.TrainingProgress:
    """A ``progress`` line as the contract's event."""
    report = pb.TrainingProgress(
        step=int(line.get("step", 0)),
        total_steps=int(line.get("steps", 0)),
        nodes=int(line.get("nodes", 0)),
        lod=int(line.get("lod", 0)),
        elapsed_seconds=float(line.get("elapsed_s", 0.0)),
        eta_seconds=float(line.get("eta_s", 0.0)),
    )
    for name, value in (line.get("losses") or {}).items():
        report.losses[name] = float(value)
    return report
