"""glTF/GLB, OBJ+MTL, PLY and STL through nbvh.worker.assets (trimesh path)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from asset_builders import (
    BOTTOM_RIGHT,
    QUAD_INDICES,
    QUAD_POSITIONS,
    TOP_LEFT,
    TOP_RIGHT,
    geometric_normals,
    linear,
    png_bytes,
    quadrant_image,
    sample,
    write_gltf,
)

from nbvh.worker.assets import load_asset


def _texel_at_triangle_corner(scene, tri: int, corner: int) -> np.ndarray:
    mat = scene.materials[scene.material_ids[tri]]
    tex = scene.textures[mat.texture]
    return sample(tex.pixels, scene.uvs[scene.triangles[tri, corner]])


def test_glb_uvs_follow_gltf_convention_and_texture_is_linear(tmp_path):
    # glTF UV (0, 0) is the image's TOP-left. Corner 0 of the quad gets UV (0.1, 0.1): must sample red.
    uvs = [(0.1, 0.1), (0.9, 0.1), (0.9, 0.9), (0.1, 0.9)]
    path = write_gltf(
        tmp_path / "quad.glb",
        QUAD_POSITIONS,
        QUAD_INDICES,
        uvs=uvs,
        image=png_bytes(quadrant_image()),
        base_color_factor=(0.5, 0.5, 0.5, 1.0),
    )
    asset = load_asset(path)
    s, r = asset.scene, asset.report
    s.validate()
    assert (r.format, r.triangles, r.meshes, r.instances, r.up_axis) == ("glb", 2, 1, 1, "Y")
    np.testing.assert_allclose(s.uvs[s.triangles[0, 0]], (0.1, 0.9), atol=1e-6)  # converted to v-up
    np.testing.assert_allclose(_texel_at_triangle_corner(s, 0, 0), linear(TOP_LEFT), atol=1e-6)
    np.testing.assert_allclose(_texel_at_triangle_corner(s, 0, 1), linear(TOP_RIGHT), atol=1e-6)
    tex = s.textures[0]
    assert tex.pixels.dtype == np.float32 and tex.pixels.shape == (8, 8, 3)
    assert r.textures == ["quad.glb#image0"] and r.missing_textures == []
    np.testing.assert_allclose(s.materials[s.material_ids[0]].base_color, 0.5, atol=3e-3)  # factor x texture
    assert s.positions.dtype == np.float32 and s.triangles.dtype == np.int32
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
    json.dumps(r.to_dict())


def test_srgb_decode_is_the_standard_piecewise_curve(tmp_path):
    from PIL import Image

    levels = np.array([[0, 10, 11, 128, 200, 255]], np.uint8)
    img = Image.fromarray(np.repeat(levels[..., None], 3, axis=2))
    path = write_gltf(tmp_path / "ramp.glb", QUAD_POSITIONS, QUAD_INDICES, uvs=[(0, 0)] * 4, image=png_bytes(img))
    px = load_asset(path).scene.textures[0].pixels[0, :, 0]
    c = levels[0] / 255.0
    expected = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(px, expected, rtol=1e-6, atol=1e-7)


def test_gltf_with_external_buffer_and_image(tmp_path):
    quadrant_image().save(tmp_path / "albedo.png")
    path = write_gltf(
        tmp_path / "quad.gltf",
        QUAD_POSITIONS,
        QUAD_INDICES,
        uvs=[(0, 0), (1, 0), (1, 1), (0, 1)],
        image_uri="albedo.png",
        buffer_uri="quad.bin",
    )
    r = load_asset(path).report
    assert (r.format, r.triangles, r.textures, r.missing_textures) == ("gltf", 2, ["albedo.png"], [])


def test_gltf_missing_image_warns_and_falls_back_to_constant(tmp_path):
    path = write_gltf(
        tmp_path / "quad.gltf",
        QUAD_POSITIONS,
        QUAD_INDICES,
        uvs=[(0, 0)] * 4,
        image_uri="gone.png",
        buffer_uri="quad.bin",
        base_color_factor=(0.2, 0.4, 0.6, 1),
    )
    asset = load_asset(path)
    assert asset.report.missing_textures == ["gone.png"]
    assert any("gone.png" in w for w in asset.report.warnings)
    m = asset.scene.materials[asset.scene.material_ids[0]]
    assert m.texture is None
    np.testing.assert_allclose(m.base_color, (0.2, 0.4, 0.6), atol=3e-3)


def test_gltf_node_matrices_instancing_and_mirroring(tmp_path):
    # One mesh used by three nodes: identity, translated by +5 in x, and mirrored in x (negative determinant).
    translate = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 0, 0, 1]  # column-major, as glTF stores it
    mirror = [-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    path = write_gltf(tmp_path / "nodes.glb", QUAD_POSITIONS, QUAD_INDICES, node_matrices=[None, translate, mirror])
    asset = load_asset(path)
    s, r = asset.scene, asset.report
    assert (r.triangles, r.meshes, r.instances) == (6, 1, 3)
    lo, hi = s.bounds()
    np.testing.assert_allclose(lo, (-1, 0, 0), atol=1e-6)
    np.testing.assert_allclose(hi, (6, 1, 0), atol=1e-6)
    # Every copy, the mirrored one included, still faces +Z (winding flipped back) with matching shading normals.
    np.testing.assert_allclose(geometric_normals(s), np.tile((0, 0, 1.0), (6, 1)), atol=1e-6)
    np.testing.assert_allclose(s.normals, np.tile((0, 0, 1.0), (len(s.normals), 1)), atol=1e-6)


def test_glb_written_by_trimesh_scene_graph(tmp_path):
    # A trimesh-authored scene: a box placed twice (rotated + translated) and a sphere, all in one GLB.
    box = trimesh.creation.box(extents=(1, 2, 3))
    sphere = trimesh.creation.icosphere(subdivisions=1)
    scene = trimesh.Scene()
    scene.add_geometry(box, geom_name="box", node_name="box_a")
    t = trimesh.transformations.rotation_matrix(np.pi / 2, (0, 0, 1))
    t[:3, 3] = (10, 0, 0)
    scene.graph.update(frame_to="box_b", frame_from=scene.graph.base_frame, geometry="box", matrix=t)  # instance
    scene.add_geometry(sphere, geom_name="sphere", node_name="ball")
    path = tmp_path / "multi.glb"
    path.write_bytes(scene.export(file_type="glb"))
    asset = load_asset(path)
    assert asset.report.triangles == 2 * 12 + len(sphere.faces)
    assert asset.report.instances == 3 and asset.report.meshes == 2
    _lo, hi = asset.scene.bounds()
    assert hi[0] == pytest.approx(11.0, abs=1e-5)  # rotated box: its 2-unit side now along x, centred at 10


def test_textured_glb_written_by_trimesh(tmp_path):
    uv = np.array([(0.1, 0.9), (0.9, 0.9), (0.9, 0.1), (0.1, 0.1)])  # trimesh's UVs are v-up (OBJ convention)
    mesh = trimesh.Trimesh(
        np.array(QUAD_POSITIONS, float),
        np.array(QUAD_INDICES).reshape(-1, 3),
        process=False,
        visual=trimesh.visual.TextureVisuals(uv=uv, image=quadrant_image()),
    )
    path = tmp_path / "tm.glb"
    path.write_bytes(trimesh.Scene(mesh).export(file_type="glb"))
    s = load_asset(path).scene
    px = s.textures[s.materials[s.material_ids[0]].texture].pixels
    corner = {tuple(np.round(s.positions[v, :2], 3)): s.uvs[v] for v in range(s.vertex_count)}
    np.testing.assert_allclose(sample(px, corner[(0.0, 0.0)]), linear(TOP_LEFT), atol=1e-6)
    np.testing.assert_allclose(sample(px, corner[(1.0, 1.0)]), linear(BOTTOM_RIGHT), atol=1e-6)


def test_gltf_vertex_colors_are_linear(tmp_path):
    colors = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.5, 0.5, 0.5)]
    path = write_gltf(tmp_path / "vc.glb", QUAD_POSITIONS, QUAD_INDICES, colors=colors)
    s = load_asset(path).scene
    assert s.vertex_colors is not None
    np.testing.assert_allclose(s.vertex_colors[s.triangles[1, 2]], (0.5, 0.5, 0.5), atol=3e-3)


def _write_obj(tmp_path, *, kd="0.5 0.5 0.5", map_kd="tex.png", quad=True):
    quadrant_image().save(tmp_path / "tex.png")
    (tmp_path / "m.mtl").write_text(f"newmtl painted\nKd {kd}\n" + (f"map_Kd {map_kd}\n" if map_kd else ""))
    face = "f 1/1 2/2 3/3 4/4\n" if quad else "f 1/1 2/2 3/3\n"
    (tmp_path / "m.obj").write_text(
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
        "vt 0.1 0.9\nvt 0.9 0.9\nvt 0.9 0.1\nvt 0.1 0.1\nusemtl painted\n" + face
    )
    return tmp_path / "m.obj"


def test_obj_mtl_texture_kd_and_v_up_uvs(tmp_path):
    # OBJ vt is v-up: corner 1 has vt (0.1, 0.9) -> top-left red; corner 3 (0.9, 0.1) -> bottom-right white.
    asset = load_asset(_write_obj(tmp_path))
    s, r = asset.scene, asset.report
    assert (r.format, r.triangles, r.textures, r.missing_textures) == ("obj", 2, ["tex.png"], [])
    m = s.materials[s.material_ids[0]]
    np.testing.assert_allclose(m.base_color, 0.5, atol=3e-3)  # Kd multiplies map_Kd
    by_pos = {tuple(np.round(s.positions[i], 3)): s.uvs[i] for i in range(s.vertex_count)}
    px = s.textures[m.texture].pixels
    np.testing.assert_allclose(sample(px, by_pos[(0.0, 0.0, 0.0)]), linear(TOP_LEFT), atol=1e-6)
    np.testing.assert_allclose(sample(px, by_pos[(1.0, 1.0, 0.0)]), linear(BOTTOM_RIGHT), atol=1e-6)


def test_obj_missing_texture_falls_back_to_kd(tmp_path):
    asset = load_asset(_write_obj(tmp_path, map_kd="nowhere.png", kd="0.2 0.3 0.4"))
    assert asset.report.missing_textures == ["nowhere.png"]
    m = asset.scene.materials[asset.scene.material_ids[0]]
    assert m.texture is None
    np.testing.assert_allclose(m.base_color, (0.2, 0.3, 0.4), atol=3e-3)


def test_obj_with_missing_mtl_warns_and_uses_grey(tmp_path):
    (tmp_path / "m.obj").write_text("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl x\nf 1 2 3\n")
    asset = load_asset(tmp_path / "m.obj")
    assert any("gone.mtl" in w for w in asset.report.warnings)
    np.testing.assert_allclose(asset.scene.materials[0].base_color, 0.8, atol=1e-6)


def test_obj_without_material_gets_grey_and_computed_area_weighted_normals(tmp_path):
    # A fold: a big triangle in the XY plane and a small one in the XZ plane share the edge (0,0,0)-(1,0,0).
    (tmp_path / "fold.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 10 0\nv 0 0 -0.1\nf 1 2 3\nf 2 1 4\n")
    s = load_asset(tmp_path / "fold.obj").scene
    np.testing.assert_allclose(s.materials[s.material_ids[0]].base_color, 0.8, atol=1e-6)
    big, small = np.array([0, 0, 10.0]), np.array([0, -0.1, 0.0])  # cross products: 2 x area x unit normal
    expected = (big + small) / np.linalg.norm(big + small)
    shared = [i for i in range(s.vertex_count) if np.allclose(s.positions[i], (0, 0, 0))]
    np.testing.assert_allclose(s.normals[shared[0]], expected, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-6)


def test_ply_with_srgb_vertex_colors(tmp_path):
    (tmp_path / "c.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0 255 0 0\n1 0 0 0 128 0\n0 1 0 0 0 255\n3 0 1 2\n"
    )
    asset = load_asset(tmp_path / "c.ply")
    s = asset.scene
    assert asset.report.format == "ply" and s.triangle_count == 1
    np.testing.assert_allclose(s.vertex_colors[1], linear((0, 128, 0)), atol=1e-6)
    np.testing.assert_allclose(s.materials[s.material_ids[0]].base_color, 1.0)


def test_stl_binary(tmp_path):
    path = tmp_path / "box.stl"
    path.write_bytes(trimesh.creation.box().export(file_type="stl"))
    asset = load_asset(path)
    assert (asset.report.format, asset.report.triangles) == ("stl", 12)
    asset.scene.validate()
