"""Scene jobs: an asset whose pieces repeat, compressed per prototype into a scene package.

``compress_scene`` imports the asset keeping its instancing (:mod:`nbvh.worker.assets.instancing`), decides for
every prototype whether it becomes a bundle or keeps its triangles and splits the byte budget (:mod:`.budget`),
trains each bundle with the ordinary pipeline on the prototype alone (its own frame, its own budget share), writes
the kept ones as GLB (:mod:`.mesh_file`) and the package: ``scene.nbvh.json`` (nbvh.v1.SceneManifest,
proto/nbvh/v1/scene.proto), ``bundles/``, ``meshes/``; a folder, or a .zip of one when the output ends in .zip."""

from __future__ import annotations

import copy
import os
import re
import shutil
import tempfile
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf import json_format

from nbvh.client.digest import file_sha256
from nbvh.client.query.scene import world_boxes
from nbvh.proto.manifest import Bounds, Vec3
from nbvh.proto.scene import (
    MANIFEST_NAME,
    PACKAGE_VERSION,
    PROTOTYPE_REPRESENTATION_NEURAL,
    PROTOTYPE_REPRESENTATION_TRIANGLES,
    SCENE_SCHEMA,
    SceneInstance,
    SceneManifest,
    ScenePrototype,
    manifest_json,
)
from nbvh.worker.assets import ImportedAsset, ImportOptions, ImportReport
from nbvh.worker.assets.instancing import InstancedAsset, load_instanced
from nbvh.worker.bvh import BVHConfig, build_bvh
from nbvh.worker.engine.config import CompressConfig
from nbvh.worker.engine.export_bundle import PRODUCER
from nbvh.worker.engine.pipeline import CompressResult, StageCallback, compress_asset, portable_warnings
from nbvh.worker.engine.trainer import ProgressCallback
from nbvh.worker.intake.formats import USD_FORMATS

from . import budget
from .mesh_file import write_glb

SCENE_MODES = ("auto", "per-prototype", "flatten")
"""``--scene-mode``: "auto" (per-prototype when the output is a .zip or an existing folder, or when the asset's
instancing repeats triangles and the output is not a .nbvh file; else flatten), "per-prototype" (a scene
package), "flatten" (one bundle over every triangle, as before scenes)."""

PrototypeCallback = Callable[[int, int, str, bool], None]
"""Called with (prototype index, prototypes, name, neural) as each prototype starts."""


def choose_mode(requested: str, asset: InstancedAsset, out: str | os.PathLike) -> tuple[str, str]:
    """The mode a job runs ("per-prototype" or "flatten") and why, for ``--scene-mode requested``."""
    if requested not in SCENE_MODES:
        raise ValueError(f"--scene-mode must be one of {', '.join(SCENE_MODES)}, not {requested!r}")
    bundle_out = Path(out).suffix.lower() == ".nbvh"
    if requested == "per-prototype":
        if bundle_out:
            raise ValueError(f"{out}: a scene package is a folder or a .zip, not a .nbvh bundle")
        return requested, "asked for"
    if requested == "flatten":
        return requested, "asked for"
    counts = asset.instance_counts
    if Path(out).suffix.lower() == ".zip" or Path(out).is_dir():
        return "per-prototype", "the output is a .zip or a folder: a scene package"
    if not asset.repeats_triangles:
        return "flatten", "no prototype is placed more than once"
    why = (
        f"{len(asset.prototypes)} prototypes, {asset.instance_count} instances: {asset.unique_triangles:,} triangles "
        f"stand for {asset.flattened_triangles:,} (the most repeated {int(counts.max())} times)"
    )
    if bundle_out:
        return "flatten", f"{why}, but the output is a .nbvh bundle (give a folder or .zip for a scene package)"
    return "per-prototype", why


@dataclass
class PrototypeOutcome:
    """What the job did with one prototype."""

    name: str
    neural: bool
    file: str
    """Package-relative path of its bundle or mesh."""
    share: budget.Share
    result: CompressResult | None = None
    """The pipeline's result for a bundle; None for kept triangles."""


@dataclass
class SceneResult:
    package: Path
    manifest: SceneManifest
    prototypes: list[PrototypeOutcome]
    import_report: ImportReport
    timings: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        b = self.manifest.budget
        return {
            "package": str(self.package),
            "scene_mode": "per-prototype",
            "prototypes": len(self.prototypes),
            "neural_prototypes": sum(p.neural for p in self.prototypes),
            "instances": len(self.manifest.instances),
            "triangles": self.import_report.triangles,  # the asset's, every instance placed
            "budget": json_format.MessageToDict(b, preserving_proto_field_name=True),
            "timings_s": {k: round(v, 3) for k, v in self.timings.items()},
            "prototype_results": [
                {"name": p.name, "neural": p.neural, "file": p.file, "decision": p.share.reason}
                | ({"summary": p.result.summary()} if p.result else {})
                for p in self.prototypes
            ],
        }


def compress_scene(
    asset: str | os.PathLike,
    out: str | os.PathLike,
    config: CompressConfig,
    *,
    asset_root: str | os.PathLike | None = None,
    options: ImportOptions | None = None,
    instanced: InstancedAsset | None = None,
    progress: ProgressCallback | None = None,
    stage: StageCallback | None = None,
    on_prototype: PrototypeCallback | None = None,
) -> SceneResult:
    """Compress ``asset`` per prototype into the scene package ``out`` (see the module docstring).
    ``config.targets.max_bytes`` is the whole scene's budget; ``instanced``: the asset already imported."""
    stage = stage or (lambda _name: None)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    stage("importing")
    options = options or ImportOptions()
    scene_asset = instanced or load_instanced(asset, asset_root=asset_root, options=options)
    report = scene_asset.report()
    timings["import"] = time.perf_counter() - t

    t = time.perf_counter()
    stage("planning")
    costs = []
    for proto, count in zip(scene_asset.prototypes, scene_asset.instance_counts):
        nodes = build_bvh(proto.scene.positions, proto.scene.triangles, BVHConfig(threads=config.train.threads))
        costs.append(
            budget.PrototypeCost(
                proto.scene.triangle_count, int(count), proto.scene.in_memory_bytes(nodes.node_count), nodes.node_count
            )
        )
    shares = budget.decide(config, costs, config.targets.max_bytes)
    timings["plan"] = time.perf_counter() - t

    out = Path(out)
    zipped = out.suffix.lower() == ".zip"
    work = Path(tempfile.mkdtemp(prefix=".nbvh-scene-", dir=out.parent)) if zipped else _fresh_package_dir(out)
    try:
        outcomes = _write_prototypes(
            asset, work, config, scene_asset, report, shares, asset_root, options, progress, stage, on_prototype
        )
        stage("writing the package")
        manifest = _manifest(asset, asset_root, options, scene_asset, report, costs, outcomes, work, config)
        if report.format in USD_FORMATS:
            from .usd_layer import write_usd_layer  # pxr only for USD assets

            manifest.usd_layer = write_usd_layer(
                manifest, work, Path(asset), out.with_suffix("") if zipped else out
            ).name
        (work / MANIFEST_NAME).write_text(manifest_json(manifest))
        if zipped:
            _zip(work, out)
    finally:
        if zipped:
            shutil.rmtree(work, ignore_errors=True)
    timings["train"] = sum(o.result.timings.get("train", 0.0) for o in outcomes if o.result)
    timings["total"] = (
        sum(timings.values()) - timings["train"] + sum(sum(o.result.timings.values()) for o in outcomes if o.result)
    )
    return SceneResult(out, manifest, outcomes, report, timings)


def _write_prototypes(
    asset, work, config, scene_asset, report, shares, asset_root, options, progress, stage, on_prototype
) -> list[PrototypeOutcome]:
    outcomes = []
    total = len(scene_asset.prototypes)
    for k, (proto, share) in enumerate(zip(scene_asset.prototypes, shares)):
        slug = _slug(proto.name)
        if on_prototype:
            on_prototype(k, total, proto.name, share.neural)
        if not share.neural:
            rel = f"meshes/p{k:03d}_{slug}.glb"
            write_glb(proto.scene, work / rel)
            outcomes.append(PrototypeOutcome(proto.name, False, rel, share))
            continue
        rel = f"bundles/p{k:03d}_{slug}.nbvh"
        (work / "bundles").mkdir(parents=True, exist_ok=True)
        cfg = copy.deepcopy(config)
        cfg.targets.max_bytes = share.bytes if config.targets.max_bytes else 0
        proto_report = replace(
            report,
            triangles=proto.scene.triangle_count,
            vertices=proto.scene.vertex_count,
            degenerate_triangles=proto.degenerate_triangles,
            instances=1,
            warnings=[],
            textures=[t.name for t in proto.scene.textures],
        )
        result = compress_asset(
            asset,
            work / rel,
            cfg,
            progress,
            _prefixed(stage, f"prototype {k + 1}/{total}"),
            asset_root,
            options,
            imported=ImportedAsset(proto.scene, proto_report),
        )
        outcomes.append(PrototypeOutcome(proto.name, True, rel, share, result))
    return outcomes


def _prefixed(stage: StageCallback, where: str) -> StageCallback:
    return lambda name: stage(f"{where}: {name}")


def _manifest(asset, asset_root, options, scene_asset, report, costs, outcomes, work, config) -> SceneManifest:
    m = SceneManifest(
        schema=SCENE_SCHEMA,
        package_version=PACKAGE_VERSION,
        producer=PRODUCER,
        created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        scene_mode="per-prototype",
    )
    s = m.source
    s.name, s.sha256, s.format = Path(asset).name, file_sha256(asset), report.format
    s.triangles, s.vertices = report.triangles, report.vertices
    s.meters_per_unit, s.up_axis = report.meters_per_unit, report.up_axis
    s.import_warnings.extend(portable_warnings(report.warnings, asset, asset_root))
    s.variants.extend(str(v) for v in options.variants)
    s.subdivision = options.subdivision.mode
    if options.subdivision.mode == "refine":
        s.subdivision_tolerance = options.subdivision.tolerance
    for proto, cost, o in zip(scene_asset.prototypes, costs, outcomes):
        lo, hi = proto.scene.bounds()
        path = work / o.file
        p = ScenePrototype(
            name=proto.name,
            representation=PROTOTYPE_REPRESENTATION_NEURAL if o.neural else PROTOTYPE_REPRESENTATION_TRIANGLES,
            file=o.file,
            file_bytes=path.stat().st_size,
            file_sha256=file_sha256(path),
            triangles=proto.scene.triangle_count,
            bounds=_bounds(lo, hi),
            lod_count=config.cut.lods if o.neural else 0,
            mesh_bytes=cost.mesh_bytes,
            memory_bytes=path.stat().st_size if o.neural else cost.mesh_bytes,
            budget_bytes=o.share.bytes if (o.neural and config.targets.max_bytes) else 0,
            budget_weight=o.share.weight,
            instance_count=cost.instances,
            found_by=proto.found_by,
            decision=o.share.reason,
        )
        if o.result is not None:
            p.train_seconds = o.result.timings.get("train", 0.0)
            if o.result.quality is not None:
                p.quality.CopyFrom(o.result.quality)
        m.prototypes.append(p)
    for which, transform, where in zip(
        scene_asset.instance_prototype, scene_asset.transforms, scene_asset.instance_paths
    ):
        m.instances.append(SceneInstance(prototype=int(which), transform=transform.reshape(-1).tolist(), path=where))
    b = m.budget
    b.max_bytes = config.targets.max_bytes
    b.rule = budget.RULE
    b.neural_bytes = sum(p.file_bytes for p in m.prototypes if p.representation == PROTOTYPE_REPRESENTATION_NEURAL)
    b.triangle_bytes = sum(p.mesh_bytes for p in m.prototypes if p.representation != PROTOTYPE_REPRESENTATION_NEURAL)
    b.total_bytes = b.neural_bytes + b.triangle_bytes
    b.all_triangles_bytes = sum(c.mesh_bytes for c in costs)
    b.flattened_triangle_bytes = sum(
        (c.mesh_bytes - _texture_bytes(p.scene)) * c.instances + _texture_bytes(p.scene)
        for p, c in zip(scene_asset.prototypes, costs)
    )
    lo, hi = _scene_bounds(scene_asset)
    m.bounds.CopyFrom(_bounds(lo, hi))
    return m


def _texture_bytes(scene) -> int:
    return sum(t.nbytes_decoded for t in scene.textures)


def _scene_bounds(asset: InstancedAsset) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of every instance's prototype box, transformed (tight for the prototypes' boxes, not their points)."""
    boxes = np.array([np.stack(p.scene.bounds()) for p in asset.prototypes])  # (P, 2, 3)
    world = world_boxes(boxes[asset.instance_prototype], asset.transforms)
    return world[:, 0].min(0), world[:, 1].max(0)


def _bounds(lo: np.ndarray, hi: np.ndarray) -> Bounds:
    return Bounds(min=Vec3(x=lo[0], y=lo[1], z=lo[2]), max=Vec3(x=hi[0], y=hi[1], z=hi[2]))


def _slug(name: str) -> str:
    tail = name.rstrip("/").rsplit("/", 1)[-1] or "prototype"
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", tail)[:40].strip("._") or "prototype"


def _fresh_package_dir(out: Path) -> Path:
    """``out`` emptied for a package: a new folder, or an earlier package there (nothing else is overwritten)."""
    if out.exists():
        if not out.is_dir():
            raise ValueError(f"{out}: exists and is not a folder; a scene package is a folder or a .zip")
        if any(out.iterdir()):
            if not (out / MANIFEST_NAME).is_file():
                raise ValueError(f"{out}: a folder that is not a scene package; give an empty or new folder")
            shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _zip(folder: Path, out: Path) -> None:
    partial = out.with_name(out.name + ".partial")
    with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                z.write(path, path.relative_to(folder).as_posix())
    partial.replace(out)
