"""Run one compression job in this process: unpack the upload, compress, write the report, report events.

The dispatcher starts ``nbvh-worker run-job JOB_DIR --events-fd N`` per job, so a crash, an out-of-memory kill
or a cancel ends this process only. ``JOB_DIR/job.json`` says what to do (:class:`JobFiles`); results go to
``JOB_DIR/out/``. Exit status: 0 done, 2 the job failed for a reason retrying cannot fix (its ``failed`` event
says why), anything else a crash the dispatcher may retry.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import sys
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

from google.protobuf import json_format

from nbvh.proto import scene_mode
from nbvh.proto.job_spec import SpecError
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.worker import (
    BUNDLE_NAME,
    PREVIEW_NAME,
    REPORT_NAME,
    REPORT_VIEW_HEIGHT,
    REPORT_VIEW_WIDTH,
    report_view_names,
)
from nbvh.worker.jobs import sandbox
from nbvh.worker.jobs.events import DONE, FAILED, PROGRESS, STAGE, EventWriter
from nbvh.worker.jobs.spec import spec_to_config, spec_to_import_options

EXIT_DONE, EXIT_JOB_FAILED, EXIT_ORPHANED = 0, 2, 3
SCENE_PACKAGE_NAME = "scene.zip"
"""A scene job's package in the job's out/ folder; it travels in the bundle's result slot."""


@dataclass
class JobFiles:
    """The contents of ``job.json``, written by the dispatcher."""

    job_id: str
    """The service's job id (for log lines only)."""
    upload: str
    """Path of the uploaded file (a single asset or a .zip)."""
    filename: str
    """The name the client uploaded it under; its extension says what it is."""
    spec_json: str
    """The JobSpec as proto JSON."""
    root_file: str = ""
    """For a .zip: the asset file inside it (empty: the only asset file in the archive)."""
    threads: int = 0
    """CPU threads for training and ray tracing (0: all)."""
    preview: bool = True
    """Render reference | neural | error after training (adds an import and two small renders)."""
    report_views: int = 0
    """Frame-filling views of the quality report (0: none): each the reference, the bundle, its FLIP map, the
    original decimated to the bundle's bytes and its FLIP map (``nbvh-worker eval``'s renders and names)."""
    report_width: int = REPORT_VIEW_WIDTH
    """Pixels across each report view."""
    report_height: int = REPORT_VIEW_HEIGHT
    """Pixels down each report view."""
    limits: dict = field(default_factory=dict)
    """PackageLimits fields for unpacking the upload (empty: the defaults)."""
    sandbox: dict = field(default_factory=dict)
    """``sandbox.Sandbox`` fields: what the job process confines itself to before it reads the upload (empty:
    nothing)."""

    def save(self, job_dir: Path) -> None:
        (job_dir / "job.json").write_text(json.dumps(asdict(self), indent=2))

    @classmethod
    def load(cls, job_dir: Path) -> JobFiles:
        return cls(**json.loads((job_dir / "job.json").read_text()))


REPORT_HELD_OUT_RAYS = 1 << 12
"""Held-out rays of the report's geometric metrics (the eval's default is 8x more; the training's own validation
already measures these)."""
LOG_NAME = "worker.log"
LOG_TAIL_BYTES = 4000


def log_tail(job_dir: Path, limit: int = LOG_TAIL_BYTES) -> str:
    """The end of a job's worker log: what a crash report shows of it."""
    path = job_dir / LOG_NAME
    try:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - limit))
            return f.read().decode("utf-8", "replace").strip()
    except OSError:
        return "(no worker log)"


PARENT_PID_VARIABLE = "NBVH_PARENT_PID"
"""Set by whoever starts ``run-job`` to its own pid, so the job process can tell that it was orphaned at birth."""


def die_with_parent() -> None:
    """Linux: SIGKILL this process when the process that started it dies, so a killed server or worker leaves no
    orphan training a job that will run again elsewhere. A parent that died before the request took effect shows
    as a changed parent pid: exit then."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        return
    expected = os.environ.get(PARENT_PID_VARIABLE, "")
    if expected.isdigit() and os.getppid() != int(expected):
        os._exit(EXIT_ORPHANED)


def run_job(job_dir: Path, events: EventWriter) -> int:
    from nbvh.worker.intake import AssetError, PackageLimits, sniff_asset, unpack_upload

    job = JobFiles.load(job_dir)
    out = job_dir / "out"
    shutil.rmtree(out, ignore_errors=True)  # a retried attempt starts clean
    out.mkdir(parents=True)
    try:
        spec = json_format.Parse(job.spec_json, pb.JobSpec())
        config = spec_to_config(spec, threads=job.threads)
        options = spec_to_import_options(spec)
        events.emit(STAGE, stage="importing", message=f"unpacking {job.filename}")
        package_dir = job_dir / "asset"
        shutil.rmtree(package_dir, ignore_errors=True)
        unpacked = unpack_upload(
            Path(job.upload), job.filename, package_dir, root_file=job.root_file, limits=PackageLimits(**job.limits)
        )
        sniff_asset(unpacked.entry)
    except SpecError as exc:
        events.emit(FAILED, code="INVALID_SPEC", message=str(exc))
        return EXIT_JOB_FAILED
    except AssetError as exc:
        _asset_failed(events, exc, job, job_dir)
        return EXIT_JOB_FAILED

    if spec.dry_run:
        return _dry_run(job, job_dir, unpacked, options, events)

    from nbvh.worker.engine.pipeline import compress_asset

    def on_progress(p) -> None:
        events.emit(
            PROGRESS,
            step=p.step,
            steps=p.steps,
            losses=p.losses,
            nodes=p.nodes,
            lod=p.lod,
            elapsed_s=p.elapsed_s,
            eta_s=p.eta_s,
        )

    if scene_mode.mode_word(spec.scene_mode) == "per-prototype":
        return _scene_job(job, job_dir, unpacked, config, options, events, on_progress)

    bundle = out / BUNDLE_NAME
    try:
        result = compress_asset(
            unpacked.entry,
            bundle,
            config,
            progress=on_progress,
            stage=lambda name: events.emit(STAGE, stage=name.split(" ")[0], message=name),
            asset_root=unpacked.root,
            options=options,
        )
    except AssetError as exc:
        _asset_failed(events, exc, job, job_dir)
        return EXIT_JOB_FAILED
    summary = result.summary()
    summary["bundle"] = BUNDLE_NAME
    images = []
    if job.preview:
        images.append(
            str(_write_preview(unpacked, options, bundle, out / PREVIEW_NAME, result.import_report.up_axis, summary))
        )
    if job.report_views:
        events.emit(STAGE, stage="evaluating", message=f"report: {job.report_views} views against decimation")
        images += [str(p) for p in _write_report_views(job, unpacked, options, bundle, out, summary)]
    report = out / REPORT_NAME
    report.write_text(json.dumps(summary, indent=2, default=str))
    events.emit(DONE, bundle=str(bundle), report=str(report), images=images, summary=summary)
    return EXIT_DONE


def _write_report_views(job: JobFiles, unpacked, options, bundle: Path, out: Path, summary: dict) -> list[Path]:
    """The quality report's views (``report_view_names``), rendered by the eval of ``nbvh-worker eval`` with its
    decimation baseline at the bundle's bytes; their scores go into the summary as ``report_views``."""
    from nbvh.worker.fidelity.report import EvalConfig, evaluate_bundle

    config = EvalConfig(
        views=job.report_views, width=job.report_width, height=job.report_height, held_out_rays=REPORT_HELD_OUT_RAYS
    )
    work = out / "report_views"
    report = evaluate_bundle(bundle, unpacked.entry, work, config, asset_root=unpacked.root, options=options)
    summary["report_views"] = {
        "views": job.report_views,
        "width": job.report_width,
        "height": job.report_height,
        "framing": report["framing"],
        "mean": report["mean"],
        "sizes": report["sizes"],
        "decimation": {k: report["decimation"][k] for k in ("triangles", "runtime_bytes", "texture_halvings")},
    }
    kept = []
    for name in report_view_names(job.report_views):  # flat names beside the bundle: the result files' names
        if (work / name).is_file():
            kept.append((work / name).rename(out / name))
    return kept


def _scene_job(job: JobFiles, job_dir: Path, unpacked, config, options, events: EventWriter, on_progress) -> int:
    """SceneMode PER_PROTOTYPE: a scene package (worker/scene/job.py) as the job's result, in the bundle's slot."""
    from nbvh.worker.assets import AssetError
    from nbvh.worker.scene.job import compress_scene

    package = job_dir / "out" / SCENE_PACKAGE_NAME
    try:
        result = compress_scene(
            unpacked.entry,
            package,
            config,
            asset_root=unpacked.root,
            options=options,
            progress=on_progress,
            stage=lambda name: events.emit(STAGE, stage=name.split(" ")[0], message=name),
        )
    except AssetError as exc:
        _asset_failed(events, exc, job, job_dir)
        return EXIT_JOB_FAILED
    summary = _tenant_values(result.summary(), job_dir)
    summary["package"] = SCENE_PACKAGE_NAME
    report = job_dir / "out" / REPORT_NAME
    report.write_text(json.dumps(summary, indent=2, default=str))
    events.emit(DONE, bundle=str(package), report=str(report), images=[], summary=summary)
    return EXIT_DONE


def _dry_run(job: JobFiles, job_dir: Path, unpacked, options, events: EventWriter) -> int:
    """Import only: the report a compression job would have started from, as its metrics.json."""
    from nbvh.worker.assets import AssetError, load_asset

    events.emit(STAGE, stage="importing", message=f"importing {unpacked.entry.name} (dry run)")
    try:
        imported = load_asset(unpacked.entry, asset_root=unpacked.root, options=options)
    except AssetError as exc:
        _asset_failed(events, exc, job, job_dir)
        return EXIT_JOB_FAILED
    # The job id makes the file, so its blob, this job's alone: deleting the job may delete it (core._drop_blobs).
    summary = {"dry_run": True, "job": job.job_id, "import_report": _tenant_values(imported.summary(), job_dir)}
    report = job_dir / "out" / REPORT_NAME
    report.write_text(json.dumps(summary, indent=2))
    events.emit(DONE, bundle="", report=str(report), images=[], summary=summary, dry_run=True)
    return EXIT_DONE


def _asset_failed(events: EventWriter, exc: Exception, job: JobFiles, job_dir: Path) -> None:
    """The ``failed`` event of an importer's error; one caused by a sandbox limit (an importer that wraps every
    exception, a ``MemoryError`` too) says which limit rather than blaming the asset's bytes."""
    exhausted = sandbox.limit_of_exception(exc, sandbox.Sandbox.from_json(job.sandbox))
    if exhausted:
        events.emit(FAILED, code=sandbox.RESOURCE_EXHAUSTED, message=exhausted)
    else:
        code, message = getattr(exc, "code", "corrupt"), getattr(exc, "message", str(exc))
        events.emit(FAILED, code=f"ASSET_{code.upper()}", message=_tenant_view(message, job_dir))


def _tenant_values(value, job_dir: Path):
    """``value`` (JSON data) with every string in it as :func:`_tenant_view` shows it."""
    if isinstance(value, str):
        return _tenant_view(value, job_dir)
    if isinstance(value, dict):
        return {k: _tenant_values(v, job_dir) for k, v in value.items()}
    if isinstance(value, list):
        return [_tenant_values(v, job_dir) for v in value]
    return value


def _tenant_view(message: str, job_dir: Path) -> str:
    """The message as the uploader should read it: paths inside the unpacked package relative to it, and no
    other path of the worker machine."""
    for folder, shown in ((job_dir / "asset", "<package>"), (job_dir, "<job>"), (Path.cwd(), "<worker>")):
        for form in {str(folder), str(folder.resolve())}:
            message = message.replace(form + os.sep, shown + "/").replace(form, shown)
    return message


def _write_preview(unpacked, options, bundle: Path, png: Path, up_axis: str, summary: dict) -> Path:
    from nbvh.client.query import NeuralBVH
    from nbvh.worker.assets import load_asset
    from nbvh.worker.fidelity.preview import render_comparison
    from nbvh.worker.oracle import EmbreeOracle

    scene = load_asset(unpacked.entry, asset_root=unpacked.root, options=options).scene
    summary["preview"] = render_comparison(
        NeuralBVH.open(bundle), EmbreeOracle(scene), scene.bounds(), png, up_axis=up_axis
    )
    return png


def main(job_dir: Path, events_fd: int) -> int:
    die_with_parent()
    job_dir = Path(job_dir).resolve()  # the sandbox changes into it: a relative path would name nothing after
    events = EventWriter(events_fd)
    limits = sandbox.Sandbox()
    try:
        limits = sandbox.Sandbox.from_json(JobFiles.load(job_dir).sandbox)
        sandbox.enter(limits, job_dir)
        return run_job(job_dir, events)
    except Exception as exc:  # a bug or an environment failure: report it, exit non-zero so the dispatcher may retry
        exhausted = sandbox.limit_of_exception(exc, limits)
        if exhausted:  # the job is too large for its limits: running it again would end the same way
            traceback.print_exc(file=sys.stderr)
            events.emit(FAILED, code=sandbox.RESOURCE_EXHAUSTED, message=exhausted)
            return EXIT_JOB_FAILED
        traceback.print_exc(file=sys.stderr)
        raise
    finally:
        events.close()
