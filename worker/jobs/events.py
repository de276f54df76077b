"""The runner -> dispatcher channel: one JSON object per line on a file descriptor of its own.

stdout/stderr stay free for libraries that print; the dispatcher reads only this descriptor, so nothing a
dependency writes can be mistaken for an event. Line kinds (``"type"``):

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

STAGE, PROGRESS, DONE, FAILED = "stage", "progress", "done", "failed"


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
