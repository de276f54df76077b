"""The importers' shared intermediate form: a triangulated mesh in its own frame, placed by one or more matrices.

Importers build one :class:`MeshPart` per *distinct* source mesh (a glTF primitive, a USD prototype mesh) and
one :class:`MeshInstance` per placement, so that instanced geometry is triangulated and welded once and only
transformed per instance (see finalize.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError


@dataclass
class MeshPart:
    """A welded triangle mesh in local coordinates. Vertex attribute arrays all have one row per vertex."""

    name: str
    """The mesh name (trimesh geometry) or prim path (USD prototype mesh), used in messages."""
    positions: np.ndarray
    """(V, 3) float64."""
    triangles: np.ndarray
    """(T, 3) int64, counter-clockwise front faces."""
    normals: np.ndarray
    """(V, 3) float64 unit normals (computed where the source has none)."""
    slots: np.ndarray
    """(T,) int32 material slot of every triangle; a :class:`MeshInstance` maps slots to scene materials."""
    uvs: np.ndarray | None = None
    """(V, 2) float64, v up (glTF/OpenGL convention as in scene.py), or None."""
    colors: np.ndarray | None = None
    """(V, 3) float64 linear RGB multiplied into the albedo, or None."""
    slot_has_color: list[bool] = field(default_factory=list)
    """Per slot: whether ``colors`` carries that slot's requested colour primvar (USD) for its triangles."""

    @property
    def triangle_count(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def vertex_count(self) -> int:
        return int(self.positions.shape[0])


@dataclass
class Owner:
    """The instancing a placement came through (a USD native instance or PointInstancer prototype), kept for
    :mod:`.instancing`: row ``i`` of :attr:`MeshInstance.matrices` is ``local @ frames[i]``, the part placed in its
    prototype, the prototype placed in the world. Flattening ignores it."""

    kind: str
    """What placed it: "usd_instance" (a native instance, ``instanceable = true``) or "point_instancer" (an
    instance of a PointInstancer)."""
    key: str
    """What it instances: a USD prototype's path (``/__Prototype_1``; a PointInstancer prototype that is an
    instanceable reference shares it with the native instances) or, for a PointInstancer prototype that is not
    instanceable, that prototype's path."""
    group: str
    """Placements sharing a group and a row are one instance (the meshes of one prototype, placed together)."""
    local: np.ndarray
    """(4, 4) float64 part-to-prototype transform, row-vector convention."""
    frames: np.ndarray
    """(N, 4, 4) float64 prototype-to-world transforms, one per row of the placement, row-vector convention."""


@dataclass
class MeshInstance:
    """One or more placements of a :class:`MeshPart`."""

    part: MeshPart
    matrices: np.ndarray
    """(N, 4, 4) float64 local-to-world transforms in row-vector convention: ``p_world = [p, 1] @ M``
    (USD's convention; trimesh/glTF column matrices are transposed on the way in)."""
    slot_materials: np.ndarray
    """(S,) int32 scene material index for every slot of the part."""
    path: str = ""
    """Where it was placed (node name, prim path), used in messages."""
    owner: Owner | None = None
    """The instance of a prototype these placements belong to (USD instancing), else None: each placement is
    then its own instance of the part."""

    @property
    def count(self) -> int:
        return int(self.matrices.shape[0])


def check_part(part: MeshPart, *, source: str) -> None:
    """Raise ``index_out_of_range`` / ``non_finite`` naming the mesh, before anything is derived from it."""
    v = part.vertex_count
    if part.triangle_count:
        lo, hi = int(part.triangles.min()), int(part.triangles.max())
        if lo < 0 or hi >= v:
            bad = lo if lo < 0 else hi
            raise AssetError(
                errors.INDEX_OUT_OF_RANGE,
                f"{source}: mesh {part.name!r} has a face referencing vertex {bad}, but only {v} vertices exist",
                source=source,
                where=part.name,
            )
    check_finite_positions(part.positions, source=source, mesh=part.name)


def check_finite_positions(positions: np.ndarray, *, source: str, mesh: str) -> None:
    finite = np.isfinite(positions).all(axis=1)
    if not finite.all():
        first = int(np.argmin(finite))
        raise AssetError(
            errors.NON_FINITE,
            f"{source}: mesh {mesh!r} has {int((~finite).sum())} vertices with NaN/inf coordinates "
            f"(first: vertex {first} = {positions[first].tolist()})",
            source=source,
            where=mesh,
        )


def weld(
    point_ids: np.ndarray, attributes: Sequence[np.ndarray | None]
) -> tuple[np.ndarray, list[np.ndarray | None], np.ndarray]:
    """Merge corners that agree on (point, every attribute) into one vertex.

    ``point_ids`` is (C,) and every attribute (C, k) (or None). Returns (vertex point ids (V,), vertex attributes,
    inverse (C,) corner -> vertex). This is what turns per-corner (faceVarying/uniform) data into an indexed mesh
    with seams split only where the data actually differs. Rows are compared bytewise through a void view so
    np.unique sorts them once, without Python-level hashing.
    """
    cols = [np.asarray(point_ids, dtype=np.float64).reshape(-1, 1)]  # ids < 2**53 are exact in float64
    widths = []
    for a in attributes:
        if a is not None:
            cols.append(np.asarray(a, dtype=np.float64).reshape(len(point_ids), -1))
            widths.append(cols[-1].shape[1])
        else:
            widths.append(0)
    table = np.ascontiguousarray(np.concatenate(cols, axis=1))
    table[table == 0.0] = 0.0  # -0.0 and 0.0 differ bytewise but not in value
    row = np.dtype((np.void, table.dtype.itemsize * table.shape[1]))
    _, first, inverse = np.unique(table.view(row).reshape(-1), return_index=True, return_inverse=True)
    unique_rows = table[first]
    out: list[np.ndarray | None] = []
    col = 1
    for a, w in zip(attributes, widths):
        if a is None:
            out.append(None)
        else:
            out.append(unique_rows[:, col : col + w])
            col += w
    return unique_rows[:, 0].astype(np.int64), out, inverse.reshape(-1).astype(np.int64)


@dataclass
class ImportedParts:
    """What a format importer hands to finalize: placements plus the scene-level facts for the report."""

    instances: list[MeshInstance]
    meshes: int
    """Distinct parts built (each prototype once)."""
    meters_per_unit: float = 1.0
    up_axis: str = "Y"
    subdivision_cages: list[str] = field(default_factory=list)
    subdivided: list[dict[str, Any]] = field(default_factory=list)
    skipped_prims: list[str] = field(default_factory=list)
    variant_sets: list[dict[str, Any]] = field(default_factory=list)
    """Every variant set after the selection: see :attr:`~.report.ImportReport.variant_sets`."""
