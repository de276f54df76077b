"""Scene jobs (worker/scene/): the mode, the byte rule and the budget split, kept meshes as GLB, and a whole
per-prototype job through ``nbvh-worker compress`` into a scene package."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402
from scene_builders import usd_trimesh  # noqa: E402

from nbvh.client.query import NeuralBVH  # noqa: E402
from nbvh.proto.scene import (  # noqa: E402
    MANIFEST_NAME,
    PROTOTYPE_REPRESENTATION_NEURAL,
    PROTOTYPE_REPRESENTATION_TRIANGLES,
    parse_manifest,
)
from nbvh.worker import cli  # noqa: E402
from nbvh.worker.assets import load_asset  # noqa: E402
from nbvh.worker.assets.instancing import load_instanced  # noqa: E402
from nbvh.worker.engine.config import preset  # noqa: E402
from nbvh.worker.scene import budget  # noqa: E402
from nbvh.worker.scene.job import choose_mode  # noqa: E402
from nbvh.worker.scene.mesh_file import write_glb  # noqa: E402

BIN = Path(sys.executable).parent
ASSETS = os.environ.get("NBVH_TEST_ASSETS")


@pytest.fixture
def balls(tmp_path) -> Path:
    """A detailed ball (5,120 triangles) instanced 6 times (an in-file class referenced instanceable) and a box
    (12 triangles) placed once: the ball is worth a bundle, the box is not."""
    path = tmp_path / "balls.usda"
    stage = Usd.Stage.CreateNew(str(path))
    protos = stage.CreateClassPrim("/Protos")
    assert protos
    UsdGeom.Xform.Define(stage, "/Protos/Ball")
    usd_trimesh(stage, "/Protos/Ball/Mesh", trimesh.creation.icosphere(subdivisions=4, radius=0.5))
    for k in range(6):
        xf = UsdGeom.Xform.Define(stage, f"/World/Ball{k}")
        xf.AddTranslateOp().Set((1.5 * k, 0, 0))
        xf.AddRotateYOp().Set(15.0 * k)
        xf.GetPrim().GetReferences().AddInternalReference(Sdf.Path("/Protos/Ball"))
        xf.GetPrim().SetInstanceable(True)
    box = usd_trimesh(stage, "/World/Box", trimesh.creation.box(extents=(8, 0.1, 2)))
    box.AddTranslateOp().Set((3.5, -0.6, 0))
    stage.Save()
    return path


# -- mode, byte rule, budget split (no training) -----------------------------------------------------------------------
def test_auto_mode_follows_the_assets_instancing_and_the_output(balls, tmp_path):
    instanced = load_instanced(balls)
    assert choose_mode("auto", instanced, tmp_path / "pkg")[0] == "per-prototype"
    assert choose_mode("auto", instanced, tmp_path / "pkg.zip")[0] == "per-prototype"
    mode, why = choose_mode("auto", instanced, tmp_path / "one.nbvh")
    assert mode == "flatten" and ".nbvh bundle" in why
    with pytest.raises(ValueError, match=r"not a \.nbvh bundle"):
        choose_mode("per-prototype", instanced, tmp_path / "one.nbvh")
    single = tmp_path / "one.obj"
    trimesh.creation.icosphere().export(single)
    assert choose_mode("auto", load_instanced(single), tmp_path / "pkg") == (
        "flatten",
        "no prototype is placed more than once",
    )
    assert choose_mode("auto", load_instanced(single), tmp_path / "pkg.zip")[0] == "per-prototype"  # asked for
    with pytest.raises(ValueError, match="--scene-mode"):
        choose_mode("every", instanced, tmp_path / "pkg")


def test_without_a_budget_a_prototype_is_a_bundle_only_when_smaller_than_its_mesh():
    config = preset("tiny")
    bundle = budget.configured_bundle(config, 10_000)
    costs = [
        budget.PrototypeCost(triangles=50_000, instances=1, mesh_bytes=bundle + 1, full_bvh_nodes=10_000),
        budget.PrototypeCost(triangles=12, instances=40, mesh_bytes=bundle, full_bvh_nodes=10_000),
    ]
    shares = budget.decide(config, costs)
    assert [s.neural for s in shares] == [True, False]
    assert shares[1].bytes == bundle and "kept as triangles" in shares[1].reason


def test_budget_is_split_by_triangles_and_sqrt_instances_and_covers_kept_meshes():
    config = preset("tiny")
    floor = budget.smallest_bundle(config, 4_000)
    big = 10**9  # meshes far bigger than any share: every prototype is a bundle
    costs = [
        budget.PrototypeCost(triangles=1_000, instances=1, mesh_bytes=big, full_bvh_nodes=4_000),
        budget.PrototypeCost(triangles=1_000, instances=100, mesh_bytes=big, full_bvh_nodes=4_000),
        budget.PrototypeCost(triangles=10, instances=1, mesh_bytes=500, full_bvh_nodes=19),  # no bundle is smaller
    ]
    max_bytes = 2_000_000
    shares = budget.decide(config, costs, max_bytes)
    assert [s.neural for s in shares] == [True, True, False]
    assert shares[1].bytes == pytest.approx(10 * shares[0].bytes, abs=10)  # sqrt(100) times the bytes
    assert sum(s.bytes for s in shares) <= max_bytes
    assert shares[0].bytes + shares[1].bytes == pytest.approx(max_bytes - 500, abs=2)

    # A small budget: the light prototype is raised to the smallest bundle, the other takes the rest.
    shares = budget.decide(config, costs[:2], 11 * floor)
    assert shares[0].bytes == floor and shares[1].bytes == pytest.approx(10 * floor, abs=1)
    with pytest.raises(ValueError, match="cannot hold the scene"):
        budget.decide(config, costs[:2], 2 * floor - 1)


def test_a_share_not_smaller_than_the_mesh_keeps_the_triangles_and_frees_bytes_for_the_others():
    config = preset("tiny")
    floor = budget.smallest_bundle(config, 4_000)
    costs = [
        budget.PrototypeCost(triangles=1_000, instances=1, mesh_bytes=10**9, full_bvh_nodes=4_000),
        budget.PrototypeCost(triangles=3_000, instances=1, mesh_bytes=4 * floor, full_bvh_nodes=4_000),
    ]
    shares = budget.decide(config, costs, 20 * floor)  # the second's share (15 floors) is above its mesh
    assert [s.neural for s in shares] == [True, False]
    assert shares[0].bytes == 16 * floor and shares[1].bytes == 4 * floor


def test_kept_mesh_glb_reads_back_as_the_same_triangles(tmp_path):
    scene = trimesh.Scene()
    ball = trimesh.creation.icosphere(subdivisions=2)
    ball.visual = trimesh.visual.TextureVisuals(
        material=trimesh.visual.material.PBRMaterial(baseColorFactor=[0.2, 0.5, 0.9, 1.0])
    )
    scene.add_geometry(ball, geom_name="ball")
    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(
        material=trimesh.visual.material.PBRMaterial(baseColorFactor=[0.9, 0.1, 0.1, 1.0])
    )
    scene.add_geometry(box, geom_name="box", transform=trimesh.transformations.translation_matrix((3, 0, 0)))
    source = tmp_path / "in.glb"
    source.write_bytes(scene.export(file_type="glb"))
    original = load_asset(source).scene
    write_glb(original, tmp_path / "kept.glb")
    back = load_asset(tmp_path / "kept.glb").scene
    assert back.triangle_count == original.triangle_count
    np.testing.assert_allclose(np.stack(back.bounds()), np.stack(original.bounds()), atol=1e-6)

    def albedo_by_centroid(s):
        c = s.positions[s.triangles].mean(axis=1).round(4)
        order = np.lexsort(c.T)
        return c[order], np.array([s.materials[m].base_color for m in s.material_ids])[order]

    (c0, a0), (c1, a1) = albedo_by_centroid(original), albedo_by_centroid(back)
    np.testing.assert_allclose(c0, c1, atol=1e-4)
    np.testing.assert_allclose(a0, a1, atol=1 / 255)


# -- whole jobs (training) ---------------------------------------------------------------------------------------------
def _run(*args):
    proc = subprocess.run(
        [str(BIN / "nbvh-worker"), "-q", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert proc.returncode == 0, proc.stderr + proc.stdout
    return proc


@pytest.mark.slow
def test_compress_per_prototype_writes_a_scene_package(balls, tmp_path):
    out, summary = tmp_path / "balls.zip", tmp_path / "summary.json"
    max_bytes = 200_000
    _run("compress", balls, "-o", out, "--preset", "tiny", "--steps", "30", "--max-bytes", max_bytes, "--json", summary)
    with zipfile.ZipFile(out) as z:
        names = set(z.namelist())
        manifest = parse_manifest(z.read(MANIFEST_NAME))
        z.extractall(tmp_path / "unpacked")
    assert json.loads(summary.read_text())["scene_mode"] == "per-prototype"
    assert {p.file for p in manifest.prototypes} | {MANIFEST_NAME, manifest.usd_layer} == names
    assert manifest.usd_layer == "scene.nbvh.usda"  # a USD asset: the layer over its stage (test_usd_layer.py)
    ball, box = sorted(manifest.prototypes, key=lambda p: -p.triangles)
    assert (ball.representation, ball.instance_count, ball.triangles) == (PROTOTYPE_REPRESENTATION_NEURAL, 6, 5120)
    assert (box.representation, box.instance_count, box.triangles) == (PROTOTYPE_REPRESENTATION_TRIANGLES, 1, 12)
    assert ball.found_by == ["usd_instance"] and ball.HasField("quality") and ball.lod_count == 1
    assert "below its mesh" in ball.decision and ball.file_bytes <= ball.budget_bytes < ball.mesh_bytes

    # One budget for the whole scene: the bundle and the kept mesh together.
    b = manifest.budget
    assert b.max_bytes == max_bytes and b.total_bytes == ball.file_bytes + box.mesh_bytes <= max_bytes
    assert b.flattened_triangle_bytes > b.all_triangles_bytes > b.total_bytes

    # The package's files are what the manifest says, and open as a bundle and as an asset.
    unpacked = tmp_path / "unpacked"
    bvh = NeuralBVH.open(unpacked / ball.file)
    assert bvh.lod_count == ball.lod_count
    assert load_asset(unpacked / box.file).scene.triangle_count == 12

    # Instances: the import's transforms, row-major column-vector.
    instanced = load_instanced(balls)
    assert len(manifest.instances) == instanced.instance_count == 7
    got = np.array([i.transform for i in manifest.instances]).reshape(-1, 4, 4)
    np.testing.assert_allclose(got, instanced.transforms)
    np.testing.assert_allclose(
        got[next(i for i, inst in enumerate(manifest.instances) if inst.path == "/World/Ball3")][:3, 3], (4.5, 0, 0)
    )


@pytest.mark.slow
def test_auto_mode_to_a_bundle_file_flattens_as_before(balls, tmp_path):
    out = tmp_path / "one.nbvh"
    assert cli.main(["-q", "compress", str(balls), "-o", str(out), "--preset", "tiny", "--steps", "20"]) == 0
    assert NeuralBVH.open(out).bundle.manifest.source.triangles == 6 * 5120 + 12


@pytest.mark.slow
@pytest.mark.assets
def test_teapot_layout_is_one_bundle_for_a_thousand_instances(tmp_path):
    if not ASSETS:
        pytest.skip("NBVH_TEST_ASSETS is not set (the third-party assets, ../shared/assets)")
    root = Path(ASSETS) / "usd/intent-vfx_teapots"
    out = tmp_path / "teapots"
    _run(
        "compress",
        root / "scenes/teapotScene_layout.usd",
        "--asset-root",
        root,
        "-o",
        out,
        "--preset",
        "tiny",
        "--steps",
        "30",
        "--max-bytes",
        120_000,
    )
    manifest = parse_manifest((out / MANIFEST_NAME).read_text())
    assert len(manifest.prototypes) == 1 and len(manifest.instances) == 1000
    teapot = manifest.prototypes[0]
    assert teapot.representation == PROTOTYPE_REPRESENTATION_NEURAL and teapot.triangles == 2472
    assert manifest.budget.total_bytes == teapot.file_bytes <= 120_000
    assert manifest.source.triangles == 2_472_000
