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
from .mesh_part import MeshInstance, MeshPart, check_finite_positions
from .normals import normal_matrices
from .report import WarningLog
from .sanity import check_geometry
from .scene import Material, Texture, TriangleScene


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

    groups = _group(instances)
    any_uv = any(g.part.uvs is not None for g in groups)
    any_color = any(g.part.colors is not None for g in groups)

    positions = np.empty((total_v, 3), np.float32)
    normals = np.empty((total_v, 3), np.float32)
    triangles = np.empty((total_t, 3), np.int32)
    material_ids = np.empty(total_t, np.int32)
    # Parts without UVs sample (0, 0) (their textured materials were swapped for untextured ones below);
    # parts without colours multiply by white.
    uvs = np.zeros((total_v, 2), np.float32) if any_uv else None
    colors = np.ones((total_v, 3), np.float32) if any_color else None

    v0 = t0 = 0
    for g in groups:
        part, n = g.part, g.matrices.shape[0]
        nv, nt = part.vertex_count, part.triangle_count
        lin, trans = g.matrices[:, :3, :3], g.matrices[:, 3, :3]
        world = np.matmul(part.positions, lin) + trans[:, None, :]  # (V,3) @ (N,3,3) -> (N,V,3), batched BLAS
        if not np.isfinite(world).all():
            bad = int(np.argmin(np.isfinite(world).reshape(n, -1).all(axis=1)))
            check_finite_positions(world[bad], source=source, mesh=f"{part.name} (placed at {g.paths[bad]})")
        positions[v0 : v0 + n * nv] = world.reshape(-1, 3)
        nmat = normal_matrices(lin)
        wn = np.matmul(part.normals, nmat).reshape(-1, 3)
        normals[v0 : v0 + n * nv] = _unit(wn, part.normals, n)

        # A mirroring transform (negative determinant) turns counter-clockwise faces clockwise: swap two
        # corners so front faces stay front faces (glTF and USD both specify this).
        det = np.linalg.det(lin)
        offsets = (v0 + nv * np.arange(n, dtype=np.int64))[:, None, None]
        tri = np.broadcast_to(part.triangles[None], (n, nt, 3)) + offsets
        mirrored = det < 0
        if mirrored.any():
            tri = tri.copy()
            tri[mirrored] = tri[mirrored][:, :, [0, 2, 1]]
        triangles[t0 : t0 + n * nt] = tri.reshape(-1, 3)

        slot_mats = g.slot_materials
        if part.uvs is None:
            slot_mats = np.vectorize(table.untextured, otypes=[np.int32])(slot_mats) if slot_mats.size else slot_mats
            if any(table.materials[int(m)].texture is not None for m in g.slot_materials.reshape(-1)):
                log.warn(
                    f"mesh {part.name!r} has a textured material but no texture coordinates; "
                    f"the texture is ignored for it"
                )
        material_ids[t0 : t0 + n * nt] = np.take_along_axis(
            slot_mats, np.broadcast_to(part.slots[None], (n, nt)).astype(np.int64), axis=1
        ).reshape(-1)
        if uvs is not None and part.uvs is not None:
            uvs[v0 : v0 + n * nv] = np.tile(part.uvs, (n, 1))
        if colors is not None and part.colors is not None:
            colors[v0 : v0 + n * nv] = np.tile(part.colors, (n, 1))
        v0 += n * nv
        t0 += n * nt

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
    return [
        _Group(part, np.concatenate(mats), np.concatenate(slots), paths)
        for part, mats, slots, paths in pending.values()
    ]
