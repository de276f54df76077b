"""A scene read from its USD layer (worker/scene/usd_scene.py): the layer as written traces exactly as the package's
manifest does, and a pipeline's edits over it (an instance moved, one added without a bundle) are what is traced."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402
from scene_builders import usd_trimesh  # noqa: E402

from nbvh.client.query.scene import ScenePackage  # noqa: E402
from nbvh.proto.scene import PROTOTYPE_REPRESENTATION_NEURAL, SceneManifestError  # noqa: E402
from nbvh.worker.scene.trace import triangle_tracer  # noqa: E402
from nbvh.worker.scene.usd_layer import LAYER_NAME  # noqa: E402
from nbvh.worker.scene.usd_scene import BUNDLE_ATTRIBUTE, is_usd_layer, open_usd_layer  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def package(tmp_path_factory) -> Path:
    """Four instanceable balls (5,120 triangles) and a box: the balls become one bundle, the box stays triangles."""
    folder = tmp_path_factory.mktemp("usd_scene")
    asset = folder / "balls.usda"
    stage = Usd.Stage.CreateNew(str(asset))
    stage.CreateClassPrim("/Protos")
    UsdGeom.Xform.Define(stage, "/Protos/Ball")
    usd_trimesh(stage, "/Protos/Ball/Mesh", trimesh.creation.icosphere(subdivisions=4, radius=0.5))
    for k in range(4):
        xf = UsdGeom.Xform.Define(stage, f"/World/Ball{k}")
        xf.AddTranslateOp().Set((1.5 * k, 0, 0))
        xf.GetPrim().GetReferences().AddInternalReference(Sdf.Path("/Protos/Ball"))
        xf.GetPrim().SetInstanceable(True)
    usd_trimesh(stage, "/World/Box", trimesh.creation.box(extents=(6, 0.1, 2))).AddTranslateOp().Set((2.25, -0.6, 0))
    stage.Save()
    out = folder / "pkg"
    worker("compress", asset, "-o", out, "--scene-mode", "per-prototype", "--preset", "tiny", "--steps", "30")
    return out


def worker(*args) -> None:
    """``nbvh-worker ARGS`` (the default budget of 120 kB makes the balls a bundle and keeps the box)."""
    more = ["--max-bytes", "120000"] if args[0] == "compress" else []
    done = subprocess.run(
        [str(Path(sys.executable).parent / "nbvh-worker"), "-q", *map(str, args), *more],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert done.returncode == 0, done.stderr + done.stdout


def rays(n: int = 4000, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    origins = np.array([2.25, 1.0, 0.0]) + rng.normal(size=(n, 3)) * [0.2, 0.2, 0.2] + [0, 0, 6]
    targets = np.array([2.25, 0.0, 0.0]) + rng.uniform(-1, 1, size=(n, 3)) * [3.2, 0.8, 0.8]
    d = targets - origins
    return origins, d / np.linalg.norm(d, axis=1, keepdims=True)


def test_the_layer_as_written_traces_as_the_manifest_does(package):
    layer = package / LAYER_NAME
    assert is_usd_layer(layer) and not is_usd_layer(package)
    scene = open_usd_layer(layer)
    protos = scene.package.manifest.prototypes
    kinds = sorted((p.representation == PROTOTYPE_REPRESENTATION_NEURAL, p.instance_count) for p in protos)
    assert kinds == [(False, 1), (True, 4)]
    reference = ScenePackage.open(package, native=False)
    o, d = rays()
    got = scene.package.closest_hit(o, d, triangles=scene.triangles)
    want = reference.closest_hit(o, d, triangles=triangle_tracer(reference))
    assert 0.2 < got.hit.mean() < 1.0  # the rays see balls, box and background
    np.testing.assert_array_equal(got.hit, want.hit)
    np.testing.assert_allclose(got.t[got.hit], want.t[want.hit], rtol=1e-5, atol=1e-5)
    memory = scene.memory()
    assert (
        memory["hybrid_neural_bytes"]
        == reference.file(next(k for k, p in enumerate(reference.manifest.prototypes) if reference.is_neural(k)))
        .stat()
        .st_size
    )
    assert memory["instanced_triangles_bytes"] > memory["hybrid_triangle_bytes"] > 0


def test_edits_over_the_layer_are_what_is_traced(package, tmp_path):
    # A shot layer over the package's: Ball1 moved up by 3, a new Ball4 placed with no bundle attribute.
    shot = tmp_path / "shot.usda"
    stage = Usd.Stage.CreateNew(str(shot))
    stage.GetRootLayer().subLayerPaths.append(str(package / LAYER_NAME))
    UsdGeom.Xformable(stage.OverridePrim("/World/Ball1")).GetOrderedXformOps()[0].Set((1.5, 3.0, 0))
    added = UsdGeom.Xform.Define(stage, "/World/Ball4")
    added.AddTranslateOp().Set((0.0, 3.0, 0))
    added.GetPrim().GetReferences().AddInternalReference(Sdf.Path("/Protos/Ball"))
    added.GetPrim().SetInstanceable(True)
    stage.Save()

    scene = open_usd_layer(shot)
    by_path = {i.path: i for i in scene.package.manifest.instances}
    assert set(by_path) >= {"/World/Ball1", "/World/Ball4"}
    neural = {i.path for i in scene.package.manifest.instances if scene.package.is_neural(i.prototype)}
    assert neural == {"/World/Ball0", "/World/Ball1", "/World/Ball2", "/World/Ball3"}  # Ball4 names no bundle
    np.testing.assert_allclose(np.array(by_path["/World/Ball1"].transform).reshape(4, 4)[:3, 3], (1.5, 3.0, 0))

    # Straight down onto where Ball1 now is and where Ball4 is: hits at the moved height, the neural one and the
    # triangle one both at the top of a radius-0.5 ball centred 3 up (from 10 up: t ~ 6.5).
    o = np.array([[1.5, 10.0, 0.0], [0.0, 10.0, 0.0], [1.5, 10.0, 0.0]])
    d = np.array([[0.0, -1.0, 0.0]] * 3)
    hits = scene.package.closest_hit(o[:2], d[:2], triangles=scene.triangles)
    assert hits.hit.all()
    np.testing.assert_allclose(hits.t, [6.5, 6.5], atol=0.05)
    assert scene.package.is_neural(int(hits.prototype[0])) and not scene.package.is_neural(int(hits.prototype[1]))


def test_a_bundle_path_that_names_no_file_is_refused(package, tmp_path):
    shot = tmp_path / "broken.usda"
    stage = Usd.Stage.CreateNew(str(shot))
    stage.GetRootLayer().subLayerPaths.append(str(package / LAYER_NAME))
    stage.OverridePrim("/World/Ball2").CreateAttribute(BUNDLE_ATTRIBUTE, Sdf.ValueTypeNames.Asset).Set(
        Sdf.AssetPath("./gone.nbvh")
    )
    stage.Save()
    with pytest.raises(SceneManifestError, match=r"/World/Ball2 names the bundle './gone.nbvh'"):
        open_usd_layer(shot)


def test_eval_scores_the_layer_against_its_own_triangles(package, tmp_path):
    out = tmp_path / "eval"
    worker("eval", "--scene", package / LAYER_NAME, "--out", out, "--views", "1", "--width", "96", "--height", "64")
    report = json.loads((out / "metrics.json").read_text())
    assert (report["prototypes"], report["instances"]) == (2, 5)
    memory = report["memory"]
    assert memory["hybrid_bytes"] == memory["hybrid_neural_bytes"] + memory["hybrid_triangle_bytes"]
    assert memory["flattened_triangles_bytes"] > memory["instanced_triangles_bytes"] > memory["hybrid_bytes"]
    assert 0 < report["mean"]["hybrid"]["flip"] < 0.5
