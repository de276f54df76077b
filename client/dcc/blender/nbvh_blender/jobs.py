"""The add-on's job, without Blender: submit an exported asset, follow its events, download the bundle and the
quality report next to the .blend, and trace the preview points, on a background thread whose state the UI polls
(no bpy here: Blender's UI thread only reads ``JobTask.snapshot()`` and asks for ``cancel()``)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Where the whole job's progress bar stands at the start of each phase (fractions of 1).
UPLOAD, QUEUED, TRAIN, FINISH, DOWNLOAD, PREVIEW = 0.02, 0.1, 0.15, 0.85, 0.9, 0.95
STAGE_WORDS = {
    "STAGE_QUEUED": "queued",
    "STAGE_IMPORTING": "importing",
    "STAGE_BUILDING_BVH": "building the BVH",
    "STAGE_TRAINING": "training",
    "STAGE_EXPORTING": "writing the bundle",
    "STAGE_EVALUATING": "rendering the quality report",
}


@dataclass(frozen=True)
class JobOptions:
    """What the panel holds. ``server`` and ``profile`` are resolved as the SDK does (``ClientSettings``): an empty
    server takes the profile's, and the token always comes from the profile (config file) or ``NBVH_TOKEN``, never
    from the .blend."""

    server: str = ""
    profile: str = ""
    preset: str = "fast"
    max_bytes: int = 0
    steps: int = 0
    name: str = ""
    labels: dict[str, str] = field(default_factory=dict)
    preview_resolution: int = 64

    def spec_fields(self) -> dict[str, Any]:
        fields: dict[str, Any] = {"preset": self.preset, "name": self.name, "labels": dict(self.labels)}
        if self.max_bytes:
            fields["max_bytes"] = int(self.max_bytes)
        if self.steps:
            fields["steps"] = int(self.steps)
        return fields


def output_paths(blend_file: str | Path, name: str) -> tuple[Path, Path]:
    """The bundle and the report folder next to the .blend: ``<blend>_<name>.nbvh`` and ``<blend>_<name>_report/``."""
    blend = Path(blend_file)
    stem = f"{blend.stem}_{safe_name(name)}"
    return blend.with_name(stem + ".nbvh"), blend.with_name(stem + "_report")


def safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "selection"


@dataclass
class Snapshot:
    """What the UI shows; a copy, taken under the task's lock."""

    fraction: float = 0.0
    status: str = "starting"
    state: str = "RUNNING"
    """RUNNING, then SUCCEEDED, FAILED or CANCELLED."""
    job_id: str = ""
    error: str = ""
    events: int = 0


class JobTask:
    """One submission on its own thread: ``start()``, then ``snapshot()`` from the UI until its state is not
    RUNNING; ``cancel()`` cancels the job on the server (or stops before submitting). When it SUCCEEDED,
    ``bundle_path``, ``report_dir``, ``report_image`` and ``preview`` (a ``PreviewPoints``) are set."""

    def __init__(self, asset: str | Path, blend_file: str | Path, options: JobOptions, client: Any = None) -> None:
        self.asset = Path(asset)
        self.options = options
        self.bundle_path, self.report_dir = output_paths(blend_file, options.name or self.asset.stem)
        self.report_image: Path | None = None
        self.preview: Any = None
        self.events: list[Any] = []
        self._client = client
        self._lock = threading.Lock()
        self._snap = Snapshot()
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._run, name="nbvh-job", daemon=True)

    # -- the UI's side -------------------------------------------------------------------------------------------
    def start(self) -> JobTask:
        self._thread.start()
        return self

    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(**vars(self._snap))

    @property
    def done(self) -> bool:
        return self.snapshot().state != "RUNNING"

    def join(self, timeout: float | None = None) -> Snapshot:
        self._thread.join(timeout)
        return self.snapshot()

    def cancel(self) -> None:
        """Ask the server to cancel the job (on a short thread of its own: the UI never waits on the network). The
        job's own events then end the task as CANCELLED."""
        self._cancel.set()
        job_id = self.snapshot().job_id
        if job_id:
            threading.Thread(target=self._send_cancel, args=(job_id,), name="nbvh-cancel", daemon=True).start()

    # -- the thread's side ---------------------------------------------------------------------------------------
    def _set(self, **values: Any) -> None:
        with self._lock:
            for k, v in values.items():
                setattr(self._snap, k, v)

    def client(self):
        if self._client is None:
            from nbvh.client.api import Client

            self._client = Client(self.options.server or None, profile=self.options.profile or None)
        return self._client

    def _send_cancel(self, job_id: str) -> None:
        try:
            self.client().cancel(job_id)
        except Exception as exc:  # already finished, or the server went away: the watch reports what happened
            self._set(status=f"cancel: {exc}")

    def _run(self) -> None:
        try:
            self._submit_and_follow()
        except Exception as exc:
            self._set(state="FAILED", error=f"{type(exc).__name__}: {exc}", status=f"failed: {exc}")

    def _submit_and_follow(self) -> None:
        from nbvh.proto.nbvh.v1 import service_pb2 as pb

        client = self.client()
        if self._cancel.is_set():
            self._set(state="CANCELLED", status="cancelled before submitting")
            return

        def uploaded(sent: int, total: int) -> None:
            self._set(fraction=UPLOAD + (QUEUED - UPLOAD) * sent / max(total, 1), status=f"uploading {sent >> 10} KiB")

        self._set(fraction=UPLOAD, status=f"uploading {self.asset.name}")
        job = client.submit(self.asset, on_upload=uploaded, **self.options.spec_fields())
        self._set(job_id=job.id, fraction=QUEUED, status=f"job {job.id[:8]} queued")
        if self._cancel.is_set():  # cancel pressed during the upload
            self._send_cancel(job.id)
        for event in client.watch(job.id):
            self.events.append(event)
            self._set(events=len(self.events), **self._describe(event, pb))
        job = client.get(job.id)
        state = pb.JobState.Name(job.state)
        if state != "SUCCEEDED":
            reason = job.error.message or job.message or state.lower()
            self._set(state=state, status=f"{state.lower()}: {reason}", error=reason)
            return

        def downloaded(got: int, total: int) -> None:
            self._set(fraction=DOWNLOAD + (PREVIEW - DOWNLOAD) * got / max(total, 1), status="downloading the bundle")

        self._set(fraction=FINISH, status="downloading the bundle")
        client.download(job.id, self.bundle_path, on_progress=downloaded)
        report = client.report(job.id)
        self.report_dir.mkdir(parents=True, exist_ok=True)
        (self.report_dir / "metrics.json").write_text(report.metrics_json)
        for image in report.images:
            path = self.report_dir / Path(image.name).name
            path.write_bytes(image.data)
            if self.report_image is None and path.suffix.lower() == ".png":
                self.report_image = path
        self._set(fraction=PREVIEW, status="tracing the preview")
        from .preview_points import trace_preview

        self.preview = trace_preview(self.bundle_path, self.options.preview_resolution)
        self._set(fraction=1.0, state="SUCCEEDED", status=f"done: {len(self.preview.points)} preview points")

    def _describe(self, event: Any, pb: Any) -> dict[str, Any]:
        kind = pb.EventType.Name(event.type)
        if kind == "EVENT_PROGRESS" and event.progress.total_steps:
            p = event.progress
            loss = sum(p.losses.values()) if p.losses else 0.0
            eta = f", {p.eta_seconds:.0f} s left" if p.eta_seconds else ""
            return {
                "fraction": TRAIN + (FINISH - TRAIN) * p.step / p.total_steps,
                "status": f"training step {p.step}/{p.total_steps} (loss {loss:.4g}{eta})",
            }
        if kind == "EVENT_STAGE":
            word = STAGE_WORDS.get(pb.Stage.Name(event.stage), pb.Stage.Name(event.stage).lower())
            return {"status": word + (f": {event.message}" if event.message else "")}
        if kind == "EVENT_CANCELLED":
            return {"status": "cancelling"}
        if kind == "EVENT_RETRY":
            return {"status": f"retrying: {event.message}"}
        return {"status": event.message or kind.removeprefix("EVENT_").lower()}


def wait(task: JobTask, timeout_s: float = 600.0, poll_s: float = 0.1) -> Snapshot:
    """Block until ``task`` ends (scripts and the farm; the UI polls instead)."""
    deadline = time.monotonic() + timeout_s
    while not task.done:
        if time.monotonic() > deadline:
            raise TimeoutError(f"the nbvh job did not end in {timeout_s:.0f} s: {task.snapshot().status}")
        time.sleep(poll_s)
    return task.snapshot()
