"""What a job imports, through the service: a job's spec chooses the variant that trains, the bundle's manifest
records the choice, a choice the asset lacks fails only that job with its code, a malformed one is refused at
submission (gRPC and REST alike); a dry run imports without training and answers the import report."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest

from nbvh.client import ApiError, Client
from nbvh.client.bundle import read_bundle
from nbvh.proto.nbvh.v1 import service_pb2 as pb
from nbvh.server.store.blobs import LocalBlobStore
from tests.support.service import TINY_SPEC

pytestmark = pytest.mark.slow
pxr = pytest.importorskip("pxr")


def grid_mesh(stage, path: str, cells: int, lift: float) -> None:
    """A ``cells`` x ``cells`` grid of quads on a bump of height ``lift``: 2 * cells^2 triangles."""
    from pxr import Gf, UsdGeom

    u = np.linspace(-1.0, 1.0, cells + 1)
    x, y = np.meshgrid(u, u)
    z = lift * np.exp(-2.0 * (x**2 + y**2))
    points = np.stack([x, y, z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(cells), np.arange(cells))
    corner = (j * (cells + 1) + i).ravel()
    quads = np.stack([corner, corner + 1, corner + cells + 2, corner + cells + 1], -1)
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in points])
    mesh.CreateFaceVertexCountsAttr([4] * len(quads))
    mesh.CreateFaceVertexIndicesAttr(quads.ravel().tolist())
    mesh.CreateSubdivisionSchemeAttr("none")


@pytest.fixture(scope="module")
def hill(tmp_path_factory) -> Path:
    """/Hill with a variant set `detail`: coarse (8x8 cells, authored) or fine (24x24 cells)."""
    from pxr import Usd, UsdGeom

    path = tmp_path_factory.mktemp("variants") / "hill.usda"
    stage = Usd.Stage.CreateNew(str(path))
    prim = UsdGeom.Xform.Define(stage, "/Hill").GetPrim()
    stage.SetDefaultPrim(prim)
    vset = prim.GetVariantSets().AddVariantSet("detail")
    for name, cells in (("coarse", 8), ("fine", 24)):
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            grid_mesh(stage, "/Hill/Geo", cells, 0.5)
    vset.SetVariantSelection("coarse")
    stage.GetRootLayer().Save()
    return path


def test_the_spec_chooses_the_variant_that_trains(server, hill, tmp_path):
    with Client(server.grpc_target) as client:
        authored = client.submit(hill, **TINY_SPEC)
        fine = client.submit(hill, **TINY_SPEC, variants=["/Hill{detail=fine}"])
        missing = client.submit(hill, **TINY_SPEC, variants=["detail=ultra"])
        assert list(fine.spec.variants) == ["/Hill{detail=fine}"]
        for job in (authored, fine):
            done = client.wait(job.id)
            assert done.state == pb.SUCCEEDED, done.error.message
        failed = client.wait(missing.id)
        assert failed.state == pb.FAILED and failed.error.code == "ASSET_UNKNOWN_VARIANT"
        assert "no variant set 'detail' has a variant 'ultra' (between them they have: coarse, fine)" in (
            failed.error.message
        )
        manifests = {
            name: read_bundle(client.download(job.id, tmp_path / f"{name}.nbvh")).manifest.source
            for name, job in (("authored", authored), ("fine", fine))
        }
    assert manifests["authored"].triangles == 2 * 8 * 8 and list(manifests["authored"].variants) == []
    assert manifests["fine"].triangles == 2 * 24 * 24 and list(manifests["fine"].variants) == ["/Hill{detail=fine}"]


def test_a_malformed_selection_is_refused_at_submission(server, hill):
    with Client(server.grpc_target) as client, pytest.raises(ApiError) as err:
        client.submit(hill, **TINY_SPEC, variants=["detail"])
    assert err.value.status == "INVALID_ARGUMENT" and "spec.variants: " in str(err.value), err.value
    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        r = http.post(
            "/v1/jobs",
            params={"filename": "hill.usda", "spec": json.dumps({**TINY_SPEC, "variants": ["/Hill{detail}"]})},
            content=hill.read_bytes(),
        )
    assert r.status_code == 400 and "spec.variants" in r.text, r.text


def test_a_dry_run_answers_the_import_report_and_no_bundle(server, hill, tmp_path):
    with Client(server.grpc_target) as client:
        first = client.submit(hill, **TINY_SPEC, variants=["detail=fine"], dry_run=True)
        again = client.submit(hill, **TINY_SPEC, variants=["detail=fine"], dry_run=True)
        assert not again.cached and not again.follows  # dry runs are neither cached nor followed
        for job in (first, again):
            done = client.wait(job.id)
            assert done.state == pb.SUCCEEDED and done.bundle.size == 0 and "dry run" in done.message
            assert done.progress.step == 0  # nothing trained
        stages = {e.stage for e in client.watch(first.id) if e.type == pb.EVENT_STAGE}
        assert pb.STAGE_IMPORTING in stages and pb.STAGE_TRAINING not in stages
        metrics = json.loads(client.report(first.id).metrics_json)
        assert metrics["dry_run"] and metrics["job"] == first.id
        report = metrics["import_report"]
        assert report["triangles"] == 2 * 24 * 24 and report["format"] == "usda"
        assert report["variant_sets"] == [
            {"prim": "/Hill", "set": "detail", "selection": "fine", "variants": ["coarse", "fine"]}
        ]
        assert report["source"] == "<package>/hill.usda"  # no path of the worker's machine
        assert report["bounds"][0][0] == pytest.approx(-1.0) and report["bytes"] > 0
        with pytest.raises(ApiError) as err:
            client.download(first.id, tmp_path / "none.nbvh")
        assert err.value.status == "FAILED_PRECONDITION" and err.value.reason == "DRY_RUN_HAS_NO_BUNDLE"

        broken = tmp_path / "broken.usda"
        broken.write_text('#usda 1.0\ndef Mesh "M" { int[] faceVertexCounts = [3\n')
        failed = client.wait(client.submit(broken, **TINY_SPEC, dry_run=True).id)
        assert failed.state == pb.FAILED and failed.error.code == "ASSET_UNREADABLE", failed.error

        blobs = LocalBlobStore(tmp_path / "data" / "blobs")  # the `server` fixture's data folder
        first_report, again_report = (client.get(j.id).report_files[0].sha256 for j in (first, again))
        assert first_report != again_report and blobs.exists(first_report) and blobs.exists(again_report)
        client.delete(first.id)
        assert not blobs.exists(first_report) and blobs.exists(again_report)  # each dry run's report is its own
    with httpx.Client(base_url=server.http_url, timeout=60) as http:
        assert http.get(f"/v1/jobs/{again.id}/report").status_code == 200


def test_the_spec_chooses_how_subdivision_surfaces_are_read(server, tmp_path):
    from pxr import Usd, UsdGeom

    path = tmp_path / "pillow.usda"
    stage = Usd.Stage.CreateNew(str(path))
    mesh = UsdGeom.Mesh.Define(stage, "/Pillow")
    corners = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    mesh.CreatePointsAttr(corners)
    faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    mesh.CreateFaceVertexIndicesAttr([i for f in faces for i in f])
    mesh.CreateSubdivisionSchemeAttr("catmullClark")
    stage.GetRootLayer().Save()
    with Client(server.grpc_target) as client:
        jobs = {
            "cage": client.submit(path, **TINY_SPEC, subdivision="cage"),
            "coarse": client.submit(path, **TINY_SPEC, subdivision_tolerance=0.05),
        }
        sources = {}
        for name, job in jobs.items():
            done = client.wait(job.id)
            assert done.state == pb.SUCCEEDED, done.error.message
            sources[name] = read_bundle(client.download(job.id, tmp_path / f"{name}.nbvh")).manifest.source
    assert (sources["cage"].triangles, sources["cage"].subdivision) == (12, "cage")
    coarse = sources["coarse"]
    assert coarse.subdivision == "refine" and coarse.subdivision_tolerance == pytest.approx(0.05)
    assert coarse.triangles == 12 * 16  # level 2 at 5 % of the diagonal (the default 0.2 % gives level 3: 768)
