"""USD (.usda/.usdc/.usd/.usdz) import: traverse the composed stage and place every renderable mesh.

Traversal visits native-instance proxies, prunes invisible and guide/proxy-purpose subtrees, and expands
PointInstancers (recursively: prototypes may contain instancers). Meshes are read once per prototype (native
instances share a USD prototype prim) and placed by their world matrices, so a thousand instanced teapots cost
one triangulation plus one batched transform in finalize.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Tf, Usd, UsdGeom

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from . import subdivision
from .limits import ImportLimits
from .materials import MaterialTable
from .mesh_part import ImportedParts, MeshInstance, MeshPart, Owner
from .options import ImportOptions
from .paths import AssetRoot
from .report import WarningLog
from .subdivision import SubdivisionOptions
from .usd_materials import UsdMaterialResolver
from .usd_mesh import read_mesh, value_at_default
from .usd_mtlx_network import transform_uvs
from .usd_stage import open_stage, tf_message
from .usd_variants import list_variant_sets

FORMATS = ("usda", "usdc", "usd", "usdz")
_SKIPPED_PURPOSES = (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy)


def import_usd(
    path: Path,
    fmt: str,
    root: AssetRoot,
    table: MaterialTable,
    limits: ImportLimits,
    log: WarningLog,
    options: ImportOptions | None = None,
) -> ImportedParts:
    options = options or ImportOptions()
    stage = open_stage(path, root, limits, log, options.variants)
    walker = _Walker(stage, table, root, limits, log, str(path), options.subdivision)
    try:
        walker.walk(stage.GetPseudoRoot(), frames=None)
        walker.refine_subdivision_surfaces()
        walker.summarize()
        up = str(UsdGeom.GetStageUpAxis(stage))
        meters_per_unit = float(UsdGeom.GetStageMetersPerUnit(stage))
    except Tf.ErrorException as exc:
        # usd-core raises its own errors for values the file holds but the schema cannot use (an xformOp whose
        # value does not fit its op type, found by fuzzing): the stage is unreadable, not the importer broken.
        raise AssetError(errors.UNREADABLE, f"{path}: {tf_message(exc)}", source=str(path)) from exc
    return ImportedParts(
        instances=walker.instances,
        meshes=len(walker.mesh_keys),
        meters_per_unit=meters_per_unit,
        up_axis=up if up in ("Y", "Z") else "Y",
        subdivision_cages=walker.cages,
        subdivided=walker.subdivided,
        skipped_prims=walker.skipped,
        variant_sets=list_variant_sets(stage, log, str(path)),
    )


class _Walker:
    def __init__(
        self,
        stage: Usd.Stage,
        table: MaterialTable,
        root: AssetRoot,
        limits: ImportLimits,
        log: WarningLog,
        source: str,
        subdivision: SubdivisionOptions | None = None,
    ):
        self.stage = stage
        self.time = Usd.TimeCode.Default()
        self.xforms = UsdGeom.XformCache(self.time)
        self.materials = UsdMaterialResolver(table, root, log, source)
        self.limits = limits
        self.log = log
        self.source = source
        self.instances: list[MeshInstance] = []
        self.cache: dict[tuple, MeshPart | None] = {}
        self.mesh_keys: set[str] = set()
        self.cages: list[str] = []
        self.subdivision = subdivision or SubdivisionOptions()
        self.subdivided: list[dict] = []
        self._to_refine: dict[tuple, tuple] = {}  # cache key -> what re-reading the cage refined takes
        self.skipped: list[str] = []
        self._skip_reasons: dict[str, int] = {}
        self._other_gprims: dict[str, int] = {}
        self._triangles = 0
        self._placed = 0
        self._walks = 0  # numbers the walks, so that instances placed by different ones stay apart

    # -- traversal -----------------------------------------------------------------------------------------
    def walk(self, root: Usd.Prim, frames: np.ndarray | None) -> None:
        """Visit ``root``'s subtree. ``frames`` is None for the stage itself (prims are placed by their world
        transform) or (N, 4, 4): the N placements of ``root`` by a PointInstancer, prims being placed by their
        transform relative to ``root`` times each frame."""
        it = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies()))
        self._walks += 1
        walk = self._walks
        for prim in it:
            if not self._renderable(prim):
                it.PruneChildren()
                continue
            if prim.IsA(UsdGeom.PointInstancer):
                self._point_instancer(prim, root, frames)
                it.PruneChildren()  # prototypes under an instancer are drawn only through it
            elif prim.IsA(UsdGeom.Mesh):
                self._mesh(prim, root, frames, walk)
            elif prim.IsA(UsdGeom.Gprim):
                kind = prim.GetTypeName()
                self._other_gprims[kind] = self._other_gprims.get(kind, 0) + 1

    def _renderable(self, prim: Usd.Prim) -> bool:
        """Visibility and purpose, checked top-down: both inherit, so pruning a subtree at the first prim that
        is invisible or guide/proxy is equivalent to ComputeVisibility/ComputePurpose on every descendant."""
        if not prim.IsA(UsdGeom.Imageable):
            return True
        img = UsdGeom.Imageable(prim)
        if value_at_default(img.GetVisibilityAttr()) == UsdGeom.Tokens.invisible:
            reason = "invisible"
        else:
            purpose = img.GetPurposeAttr().Get()
            if purpose not in _SKIPPED_PURPOSES:
                return True
            reason = f"purpose {purpose}"
        self.skipped.append(str(prim.GetPath()))
        self._skip_reasons[reason] = self._skip_reasons.get(reason, 0) + 1
        return False

    def summarize(self) -> None:
        if self._skip_reasons:
            parts = ", ".join(f"{n} {r}" for r, n in sorted(self._skip_reasons.items()))
            self.log.warn(f"{self.source}: skipped {len(self.skipped)} prim subtrees ({parts}); see skipped_prims")
        for kind, n in sorted(self._other_gprims.items()):
            self.log.warn(f"{self.source}: {n} {kind} prim(s) ignored: only Mesh geometry is imported")

    # -- placement -----------------------------------------------------------------------------------------
    def _world(self, prim: Usd.Prim, root: Usd.Prim, frames: np.ndarray | None) -> np.ndarray:
        """(N, 4, 4) row-vector local-to-world matrices of ``prim`` (see :meth:`walk`)."""
        if frames is None:
            return np.array(self.xforms.GetLocalToWorldTransform(prim), dtype=np.float64)[None]
        rel, _ = self.xforms.ComputeRelativeTransform(prim, root)
        return np.matmul(np.array(rel, dtype=np.float64)[None], frames)

    def _point_instancer(self, prim: Usd.Prim, root: Usd.Prim, frames: np.ndarray | None) -> None:
        pi = UsdGeom.PointInstancer(prim)
        path = str(prim.GetPath())
        proto_indices = np.asarray(value_at_default(pi.GetProtoIndicesAttr()) or [], dtype=np.int64)
        if not len(proto_indices):
            return
        xforms = pi.ComputeInstanceTransformsAtTime(
            self.time, self.time, UsdGeom.PointInstancer.IncludeProtoXform, UsdGeom.PointInstancer.IgnoreMask
        )
        local = np.array(xforms, dtype=np.float64).reshape(-1, 4, 4)
        if len(local) != len(proto_indices):
            self.log.warn(
                f"{self.source}: PointInstancer {path}: positions/orientations/scales do not match its "
                f"{len(proto_indices)} protoIndices; skipped"
            )
            return
        keep = np.ones(len(proto_indices), dtype=bool)
        mask = pi.ComputeMaskAtTime(self.time)  # invisibleIds and inactive ids; empty when all are shown
        if mask is not None and len(mask) == len(keep):
            keep &= np.asarray(mask, dtype=bool)
        targets = pi.GetPrototypesRel().GetTargets()
        out_of_range = int(((proto_indices < 0) | (proto_indices >= len(targets))).sum())
        if out_of_range:
            self.log.warn(
                f"{self.source}: PointInstancer {path}: {out_of_range} protoIndices reference missing "
                f"prototypes; those instances are skipped"
            )
        world = self._world(prim, root, frames)
        for index, target in enumerate(targets):
            selected = local[keep & (proto_indices == index)]
            if not len(selected):
                continue
            n = len(selected) * len(world)
            if self._placed + n > self.limits.max_instances:
                raise AssetError(
                    errors.TOO_LARGE,
                    f"{self.source}: PointInstancer {path} expands past the limit of "
                    f"{self.limits.max_instances} mesh instances",
                    source=self.source,
                    where=path,
                )
            proto = self.stage.GetPrimAtPath(target)
            if not proto:
                self.log.warn(f"{self.source}: PointInstancer {path}: prototype {target} does not exist")
                continue
            # instance m of prototype p, placed by frame k: proto-local -> instancer -> world.
            self.walk(proto, np.matmul(selected[:, None], world[None]).reshape(-1, 4, 4))

    def _mesh(self, prim: Usd.Prim, root: Usd.Prim, frames: np.ndarray | None, walk: int = 0) -> None:
        path = str(prim.GetPath())
        key_prim = prim.GetPrimInPrototype() if prim.IsInstanceProxy() else prim
        key_path = str(key_prim.GetPath())
        subsets = UsdGeom.Subset.GetGeomSubsets(UsdGeom.Mesh(prim), UsdGeom.Tokens.face, "materialBind")
        slots = [self.materials.for_prim(prim)] + [self.materials.for_prim(s.GetPrim()) for s in subsets]
        uv_name = next((s.uv_primvar for s in slots if s.uv_primvar), None)
        uv_xf = next((s.uv_transform for s in slots if s.uv_transform), None)  # one UV set per mesh: the first
        colors = tuple(s.color_primvar for s in slots)
        cache_key = (key_path, uv_name, colors, uv_xf)
        if cache_key not in self.cache:
            read = read_mesh(
                prim, subsets, uv_primvar=uv_name, color_primvars=colors, name=path, source=self.source, log=self.log
            )
            if read and uv_xf and read.part.uvs is not None:  # MaterialX uvtiling/uvoffset, place2d
                read.part.uvs = transform_uvs(read.part.uvs, uv_xf)
            self.cache[cache_key] = read.part if read else None
            first = key_path not in self.mesh_keys  # reported once per prim, though read once per binding
            if read and read.subdivision and self.subdivision.mode == "refine":  # once the scene's size is known
                self._to_refine[cache_key] = (prim, subsets, uv_name, colors, uv_xf, path, first)
            elif read and read.subdivision and first:
                self.cages.append(path)
            if read:
                self.mesh_keys.add(key_path)
        part = self.cache[cache_key]
        if part is None:
            return
        matrices = self._world(prim, root, frames)
        self._placed += len(matrices)
        self._triangles += part.triangle_count * len(matrices)
        for what, value, limit in (
            ("triangles", self._triangles, self.limits.max_triangles),
            ("mesh instances", self._placed, self.limits.max_instances),
        ):
            if value > limit:  # checked while walking, before any instance is expanded
                raise AssetError(
                    errors.TOO_LARGE,
                    f"{self.source}: the flattened scene exceeds the limit of {limit} {what} (reached at {path})",
                    source=self.source,
                    where=path,
                )
        slot_ids = [
            s.material_id if s.color_primvar is None or part.slot_has_color[k] else s.fallback_id
            for k, s in enumerate(slots)
        ]
        self.instances.append(
            MeshInstance(
                part=part,
                matrices=matrices,
                slot_materials=np.asarray(slot_ids, np.int32),
                path=path,
                owner=self._owner(prim, root, frames, walk),
            )
        )

    def _owner(self, prim: Usd.Prim, root: Usd.Prim, frames: np.ndarray | None, walk: int) -> Owner | None:
        """The innermost instancing that places ``prim``: the nearest native instance above it (its USD
        prototype), else the PointInstancer prototype ``root`` this walk expands; None outside both, or where a
        transform in between resets the xform stack (the prototype's frame would not place it)."""
        anchor, key, group = None, "", ""
        up = prim
        while up != root and not up.IsPseudoRoot():  # the ancestors up to root, root included
            up = up.GetParent()
            if up.IsInstance():
                anchor, key, group = up, str(up.GetPrototype().GetPath()), f"{walk}:{up.GetPath()}"
                break
        if anchor is None and frames is not None:
            anchor, key, group = root, str(root.GetPath()), f"{walk}:{root.GetPath()}"
        if anchor is None:
            return None
        kind = "usd_instance" if frames is None else "point_instancer"  # what placed it (key: what it instances)
        local, reset = self.xforms.ComputeRelativeTransform(prim, anchor)
        if reset:
            return None
        frames_of_anchor = frames if anchor == root and frames is not None else self._world(anchor, root, frames)
        return Owner(kind=kind, key=key, group=group, local=np.array(local, dtype=np.float64), frames=frames_of_anchor)

    # -- subdivision surfaces ------------------------------------------------------------------------------
    def refine_subdivision_surfaces(self) -> None:
        """Re-read every subdivision surface refined, now that the placed scene's size is known: the tolerance is
        a fraction of its world bounding-box diagonal, divided by the largest scale a surface is placed at."""
        if not self._to_refine:
            return
        if not subdivision.available():
            self.log.warn(
                f"{self.source}: {len(self._to_refine)} subdivision surface(s) imported as their control cage: "
                "nbvh was built without OpenSubdiv (install libosd-dev and reinstall); see subdivision_cages"
            )
            self.cages.extend(entry[-2] for entry in self._to_refine.values() if entry[-1])
            return
        lo, hi = _world_bounds(self.instances)
        tolerance = self.subdivision.tolerance * float(np.linalg.norm(hi - lo))
        for key, (prim, subsets, uv_name, colors, uv_xf, path, first) in self._to_refine.items():
            cage = self.cache[key]
            placed = [i for i in self.instances if i.part is cage]
            scale = max((_max_scale(i.matrices) for i in placed), default=1.0)
            read = read_mesh(
                prim,
                subsets,
                uv_primvar=uv_name,
                color_primvars=colors,
                name=path,
                source=self.source,
                log=self.log,
                refine=(self.subdivision, tolerance / scale if scale > 0 else tolerance),
            )
            if read is None or read.level is None:
                if first:
                    self.cages.append(path)
                continue
            if uv_xf and read.part.uvs is not None:
                read.part.uvs = transform_uvs(read.part.uvs, uv_xf)
            scheme = str(UsdGeom.Mesh(prim).GetSubdivisionSchemeAttr().Get())
            if first:
                self.subdivided.append({"prim": path, "scheme": scheme, "level": read.level})
            self.cache[key] = read.part
            for instance in placed:
                instance.part = read.part


def _world_bounds(instances: list[MeshInstance]) -> tuple[np.ndarray, np.ndarray]:
    """The placed parts' world bounding box (each part's local box corners through its matrices)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i in instances:
        if not i.part.vertex_count:
            continue
        a, b = i.part.positions.min(axis=0), i.part.positions.max(axis=0)
        corners = np.array([[x[0], y[1], z[2], 1.0] for x in (a, b) for y in (a, b) for z in (a, b)])
        for first in range(0, len(i.matrices), 1 << 16):  # bounded temporaries, whatever the placement count
            world = np.einsum("ck,nkj->ncj", corners, i.matrices[first : first + (1 << 16)])[..., :3]
            lo, hi = np.minimum(lo, world.min(axis=(0, 1))), np.maximum(hi, world.max(axis=(0, 1)))
    return (lo, hi) if np.isfinite(lo).all() else (np.zeros(3), np.zeros(3))


def _max_scale(matrices: np.ndarray) -> float:
    """The largest factor any of the (N, 4, 4) row-vector placements stretches a length by."""
    return float(np.linalg.norm(matrices[:, :3, :3], ord=2, axis=(1, 2)).max()) if len(matrices) else 1.0
