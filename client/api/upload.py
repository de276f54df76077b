"""What both clients send: the JobSpec from keyword arguments, and the asset (a file, or a folder zipped on the
fly) as an UploadHeader followed by chunks."""

from __future__ import annotations

import os
import tempfile
import uuid
import zipfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nbvh.client.digest import file_sha256
from nbvh.proto import scene_mode as scene_modes
from nbvh.proto import subdivision_choice
from nbvh.proto.job_spec import set_fields
from nbvh.proto.nbvh.v1 import service_pb2 as pb

CHUNK_BYTES = 1 << 20
UploadProgress = Callable[[int, int], None]
"""Called with (bytes sent, total bytes)."""


def make_spec(
    spec: pb.JobSpec | None = None,
    *,
    name: str = "",
    labels: dict[str, str] | None = None,
    variants: Sequence[str] = (),
    dry_run: bool = False,
    subdivision: str | None = None,
    subdivision_tolerance: float | None = None,
    scene_mode: str | None = None,
    **knobs: Any,
) -> pb.JobSpec:
    """A JobSpec: ``spec`` (copied) with the given knobs set on top, by JobSpec field name (preset, max_bytes,
    target_flip, lods, nodes, table_log2, steps, seed, device, batch_size, lr_decay_start, grid_precision,
    mlp_precision, point_normals: see service.proto). Enum knobs take their words ("gpu", "int8"); None, and zero
    on a field without presence, leave the field as it is. ``name`` is the display name. ``variants`` (each
    "SET=NAME" or "/Prim/Path{SET=NAME}") are appended to the spec's own, so they win over them. ``dry_run``: import
    only, for the import report (``Client.report``), no bundle. ``subdivision``: "refine" or "cage" (USD
    subdivision surfaces), with ``subdivision_tolerance`` for refinement; None leaves the spec's. ``scene_mode``:
    "flatten" (one bundle, the default) or "per-prototype" (a scene package: ``Client.download`` then writes a
    .zip)."""
    out = pb.JobSpec()
    if spec is not None:
        out.CopyFrom(spec)
    set_fields(out, knobs)
    if name:
        out.display_name = name
    out.labels.update(labels or {})
    out.variants.extend(variants)
    if dry_run:
        out.dry_run = True
    if subdivision is not None:
        if subdivision not in subdivision_choice.MODES:
            raise ValueError(f"subdivision {subdivision!r}: choose one of {', '.join(subdivision_choice.MODES)}")
        out.subdivision = subdivision_choice.MODES[subdivision]
    if subdivision_tolerance is not None:
        out.subdivision_tolerance = subdivision_tolerance
    if scene_mode is not None:
        if scene_mode not in scene_modes.MODES:
            raise ValueError(f"scene_mode {scene_mode!r}: choose one of {', '.join(scene_modes.MODES)}")
        out.scene_mode = scene_modes.MODES[scene_mode]
    return out


@dataclass
class PreparedUpload:
    path: Path
    filename: str
    root_file: str
    size: int
    sha256: str


@contextmanager
def prepare_upload(asset: str | os.PathLike, root_file: str = "") -> Iterator[PreparedUpload]:
    """A file is sent as is; a folder is zipped into a temporary file (``root_file`` names the asset inside)."""
    asset = Path(asset)
    if asset.is_dir():
        if not root_file:
            raise ValueError(f"{asset} is a folder: name the asset file inside it (root_file)")
        if not (asset / root_file).is_file():
            raise ValueError(f"{asset / root_file} does not exist")
        with tempfile.TemporaryDirectory(prefix="nbvh-upload-") as tmp:
            archive = Path(tmp) / f"{asset.name or 'asset'}.zip"
            with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as z:
                for path in sorted(asset.rglob("*")):
                    if path.is_file() and not path.is_symlink():
                        z.write(path, path.relative_to(asset).as_posix())
            yield PreparedUpload(archive, archive.name, root_file, archive.stat().st_size, file_sha256(archive))
        return
    if not asset.is_file():
        raise FileNotFoundError(f"{asset} does not exist")
    yield PreparedUpload(asset, asset.name, root_file, asset.stat().st_size, file_sha256(asset))


def new_request_id() -> str:
    """A submission's request id: a retry that repeats it gets the job the first attempt created."""
    return uuid.uuid4().hex


def request_stream(
    upload: PreparedUpload,
    spec: pb.JobSpec,
    on_progress: UploadProgress | None = None,
    chunk_bytes: int = CHUNK_BYTES,
    request_id: str = "",
) -> Iterator[pb.CreateJobRequest]:
    yield pb.CreateJobRequest(
        header=pb.UploadHeader(
            spec=spec,
            filename=upload.filename,
            root_file=upload.root_file,
            size=upload.size,
            sha256=upload.sha256,
            request_id=request_id,
        )
    )
    sent = 0
    with open(upload.path, "rb") as f:
        while block := f.read(chunk_bytes):
            sent += len(block)
            yield pb.CreateJobRequest(chunk=block)
            if on_progress:
                on_progress(sent, upload.size)
