"""Per-job reports: the compression summary (metrics.json) and preview images, stored as blobs and listed in the
job record (``Job.report_files``), so any server replica can serve them and retention finds them."""

from __future__ import annotations

import mimetypes
from dataclasses import dataclass
from pathlib import Path

from nbvh.proto.nbvh.v1 import service_pb2 as pb

METRICS_NAME = "metrics.json"


@dataclass
class StoredReport:
    metrics_json: str
    images: list[tuple[str, str, bytes]]
    """(name, media type, bytes)."""


def media_type(name: str) -> str:
    return mimetypes.guess_type(name)[0] or "application/octet-stream"


def store_report_files(blobs, files: list[Path]) -> list[pb.ReportFile]:
    """Put each file in the blob store; the entries to record in the job."""
    out = []
    for path in files:
        if path.is_file():
            digest = blobs.put_file(path)
            out.append(
                pb.ReportFile(name=path.name, media_type=media_type(path.name), sha256=digest, size=path.stat().st_size)
            )
    return out


def load_report(blobs, job: pb.Job, with_images: bool = True) -> StoredReport | None:
    files = {f.name: f for f in job.report_files}
    if METRICS_NAME not in files:
        return None
    metrics = blobs.read_all(files[METRICS_NAME].sha256).decode()
    images = [
        (f.name, f.media_type, blobs.read_all(f.sha256) if with_images else b"")
        for f in job.report_files
        if f.name != METRICS_NAME
    ]
    return StoredReport(metrics, images)


def report_image(blobs, job: pb.Job, name: str) -> tuple[str, bytes] | None:
    for f in job.report_files:
        if f.name == name and name != METRICS_NAME:
            return f.media_type, blobs.read_all(f.sha256)
    return None
