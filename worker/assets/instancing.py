"""Instancing kept by the import: the asset as prototypes (each a :class:`TriangleScene` in its own frame) and
their instances (a prototype and a 4 x 4 transform each), instead of one flattened triangle soup.

    >>> from nbvh.worker.assets.instancing import load_instanced
    >>> asset = load_instanced("layout.usd")
    >>> len(asset.prototypes), asset.instance_count, asset.repeats_triangles

Prototypes are found three ways, and then merged by content:

- **USD instancing**: the importer tags every placement that comes through a native instance
  (``instanceable = true``: its USD prototype, ``Usd.Prim.GetPrototype``) or a PointInstancer prototype (placed by
  ``ComputeInstanceTransformsAtTime``) with that prototype and the instance's frame (:class:`.mesh_part.Owner`);
  the innermost one wins, so a PointInstancer whose prototype is an instanceable reference shares the USD
  prototype with the native instances. The meshes of one instance are one prototype, placed together.
- **Shared meshes**: a glTF mesh used by several nodes (trimesh's scene graph) is one part placed several times.
- **Content hash**: parts whose canonical bytes agree (positions, triangles, normals, UVs, colours, material slots,
  and the materials' colour and texture rather than their names) are one prototype, however the file spelled them
  (the Mini Car Kit references one wheel asset twice: two prims, one prototype).

Then prototypes placed by exactly the same transforms are one object: a multi-primitive glTF mesh (trimesh splits
its primitives into geometries placed by one node), or meshes of one object that the file keeps apart.

Transforms are in the flattened import's convention: the stage's own units and up axis, not converted
(``metersPerUnit`` and ``upAxis`` are reported, as :class:`~.report.ImportReport` says), so transforming every
prototype by its instances' transforms gives the flattened import's triangles (tested: bounds and total area).
A transform here is column-vector (``p_world = T @ [p, 1]``, translation in the last column); the importer's
:class:`~.mesh_part.MeshInstance` matrices are their transposes.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .finalize import assemble
from .limits import ImportLimits
from .loader import ImportedAsset, PathLike, RawImport, read_parts
from .mesh_part import MeshInstance, MeshPart
from .options import ImportOptions
from .report import ImportReport, WarningLog
from .scene import TriangleScene

_IDENTITY = np.eye(4)


@dataclass
class Prototype:
    """One distinct object of the scene, in its own frame, and how it was found."""

    name: str
    """Where it first appears: the first instance's prim path (USD) or the mesh's name (glTF node geometry)."""
    scene: TriangleScene
    """Its triangles, materials and textures in its own frame (zero-area triangles dropped, as flattening does)."""
    found_by: list[str]
    """How its instances were found, sorted: "usd_instance" (native instancing), "point_instancer", "shared_mesh"
    (one mesh placed by several nodes), "content_hash" (separate meshes with the same bytes), "mesh" (a mesh
    placed once)."""
    sources: list[str]
    """The USD prototypes, PointInstancer prototypes and meshes merged into it (first few, for messages)."""
    degenerate_triangles: int = 0
    """Zero-area triangles dropped from it (once, not per instance)."""


@dataclass
class InstancedAsset:
    """An asset as prototypes and instances (see the module docstring)."""

    prototypes: list[Prototype]
    instance_prototype: np.ndarray
    """(M,) int32: the prototype of every instance."""
    transforms: np.ndarray
    """(M, 4, 4) float64 prototype-to-world transforms, column-vector (``p_world = T @ [p, 1]``)."""
    instance_paths: list[str]
    """(M,) where each instance is placed (the instance prim, PointInstancer prototype or glTF node), for
    messages."""
    instance_kinds: list[str]
    """(M,) what placed each instance: "usd_instance", "point_instancer", or "mesh" (a mesh's own placement: a
    glTF node, a USD mesh prim outside any instancing)."""
    raw: RawImport = field(repr=False)
    """The import the prototypes were built from (:meth:`flatten` assembles it)."""

    @property
    def instance_count(self) -> int:
        return int(len(self.instance_prototype))

    @cached_property
    def instance_counts(self) -> np.ndarray:
        """(P,) int64 instances of every prototype."""
        return np.bincount(self.instance_prototype, minlength=len(self.prototypes)).astype(np.int64)

    @property
    def unique_triangles(self) -> int:
        """Triangles of the prototypes, each counted once."""
        return sum(p.scene.triangle_count for p in self.prototypes)

    @property
    def flattened_triangles(self) -> int:
        """Triangles once every instance is expanded (the flattened import's count, up to zero-area triangles
        that only placement makes or unmakes)."""
        return int(sum(p.scene.triangle_count * int(n) for p, n in zip(self.prototypes, self.instance_counts)))

    @property
    def repeats_triangles(self) -> bool:
        """Whether instancing repeats triangles: some prototype is placed more than once. Such an asset is a
        scene job's natural input (``compress --scene-mode per-prototype``)."""
        return bool((self.instance_counts > 1).any())

    def instances_of(self, prototype: int) -> np.ndarray:
        """(K,) indices of the instances of ``prototype``."""
        return np.flatnonzero(self.instance_prototype == prototype)

    def flatten(self) -> ImportedAsset:
        """The flattened import of the same file (:func:`~.loader.load_asset`'s result, not read again)."""
        return self.raw.flatten()

    def report(self) -> ImportReport:
        """The import report, counting the scene the instances expand to (without assembling it)."""
        counts = self.instance_counts
        textures = list(dict.fromkeys(t.name for p in self.prototypes for t in p.scene.textures))
        return self.raw.report(
            triangles=self.flattened_triangles,
            vertices=int(sum(p.scene.vertex_count * int(n) for p, n in zip(self.prototypes, counts))),
            degenerate=int(sum(p.degenerate_triangles * int(n) for p, n in zip(self.prototypes, counts))),
            textures=textures,
        )


def load_instanced(
    path: PathLike,
    *,
    asset_root: PathLike | None = None,
    limits: ImportLimits | None = None,
    options: ImportOptions | None = None,
) -> InstancedAsset:
    """Import ``path`` keeping its instancing (the module docstring says how prototypes are found). Arguments and
    errors as :func:`~.loader.load_asset`."""
    return build_instancing(read_parts(path, asset_root=asset_root, limits=limits, options=options))


def build_instancing(raw: RawImport) -> InstancedAsset:
    """Prototypes and instances of an import's placements."""
    placed = [i for i in raw.parts.instances if i.part.triangle_count and i.count]
    if not placed:
        raise AssetError(errors.EMPTY, f"{raw.entry}: the asset contains no triangles to render", source=str(raw.entry))
    keys = _ContentKeys(raw)
    uses: dict[int, int] = {}
    for inst in placed:
        uses[id(inst.part)] = uses.get(id(inst.part), 0) + inst.count

    # 1. Instances: the placements of one owner group (row by row), or each placement of an untagged part.
    groups: dict[object, _Group] = {}
    for inst in placed:
        owner = inst.owner
        if owner is not None and len(owner.frames) == inst.count:
            group = groups.setdefault(("owner", owner.group), _Group(owner.frames, owner.kind, owner.key))
            group.add(keys.element(inst, owner.local), inst, owner.local)
        else:
            kind = "shared_mesh" if uses[id(inst.part)] > 1 else "mesh"
            group = groups.setdefault(("mesh", id(inst)), _Group(inst.matrices, kind, inst.part.name))
            group.add(keys.element(inst, _IDENTITY), inst, _IDENTITY)
        group.paths_from(inst, owner is not None and len(owner.frames) == inst.count)

    # 2. Prototypes: groups whose meshes are the same content, then objects placed by the same transforms.
    protos = _merge_by_content(groups.values())
    protos = _merge_by_content(_merge_by_placement(protos))

    prototypes: list[Prototype] = []
    which: list[np.ndarray] = []
    transforms: list[np.ndarray] = []
    paths: list[str] = []
    kinds: list[str] = []
    for proto in protos:
        made = _prototype(proto, raw)
        if made is None:
            continue
        frames = np.concatenate(proto.frames)
        which.append(np.full(len(frames), len(prototypes), np.int32))
        transforms.append(frames.transpose(0, 2, 1))  # row-vector (USD) -> column-vector
        paths.extend(proto.paths)
        kinds.extend(proto.instance_kinds)
        prototypes.append(made)
    if not prototypes:
        raise AssetError(errors.DEGENERATE, f"{raw.entry}: no surface to learn: every triangle has zero area")
    return InstancedAsset(
        prototypes=prototypes,
        instance_prototype=np.concatenate(which),
        transforms=np.ascontiguousarray(np.concatenate(transforms)),
        instance_paths=paths,
        instance_kinds=kinds,
        raw=raw,
    )


# -- internals ---------------------------------------------------------------------------------------------------
@dataclass
class _Element:
    """One part in a prototype: the part, where it sits in the prototype, its materials."""

    key: tuple
    part: MeshPart
    local: np.ndarray
    slot_materials: np.ndarray


class _Group:
    """The instances one owner (or one untagged placement) makes: N frames, each placing the same elements."""

    def __init__(self, frames: np.ndarray, kind: str, source: str) -> None:
        self.frames = np.asarray(frames, np.float64).reshape(-1, 4, 4)
        self.kind = kind
        self.source = source
        self.elements: list[_Element] = []
        self.paths: list[str] = []

    def add(self, key: tuple, inst: MeshInstance, local: np.ndarray) -> None:
        self.elements.append(_Element(key, inst.part, local, np.asarray(inst.slot_materials, np.int32)))

    def paths_from(self, inst: MeshInstance, owned: bool) -> None:
        if not self.paths:  # an owner's instances are named by its group (the instance prim), else by the mesh
            where = inst.owner.group.split(":", 1)[1] if owned and inst.owner else inst.path
            n = len(self.frames)
            self.paths = [where] if n == 1 else [f"{where}[{i}]" for i in range(n)]

    @property
    def signature(self) -> tuple:
        return tuple(sorted(e.key for e in self.elements))


class _Proto:
    """A prototype being built: its elements (from the first group) and every group's frames."""

    def __init__(self, group: _Group) -> None:
        self.elements = sorted(group.elements, key=lambda e: e.key)
        self.frames = [group.frames]
        self.paths = list(group.paths)
        self.instance_kinds = [_placed_by(group.kind)] * len(group.frames)
        self.kinds = {group.kind}
        self.sources = [group.source]

    @property
    def signature(self) -> tuple:
        return tuple(e.key for e in self.elements)

    def absorb_instances(self, other: _Proto) -> None:
        """``other`` is the same content: its instances become this one's."""
        self.frames += other.frames
        self.paths += other.paths
        self.instance_kinds += other.instance_kinds
        self.kinds |= other.kinds
        self.sources += [s for s in other.sources if s not in self.sources]

    def absorb_elements(self, other: _Proto) -> None:
        """``other`` is placed by the same transforms: its elements join this one's."""
        self.elements = sorted(self.elements + other.elements, key=lambda e: e.key)
        self.kinds |= other.kinds
        self.sources += [s for s in other.sources if s not in self.sources]

    def placement_key(self) -> tuple:
        """The multiset of its transforms (float32-rounded, order-free)."""
        rows = np.concatenate(self.frames).astype(np.float32).reshape(-1, 16)
        rows[rows == 0] = 0  # -0.0 and 0.0
        order = np.lexsort(rows.T[::-1])
        return len(rows), hashlib.sha256(rows[order].tobytes()).hexdigest()


def _placed_by(kind: str) -> str:
    return kind if kind in ("usd_instance", "point_instancer") else "mesh"


def _merge_by_content(groups) -> list[_Proto]:
    out: dict[tuple, _Proto] = {}
    for g in groups:
        proto = g if isinstance(g, _Proto) else _Proto(g)
        found = out.get(proto.signature)
        if found is None:
            out[proto.signature] = proto
        else:
            if found.sources != proto.sources:
                found.kinds.add("content_hash")
            found.absorb_instances(proto)
    return list(out.values())


def _merge_by_placement(protos: list[_Proto]) -> list[_Proto]:
    out: dict[tuple, _Proto] = {}
    for proto in protos:
        key = proto.placement_key()
        if key in out:
            out[key].absorb_elements(proto)
        else:
            out[key] = proto
    return list(out.values())


def _prototype(proto: _Proto, raw: RawImport) -> Prototype | None:
    """The prototype's triangle scene (its elements assembled in its frame); None, with a warning, when none of
    its triangles has an area."""
    name = proto.paths[0] if proto.paths else proto.sources[0]
    pieces = [
        MeshInstance(part=e.part, matrices=e.local[None], slot_materials=e.slot_materials, path=name)
        for e in proto.elements
    ]
    log = WarningLog()  # the flattened import already said what assembling says (textures without UVs, ...)
    try:
        scene, degenerate = assemble(pieces, raw.table, raw.limits, log, source=name)
    except AssetError as exc:
        if exc.code != errors.DEGENERATE:
            raise
        raw.log.warn(f"{raw.entry}: prototype {name}: every triangle has zero area; left out")
        return None
    found_by = sorted(proto.kinds)
    return Prototype(
        name=name, scene=scene, found_by=found_by, sources=proto.sources[:8], degenerate_triangles=degenerate
    )


class _ContentKeys:
    """Content keys of parts and materials: equal keys, equal triangles to learn."""

    def __init__(self, raw: RawImport) -> None:
        self.table = raw.table
        self._parts: dict[int, str] = {}
        self._materials: dict[int, bytes] = {}

    def element(self, inst: MeshInstance, local: np.ndarray) -> tuple:
        return (self.part(inst.part), _matrix_key(local), tuple(self.material(int(m)) for m in inst.slot_materials))

    def part(self, part: MeshPart) -> str:
        found = self._parts.get(id(part))
        if found is None:
            h = hashlib.sha256()
            for name, a in (
                ("p", part.positions),
                ("t", part.triangles),
                ("n", part.normals),
                ("s", part.slots),
                ("u", part.uvs),
                ("c", part.colors),
            ):
                h.update(name.encode())
                if a is not None:
                    h.update(_canonical(a))
            h.update(bytes(bool(b) for b in part.slot_has_color))
            found = self._parts[id(part)] = h.hexdigest()
        return found

    def material(self, index: int) -> bytes:
        found = self._materials.get(index)
        if found is None:
            m = self.table.materials[index]
            texture = -1 if m.texture is None else m.texture
            found = np.asarray(m.base_color, np.float32).tobytes() + int(texture).to_bytes(8, "little", signed=True)
            self._materials[index] = found
        return found


def _canonical(a: np.ndarray) -> bytes:
    """Bytes of an array by value: float64 (or int64) in C order, -0.0 as 0.0, with its shape."""
    if a.dtype.kind == "f":
        c = np.ascontiguousarray(a, np.float64)
        c = np.where(c == 0, 0.0, c)
    else:
        c = np.ascontiguousarray(a, np.int64)
    return repr(c.shape).encode() + c.tobytes()


def _matrix_key(m: np.ndarray) -> bytes:
    """A transform by value, rounded to float32 (instances of one prototype compose it identically)."""
    r = np.asarray(m, np.float32)
    return np.where(r == 0, np.float32(0), r).tobytes()


__all__ = ["InstancedAsset", "Prototype", "build_instancing", "load_instanced"]
