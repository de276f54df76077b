"""Every failure mode raises AssetError with a specific code and a message naming the file and the culprit."""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np
import pytest
from asset_builders import QUAD_INDICES, QUAD_POSITIONS, png_bytes, quadrant_image, usd_mesh, usd_quad, write_gltf

from nbvh.worker.assets import AssetError, ImportLimits, load_asset

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402


def expect(code: str, path, *needles: str, **kwargs) -> AssetError:
    with pytest.raises(AssetError) as info:
        load_asset(path, **kwargs)
    err = info.value
    assert err.code == code, str(err)
    for needle in needles:
        assert needle in err.message, (needle, err.message)
    return err


# -- format, existence, corruption ---------------------------------------------------------------------------


def test_unsupported_extension(tmp_path):
    (tmp_path / "model.fbx").write_bytes(b"Kaydara FBX Binary")
    expect("unsupported_format", tmp_path / "model.fbx", ".fbx")


def test_missing_entry_file(tmp_path):
    expect("not_found", tmp_path / "nope.glb", "nope.glb")


def test_corrupt_glb_bytes(tmp_path):
    (tmp_path / "junk.glb").write_bytes(os.urandom(256))
    expect("unreadable", tmp_path / "junk.glb", "junk.glb")


def test_glb_with_garbage_after_a_valid_header(tmp_path):
    good = write_gltf(tmp_path / "good.glb", QUAD_POSITIONS, QUAD_INDICES).read_bytes()
    head = good[:20]  # GLB header + JSON chunk header, then noise of the same length
    (tmp_path / "noise.glb").write_bytes(head + os.urandom(len(good) - 20))
    expect("unreadable", tmp_path / "noise.glb", "noise.glb")


@pytest.mark.parametrize("keep", [0.3, 0.9])
def test_truncated_glb(tmp_path, keep):
    good = write_gltf(
        tmp_path / "good.glb", QUAD_POSITIONS, QUAD_INDICES, uvs=[(0, 0)] * 4, image=png_bytes(quadrant_image(64))
    ).read_bytes()
    (tmp_path / "cut.glb").write_bytes(good[: int(len(good) * keep)])
    expect("unreadable", tmp_path / "cut.glb", "cut.glb", "truncated")


def test_truncated_usdc(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "full.usdc"))
    usd_quad(stage, "/Q")
    stage.Save()
    data = (tmp_path / "full.usdc").read_bytes()
    (tmp_path / "cut.usdc").write_bytes(data[: len(data) // 2])
    expect("unreadable", tmp_path / "cut.usdc", "cut.usdc")


def test_corrupt_usda_text(tmp_path):
    (tmp_path / "bad.usda").write_text('#usda 1.0\ndef Mesh "M" {\n  point3f[] points = [(0, 0, \n')
    expect("unreadable", tmp_path / "bad.usda", "bad.usda")


def test_truncated_binary_ply(tmp_path):
    import trimesh

    data = trimesh.creation.icosphere().export(file_type="ply")  # binary little-endian
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    expect("truncated", tmp_path / "cut.ply", "cut.ply")  # the body ends before its declared rows


# -- geometry validity ---------------------------------------------------------------------------------------


def test_nan_vertex_obj_names_the_mesh(tmp_path):
    (tmp_path / "nan.obj").write_text("o Wing\nv 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    expect("non_finite", tmp_path / "nan.obj", "Wing", "NaN")


def test_inf_point_usd_names_the_prim(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "inf.usda"))
    usd_mesh(stage, "/World/Broken", [(0, 0, 0), (float("inf"), 0, 0), (0, 1, 0)], [3], [0, 1, 2])
    stage.Save()
    expect("non_finite", tmp_path / "inf.usda", "/World/Broken")


def test_out_of_range_index_ply(tmp_path):
    (tmp_path / "oor.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    )
    expect("index_out_of_range", tmp_path / "oor.ply", "7", "3 vertices")


def test_out_of_range_index_obj(tmp_path):
    (tmp_path / "oor.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    expect("index_out_of_range", tmp_path / "oor.obj", "oor.obj")


def test_out_of_range_index_usd(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "oor.usda"))
    usd_mesh(stage, "/Bad", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3], [0, 1, 5])
    stage.Save()
    expect("index_out_of_range", tmp_path / "oor.usda", "/Bad", "point 5")


def test_face_counts_disagree_with_indices_usd(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "topo.usda"))
    usd_mesh(stage, "/Bad", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [4], [0, 1, 2])
    stage.Save()
    expect("invalid_topology", tmp_path / "topo.usda", "/Bad")


def test_ply_point_cloud_is_empty(tmp_path):
    (tmp_path / "pc.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 1 1\n"
    )
    expect("empty", tmp_path / "pc.ply", "pc.ply")


def test_usd_without_meshes_is_empty(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "none.usda"))
    UsdGeom.Xform.Define(stage, "/World")
    UsdGeom.Sphere.Define(stage, "/World/Ball")  # implicit surfaces are not imported
    hidden = usd_quad(stage, "/World/Hidden")
    hidden.CreateVisibilityAttr("invisible")
    stage.Save()
    err = expect("empty", tmp_path / "none.usda", "no triangles")
    assert err.source.endswith("none.usda")


# -- asset root confinement ----------------------------------------------------------------------------------


@pytest.fixture
def outside(tmp_path):
    """A folder beside the asset root holding files the asset must not read."""
    d = tmp_path / "outside"
    d.mkdir()
    quadrant_image().save(d / "secret.png")
    (d / "secret.mtl").write_text("newmtl m\nKd 1 0 0\n")
    stage = Usd.Stage.CreateNew(str(d / "secret.usda"))
    usd_quad(stage, "/Secret")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Secret"))
    stage.Save()
    root = tmp_path / "root"
    root.mkdir()
    return root


def test_obj_mtllib_outside_root(outside):
    (outside / "m.obj").write_text("mtllib ../outside/secret.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\nf 1 2 3\n")
    expect("outside_reference", outside / "m.obj", "../outside/secret.mtl")


def test_gltf_image_outside_root(outside):
    path = write_gltf(
        outside / "q.gltf",
        QUAD_POSITIONS,
        QUAD_INDICES,
        uvs=[(0, 0)] * 4,
        image_uri="../outside/secret.png",
        buffer_uri="q.bin",
    )
    expect("outside_reference", path, "secret.png")


def test_gltf_buffer_absolute_path_outside_root(outside):
    write_gltf(outside.parent / "outside" / "real.gltf", QUAD_POSITIONS, QUAD_INDICES, buffer_uri="real.bin")
    import json

    doc = json.loads((outside.parent / "outside" / "real.gltf").read_text())
    doc["buffers"][0]["uri"] = str(outside.parent / "outside" / "real.bin")
    (outside / "abs.gltf").write_text(json.dumps(doc))
    expect("outside_reference", outside / "abs.gltf", "real.bin")


def test_usd_reference_outside_root_via_dotdot(outside):
    stage = Usd.Stage.CreateNew(str(outside / "scene.usda"))
    stage.DefinePrim("/Ref").GetReferences().AddReference("../outside/secret.usda")
    stage.Save()
    expect("outside_reference", outside / "scene.usda", "secret.usda")


def test_usd_sublayer_symlink_escaping_root(outside):
    os.symlink(outside.parent / "outside" / "secret.usda", outside / "innocent.usda")
    layer = Sdf.Layer.CreateNew(str(outside / "scene.usda"))
    layer.subLayerPaths.append("./innocent.usda")
    layer.Save()
    expect("outside_reference", outside / "scene.usda", "innocent.usda")


def test_usd_texture_outside_root(outside):
    from asset_builders import bind, preview_material

    stage = Usd.Stage.CreateNew(str(outside / "t.usda"))
    mesh = usd_quad(stage, "/M")
    bind(mesh.GetPrim(), preview_material(stage, "/Mat", texture="../outside/secret.png"))
    stage.Save()
    expect("outside_reference", outside / "t.usda", "secret.png")


def test_texture_symlink_escaping_root(outside):
    os.symlink(outside.parent / "outside" / "secret.png", outside / "tex.png")
    path = write_gltf(
        outside / "q.gltf", QUAD_POSITIONS, QUAD_INDICES, uvs=[(0, 0)] * 4, image_uri="tex.png", buffer_uri="q.bin"
    )
    expect("outside_reference", path, "tex.png")


def test_explicit_asset_root_allows_parent_folder(outside):
    stage = Usd.Stage.CreateNew(str(outside / "scene.usda"))
    stage.DefinePrim("/Ref").GetReferences().AddReference("../outside/secret.usda")
    stage.Save()
    asset = load_asset(outside / "scene.usda", asset_root=outside.parent)
    assert asset.report.triangles == 2


def test_entry_file_outside_given_root(outside):
    write_gltf(outside / "q.glb", QUAD_POSITIONS, QUAD_INDICES)
    expect("outside_reference", outside / "q.glb", "entry file", asset_root=outside.parent / "outside")


# -- limits --------------------------------------------------------------------------------------------------


def test_triangle_limit_checked_before_instances_are_expanded(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "many.usda"))
    pi = UsdGeom.PointInstancer.Define(stage, "/PI")
    usd_quad(stage, "/PI/Protos/Q")
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/PI/Protos/Q")])
    pi.CreateProtoIndicesAttr([0] * 1000)
    pi.CreatePositionsAttr(np.zeros((1000, 3), np.float32))
    stage.Save()
    expect("too_large", tmp_path / "many.usda", "limit", limits=ImportLimits(max_triangles=1999))
    assert load_asset(tmp_path / "many.usda", limits=ImportLimits(max_triangles=2000)).report.triangles == 2000


def test_a_texture_over_the_pixel_limit_is_dropped_and_said(tmp_path):
    path = write_gltf(
        tmp_path / "big.glb", QUAD_POSITIONS, QUAD_INDICES, uvs=[(0, 0)] * 4, image=png_bytes(quadrant_image(64))
    )
    asset = load_asset(path, limits=ImportLimits(max_texture_pixels=1000))
    assert asset.scene.textures == [] and asset.scene.triangle_count == 2  # the geometry is kept
    assert len(asset.report.missing_textures) == 1
    assert any("64x64" in w and "over the limit" in w for w in asset.report.warnings), asset.report.warnings
    total = load_asset(path, limits=ImportLimits(max_total_texture_pixels=1000))
    assert total.scene.textures == [] and any("in all" in w for w in total.report.warnings)


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width x height`` and whose data is a few bytes: a decompression bomb."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def test_an_obj_texture_bomb_is_named_not_silently_dropped(tmp_path):
    (tmp_path / "tex").mkdir()
    (tmp_path / "tex" / "huge.png").write_bytes(_png_header_only(20000, 20000))
    (tmp_path / "m.mtl").write_text("newmtl a\nKd 0.5 0.25 1\nmap_Kd tex/huge.png\n")
    (tmp_path / "q.obj").write_text(
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nusemtl a\nf 1/1 2/2 3/3\n"
    )
    asset = load_asset(tmp_path / "q.obj")
    assert asset.scene.triangle_count == 1 and asset.scene.textures == []
    assert asset.report.missing_textures == ["tex/huge.png"]
    assert any("tex/huge.png" in w and "too large" in w for w in asset.report.warnings), asset.report.warnings
    kd = asset.scene.materials[asset.scene.material_ids[0]].base_color  # Kd, through trimesh's 8-bit colours
    np.testing.assert_allclose(kd, (0.5, 0.25, 1.0), atol=1 / 255)


def test_file_size_limit(tmp_path):
    path = write_gltf(tmp_path / "q.glb", QUAD_POSITIONS, QUAD_INDICES)
    expect("too_large", path, "bytes", limits=ImportLimits(max_file_bytes=100))
