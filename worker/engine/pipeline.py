"""The compression job: import -> full BVH -> Embree oracle -> training -> bundle -> accuracy on held-out rays."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf import json_format

from nbvh.client.digest import file_sha256
from nbvh.client.query import NeuralBVH
from nbvh.proto.manifest import Quality
from nbvh.worker.assets import ImportedAsset, ImportOptions, ImportReport, load_asset
from nbvh.worker.bvh import BVHConfig, build_bvh
from nbvh.worker.engine.config import CompressConfig
from nbvh.worker.engine.evaluate import AccuracyReport, compare, held_out_rays
from nbvh.worker.engine.export_bundle import export_bundle
from nbvh.worker.engine.trainer import ProgressCallback, train_nbvh
from nbvh.worker.oracle import EmbreeOracle

StageCallback = Callable[[str], None]
"""Called with "importing", "building_bvh", "training", "exporting", "evaluating" as the job advances."""


@dataclass
class CompressResult:
    bundle_path: Path
    bundle_bytes: int
    original_bytes: int
    triangles: int
    full_bvh_nodes: int
    cut_nodes: int
    import_report: ImportReport
    timings: dict[str, float] = field(default_factory=dict)
    accuracy: list[AccuracyReport] = field(default_factory=list)
    quality: Quality | None = None
    """Validation-render quality (FLIP etc.) and which limit stopped training."""
    flip_checks: list[tuple[int, float]] = field(default_factory=list)
    """(step, validation FLIP) of every --target-flip check."""
    config: CompressConfig | None = None
    """The configuration actually trained (after fitting a byte budget)."""

    @property
    def ratio(self) -> float:
        return self.original_bytes / max(1, self.bundle_bytes)

    def summary(self) -> dict:
        return {
            "bundle": str(self.bundle_path),
            "bundle_bytes": self.bundle_bytes,
            "original_bytes": self.original_bytes,
            "ratio": round(self.ratio, 2),
            "triangles": self.triangles,
            "full_bvh_nodes": self.full_bvh_nodes,
            "cut_nodes": self.cut_nodes,
            "timings_s": {k: round(v, 3) for k, v in self.timings.items()},
            "accuracy": [a.__dict__ for a in self.accuracy],
            "quality": json_format.MessageToDict(self.quality, preserving_proto_field_name=True)
            if self.quality
            else None,
            "flip_checks": self.flip_checks,
            "table_log2": self.config.model.grid.log2_table_size if self.config else None,
        }


def compress_asset(
    asset: str | os.PathLike,
    out: str | os.PathLike,
    config: CompressConfig,
    progress: ProgressCallback | None = None,
    stage: StageCallback | None = None,
    asset_root: str | os.PathLike | None = None,
    options: ImportOptions | None = None,
    imported: ImportedAsset | None = None,
) -> CompressResult:
    """``asset_root``: the folder every file the asset references must stay inside (default: the entry file's
    folder). ``options``: what the import reads (variant selections). ``config.targets`` may ask for a byte budget
    and/or a FLIP target. ``imported``: the scene to train instead of importing ``asset`` (a scene job's prototype,
    worker/scene/job.py); ``asset`` still names the source in the manifest."""
    from nbvh.worker.engine.budget import fit_to_budget, predicted_bytes
    from nbvh.worker.fidelity.render import framing_points
    from nbvh.worker.fidelity.validation import ValidationRenders

    stage = stage or (lambda _name: None)
    targets = config.targets
    budget_note = ""
    if targets.max_bytes:  # fail fast, before the import, when no bundle can be that small
        fit_to_budget(config, targets.max_bytes)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    stage("importing")
    options = options or ImportOptions()
    imported = imported or load_asset(asset, asset_root=asset_root, options=options)
    scene, report = imported.scene, imported.report
    timings["import"] = time.perf_counter() - t

    t = time.perf_counter()
    stage("building_bvh")
    bvh = build_bvh(scene.positions, scene.triangles, BVHConfig(threads=config.train.threads))
    timings["bvh"] = time.perf_counter() - t

    oracle = EmbreeOracle(scene, threads=config.train.threads)
    original = scene.in_memory_bytes(bvh.node_count)
    source: dict[str, Any] = {
        "name": Path(asset).name,
        "sha256": file_sha256(asset),
        "format": report.format,
        "triangles": scene.triangle_count,
        "vertices": scene.vertex_count,
        "full_bvh_nodes": bvh.node_count,
        "in_memory_bytes": original,
        "meters_per_unit": report.meters_per_unit,
        "up_axis": report.up_axis,
        # A bundle travels: its warnings name files relative to the asset root, never the machine it was made on.
        "import_warnings": portable_warnings(report.warnings, asset, asset_root),
    }
    if options.variants:
        source["variants"] = [str(v) for v in options.variants]
    source["subdivision"] = options.subdivision.mode
    if options.subdivision.mode == "refine":
        source["subdivision_tolerance"] = options.subdivision.tolerance
    if targets.max_bytes:  # now the full BVH's size (the most nodes a cut can have) and the manifest's are known
        choice = fit_to_budget(
            config, targets.max_bytes, full_bvh_nodes=bvh.node_count, source_bytes=len(json.dumps(source))
        )
        config, budget_note = choice.config, choice.reason
    bundle_estimate = predicted_bytes(
        config, min(config.cut.target_nodes, bvh.node_count), source_bytes=len(json.dumps(source))
    )
    if bundle_estimate >= original:  # said in the report, the manifest, the job's message and the CLI summary
        note = (
            f"the asset takes {original:,} B in memory, no more than the ~{bundle_estimate:,} B bundle this "
            "configuration writes: the bundle saves no memory (keep the triangles, or ask for fewer --max-bytes)"
        )
        report.warnings.append(note)
        source["import_warnings"].append(note)
        stage(f"warning: {note}")
    bounds = scene.bounds()
    validation = ValidationRenders(oracle, framing_points(scene.referenced_positions()), report.up_axis, targets)
    checks: list[tuple[int, float]] = []

    def check(step: int, partial) -> bool:
        export_bundle(out, partial, config, source, bounds)
        flip = validation.score(NeuralBVH.open(out, threads=config.train.threads)).flip
        checks.append((step, flip))
        stage(f"training (step {step}: validation FLIP {flip:.4f})")
        return flip <= targets.target_flip

    stage("training")
    trained = train_nbvh(
        scene,
        bvh,
        oracle,
        config,
        progress,
        checkpoint=check if targets.target_flip > 0 else None,
        checkpoint_every=targets.check_every,
    )
    timings["train"] = trained.seconds

    t = time.perf_counter()
    stage("exporting")
    export_bundle(out, trained, config, source, bounds)
    timings["export"] = time.perf_counter() - t

    t = time.perf_counter()
    stage("evaluating")
    runtime = NeuralBVH.open(out, threads=config.train.threads)
    origins, dirs = held_out_rays(bounds, config.train.held_out_rays, config.train.ray_box_scale, config.train.seed)
    diag = float(np.linalg.norm(bounds[1] - bounds[0]))
    accuracy = [compare(runtime, oracle, origins, dirs, diag, lod) for lod in range(runtime.lod_count)]
    metrics = validation.score(runtime)
    if targets.target_flip > 0:
        stopped_by = "target_flip" if metrics.flip <= targets.target_flip else "max_steps"
    else:
        stopped_by = "steps"
    quality = validation.quality(metrics, stopped_by, budget_note)
    timings["evaluate"] = time.perf_counter() - t
    # Same sections; the manifest now carries its accuracy and quality report.
    size = export_bundle(out, trained, config, source, bounds, [a.to_proto() for a in accuracy], quality)
    if targets.max_bytes and size > targets.max_bytes:  # cannot happen unless the overhead margin is wrong
        raise RuntimeError(f"bundle is {size} bytes, over --max-bytes {targets.max_bytes}")
    tree, _ = trained.cut.tree()
    return CompressResult(
        Path(out),
        size,
        original,
        scene.triangle_count,
        bvh.node_count,
        tree.node_count,
        report,
        timings,
        accuracy,
        quality=quality,
        flip_checks=checks,
        config=config,
    )


def portable_warnings(warnings: list[str], asset: str | os.PathLike, asset_root: str | os.PathLike | None) -> list[str]:
    """Import warnings as a bundle or scene manifest stores them: paths relative to the asset root (default: the
    asset's folder), never the machine the job ran on."""
    root = asset_root or Path(asset).parent
    return [_inside(w, root) for w in warnings]


def _inside(message: str, root: str | os.PathLike) -> str:
    """``message`` with the asset root's absolute path (as given and resolved) taken off the paths in it."""
    for form in {os.path.abspath(root), os.path.realpath(root)}:
        message = message.replace(form + os.sep, "")
    return message
