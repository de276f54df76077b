"""A scene read from its USD layer rather than its package manifest: ``scene.nbvh.usda``, or any stage a pipeline
composed over it (instances moved, added or removed, the layer referenced into a shot).

The stage is the truth for placement. It is imported keeping its instancing (the ``triangles`` representation
selected, :mod:`nbvh.worker.assets.instancing`), so prototypes and their frames are found exactly as the job that
trained the bundles found them; an instance whose prim (:func:`.usd_layer.anchor_path`) carries ``nbvh:bundle`` is
drawn by that bundle, every other instance by its triangles. A prototype some of whose instances name a bundle and
others none (a prim the pipeline added without the attribute) is split: each placement keeps what its prim says.

    >>> scene = open_usd_layer("pkg/scene.nbvh.usda")
    >>> hits = scene.package.closest_hit(origins, directions, triangles=scene.triangles)
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd

from nbvh.client.query.runtime import QueryResult
from nbvh.client.query.scene import ScenePackage, TriangleTracer
from nbvh.proto.manifest import Bounds, Vec3
from nbvh.proto.scene import (
    PROTOTYPE_REPRESENTATION_NEURAL,
    PROTOTYPE_REPRESENTATION_TRIANGLES,
    SceneInstance,
    SceneManifest,
    SceneManifestError,
    ScenePrototype,
)
from nbvh.proto.variants import VariantChoice
from nbvh.worker.assets import ImportOptions, TriangleScene
from nbvh.worker.assets.instancing import InstancedAsset, load_instanced
from nbvh.worker.bvh import BVHConfig, build_bvh
from nbvh.worker.oracle import EmbreeOracle

from .usd_layer import VARIANT_SET, anchor_path

BUNDLE_ATTRIBUTE = "nbvh:bundle"
LOD_COUNT_ATTRIBUTE = "nbvh:lodCount"


@dataclass
class UsdLayerScene:
    """A USD layer's scene, ready to trace: its instances as a package, and the tracer of its triangle ones."""

    package: ScenePackage
    """Every instance: bundles where the stage names one, the instanced import's prototypes elsewhere."""
    triangles: TriangleTracer
    """Embree over the prototypes drawn as triangles (pass as ``triangles=`` to the package's queries)."""
    scenes: list[TriangleScene]
    """Each package prototype's triangles in its own frame (what its bundle was trained on, for neural ones)."""
    options: ImportOptions
    """What the stage was imported with (the ``triangles`` representation selected): its reference as triangles."""
    asset_root: Path
    """The import's asset root."""

    def memory(self) -> dict[str, int]:
        """Runtime bytes as the scene job counts them: the bundles' files, the kept prototypes' meshes with their
        BVHs (once per prototype: instancing), and all of it as triangles."""
        neural = triangles = all_triangles = 0
        for k, proto in enumerate(self.package.manifest.prototypes):
            mesh = _mesh_bytes(self.scenes[k])
            all_triangles += mesh
            if proto.representation == PROTOTYPE_REPRESENTATION_NEURAL:
                neural += self.package.file(k).stat().st_size
            else:
                triangles += mesh
        return {
            "instanced_triangles_bytes": all_triangles,
            "hybrid_bytes": neural + triangles,
            "hybrid_neural_bytes": neural,
            "hybrid_triangle_bytes": triangles,
        }


def is_usd_layer(path: str | os.PathLike) -> bool:
    """A USD file (to be read as a scene layer), as opposed to a scene package folder or .zip."""
    return Path(path).suffix.lower() in {".usd", ".usda", ".usdc"} and Path(path).is_file()


def triangles_options(options: ImportOptions | None, stage: Usd.Stage) -> ImportOptions:
    """``options`` with the representation switch set to ``triangles`` (where the stage has it and they do not
    choose it already): the import must see every prototype's meshes, the ones a bundle replaces too."""
    options = options or ImportOptions()
    chosen = any(v.variant_set == VARIANT_SET for v in options.variants)
    if chosen or not any(p.GetVariantSets().HasVariantSet(VARIANT_SET) for p in stage.Traverse()):
        return options
    choice = VariantChoice(variant_set=VARIANT_SET, variant="triangles")
    return ImportOptions(variants=(*options.variants, choice), subdivision=options.subdivision)


def open_usd_layer(
    path: str | os.PathLike,
    *,
    asset_root: str | os.PathLike | None = None,
    options: ImportOptions | None = None,
    threads: int = 0,
    **bundle_options,
) -> UsdLayerScene:
    """Read the stage at ``path`` as a scene (see the module docstring). ``bundle_options`` go to every bundle's
    :class:`~nbvh.client.query.NeuralBVH`. Raises ``SceneManifestError`` for a bundle path that names no file."""
    path = Path(path)
    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise SceneManifestError(f"{path}: usd-core cannot open the stage")
    root_folder = asset_root if asset_root is not None else default_asset_root(path)
    import_options = triangles_options(options, stage)
    instanced = load_instanced(path, asset_root=root_folder, options=import_options)
    root = path.parent
    manifest, scenes = _manifest(instanced, _bundles(stage, instanced, path), root)
    package = ScenePackage(root, manifest, native=False, threads=threads, **bundle_options)
    return UsdLayerScene(package, _tracer(scenes, manifest, threads), scenes, import_options, Path(root_folder))


def default_asset_root(layer: Path) -> Path:
    """The folder holding the layer and the layers it sublayers directly (the package's layer sublayers the
    original asset, which sits outside the package): the import's outside-reference check is then about what the
    stage references beyond those, as it is for an upload."""
    opened = Sdf.Layer.FindOrOpen(str(layer))
    folders = [os.path.abspath(layer.parent)]
    for sub in opened.subLayerPaths if opened else []:
        folders.append(os.path.dirname(os.path.abspath(os.path.join(layer.parent, sub))))
    return Path(os.path.commonpath(folders))


@dataclass(frozen=True)
class _Bundle:
    file: str
    """Relative to the layer's folder (the package root)."""
    lod_count: int


def _bundles(stage: Usd.Stage, instanced: InstancedAsset, layer: Path) -> dict[str, _Bundle | None]:
    """Per anchor prim of the instances: the bundle it names, or None."""
    out: dict[str, _Bundle | None] = {}
    for where in instanced.instance_paths:
        anchor = anchor_path(where)
        if anchor in out:
            continue
        prim = stage.GetPrimAtPath(anchor) if Sdf.Path.IsValidPathString(anchor) else Usd.Prim()
        attr = prim.GetAttribute(BUNDLE_ATTRIBUTE) if prim else None
        value = attr.Get() if attr and attr.HasAuthoredValue() else None
        if not value or not value.path:
            out[anchor] = None
            continue
        resolved = Path(value.resolvedPath) if value.resolvedPath else _relative_to(attr, value.path)
        if not resolved.is_file():
            raise SceneManifestError(f"{layer}: {anchor} names the bundle {value.path!r}, which is not a file")
        lods = prim.GetAttribute(LOD_COUNT_ATTRIBUTE)
        out[anchor] = _Bundle(
            os.path.relpath(resolved, layer.parent), int(lods.Get()) if lods and lods.HasAuthoredValue() else 1
        )
    return out


def _relative_to(attr: Usd.Attribute, asset_path: str) -> Path:
    """An unresolved asset path, anchored at the layer that authored it (as USD's default resolver would)."""
    for spec in attr.GetPropertyStack(Usd.TimeCode.Default()):
        if spec.HasDefaultValue():
            return Path(spec.layer.realPath).parent / asset_path
    return Path(asset_path)


def _manifest(
    instanced: InstancedAsset, bundles: dict[str, _Bundle | None], root: Path
) -> tuple[SceneManifest, list[TriangleScene]]:
    manifest, scenes = SceneManifest(scene_mode="per-prototype"), []
    index: dict[tuple[int, _Bundle | None], int] = {}
    for which, transform, where in zip(instanced.instance_prototype, instanced.transforms, instanced.instance_paths):
        key = (int(which), bundles[anchor_path(where)])
        if key not in index:
            proto, bundle = instanced.prototypes[key[0]], key[1]
            lo, hi = proto.scene.bounds()
            index[key] = len(manifest.prototypes)
            manifest.prototypes.append(
                ScenePrototype(
                    name=proto.name,
                    representation=PROTOTYPE_REPRESENTATION_NEURAL if bundle else PROTOTYPE_REPRESENTATION_TRIANGLES,
                    file=bundle.file if bundle else "",
                    lod_count=bundle.lod_count if bundle else 0,
                    triangles=proto.scene.triangle_count,
                    bounds=Bounds(min=Vec3(x=lo[0], y=lo[1], z=lo[2]), max=Vec3(x=hi[0], y=hi[1], z=hi[2])),
                    found_by=proto.found_by,
                )
            )
            scenes.append(proto.scene)
        manifest.instances.append(
            SceneInstance(prototype=index[key], transform=np.asarray(transform).reshape(-1).tolist(), path=where)
        )
    counts = Counter(i.prototype for i in manifest.instances)
    for k, proto in enumerate(manifest.prototypes):
        proto.instance_count = counts[k]
    return manifest, scenes


def _tracer(scenes: list[TriangleScene], manifest: SceneManifest, threads: int) -> TriangleTracer:
    oracles: dict[int, EmbreeOracle] = {}

    def trace(prototype: int, o: np.ndarray, d: np.ndarray, tmin: np.ndarray, tmax: np.ndarray) -> QueryResult:
        if manifest.prototypes[prototype].representation == PROTOTYPE_REPRESENTATION_NEURAL:
            raise ValueError(f"prototype {prototype} is drawn by its bundle, not by triangles")
        if prototype not in oracles:
            oracles[prototype] = EmbreeOracle(scenes[prototype], threads=threads)
        r = oracles[prototype].closest_hit(o.astype(np.float32), d.astype(np.float32), tmin, tmax)
        return QueryResult(r.hit, r.t, r.normal, r.albedo)

    return trace


def _mesh_bytes(scene: TriangleScene) -> int:
    nodes = build_bvh(scene.positions, scene.triangles, BVHConfig())
    return scene.in_memory_bytes(nodes.node_count)
