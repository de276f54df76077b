"""Validate importer output and flatten it into one world-space :class:`TriangleScene`.

This is where instancing pays off: every distinct :class:`MeshPart` is transformed by all of its placement
matrices in one batched einsum and written straight into preallocated output arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .limits import ImportLimits
from .materials import MaterialTable
from .memory_budget import check_flatten_memory
from .mesh_part import MeshInstance, MeshPart, check_finite_positions
from .normals import normal_matrices
from .report import WarningLog
from .sanity import check_geometry
from .scene import Material, Texture, TriangleScene

ASSEMBLE_CHUNK_VERTICES = 1 << 18
"""Vertices placed per batch while flattening: bounds the float64 temporaries (~100 bytes a vertex)."""


@dataclass
class _Arrays:
    """The flattened scene's arrays, preallocated and filled part by part."""

    positions: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    material_ids: np.ndarray
    uvs: np.ndarray | None
    colors: np.ndarray | None


@dataclass
class _Group:
    part: MeshPart
    matrices: np.ndarray  # (N, 4, 4)
    slot_materials: np.ndarray  # (N, S): per placement, since bindings may differ between instances
    paths: list[str]


def check_limits(instances: list[MeshInstance], limits: ImportLimits, *, source: str) -> tuple[int, int, int]:
    """Totals (triangles, vertices, placements), raising ``too_large`` before anything is expanded."""
    tris = sum(i.part.triangle_count * i.count for i in instances)
    verts = sum(i.part.vertex_count * i.count for i in instances)
    placed = sum(i.count for i in instances)
    for what, value, limit in (
        ("triangles", tris, min(limits.max_triangles, 2**31 - 1)),  # int32 indices
        ("vertices", verts, min(limits.max_vertices, 2**31 - 1)),
        ("mesh instances", placed, limits.max_instances),
    ):
        if value > limit:
            raise AssetError(
                errors.TOO_LARGE,
                f"{source}: the flattened scene has {value} {what}, over the limit of {limit}",
                source=source,
            )
    return tris, verts, placed


def assemble(
    instances: list[MeshInstance], table: MaterialTable, limits: ImportLimits, log: WarningLog, *, source: str
) -> tuple[TriangleScene, int]:
    """Flatten placed parts into a validated TriangleScene (float32 positions/normals, int32 indices), checked by
    :func:`~nbvh.worker.assets.sanity.check_geometry`; returns it and the zero-area triangles dropped."""
    instances = [i for i in instances if i.part.triangle_count and i.count]
    if not instances:
        raise AssetError(errors.EMPTY, f"{source}: the asset contains no triangles to render", source=source)
    total_t, total_v, _ = check_limits(instances, limits, source=source)

    any_uv = any(i.part.uvs is not None for i in instances)
    any_color = any(i.part.colors is not None for i in instances)
    check_flatten_memory(total_v, total_t, uvs=any_uv, colors=any_color, source=source)
    groups = _group(instances)

    # Parts without UVs sample (0, 0) (their textured materials were swapped for untextured ones below);
    # parts without colours multiply by white.
    out = _Arrays(
        positions=np.empty((total_v, 3), np.float32),
        normals=np.empty((total_v, 3), np.float32),
        triangles=np.empty((total_t, 3), np.int32),
        material_ids=np.empty(total_t, np.int32),
        uvs=np.zeros((total_v, 2), np.float32) if any_uv else None,
        colors=np.ones((total_v, 3), np.float32) if any_color else None,
    )

    v0 = t0 = 0
    for g in groups:
        # A few placements at a time: the float64 temporaries of one batch are ~100 bytes a vertex, so one batch of
        # every placement of a part (millions, from a few kB of nested instancers) would need many times the
        # scene's own size.
        per_chunk = max(1, ASSEMBLE_CHUNK_VERTICES // max(1, g.part.vertex_count))
        for first in range(0, g.matrices.shape[0], per_chunk):
            chunk = slice(first, first + per_chunk)
            _place(g.part, g.matrices[chunk], g.slot_materials[chunk], g.paths[chunk], table, v0, t0, out, source)
            n = g.matrices[chunk].shape[0]
            v0 += n * g.part.vertex_count
            t0 += n * g.part.triangle_count
        if g.part.uvs is None and any(
            table.materials[int(m)].texture is not None for m in g.slot_materials.reshape(-1)
        ):
            log.warn(
                f"mesh {g.part.name!r} has a textured material but no texture coordinates; "
                "the texture is ignored for it"
            )
    positions, normals, triangles, material_ids = out.positions, out.normals, out.triangles, out.material_ids
    uvs, colors = out.uvs, out.colors

    degenerates = check_geometry(positions, triangles, source=source)
    if degenerates.dropped:
        triangles, material_ids = triangles[degenerates.keep], material_ids[degenerates.keep]
        log.warn(f"{source}: {degenerates.dropped} zero-area triangle(s) dropped (repeated or collinear corners)")
    materials, textures, material_ids = _compact(table.materials, table.textures, material_ids)
    scene = TriangleScene(
        positions=positions,
        triangles=triangles,
        normals=normals,
        material_ids=material_ids,
        materials=materials,
        textures=textures,
        uvs=uvs,
        vertex_colors=colors,
    )
    try:
        scene.validate()
    except ValueError as exc:  # an importer bug, but report it in the same vocabulary
        raise AssetError(errors.UNREADABLE, f"{source}: imported scene is inconsistent: {exc}", source=source) from exc
    return scene, degenerates.dropped


def _place(
    part: MeshPart,
    matrices: np.ndarray,
    slot_materials: np.ndarray,
    paths: list[str],
    table: MaterialTable,
    v0: int,
    t0: int,
    out: _Arrays,
    source: str,
) -> None:
    """Write ``part`` under each of ``matrices`` into ``out`` from vertex ``v0`` and triangle ``t0`` on."""
    n, nv, nt = matrices.shape[0], part.vertex_count, part.triangle_count
    lin, trans = matrices[:, :3, :3], matrices[:, 3, :3]
    world = np.matmul(part.positions, lin) + trans[:, None, :]  # (V,3) @ (N,3,3) -> (N,V,3), batched BLAS
    if not np.isfinite(world).all():
        bad = int(np.argmin(np.isfinite(world).reshape(n, -1).all(axis=1)))
        check_finite_positions(world[bad], source=source, mesh=f"{part.name} (placed at {paths[bad]})")
    out.positions[v0 : v0 + n * nv] = world.reshape(-1, 3)
    wn = np.matmul(part.normals, normal_matrices(lin)).reshape(-1, 3)
    out.normals[v0 : v0 + n * nv] = _unit(wn, part.normals, n)

    # A mirroring transform (negative determinant) turns counter-clockwise faces clockwise: swap two
    # corners so front faces stay front faces (glTF and USD both specify this).
    offsets = (v0 + nv * np.arange(n, dtype=np.int64))[:, None, None]
    tri = np.broadcast_to(part.triangles[None], (n, nt, 3)) + offsets
    mirrored = np.linalg.det(lin) < 0
    if mirrored.any():
        tri[mirrored] = tri[mirrored][:, :, [0, 2, 1]]
    out.triangles[t0 : t0 + n * nt] = tri.reshape(-1, 3)

    slot_mats = slot_materials
    if part.uvs is None and slot_mats.size:
        slot_mats = np.vectorize(table.untextured, otypes=[np.int32])(slot_mats)
    out.material_ids[t0 : t0 + n * nt] = np.take_along_axis(
        slot_mats, np.broadcast_to(part.slots[None], (n, nt)).astype(np.int64), axis=1
    ).reshape(-1)
    if out.uvs is not None and part.uvs is not None:
        out.uvs[v0 : v0 + n * nv] = np.tile(part.uvs, (n, 1))
    if out.colors is not None and part.colors is not None:
        out.colors[v0 : v0 + n * nv] = np.tile(part.colors, (n, 1))


def _compact(
    materials: list[Material], textures: list[Texture], material_ids: np.ndarray
) -> tuple[list[Material], list[Texture], np.ndarray]:
    """Drop materials no triangle uses and textures no kept material uses (fallback variants, textures of
    meshes without UVs), renumbering the rest: decoded textures count towards the scene's size."""
    used = np.unique(material_ids)
    remap = np.full(len(materials), -1, np.int32)
    remap[used] = np.arange(len(used), dtype=np.int32)
    kept = [materials[int(i)] for i in used]
    tex_used = sorted({m.texture for m in kept if m.texture is not None})
    tex_remap = {old: new for new, old in enumerate(tex_used)}
    out = [
        Material(name=m.name, base_color=m.base_color, texture=None if m.texture is None else tex_remap[m.texture])
        for m in kept
    ]
    return out, [textures[i] for i in tex_used], remap[material_ids]


def _unit(world_normals: np.ndarray, local_normals: np.ndarray, n: int) -> np.ndarray:
    """Normalise transformed normals; rows a degenerate transform zeroed keep their local direction."""
    length = np.sqrt(np.einsum("ij,ij->i", world_normals, world_normals))
    bad = ~(length > 1e-20)
    out = world_normals / np.where(bad, 1.0, length)[:, None]
    if bad.any():
        out[bad] = np.tile(local_normals, (n, 1))[bad]
    return out


def _group(instances: list[MeshInstance]) -> list[_Group]:
    """Merge the placements of each distinct part (in first-seen order) so it is transformed in one batch."""
    pending: dict[int, tuple[MeshPart, list[np.ndarray], list[np.ndarray], list[str]]] = {}
    for inst in instances:
        mats = np.asarray(inst.matrices, np.float64).reshape(-1, 4, 4)
        slot_row = np.asarray(inst.slot_materials, np.int32).reshape(1, -1)
        entry = pending.setdefault(id(inst.part), (inst.part, [], [], []))
        entry[1].append(mats)
        entry[2].append(np.repeat(slot_row, mats.shape[0], axis=0))
        entry[3].extend([inst.path] * mats.shape[0])
    return [_Group(part, _joined(mats), _joined(slots), paths) for part, mats, slots, paths in pending.values()]


def _joined(arrays: list[np.ndarray]) -> np.ndarray:
    """One array of them all; the array itself when there is one (a PointInstancer's millions of placements
    should not be copied to be grouped with nothing)."""
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
