"""USD import: composition, instancing, purpose/visibility, topology, primvars, materials, packages."""

from __future__ import annotations

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from asset_builders import (  # noqa: E402
    BOTTOM_RIGHT,
    TOP_LEFT,
    bind,
    geometric_normals,
    linear,
    preview_material,
    quadrant_image,
    sample,
    usd_mesh,
    usd_quad,
)
from pxr import Gf, Sdf, Usd, UsdGeom, UsdUtils, Vt  # noqa: E402

from nbvh.worker.assets import load_asset  # noqa: E402


def new_stage(path, *, up="Y", mpu=1.0):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    return stage


def tri_positions(scene, tri):
    return scene.positions[scene.triangles[tri]].astype(np.float64)


def test_references_payloads_and_binary_layers(tmp_path):
    part = new_stage(tmp_path / "part.usdc")  # binary crate layer
    usd_quad(part, "/Part/Mesh")
    part.SetDefaultPrim(part.GetPrimAtPath("/Part"))
    part.Save()
    stage = new_stage(tmp_path / "scene.usda")
    a = UsdGeom.Xform.Define(stage, "/World/A")
    a.GetPrim().GetReferences().AddReference("./part.usdc")
    a.AddTranslateOp().Set((10, 0, 0))
    b = UsdGeom.Xform.Define(stage, "/World/B")
    b.GetPrim().GetPayloads().AddPayload("./part.usdc")  # payloads must be loaded (Usd.Stage.LoadAll)
    b.AddTranslateOp().Set((0, 0, 5))
    stage.Save()
    asset = load_asset(tmp_path / "scene.usda")
    s, r = asset.scene, asset.report
    assert (r.format, r.triangles, r.meshes, r.instances) == ("usda", 4, 2, 2)
    lo, hi = s.bounds()
    np.testing.assert_allclose(lo, (0, 0, 0), atol=1e-6)
    np.testing.assert_allclose(hi, (11, 1, 5), atol=1e-6)


def test_stage_metadata_is_reported_not_applied(tmp_path):
    stage = new_stage(tmp_path / "z.usda", up="Z", mpu=0.01)
    usd_quad(stage, "/Quad")
    stage.Save()
    asset = load_asset(tmp_path / "z.usda")
    assert (asset.report.up_axis, asset.report.meters_per_unit) == ("Z", 0.01)
    assert asset.scene.bounds()[1].tolist() == [1.0, 1.0, 0.0]


def test_native_instances_share_one_prototype(tmp_path):
    proto = new_stage(tmp_path / "proto.usda")
    usd_quad(proto, "/Asset/Geo")
    proto.SetDefaultPrim(proto.GetPrimAtPath("/Asset"))
    proto.Save()
    stage = new_stage(tmp_path / "scene.usda")
    for i in range(3):
        x = UsdGeom.Xform.Define(stage, f"/World/inst{i}")
        x.GetPrim().GetReferences().AddReference("./proto.usda")
        x.GetPrim().SetInstanceable(True)
        x.AddTranslateOp().Set((3.0 * i, 0, 0))
    stage.Save()
    asset = load_asset(tmp_path / "scene.usda")
    r = asset.report
    assert (r.triangles, r.meshes, r.instances) == (6, 1, 3)
    xs = sorted({round(float(v), 4) for v in asset.scene.positions[:, 0]})
    assert xs == [0.0, 1.0, 3.0, 4.0, 6.0, 7.0]


def test_point_instancer_with_two_prototypes_and_invisible_ids(tmp_path):
    stage = new_stage(tmp_path / "pi.usda")
    UsdGeom.Xform.Define(stage, "/World").AddTranslateOp().Set((0, 100, 0))
    pi = UsdGeom.PointInstancer.Define(stage, "/World/Instancer")
    usd_quad(stage, "/World/Instancer/Protos/Quad")  # 2 triangles
    usd_mesh(stage, "/World/Instancer/Protos/Tri", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3], [0, 1, 2])
    pi.CreatePrototypesRel().SetTargets(
        [Sdf.Path("/World/Instancer/Protos/Quad"), Sdf.Path("/World/Instancer/Protos/Tri")]
    )
    pi.CreateProtoIndicesAttr([0, 1, 0, 1])
    pi.CreatePositionsAttr([Gf.Vec3f(0, 0, 0), Gf.Vec3f(10, 0, 0), Gf.Vec3f(20, 0, 0), Gf.Vec3f(30, 0, 0)])
    pi.CreateScalesAttr([Gf.Vec3f(1), Gf.Vec3f(2), Gf.Vec3f(1), Gf.Vec3f(1)])
    pi.CreateInvisibleIdsAttr([3])
    stage.Save()
    asset = load_asset(tmp_path / "pi.usda")
    s, r = asset.scene, asset.report
    # Quad at 0 and 20, triangle scaled x2 at 10; instance 3 hidden; prototypes not drawn in place.
    assert (r.triangles, r.meshes, r.instances) == (2 + 1 + 2, 2, 3)
    lo, hi = s.bounds()
    np.testing.assert_allclose(lo, (0, 100, 0), atol=1e-6)
    np.testing.assert_allclose(hi, (21, 102, 0), atol=1e-6)


def test_xform_stack_order(tmp_path):
    stage = new_stage(tmp_path / "x.usda")
    parent = UsdGeom.Xform.Define(stage, "/P")
    parent.AddTranslateOp().Set((0, 0, 7))
    mesh = usd_mesh(stage, "/P/M", [(1, 0, 0), (2, 0, 0), (1, 1, 0)], [3], [0, 1, 2])
    mesh.AddTranslateOp().Set((10, 0, 0))
    mesh.AddRotateZOp().Set(90)
    mesh.AddScaleOp().Set((2, 2, 2))
    stage.Save()
    s = load_asset(tmp_path / "x.usda").scene
    # xformOpOrder [translate, rotateZ, scale] applies scale first: (1,0,0) -> (2,0,0) -> (0,2,0) -> (10,2,0) + parent.
    np.testing.assert_allclose(tri_positions(s, 0)[0], (10, 2, 7), atol=1e-5)


def test_purpose_guide_proxy_and_invisible_are_skipped(tmp_path):
    stage = new_stage(tmp_path / "p.usda")
    for name, purpose in (("Default", None), ("Render", "render"), ("Guide", "guide"), ("Proxy", "proxy")):
        m = usd_quad(stage, f"/World/{name}")
        if purpose:
            m.CreatePurposeAttr(purpose)
    hidden = UsdGeom.Xform.Define(stage, "/World/Hidden")
    hidden.CreateVisibilityAttr("invisible")
    usd_quad(stage, "/World/Hidden/Child")
    guide_group = UsdGeom.Xform.Define(stage, "/World/GuideGroup")
    guide_group.CreatePurposeAttr("guide")
    usd_quad(stage, "/World/GuideGroup/Inherits")  # purpose inherits: skipped with its parent
    stage.Save()
    r = load_asset(tmp_path / "p.usda").report
    assert r.triangles == 4 and r.instances == 2
    assert sorted(r.skipped_prims) == ["/World/Guide", "/World/GuideGroup", "/World/Hidden", "/World/Proxy"]


def test_geomsubsets_bind_two_materials(tmp_path):
    stage = new_stage(tmp_path / "g.usda")
    mesh = usd_mesh(
        stage,
        "/M",
        [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)],
        [4, 4],
        [0, 1, 2, 3, 1, 4, 5, 2],
    )
    red = preview_material(stage, "/Mat/Red", diffuse=(1, 0, 0))
    blue = preview_material(stage, "/Mat/Blue", diffuse=(0, 0, 1))
    for name, face, mat in (("left", 0, red), ("right", 1, blue)):
        subset = UsdGeom.Subset.CreateGeomSubset(mesh, name, UsdGeom.Tokens.face, Vt.IntArray([face]), "materialBind")
        bind(subset.GetPrim(), mat)
    stage.Save()
    s = load_asset(tmp_path / "g.usda").scene
    assert s.triangle_count == 4
    for t in range(4):
        x = tri_positions(s, t)[:, 0].mean()
        expected = (1, 0, 0) if x < 1 else (0, 0, 1)
        np.testing.assert_allclose(s.materials[s.material_ids[t]].base_color, expected)


def test_left_handed_orientation_flips_winding(tmp_path):
    stage = new_stage(tmp_path / "lh.usda")
    usd_mesh(stage, "/RH", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3], [0, 1, 2])
    lh = usd_mesh(stage, "/LH", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3], [0, 1, 2], orientation="leftHanded")
    lh.AddTranslateOp().Set((0, 0, 5))
    stage.Save()
    s = load_asset(tmp_path / "lh.usda").scene
    for t in range(2):
        z = tri_positions(s, t)[0, 2]
        expected = (0, 0, -1) if z > 1 else (0, 0, 1)  # leftHanded: the same indices face the other way
        np.testing.assert_allclose(geometric_normals(s)[t], expected, atol=1e-6)
        np.testing.assert_allclose(s.normals[s.triangles[t]], np.tile(expected, (3, 1)), atol=1e-6)


def test_ngon_fan_triangulation_and_holes(tmp_path):
    ring = lambda n, z: [(np.cos(2 * np.pi * k / n), np.sin(2 * np.pi * k / n), z) for k in range(n)]  # noqa: E731
    points = ring(3, 0) + ring(4, 1) + ring(5, 2) + ring(6, 3)
    stage = new_stage(tmp_path / "n.usda")
    usd_mesh(stage, "/Ngons", points, [3, 4, 5, 6], list(range(18)))
    usd_mesh(stage, "/Holey", points, [3, 4, 5, 6], list(range(18)), holeIndices=[1, 3])
    stage.Save()
    r = load_asset(tmp_path / "n.usda").report
    assert r.triangles == (1 + 2 + 3 + 4) + (1 + 3)


def test_facevarying_indexed_st_splits_vertices(tmp_path):
    stage = new_stage(tmp_path / "st.usda")
    mesh = usd_mesh(
        stage,
        "/M",
        [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)],
        [4, 4],
        [0, 1, 2, 3, 1, 4, 5, 2],
    )
    # Two UV islands: the shared edge (points 1, 2) gets different UVs on each face -> split there only.
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set([(0, 0), (0.5, 0), (0.5, 1), (0, 1), (0.6, 0), (1, 0), (1, 1), (0.6, 1)])
    st.SetIndices(Vt.IntArray([0, 1, 2, 3, 4, 5, 6, 7]))
    stage.Save()
    s = load_asset(tmp_path / "st.usda").scene
    assert s.vertex_count == 8 and s.triangle_count == 4
    for t in range(4):
        face_right = tri_positions(s, t)[:, 0].mean() > 1
        for c in range(3):
            v = s.triangles[t, c]
            x, y = s.positions[v, :2]
            u = (0.6 + 0.4 * (x - 1)) if face_right else 0.5 * x
            np.testing.assert_allclose(s.uvs[v], (u, y), atol=1e-6)


def test_display_color_uniform_without_material(tmp_path):
    stage = new_stage(tmp_path / "dc.usda")
    mesh = usd_mesh(
        stage,
        "/M",
        [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)],
        [4, 4],
        [0, 1, 2, 3, 1, 4, 5, 2],
    )
    dc = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform)
    dc.Set([(1, 0, 0), (0, 1, 0)])
    stage.Save()
    s = load_asset(tmp_path / "dc.usda").scene
    assert s.vertex_colors is not None
    for t in range(4):
        expected = (0, 1, 0) if tri_positions(s, t)[:, 0].mean() > 1 else (1, 0, 0)
        np.testing.assert_allclose(s.vertex_colors[s.triangles[t]], np.tile(expected, (3, 1)))
    np.testing.assert_allclose(s.materials[s.material_ids[0]].base_color, 1.0)  # colour comes from the primvar


def test_preview_surface_constant_diffuse(tmp_path):
    stage = new_stage(tmp_path / "c.usda")
    mesh = usd_quad(stage, "/M")
    mesh.CreateDisplayColorPrimvar().Set([(0, 1, 0)])  # ignored: the bound material defines the albedo
    bind(mesh.GetPrim(), preview_material(stage, "/Mat/Paint", diffuse=(0.2, 0.4, 0.6)))
    stage.Save()
    s = load_asset(tmp_path / "c.usda").scene
    np.testing.assert_allclose(s.materials[s.material_ids[0]].base_color, (0.2, 0.4, 0.6), atol=1e-6)
    assert s.vertex_colors is None


def _textured_quad_stage(path, texture: str, *, fallback=None):
    stage = new_stage(path)
    mesh = usd_quad(stage, "/M")
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    st.Set([(0.1, 0.1), (0.9, 0.1), (0.9, 0.9), (0.1, 0.9)])  # USD st is v-up, like the scene contract
    bind(mesh.GetPrim(), preview_material(stage, "/Mat/Tex", texture=texture, fallback_diffuse=fallback))
    stage.Save()
    return stage


def test_preview_surface_texture_resolved_in_asset_folder(tmp_path):
    (tmp_path / "tex").mkdir()
    quadrant_image().save(tmp_path / "tex" / "quad.png")
    _textured_quad_stage(tmp_path / "t.usda", "./tex/quad.png")
    asset = load_asset(tmp_path / "t.usda")
    s = asset.scene
    assert asset.report.textures == ["tex/quad.png"]
    px = s.textures[s.materials[s.material_ids[0]].texture].pixels
    corner = {tuple(np.round(s.positions[v, :2], 3)): s.uvs[v] for v in range(s.vertex_count)}
    np.testing.assert_allclose(sample(px, corner[(0.0, 1.0)]), linear(TOP_LEFT), atol=1e-6)
    np.testing.assert_allclose(sample(px, corner[(1.0, 0.0)]), linear(BOTTOM_RIGHT), atol=1e-6)


def test_missing_texture_warns_and_uses_constant_colour(tmp_path):
    _textured_quad_stage(tmp_path / "t.usda", "./tex/missing.png", fallback=(0.3, 0.3, 0.9))
    asset = load_asset(tmp_path / "t.usda")
    assert asset.report.missing_textures == ["tex/missing.png"]
    assert any("missing.png" in w for w in asset.report.warnings)
    m = asset.scene.materials[asset.scene.material_ids[0]]
    assert m.texture is None
    np.testing.assert_allclose(m.base_color, (0.3, 0.3, 0.9), atol=1e-6)


def test_subdivision_surface_is_taken_as_cage_on_request(tmp_path):
    from nbvh.worker.assets import ImportOptions
    from nbvh.worker.assets.subdivision import SubdivisionOptions

    stage = new_stage(tmp_path / "sd.usda")
    usd_quad(stage, "/Smooth", subdivisionScheme="catmullClark")
    usd_quad(stage, "/Flat").AddTranslateOp().Set((2, 0, 0))
    stage.Save()
    cage = ImportOptions(subdivision=SubdivisionOptions(mode="cage"))
    r = load_asset(tmp_path / "sd.usda", options=cage).report
    assert r.triangles == 4 and r.subdivision_cages == ["/Smooth"] and r.subdivided == []


def test_authored_facevarying_normals_and_computed_fallback(tmp_path):
    stage = new_stage(tmp_path / "nrm.usda")
    tilt = (0.0, 0.6, 0.8)
    usd_quad(stage, "/Authored", normals=([tilt] * 4, UsdGeom.Tokens.faceVarying))
    usd_quad(stage, "/Computed").AddTranslateOp().Set((5, 0, 0))
    stage.Save()
    s = load_asset(tmp_path / "nrm.usda").scene
    for v in range(s.vertex_count):
        expected = (0, 0, 1) if s.positions[v, 0] > 2 else tilt
        np.testing.assert_allclose(s.normals[v], expected, atol=1e-6)


def test_usdz_package_with_texture(tmp_path):
    work = tmp_path / "src"
    work.mkdir()
    quadrant_image().save(work / "albedo.png")
    _textured_quad_stage(work / "pkg.usda", "./albedo.png")
    out = tmp_path / "pkg.usdz"
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(work / "pkg.usda")), str(out))
    asset = load_asset(out)
    s, r = asset.scene, asset.report
    assert r.format == "usdz" and r.triangles == 2 and r.missing_textures == []
    assert len(r.textures) == 1 and r.textures[0].startswith("pkg.usdz[") and "albedo.png" in r.textures[0]
    px = s.textures[0].pixels
    corner = {tuple(np.round(s.positions[v, :2], 3)): s.uvs[v] for v in range(s.vertex_count)}
    np.testing.assert_allclose(sample(px, corner[(0.0, 1.0)]), linear(TOP_LEFT), atol=1e-6)


def test_point_instancer_inside_native_instances(tmp_path):
    group = new_stage(tmp_path / "group.usda")
    root = UsdGeom.Xform.Define(group, "/Group")
    pi = UsdGeom.PointInstancer.Define(group, "/Group/PI")
    usd_quad(group, "/Group/PI/Protos/Q")
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/Group/PI/Protos/Q")])
    pi.CreateProtoIndicesAttr([0, 0])
    pi.CreatePositionsAttr([Gf.Vec3f(0, 0, 0), Gf.Vec3f(0, 5, 0)])
    group.SetDefaultPrim(root.GetPrim())
    group.Save()
    stage = new_stage(tmp_path / "scene.usda")
    for i in range(2):
        x = UsdGeom.Xform.Define(stage, f"/World/G{i}")
        x.GetPrim().GetReferences().AddReference("./group.usda")
        x.GetPrim().SetInstanceable(True)
        x.AddTranslateOp().Set((10.0 * i, 0, 0))
    stage.Save()
    asset = load_asset(tmp_path / "scene.usda")
    assert (asset.report.triangles, asset.report.meshes, asset.report.instances) == (8, 1, 4)
    corners = {tuple(np.round(p, 3)) for p in asset.scene.positions.astype(float)}
    assert {(0, 0, 0), (0, 5, 0), (10, 0, 0), (10, 5, 0)} <= corners


@pytest.mark.slow
def test_many_instances_import_in_seconds(tmp_path):
    import time

    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)  # 320 triangles
    stage = new_stage(tmp_path / "crowd.usda")
    pi = UsdGeom.PointInstancer.Define(stage, "/PI")
    usd_mesh(stage, "/PI/Protos/Ball", sphere.vertices, [3] * len(sphere.faces), sphere.faces.reshape(-1))
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/PI/Protos/Ball")])
    n = 5000
    pi.CreateProtoIndicesAttr([0] * n)
    pi.CreatePositionsAttr(np.random.default_rng(0).uniform(-100, 100, (n, 3)).astype(np.float32))
    stage.Save()
    start = time.perf_counter()
    r = load_asset(tmp_path / "crowd.usda").report
    assert r.triangles == n * 320 and r.meshes == 1
    assert time.perf_counter() - start < 20
