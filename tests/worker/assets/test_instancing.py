"""Instancing kept by the import (worker/assets/instancing.py): prototypes and instances from USD native instances,
PointInstancers, glTF meshes used by several nodes and identical meshes, checked against the flattened import."""

from __future__ import annotations

import collections
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

pxr = pytest.importorskip("pxr")
from asset_builders import QUAD_INDICES, QUAD_POSITIONS, bind, preview_material, usd_mesh, write_gltf  # noqa: E402
from pxr import Gf, Sdf, Usd, UsdGeom  # noqa: E402

from nbvh.worker.assets.instancing import InstancedAsset, load_instanced  # noqa: E402

ASSETS = os.environ.get("NBVH_TEST_ASSETS")

BOX_POINTS = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
BOX_FACES = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]


def box(stage, path: str, size=(1.0, 1.0, 1.0)):
    points = [tuple(np.multiply(p, size)) for p in BOX_POINTS]
    return usd_mesh(stage, path, points, [4] * 6, [i for f in BOX_FACES for i in f])


def world_triangles(asset: InstancedAsset) -> np.ndarray:
    """(T, 3, 3) float64 corners of every instance's prototype triangles, placed by its transform."""
    out = []
    for proto, transform in zip(asset.instance_prototype, asset.transforms):
        s = asset.prototypes[proto].scene
        p = s.positions.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
        out.append(p[s.triangles])
    return np.concatenate(out)


def area(corners: np.ndarray) -> float:
    return float(
        0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1).sum()
    )


def assert_reproduces_flattened(asset: InstancedAsset, rtol: float = 1e-6) -> None:
    """The transformed prototypes are the flattened import: triangle count (up to zero-area triangles placement
    makes or unmakes), bounds and total area."""
    flat = asset.flatten()
    scene, report = flat.scene, flat.report
    placed = world_triangles(asset)
    assert abs(len(placed) - scene.triangle_count) <= report.degenerate_triangles
    assert asset.flattened_triangles == len(placed)
    lo, hi = scene.bounds()
    diagonal = float(np.linalg.norm(hi - lo))
    np.testing.assert_allclose(placed.reshape(-1, 3).min(0), lo, atol=1e-5 * diagonal)
    np.testing.assert_allclose(placed.reshape(-1, 3).max(0), hi, atol=1e-5 * diagonal)
    flat_area = area(scene.positions.astype(np.float64)[scene.triangles])
    assert area(placed) == pytest.approx(flat_area, rel=rtol)
    assert asset.report().triangles == asset.flattened_triangles


@pytest.fixture
def usd_scene(tmp_path) -> Path:
    """A Z-up stage in centimetres: a two-mesh chair referenced instanceable 4 times (one instance bound red, one
    mirrored), a PointInstancer placing the chair (an instanceable prototype) and a plain cone, two separate rocks
    with the same mesh and colour but different material prims, a third rock in another colour, a floor."""
    chair_file = tmp_path / "chair.usda"
    chair = Usd.Stage.CreateNew(str(chair_file))
    UsdGeom.Xform.Define(chair, "/Chair")
    chair.SetDefaultPrim(chair.GetPrimAtPath("/Chair"))
    box(chair, "/Chair/Seat", (1, 1, 0.2))
    back = box(chair, "/Chair/Back", (1, 0.2, 1))
    back.AddTranslateOp().Set((0, 0.8, 0.2))
    bind(chair.GetPrimAtPath("/Chair"), preview_material(chair, "/Chair/Looks/Wood", diffuse=(0.5, 0.3, 0.1)))
    chair.Save()

    path = tmp_path / "layout.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.Xform.Define(stage, "/World").AddTranslateOp().Set((0, 0, 50))
    red = preview_material(stage, "/World/Looks/Red", diffuse=(0.9, 0.1, 0.1))
    placements = [((0, 0, 0), 0, 1), ((300, 0, 0), 90, 1), ((0, 300, 0), 45, 2.5), ((300, 300, 0), 0, -1)]
    for k, (t, angle, scale) in enumerate(placements):
        xf = UsdGeom.Xform.Define(stage, f"/World/Chair{k}")
        xf.AddTranslateOp().Set(t)
        xf.AddRotateZOp().Set(angle)
        xf.AddScaleOp().Set((scale, 1, 1) if scale < 0 else (scale, scale, scale))
        xf.GetPrim().GetReferences().AddReference("chair.usda")
        xf.GetPrim().SetInstanceable(True)
    bind(stage.GetPrimAtPath("/World/Chair1"), red)  # an instance-level binding: its own prototype

    pi = UsdGeom.PointInstancer.Define(stage, "/World/Crowd")
    pi.AddTranslateOp().Set((0, -500, 0))
    proto = UsdGeom.Xform.Define(stage, "/World/Crowd/Protos/Chair").GetPrim()
    proto.GetReferences().AddReference("chair.usda")
    proto.SetInstanceable(True)
    cone = usd_mesh(
        stage,
        "/World/Crowd/Protos/Cone",
        [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 2)],
        [3, 3, 3, 3],
        [0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3],
    )
    cone.AddScaleOp().Set((20, 20, 20))
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Crowd/Protos/Chair"), Sdf.Path("/World/Crowd/Protos/Cone")])
    indices = [0, 1, 0, 1, 0, 1, 0, 0]
    pi.CreateProtoIndicesAttr(indices)
    pi.CreatePositionsAttr([Gf.Vec3f(150.0 * i, 0, 0) for i in range(len(indices))])
    pi.CreateOrientationsAttr([Gf.Quath(Gf.Rotation(Gf.Vec3d(0, 0, 1), 30.0 * i).GetQuat()) for i in range(8)])
    pi.CreateScalesAttr([Gf.Vec3f(1 + 0.1 * i) for i in range(len(indices))])

    for name, x, colour in (
        ("RockA", 0, (0.4, 0.4, 0.4)),
        ("RockB", 200, (0.4, 0.4, 0.4)),
        ("RockC", 400, (0.1, 0.6, 0.2)),
    ):
        rock = box(stage, f"/World/{name}", (30, 20, 10))
        rock.AddTranslateOp().Set((x, 700, 0))
        bind(rock.GetPrim(), preview_material(stage, f"/World/Looks/{name}", diffuse=colour))
    floor = box(stage, "/World/Floor", (1000, 1500, 1))
    floor.AddTranslateOp().Set((-200, -700, -2))
    stage.Save()
    return path


def test_usd_instancing_prototypes_and_instances(usd_scene):
    asset = load_instanced(usd_scene)
    by_name = {p.name: (k, p) for k, p in enumerate(asset.prototypes)}
    counts = asset.instance_counts
    chair_k, chair = by_name["/World/Chair0"]
    # Native instances 0, 2, 3 and the PointInstancer's five chairs share one USD prototype.
    assert counts[chair_k] == 3 + 5
    assert chair.found_by == ["point_instancer", "usd_instance"]
    assert chair.scene.triangle_count == 24  # seat and back: one object
    red_k, red = by_name["/World/Chair1"]
    assert counts[red_k] == 1 and red.found_by == ["usd_instance"]
    np.testing.assert_allclose(red.scene.materials[0].base_color, (0.9, 0.1, 0.1), atol=1e-6)
    cone_k, cone = by_name["/World/Crowd/Protos/Cone[0]"]
    assert counts[cone_k] == 3 and cone.found_by == ["point_instancer"]
    rock_k, rock = by_name["/World/RockA"]
    assert counts[rock_k] == 2 and "content_hash" in rock.found_by
    assert counts[by_name["/World/RockC"][0]] == 1  # same mesh, another colour: another prototype
    assert counts[by_name["/World/Floor"][0]] == 1
    assert len(asset.prototypes) == 6 and asset.instance_count == 8 + 1 + 3 + 3 + 1
    assert collections.Counter(asset.instance_kinds) == {"usd_instance": 4, "point_instancer": 8, "mesh": 4}
    assert asset.repeats_triangles
    assert asset.unique_triangles == 24 * 2 + 4 + 12 * 3

    # Transforms are the stage's, in its own units and axis (the flattened import's convention).
    stage = Usd.Stage.Open(str(usd_scene))
    xforms = UsdGeom.XformCache()
    for k, where in enumerate(asset.instance_paths):
        if asset.instance_kinds[k] == "usd_instance":
            expected = np.array(xforms.GetLocalToWorldTransform(stage.GetPrimAtPath(where))).T
            np.testing.assert_allclose(asset.transforms[k], expected, atol=1e-9)
    crowd = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Crowd"))
    local = np.array(crowd.ComputeInstanceTransformsAtTime(Usd.TimeCode.Default(), Usd.TimeCode.Default()))
    world = local @ np.array(xforms.GetLocalToWorldTransform(crowd.GetPrim()))
    placed = asset.transforms[np.array(asset.instance_kinds) == "point_instancer"]
    np.testing.assert_allclose(np.sort(placed.transpose(0, 2, 1).reshape(-1, 16), 0), np.sort(world.reshape(-1, 16), 0))
    mirrored = np.linalg.det(asset.transforms[:, :3, :3]) < 0
    assert mirrored.sum() == 1  # /World/Chair3: kept as a transform, the prototype's winding unchanged
    assert_reproduces_flattened(asset)


def test_unit_and_axis_metadata_are_the_flattened_imports(usd_scene):
    asset = load_instanced(usd_scene)
    report = asset.report()
    flat = asset.flatten().report
    assert (report.up_axis, report.meters_per_unit) == (flat.up_axis, flat.meters_per_unit) == ("Z", 0.01)
    assert (report.triangles, report.vertices, report.instances) == (flat.triangles, flat.vertices, flat.instances)


def test_nested_point_instancer_inside_a_native_instance(tmp_path):
    """A PointInstancer inside an instanceable prototype: its instances are placed by both, once per outer
    instance, and still reproduce the flattened scene."""
    inner = tmp_path / "rack.usda"
    stage = Usd.Stage.CreateNew(str(inner))
    UsdGeom.Xform.Define(stage, "/Rack")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Rack"))
    pi = UsdGeom.PointInstancer.Define(stage, "/Rack/Bottles")
    box(stage, "/Rack/Bottles/Protos/Bottle", (0.2, 0.2, 0.6))
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/Rack/Bottles/Protos/Bottle")])
    pi.CreateProtoIndicesAttr([0, 0, 0])
    pi.CreatePositionsAttr([Gf.Vec3f(0.3 * i, 0, 0) for i in range(3)])
    box(stage, "/Rack/Frame", (1, 0.3, 0.05))
    stage.Save()
    path = tmp_path / "shop.usda"
    stage = Usd.Stage.CreateNew(str(path))
    for k in range(2):
        xf = UsdGeom.Xform.Define(stage, f"/Shop/Rack{k}")
        xf.AddTranslateOp().Set((0, 2.0 * k, 0))
        xf.GetPrim().GetReferences().AddReference("rack.usda")
        xf.GetPrim().SetInstanceable(True)
    stage.Save()
    asset = load_instanced(path)
    counts = {p.name.split("[")[0]: int(n) for p, n in zip(asset.prototypes, asset.instance_counts)}
    assert sorted(counts.values()) == [2, 6]  # the frame per rack, the bottles per rack and bottle
    assert_reproduces_flattened(asset)


def test_gltf_mesh_used_by_several_nodes(tmp_path):
    """One glTF mesh, three nodes (the file written byte by byte: trimesh's exporter writes a mesh per node)."""
    matrices = []
    for k in range(3):
        m = trimesh.transformations.rotation_matrix(0.4 * k, (0, 1, 0))
        m[:3, 3] = (3.0 * k, 0, k)
        matrices.append(m.T.reshape(-1))  # glTF: column-major
    path = write_gltf(tmp_path / "shared.glb", QUAD_POSITIONS, QUAD_INDICES, node_matrices=matrices)
    asset = load_instanced(path)
    assert len(asset.prototypes) == 1 and asset.instance_count == 3
    assert asset.prototypes[0].found_by == ["shared_mesh"]
    np.testing.assert_allclose(asset.transforms[1][:3, 3], (3, 0, 1))
    assert_reproduces_flattened(asset)


def test_gltf_identical_meshes_are_found_by_content(tmp_path):
    """trimesh's exporter writes one mesh per node: the box's three copies, two cones made alike, a sphere."""
    scene = trimesh.Scene()
    boxmesh = trimesh.creation.box(extents=(1.0, 0.5, 0.25))
    for k, t in enumerate(((0, 0, 0), (3, 0, 0), (0, 3, 1))):
        m = trimesh.transformations.rotation_matrix(0.3 * k, (0, 1, 0))
        m[:3, 3] = t
        scene.add_geometry(boxmesh, geom_name="box", node_name=f"box{k}", transform=m)
    for k in range(2):
        cone = trimesh.creation.cone(radius=0.4, height=1.0, sections=12)
        at = trimesh.transformations.translation_matrix((k * 2.0, -3, 0))
        scene.add_geometry(cone, geom_name=f"cone{k}", node_name=f"cone{k}", transform=at)
    scene.add_geometry(trimesh.creation.icosphere(subdivisions=2, radius=0.7), geom_name="sphere", node_name="sphere")
    path = tmp_path / "copies.glb"
    path.write_bytes(scene.export(file_type="glb"))
    asset = load_instanced(path)
    found = sorted(
        (p.scene.triangle_count, int(n), "content_hash" in p.found_by)
        for p, n in zip(asset.prototypes, asset.instance_counts)
    )
    assert found == [(12, 3, True), (24, 2, True), (320, 1, False)]
    assert_reproduces_flattened(asset)


def test_obj_without_instancing_is_one_prototype_placed_once(tmp_path):
    path = tmp_path / "one.obj"
    trimesh.creation.icosphere(subdivisions=1).export(path)
    asset = load_instanced(path)
    assert len(asset.prototypes) == 1 and asset.instance_count == 1 and not asset.repeats_triangles
    np.testing.assert_allclose(asset.transforms[0], np.eye(4))


# -- the suite's assets -----------------------------------------------------------------------------------------------
def _asset(rel: str) -> Path:
    if not ASSETS:
        pytest.skip("NBVH_TEST_ASSETS is not set (the third-party assets, ../shared/assets)")
    path = Path(ASSETS) / rel
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


@pytest.mark.assets
@pytest.mark.slow  # 2.47M triangles flattened, for the comparison
def test_teapot_layout_is_one_prototype_placed_1000_times():
    path = _asset("usd/intent-vfx_teapots/scenes/teapotScene_layout.usd")
    asset = load_instanced(path, asset_root=path.parents[1])
    # MANIFEST.md: 1 prototype, 471 native instances + 23 PointInstancers with 529 instances.
    assert len(asset.prototypes) == 1 and asset.instance_count == 1000
    assert collections.Counter(asset.instance_kinds) == {"usd_instance": 471, "point_instancer": 529}
    assert asset.prototypes[0].scene.triangle_count == 2472 and asset.flattened_triangles == 2_472_000
    assert asset.prototypes[0].found_by == ["point_instancer", "usd_instance"]
    assert_reproduces_flattened(asset, rtol=1e-5)


@pytest.mark.assets
def test_mini_car_kit_wheels_are_found_by_content():
    path = _asset("usd/USD_Mini_Car_Kit/assets/vehicles/vehicleVariants.usda")
    asset = load_instanced(path, asset_root=path.parents[2])
    found = sorted(
        (p.name.rsplit("/", 1)[1], int(n), "content_hash" in p.found_by)
        for p, n in zip(asset.prototypes, asset.instance_counts)
    )
    # Two wheel assets, each referenced twice (no instanceable prims): one prototype each, by content.
    assert found == [
        ("tractor", 1, False),
        ("tractorShovel", 1, False),
        ("wheelBlack", 2, True),
        ("wheelWide", 2, True),
    ]
    assert_reproduces_flattened(asset)


@pytest.mark.assets
def test_cesium_milk_truck_primitives_are_one_object_and_wheels_shared():
    asset = load_instanced(_asset("gltf/CesiumMilkTruck.glb"))
    found = sorted((p.scene.triangle_count, int(n)) for p, n in zip(asset.prototypes, asset.instance_counts))
    assert found == [(768, 2), (2088, 1)]  # the body's three primitives placed by one node; the wheels twice
    assert_reproduces_flattened(asset)


@pytest.mark.assets
def test_geom_subsets_nested_instancing():
    path = _asset("usd/OpenUSD_testUsdImagingGLGeomSubsets/testUsdImagingGLGeomSubsets.usda")
    asset = load_instanced(path)
    assert asset.instance_count == 20 and len(asset.prototypes) == 19
    assert_reproduces_flattened(asset)
