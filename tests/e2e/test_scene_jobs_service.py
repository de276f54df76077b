"""Scene jobs through the service: a JobSpec with scene_mode PER_PROTOTYPE makes a scene package (one bundle per
prototype worth it, the rest triangles, every instance placed), downloaded over gRPC and REST as JOB.scene.zip and
traced with the SDK; the default spec on the same asset still makes one bundle."""

from __future__ import annotations

import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from nbvh.client import Client
from nbvh.client.bundle import read_bundle
from nbvh.client.query.scene import ScenePackage
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.proto.scene import MANIFEST_NAME, PROTOTYPE_REPRESENTATION_NEURAL, parse_manifest
from nbvh.worker.scene.trace import triangle_tracer

pytestmark = pytest.mark.slow
pxr = pytest.importorskip("pxr")


@pytest.fixture
def balls(tmp_path) -> Path:
    """A 1,280-triangle ball placed 6 times by instanceable references and a 12-triangle box placed once."""
    import trimesh
    from pxr import Sdf, Usd, UsdGeom

    path = tmp_path / "balls.usda"
    stage = Usd.Stage.CreateNew(str(path))
    stage.CreateClassPrim("/Protos")
    UsdGeom.Xform.Define(stage, "/Protos/Ball")
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    for name, mesh in (("/Protos/Ball/Mesh", ball), ("/World/Box", trimesh.creation.box(extents=(1, 0.3, 0.6)))):
        m = UsdGeom.Mesh.Define(stage, name)
        m.CreatePointsAttr([tuple(map(float, p)) for p in mesh.vertices])
        m.CreateFaceVertexCountsAttr([3] * len(mesh.faces))
        m.CreateFaceVertexIndicesAttr([int(i) for i in mesh.faces.reshape(-1)])
        m.CreateSubdivisionSchemeAttr("none")
    for k in range(6):
        xf = UsdGeom.Xform.Define(stage, f"/World/Ball{k}")
        xf.AddTranslateOp().Set((1.3 * k, 0.2 * k, 0))
        xf.GetPrim().GetReferences().AddInternalReference(Sdf.Path("/Protos/Ball"))
        xf.GetPrim().SetInstanceable(True)
    stage.Save()
    return path


def test_a_scene_job_returns_a_scene_package(server, balls, tmp_path):
    with Client(server.grpc_target) as client:
        job = client.submit(balls, preset="tiny", steps=40, max_bytes=60_000, scene_mode="per-prototype")
        assert job.spec.scene_mode == pb.SCENE_MODE_PER_PROTOTYPE
        done = client.wait(job.id, timeout_s=600)
        assert done.state == pb.SUCCEEDED, done.error
        info = done.bundle
        assert info.scene_package and (info.prototypes, info.instances) == (2, 7)
        assert info.triangles == 6 * 1280 + 12 and info.ratio > 1 and info.size > 0
        package = client.download(job.id, tmp_path / "grpc.scene.zip")
        # The default spec on the same asset: one bundle, as before scene jobs.
        flat = client.wait(client.submit(balls, preset="tiny", steps=40).id, timeout_s=600)
        assert flat.state == pb.SUCCEEDED and not flat.bundle.scene_package
        read_bundle(client.download(flat.id, tmp_path / "flat.nbvh"))

    with zipfile.ZipFile(package) as z:
        manifest = parse_manifest(z.read(MANIFEST_NAME))
    ball = max(manifest.prototypes, key=lambda p: p.triangles)
    assert ball.representation == PROTOTYPE_REPRESENTATION_NEURAL and ball.instance_count == 6
    assert manifest.budget.total_bytes <= 60_000
    scene = ScenePackage.open(package)
    assert scene.instance_count == 7
    # Rays at every ball from the front: the package's neural instances answer where the balls are.
    centres = np.array([[1.3 * k, 0.2 * k, 0.0] for k in range(6)])
    origins = centres + np.array([0.0, 0.0, 3.0])
    hits = scene.closest_hit(origins, np.tile([0.0, 0.0, -1.0], (6, 1)), triangles=triangle_tracer(scene))
    assert hits.hit.all() and np.allclose(hits.t, 2.5, atol=0.1)

    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        response = http.get(f"/v1/jobs/{job.id}/bundle")
        assert response.status_code == 200
        assert response.headers["content-disposition"] == f'attachment; filename="{job.id}.scene.zip"'
        assert response.content == package.read_bytes()
