"""Studio asset forms through the service, as dry runs (the service's own intake and import, no training): a
Draco-compressed GLB, a USD package whose look is a MaterialX document beside it, a subdivision surface, and the
geometry a job must refuse (1e30 coordinates, no area), each with its code. Builders here are the service-side
twins of the importer tests (tests/worker/assets/), kept small: those tests check the values, these the path."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from nbvh.client import Client
from nbvh.proto.nbvh.v1 import service_pb2 as pb

pytestmark = pytest.mark.slow
pxr = pytest.importorskip("pxr")
mx = pytest.importorskip("MaterialX")
DracoPy = pytest.importorskip("DracoPy")


def dry_run(client: Client, asset: Path, **fields) -> tuple[pb.Job, dict]:
    """The finished dry-run job and its import report (empty when it failed)."""
    job = client.wait(client.submit(asset, preset="tiny", dry_run=True, **fields).id)
    if job.state != pb.SUCCEEDED:
        return job, {}
    return job, json.loads(client.report(job.id).metrics_json)["import_report"]


def draco_glb(path: Path) -> Path:
    """An icosphere (80 triangles) whose only geometry is a KHR_draco_mesh_compression buffer view."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1)
    blob = DracoPy.encode(np.asarray(sphere.vertices), np.asarray(sphere.faces), quantization_bits=14)
    blob += b"\0" * (-len(blob) % 4)
    n_vertices, n_faces = len(sphere.vertices), len(sphere.faces)
    doc = {
        "asset": {"version": "2.0"},
        "extensionsUsed": ["KHR_draco_mesh_compression"],
        "extensionsRequired": ["KHR_draco_mesh_compression"],
        "buffers": [{"byteLength": len(blob)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(blob)}],
        "accessors": [
            {"componentType": 5126, "count": n_vertices, "type": "VEC3", "min": [-1] * 3, "max": [1] * 3},
            {"componentType": 5125, "count": 3 * n_faces, "type": "SCALAR"},
        ],
        "meshes": [
            {
                "primitives": [
                    {
                        "attributes": {"POSITION": 0},
                        "indices": 1,
                        "extensions": {"KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}},
                    }
                ]
            }
        ],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return path


def materialx_package(folder: Path) -> Path:
    """scene.usda (a quad) bound to a standard_surface in looks.mtlx whose base colour is an image, wood.png."""
    from PIL import Image
    from pxr import Sdf, Usd, UsdGeom, UsdShade

    folder.mkdir()
    Image.new("RGB", (4, 4), (200, 120, 40)).save(folder / "wood.png")
    doc = mx.createDocument()
    graph = doc.addNodeGraph("NG_wood")
    image = graph.addNode("image", "img", "color3")
    image.setInputValue("file", "wood.png", "filename")
    graph.addOutput("out", "color3").setConnectedNode(image)
    shader = doc.addNode("standard_surface", "SR_wood", "surfaceshader")
    shader.addInput("base_color", "color3").setConnectedOutput(graph.getOutput("out"))
    doc.addMaterialNode("Wood", shader)
    mx.writeToXmlFile(doc, str(folder / "looks.mtlx"))
    stage = Usd.Stage.CreateNew(str(folder / "scene.usda"))
    stage.DefinePrim("/World/MaterialX").GetReferences().AddReference("./looks.mtlx", "/MaterialX")
    mesh = UsdGeom.Mesh.Define(stage, "/World/Quad")
    mesh.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, "vertex")
    st.Set([(0, 0), (1, 0), (1, 1), (0, 1)])
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    mesh.GetPrim().CreateRelationship("material:binding").SetTargets([Sdf.Path("/World/MaterialX/Materials/Wood")])
    stage.GetRootLayer().Save()
    return folder


def subdivided_cube(path: Path) -> Path:
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    mesh = UsdGeom.Mesh.Define(stage, "/Cube")
    mesh.CreatePointsAttr([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    mesh.CreateFaceVertexIndicesAttr([i for f in faces for i in f])
    mesh.CreateSubdivisionSchemeAttr("catmullClark")
    stage.GetRootLayer().Save()
    return path


def test_studio_asset_forms_import_through_the_service(server, tmp_path):
    with Client(server.grpc_target) as client:
        job, draco = dry_run(client, draco_glb(tmp_path / "sphere.glb"))
        assert job.state == pb.SUCCEEDED, job.error.message
        assert (draco["triangles"], draco["warnings"]) == (80, [])

        folder = materialx_package(tmp_path / "looks")
        job, looks = dry_run(client, folder, root_file="scene.usda")
        assert job.state == pb.SUCCEEDED, job.error.message
        assert looks["triangles"] == 2 and looks["missing_textures"] == [] and looks["warnings"] == []
        assert [Path(t).name for t in looks["textures"]] == ["wood.png"]

        cube = subdivided_cube(tmp_path / "cube.usda")
        job, refined = dry_run(client, cube)
        assert refined["subdivided"] == [{"prim": "/Cube", "scheme": "catmullClark", "level": 3}]
        assert refined["triangles"] == 12 * 4**3
        job, cage = dry_run(client, cube, subdivision="cage")
        assert cage["triangles"] == 12 and cage["subdivision_cages"] == ["/Cube"]


@pytest.mark.parametrize(
    "obj, code",
    [
        ("v 0 0 0\nv 1e30 0 0\nv 0 1 0\nf 1 2 3\n", "ASSET_COORDINATE_RANGE"),
        ("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n", "ASSET_DEGENERATE"),
    ],
)
def test_geometry_a_job_cannot_train_on_fails_with_its_code(server, tmp_path, obj, code):
    path = tmp_path / "bad.obj"
    path.write_text(obj)
    with Client(server.grpc_target) as client:
        job, _ = dry_run(client, path)
        full = client.wait(client.submit(path, preset="tiny", steps=20).id)  # a compression job: the same refusal
    assert (job.state, job.error.code) == (pb.FAILED, code), job.error.message
    assert (full.state, full.error.code) == (pb.FAILED, code), full.error.message
