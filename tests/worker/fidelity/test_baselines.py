"""Classical baselines: runtime bytes, decimation to a byte budget, Draco size (small procedural meshes)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from nbvh.worker.assets.scene import Material, Texture, TriangleScene
from nbvh.worker.bvh import build_bvh
from nbvh.worker.fidelity.baselines import (
    Decimated,
    decimate_to_bytes,
    downsample_textures,
    draco_bytes,
    runtime_bytes,
    texture_levels,
)

RED = np.array([0.9, 0.1, 0.1], np.float32)
BLUE = np.array([0.1, 0.1, 0.9], np.float32)


def sphere_scene(
    subdivisions: int = 4,
    *,
    two_colours: bool = False,
    colours: bool = False,
    inverted_normals: bool = False,
    offset=(0.0, 0.0, 0.0),
) -> TriangleScene:
    m = trimesh.creation.icosphere(subdivisions)
    pos = (m.vertices + np.asarray(offset)).astype(np.float32)
    normals = m.vertex_normals.astype(np.float32) * (-1.0 if inverted_normals else 1.0)
    tri = m.faces.astype(np.int32)
    mats = [Material("red", RED)]
    ids = np.zeros(len(tri), np.int32)
    if two_colours:
        mats.append(Material("blue", BLUE))
        ids = (m.vertices[m.faces].mean(axis=1)[:, 2] < 0).astype(np.int32)
    vc = ((m.vertices + 1.0) * 0.5).astype(np.float32) if colours else None
    return TriangleScene(
        positions=pos, triangles=tri, normals=normals, material_ids=ids, materials=mats, vertex_colors=vc
    )


def wavy(x, y):
    return 0.05 * np.sin(6.0 * x) * np.cos(5.0 * y)


def grid_scene(n: int = 40, *, seam: bool = False, texture: int = 16) -> TriangleScene:
    """A wavy unit quad grid, uv = (x, y), one textured material. With ``seam`` the column x = 0.5 is split:
    triangles right of it use duplicated vertices whose uv is (x + 1, y) (two UV charts)."""
    xs, ys = np.meshgrid(np.linspace(0.0, 1.0, n + 1), np.linspace(0.0, 1.0, n + 1))
    x, y = xs.ravel(), ys.ravel()
    pos = np.stack([x, y, wavy(x, y)], axis=1)
    uv = np.stack([x, y], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tri = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    if seam:
        right = pos[tri].mean(axis=1)[:, 0] > 0.5
        dup = np.flatnonzero(x >= 0.5 - 1e-9)  # the right half's vertices, seam column included
        remap = np.arange(len(pos))
        remap[dup] = len(pos) + np.arange(dup.size)
        pos = np.concatenate([pos, pos[dup]])
        uv = np.concatenate([uv, uv[dup] + (1.0, 0.0)])
        tri = np.where(right[:, None], remap[tri], tri)
        keep = np.unique(tri)  # drop the left copies only the right half used
        compact = np.full(len(pos), -1)
        compact[keep] = np.arange(keep.size)
        pos, uv, tri = pos[keep], uv[keep], compact[tri]
    mesh = trimesh.Trimesh(pos, tri, process=False)
    rng = np.random.default_rng(0)
    tex = Texture("checker", rng.random((texture, texture, 3)).astype(np.float32))
    return TriangleScene(
        positions=pos.astype(np.float32),
        triangles=tri.astype(np.int32),
        normals=mesh.vertex_normals.astype(np.float32),
        material_ids=np.zeros(len(tri), np.int32),
        materials=[Material("tex", texture=0)],
        textures=[tex],
        uvs=uv.astype(np.float32),
    )


# -- runtime_bytes -------------------------------------------------------------------------------------------


def test_runtime_bytes_formula_quad():
    # 4 vertices, 2 triangles (one BVH leaf), uvs, a 2x2 texture: 4*(12+12+8) + 2*12 + 2*2*4 + 1*32 = 200
    scene = TriangleScene(
        positions=np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32),
        triangles=np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        normals=np.tile([0, 0, 1], (4, 1)).astype(np.float32),
        material_ids=np.zeros(2, np.int32),
        materials=[Material("m", texture=0)],
        textures=[Texture("t", np.zeros((2, 2, 3), np.float32))],
        uvs=np.zeros((4, 2), np.float32),
    )
    assert runtime_bytes(scene) == 200


def test_runtime_bytes_formula_sphere():
    scene = sphere_scene(4)
    assert (scene.vertex_count, scene.triangle_count) == (2562, 5120)
    nodes = build_bvh(scene.positions, scene.triangles).node_count
    assert 5120 - 1 <= nodes <= 2 * 5120 - 1  # leaves of 1-2 triangles in a binary tree
    assert runtime_bytes(scene) == 24 * 2562 + 12 * 5120 + 32 * nodes


# -- decimate_to_bytes -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.7, 0.4, 0.15, 0.04])
def test_decimate_hits_target(fraction):
    scene = sphere_scene(4)
    target = int(runtime_bytes(scene) * fraction)
    d = decimate_to_bytes(scene, target)
    assert isinstance(d, Decimated)
    assert d.warning is None
    assert target * 0.98 <= d.runtime_bytes <= target
    assert d.runtime_bytes == runtime_bytes(d.scene)
    assert d.target_bytes == target
    assert d.triangles == d.scene.triangle_count < scene.triangle_count
    assert d.reduction == pytest.approx(1.0 - d.triangles / scene.triangle_count)
    assert 1 <= d.runs <= 6
    d.scene.validate()
    # still a sphere: vertices near the unit sphere, normals unit and outward
    r = np.linalg.norm(d.scene.positions, axis=1)
    assert np.all(np.abs(r - 1.0) < 0.1)
    assert np.allclose(np.linalg.norm(d.scene.normals, axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", d.scene.normals, d.scene.positions / r[:, None]) > 0.8)


def test_decimate_tighter_tolerance():
    scene = sphere_scene(4)
    target = int(runtime_bytes(scene) * 0.3)
    d = decimate_to_bytes(scene, target, tolerance=0.005)
    assert d.warning is None and target * 0.995 <= d.runtime_bytes <= target


def test_target_above_original_returns_it_unchanged():
    scene = sphere_scene(3)
    b = runtime_bytes(scene)
    for target in (b, 10 * b):
        d = decimate_to_bytes(scene, target)
        assert d.scene is scene
        assert (d.runtime_bytes, d.triangles, d.reduction, d.warning) == (b, scene.triangle_count, 0.0, None)


def test_unreachable_target_gives_minimum_with_warning():
    scene = sphere_scene(4)
    d = decimate_to_bytes(scene, 100)
    assert d.warning is not None and "smallest" in d.warning
    assert d.runtime_bytes > 100
    assert d.runtime_bytes == runtime_bytes(d.scene)
    assert 1 <= d.triangles <= 8
    d.scene.validate()


def test_textures_alone_exceed_target():
    scene = grid_scene(20, texture=64)  # 64 * 64 * 4 = 16 KiB of texels
    d = decimate_to_bytes(scene, 10_000)
    assert d.warning is not None and "textures" in d.warning
    assert d.scene.textures[0] is scene.textures[0]
    assert d.runtime_bytes > 16384 and d.triangles <= 8
    d.scene.validate()


def flat_shaded(scene: TriangleScene) -> TriangleScene:
    """Every corner its own vertex with the face normal (as a hard-edged glTF stores it)."""
    corners = scene.triangles.reshape(-1)
    pos = scene.positions[corners]
    tri = np.arange(corners.size, dtype=np.int32).reshape(-1, 3)
    p = pos[tri]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    return TriangleScene(
        positions=pos,
        triangles=tri,
        normals=np.repeat(fn, 3, axis=0).astype(np.float32),
        material_ids=scene.material_ids.copy(),
        materials=scene.materials,
    )


def test_flat_shaded_mesh_is_welded_before_decimation():
    scene = flat_shaded(sphere_scene(4))
    assert scene.vertex_count == 3 * 5120
    target = int(runtime_bytes(scene) * 0.1)
    d = decimate_to_bytes(scene, target)
    out = d.scene
    assert d.warning is None and target * 0.98 <= d.runtime_bytes <= target
    assert _border_vertices(out).shape[0] == 0  # closed: decimated as one surface, not 5120 islands
    assert out.vertex_count < 0.6 * out.triangle_count
    r = np.linalg.norm(out.positions, axis=1)
    assert np.all(np.abs(r - 1.0) < 0.1)
    assert np.all(np.einsum("ij,ij->i", out.normals, out.positions / r[:, None]) > 0.9)  # smooth normals


def test_welded_full_mesh_that_fits_is_returned_with_a_warning():
    scene = flat_shaded(sphere_scene(3))
    welded_full = 24 * 642 + 12 * 1280 + 32 * build_bvh(scene.positions, scene.triangles).node_count
    d = decimate_to_bytes(scene, int(welded_full * 1.2))
    assert d.triangles == 1280 and d.reduction == 0.0
    assert d.scene.vertex_count == 642
    assert d.warning is not None and "no decimation needed" in d.warning


def test_two_materials_stay_on_their_sides():
    scene = sphere_scene(4, two_colours=True)
    d = decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.1))
    out = d.scene
    assert len(out.materials) == 2 and out.materials[1].name == "blue"
    z = out.positions[out.triangles].mean(axis=1)[:, 2]
    assert np.all(out.material_ids[z > 0.15] == 0)
    assert np.all(out.material_ids[z < -0.15] == 1)
    assert (out.material_ids == 0).sum() > 50 and (out.material_ids == 1).sum() > 50


def test_vertex_colours_follow_the_surface():
    scene = sphere_scene(4, colours=True)
    d = decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.1))
    out = d.scene
    assert out.vertex_colors is not None and out.vertex_colors.shape == (out.vertex_count, 3)
    expected = (out.positions / np.linalg.norm(out.positions, axis=1, keepdims=True) + 1.0) * 0.5
    assert np.abs(out.vertex_colors - expected).max() < 0.05


def test_inverted_normals_keep_their_orientation():
    scene = sphere_scene(4, inverted_normals=True)
    out = decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.2)).scene
    radial = out.positions / np.linalg.norm(out.positions, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", out.normals, radial) < -0.8)


def test_uvs_interpolated_on_the_surface():
    scene = grid_scene(40)
    d = decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.5))
    out = d.scene
    assert d.warning is None and out.uvs is not None and out.uvs.shape == (out.vertex_count, 2)
    assert out.textures[0] is scene.textures[0] and out.materials[0].texture == 0
    assert np.abs(out.uvs - out.positions[:, :2]).max() < 0.01
    assert np.all(out.uvs >= -1e-6) and np.all(out.uvs <= 1 + 1e-6)


def _border_vertices(scene: TriangleScene) -> np.ndarray:
    """Positions of the vertices on border edges (edges of one triangle) once welded by position."""
    welded, weld = np.unique(scene.positions, axis=0, return_inverse=True)
    t = weld.reshape(-1)[scene.triangles]
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() <= 2
    return welded[np.unique(uniq[counts == 1])]


def test_uv_seam_stays_split_and_closed():
    scene = grid_scene(40, seam=True)
    assert scene.vertex_count == 41 * 41 + 41
    d = decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.3))
    out = d.scene
    assert d.warning is None
    offset = out.uvs[:, 0] - out.positions[:, 0]  # 0 on the left chart, 1 on the right one
    chart = np.rint(offset)
    assert set(np.unique(chart)) == {0.0, 1.0}
    assert np.all(np.abs(out.uvs[:, 1] - out.positions[:, 1]) < 0.01)
    corner_chart = chart[out.triangles]
    assert np.all(corner_chart == corner_chart[:, :1])  # no triangle mixes the two charts
    cx = out.positions[out.triangles].mean(axis=1)[:, 0]
    far = (cx < 0.4) | (cx > 0.6)
    assert np.all(corner_chart[cx < 0.4] == 0) and np.all(corner_chart[cx > 0.6] == 1)
    assert np.abs(offset - chart)[np.unique(out.triangles[far])].max() < 0.01
    # welded by position, the decimated surface's only border is the square's outline: no crack at the seam
    border = _border_vertices(out)
    assert np.minimum.reduce([border[:, 0], 1 - border[:, 0], border[:, 1], 1 - border[:, 1]]).max() < 0.03


def test_multi_part_scene():
    a = sphere_scene(3, offset=(-2.0, 0.0, 0.0))
    b = sphere_scene(3, offset=(2.0, 0.0, 0.0))
    scene = TriangleScene(
        positions=np.concatenate([a.positions, b.positions]),
        triangles=np.concatenate([a.triangles, b.triangles + a.vertex_count]),
        normals=np.concatenate([a.normals, b.normals]),
        material_ids=np.concatenate([np.zeros(a.triangle_count, np.int32), np.ones(b.triangle_count, np.int32)]),
        materials=[Material("red", RED), Material("blue", BLUE)],
    )
    d = decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.2))
    out = d.scene
    assert d.warning is None
    x = out.positions[out.triangles].mean(axis=1)[:, 0]
    assert np.all(out.material_ids[x < 0] == 0) and np.all(out.material_ids[x > 0] == 1)
    assert 0.3 < (x < 0).mean() < 0.7


def test_deterministic():
    scene = grid_scene(30, seam=True)
    target = int(runtime_bytes(scene) * 0.25)
    d1, d2 = decimate_to_bytes(scene, target), decimate_to_bytes(scene, target)
    assert d1.runtime_bytes == d2.runtime_bytes and d1.runs == d2.runs
    for name in ("positions", "triangles", "normals", "material_ids", "uvs"):
        assert np.array_equal(getattr(d1.scene, name), getattr(d2.scene, name)), name


def test_bad_arguments():
    scene = sphere_scene(2)
    with pytest.raises(ValueError):
        decimate_to_bytes(scene, 0)
    with pytest.raises(ValueError):
        decimate_to_bytes(scene, 1000, tolerance=1.5)


# -- decimate_to_bytes: parts ----------------------------------------------------------------------------------


def parts_scene(*meshes: trimesh.Trimesh) -> TriangleScene:
    """One scene of the given trimesh parts, part i with its own material i."""
    pos = np.concatenate([m.vertices for m in meshes]).astype(np.float32)
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    tri = np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]).astype(np.int32)
    normals = np.concatenate([m.vertex_normals for m in meshes]).astype(np.float32)
    ids = np.concatenate([np.full(len(m.faces), i, np.int32) for i, m in enumerate(meshes)])
    mats = [
        Material(f"part{i}", np.array([0.1 + 0.8 * i / len(meshes), 0.5, 0.5], np.float32)) for i in range(len(meshes))
    ]
    return TriangleScene(positions=pos, triangles=tri, normals=normals, material_ids=ids, materials=mats)


def box_at(size, centre) -> trimesh.Trimesh:
    b = trimesh.creation.box(np.broadcast_to(np.asarray(size, float), (3,)))
    b.apply_translation(centre)
    return b


def test_small_part_is_not_deleted():
    # A 20k-triangle sphere, a 12-triangle block standing on a 12-triangle ground slab, at 1.2 % of the bytes:
    # decimated as one mesh, the block's collapses cost less quadric error than the sphere's, so it vanished.
    sphere = trimesh.creation.icosphere(5)
    block = box_at(0.1, (2.0, 0.0, -0.95))
    ground = box_at((6.0, 3.0, 0.02), (0.5, 0.0, -1.01))
    scene = parts_scene(sphere, block, ground)
    target = int(runtime_bytes(scene) * 0.012)  # ~15 kB: one collapse is ~2-4 % of it
    d = decimate_to_bytes(scene, target)
    assert target * 0.97 <= d.runtime_bytes <= target
    assert d.warning is None or "tolerance" in d.warning
    out = d.scene
    out.validate()
    counts = np.bincount(out.material_ids, minlength=3)
    assert counts[1] == 12 and counts[2] == 12  # parts of <= 12 triangles are copied whole
    assert 100 < counts[0] < 300
    block_tri = out.positions[out.triangles[out.material_ids == 1]].reshape(-1, 3)
    assert np.allclose(
        np.sort(np.unique(block_tri, axis=0), axis=0),
        np.sort(np.unique(block.vertices.astype(np.float32), axis=0), axis=0),
    )
    # the block touches the ground slab: each keeps its own material (the source is searched per part)
    ground_z = out.positions[out.triangles[out.material_ids == 2]].reshape(-1, 3)[:, 2]
    assert np.all(ground_z < -0.99)


def test_many_small_parts_and_one_sphere_hit_the_budget():
    rng = np.random.default_rng(1)
    tet = trimesh.Trimesh(
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.05,
        [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        process=False,
    )
    tets = []
    for i in range(200):
        t = tet.copy()
        t.apply_translation([3.0 + (i % 20) * 0.1, (i // 20) * 0.1, rng.uniform(-0.5, 0.5)])
        tets.append(t)
    sphere = trimesh.creation.icosphere(5)
    scene = parts_scene(sphere, trimesh.util.concatenate(tets))  # material 1 for all 200 tetrahedra
    target = int(runtime_bytes(scene) * 0.15)  # the tetrahedra alone take ~4 % of the bytes
    d = decimate_to_bytes(scene, target)
    assert d.warning is None and target * 0.98 <= d.runtime_bytes <= target
    counts = np.bincount(d.scene.material_ids, minlength=2)
    assert counts[1] == 800  # every tetrahedron kept
    assert 1000 < counts[0] < 0.2 * sphere.faces.shape[0]
    d2 = decimate_to_bytes(scene, target)
    assert np.array_equal(d.scene.positions, d2.scene.positions)
    assert np.array_equal(d.scene.triangles, d2.scene.triangles)


def test_parts_share_one_reduction_ratio():
    fine = sphere_scene(4, offset=(-2.0, 0.0, 0.0))  # 5120 triangles
    coarse_mesh = trimesh.creation.icosphere(3)  # 1280 triangles
    coarse_mesh.apply_translation((2.0, 0.0, 0.0))
    scene = parts_scene(trimesh.Trimesh(fine.positions, fine.triangles, process=False), coarse_mesh)
    d = decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.2))
    assert d.warning is None
    counts = np.bincount(d.scene.material_ids, minlength=2)
    kept = counts / np.array([5120, 1280])
    assert 0.05 < kept[0] < 0.5 and abs(kept[0] - kept[1]) < 3.0 / 1280


def test_every_part_keeps_at_least_the_floor():
    ico = trimesh.creation.icosphere(1)  # 80 triangles each
    small = [ico.copy().apply_translation((3.0 * (i + 1), 0.0, 0.0)) for i in range(30)]
    scene = parts_scene(trimesh.creation.icosphere(5), *small)
    target = int(runtime_bytes(scene) * 0.03)  # a shared ratio below 12 / 80
    d = decimate_to_bytes(scene, target)
    assert d.warning is None and target * 0.98 <= d.runtime_bytes <= target
    counts = np.bincount(d.scene.material_ids, minlength=31)
    assert counts[1:].min() >= 12 and counts[1:].max() <= 14
    d.scene.validate()


def test_floors_shrink_only_when_the_budget_leaves_no_room():
    ico = trimesh.creation.icosphere(2)  # 320 triangles each
    scene = parts_scene(*[ico.copy().apply_translation((3.0 * i, 0.0, 0.0)) for i in range(40)])
    floor_bytes = runtime_bytes(decimate_to_bytes(scene, int(runtime_bytes(scene) * 0.04)).scene)
    target = int(floor_bytes * 0.7)  # less than 40 parts at 12 triangles each
    d = decimate_to_bytes(scene, target)
    assert d.runtime_bytes <= target
    assert d.warning is not None and "no room for 12" in d.warning
    counts = np.bincount(d.scene.material_ids, minlength=40)
    assert counts.min() >= 4 and counts.max() < 12


def test_a_part_that_stalls_leaves_its_share_to_the_others():
    # fast_simplification cannot collapse a UV sphere's pole fans: it stalls at ~9 % whatever the target.
    uv = trimesh.creation.uv_sphere(count=[72, 144])  # 40320 triangles
    ico = trimesh.creation.icosphere(4)  # 5120 triangles
    ico.apply_translation((3.0, 0.0, 0.0))
    scene = parts_scene(uv, ico)
    target = int(runtime_bytes(scene) * 0.09)
    d = decimate_to_bytes(scene, target)
    assert d.warning is None and target * 0.98 <= d.runtime_bytes <= target
    counts = np.bincount(d.scene.material_ids, minlength=2)
    assert counts[0] > 0.08 * 40320  # stalled above its 9 % share
    assert 0.02 * 5120 < counts[1] < 0.09 * 5120  # so the icosphere gave up more


def test_targets_split_by_one_ratio_with_floors():
    from nbvh.worker.fidelity.baselines import _Prepared

    ico = trimesh.creation.icosphere(1)
    parts = [
        trimesh.creation.icosphere(4),
        ico.copy().apply_translation((3.0, 0, 0)),
        box_at(0.5, (6.0, 0, 0)),
        trimesh.Trimesh([[9, 0, 0], [10, 0, 0], [9, 1, 0]], [[0, 1, 2]], process=False),
    ]
    prep = _Prepared(parts_scene(*parts))
    n = prep.part_tri
    assert sorted(n.tolist()) == [1, 12, 80, 5120]
    assert prep.min_count == 4 + 4 + 4 + 1
    for count in (prep.min_count, 20, 29, 30, 100, 500, 1000, 3333, int(n.sum()) - 1, int(n.sum())):
        t, floor = prep.targets(count)
        assert int(t.sum()) == count
        assert np.all(t <= n) and np.all(t >= np.minimum(n, floor))
    t, floor = prep.targets(1000)
    assert floor == 12 and t[n == 1] == 1 and t[n == 12] == 12
    r = t[n == 5120] / 5120
    assert abs(t[n == 80] - max(12, r * 80)) <= 1


# -- draco_bytes -------------------------------------------------------------------------------------------------


def test_draco_bytes_positive_and_smaller_than_raw():
    scene = sphere_scene(4)
    raw = scene.positions.nbytes + scene.triangles.nbytes  # float32 positions, int32 indices
    size = draco_bytes(scene)
    assert 0 < size < raw / 4


def test_draco_bytes_grows_with_quantization_bits():
    scene = sphere_scene(4)
    sizes = [draco_bytes(scene, quantization_bits=q) for q in (8, 11, 14, 20)]
    assert sizes == sorted(sizes) and len(set(sizes)) == 4


def test_draco_bytes_counts_uvs_and_textures():
    scene = grid_scene(20)
    bare = TriangleScene(
        positions=scene.positions,
        triangles=scene.triangles,
        normals=scene.normals,
        material_ids=scene.material_ids,
        materials=[Material("plain")],
    )
    with_uv = TriangleScene(
        positions=scene.positions,
        triangles=scene.triangles,
        normals=scene.normals,
        material_ids=scene.material_ids,
        materials=[Material("plain")],
        uvs=scene.uvs,
    )
    b, u, full = draco_bytes(bare), draco_bytes(with_uv), draco_bytes(scene)
    assert 0 < b < u < full
    assert full - u > 16 * 16 * 3 * 0.5  # the random 16x16 texture barely compresses
    assert draco_bytes(scene, include_normals=True) > full


def test_draco_bytes_per_material():
    one = sphere_scene(4)
    two = sphere_scene(4, two_colours=True)
    assert draco_bytes(two) > draco_bytes(one)  # two primitives; the equator vertices twice


def test_draco_bytes_counts_vertex_colours():
    plain, coloured = sphere_scene(4), sphere_scene(4, colours=True)
    assert draco_bytes(coloured) > draco_bytes(plain) == draco_bytes(coloured, include_vertex_colors=False)


# -- textured baselines: mip levels and the split of the bytes -------------------------------------------------
def test_downsample_textures_averages_2x2_texels_in_linear_light():
    scene = grid_scene(8, texture=8)
    pixels = scene.textures[0].pixels
    once = downsample_textures(scene, 1)
    assert once.textures[0].pixels.shape == (4, 4, 3) and once.textures[0].nbytes_decoded * 4 == 8 * 8 * 4
    np.testing.assert_allclose(once.textures[0].pixels[1, 2], pixels[2:4, 4:6].reshape(4, 3).mean(axis=0), rtol=1e-6)
    assert once.positions is scene.positions and once.uvs is scene.uvs  # geometry and UVs untouched
    assert downsample_textures(scene, 0) is scene
    tiny = downsample_textures(scene, 10)  # stops at 1 x 1: the texture's mean
    assert tiny.textures[0].pixels.shape == (1, 1, 3)
    np.testing.assert_allclose(tiny.textures[0].pixels[0, 0], pixels.reshape(-1, 3).mean(axis=0), rtol=1e-5)
    odd = Texture("odd", np.ones((5, 3, 3), np.float32))
    assert downsample_textures(dataclasses.replace(scene, textures=[odd]), 1).textures[0].pixels.shape == (2, 1, 3)


def test_texture_levels_start_where_geometry_fits_and_stop_at_a_small_share():
    scene = grid_scene(20, texture=256)  # 262,144 B of texels
    assert texture_levels(sphere_scene(), 10_000) == [0]  # untextured
    levels = texture_levels(scene, 100_000)
    assert levels[0] == 1  # 128 x 128 (65,536 B) is the first level under the budget
    share = [sum(t.nbytes_decoded for t in downsample_textures(scene, k).textures) / 100_000 for k in levels]
    assert share[-1] <= 1 / 64 < share[-2] and levels == list(range(levels[0], levels[-1] + 1))


@pytest.mark.slow  # decimates and renders every candidate split
def test_the_textured_baseline_takes_the_split_that_renders_best(tmp_path):
    from nbvh.worker.fidelity.render import framed_cameras
    from nbvh.worker.fidelity.report import decimation_baseline
    from nbvh.worker.oracle import EmbreeOracle

    scene = grid_scene(60, texture=256)
    target = runtime_bytes(scene) // 3
    cameras = framed_cameras(scene.positions, "Z", 2, 160, 120)
    dec, level, candidates = decimation_baseline(scene, target, cameras, EmbreeOracle(scene), 1.5)
    assert [c["texture_halvings"] for c in candidates] == texture_levels(scene, target)
    fitting = [c for c in candidates if c["runtime_bytes"] <= target]
    best = min(fitting, key=lambda c: c["preview_flip"])
    assert level == best["texture_halvings"] and dec.runtime_bytes == best["runtime_bytes"] <= target
    assert sum(t.nbytes_decoded for t in dec.scene.textures) == best["texture_bytes"]
