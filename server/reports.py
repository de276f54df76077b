"""Per-job reports (the compression summary as JSON plus preview images), kept in the blob store and indexed by
a small JSON file per job so that retention and the API find them without a schema of their own."""
from __future__ import annotations

import json
import mimetypes
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from nbvh.server.store.blobs import LocalBlobStore


@dataclass
class StoredReport:
    metrics_json: str
    images: list[tuple[str, str, bytes]]
    """(name, media type, bytes)."""


class ReportStore:
    def __init__(self, blobs: LocalBlobStore, index_dir: Path):
        self.blobs = blobs
        self.index_dir = Path(index_dir)
        self.index_dir.mkdir(parents=True, exist_ok=True)

    def _index(self, job_id: str) -> Path:
        return self.index_dir / f"{job_id}.json"

    def save(self, job_id: str, metrics: Path, images: list[Path]) -> None:
        entry = {"metrics": self.blobs.put_file(metrics),
                 "images": {p.name: self.blobs.put_file(p) for p in images if p.is_file()}}
        tmp = self._index(job_id).with_suffix(".tmp")
        tmp.write_text(json.dumps(entry))
        tmp.replace(self._index(job_id))

    def copy(self, source_job: str, job_id: str) -> None:
        """A cached job shares its report with the job that built the bundle."""
        if self._index(source_job).is_file():
            self._index(job_id).write_text(self._index(source_job).read_text())

    def load(self, job_id: str, with_images: bool = True) -> Optional[StoredReport]:
        try:
            entry = json.loads(self._index(job_id).read_text())
        except FileNotFoundError:
            return None
        with self.blobs.open(entry["metrics"]) as f:
            metrics = f.read().decode()
        images = []
        if with_images:
            for name, digest in entry["images"].items():
                with self.blobs.open(digest) as f:
                    images.append((name, mimetypes.guess_type(name)[0] or "application/octet-stream", f.read()))
        return StoredReport(metrics, images)

    def image(self, job_id: str, name: str) -> Optional[tuple[str, bytes]]:
        report = self.load(job_id)
        for image_name, media_type, data in (report.images if report else []):
            if image_name == name:
                return media_type, data
        return None

    def delete(self, job_id: str) -> None:
        self._index(job_id).unlink(missing_ok=True)

    def referenced_blobs(self) -> set[str]:
        digests: set[str] = set()
        for index in self.index_dir.glob("*.json"):
            entry = json.loads(index.read_text())
            digests.add(entry["metrics"])
            digests.update(entry["images"].values())
        return digests
