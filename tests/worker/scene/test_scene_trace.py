"""Tracing a scene package (client/query/scene.py, worker/scene/trace.py): the scene tracer against the flattened
import (all-triangle package) and against the per-instance reference (each instance traced alone, nearest kept)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from scene_builders import write_scene  # noqa: E402

from nbvh.client.query.scene import ScenePackage  # noqa: E402
from nbvh.proto.scene import MANIFEST_NAME, SceneManifestError  # noqa: E402
from nbvh.worker.assets import load_asset  # noqa: E402
from nbvh.worker.engine.config import preset  # noqa: E402
from nbvh.worker.oracle import EmbreeOracle  # noqa: E402
from nbvh.worker.scene.job import compress_scene  # noqa: E402
from nbvh.worker.scene.trace import triangle_tracer  # noqa: E402


def camera_rays(lo, hi, n=3000, seed=0):
    rng = np.random.default_rng(seed)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    d = rng.normal(size=(n, 3))
    origins = centre + 1.5 * radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, (n, 3))
    return origins, targets - origins  # unnormalised: t is in units of these


def bounds(package: ScenePackage):
    b = package.manifest.bounds
    return np.array([b.min.x, b.min.y, b.min.z]), np.array([b.max.x, b.max.y, b.max.z])


@pytest.fixture
def triangles_package(tmp_path) -> Path:
    """Without a budget the small meshes stay triangles: a package with no bundle (nothing trains)."""
    asset = write_scene(tmp_path / "scene.usda", ball_subdivisions=2)
    compress_scene(asset, tmp_path / "pkg.zip", preset("tiny"))
    return tmp_path / "pkg.zip"


def test_all_triangle_package_traces_as_the_flattened_import(triangles_package, tmp_path):
    package = ScenePackage.open(triangles_package)
    assert package.instance_count == 7 and not any(package.is_neural(p) for p in range(2))
    o, d = camera_rays(*bounds(package))
    got = package.closest_hit(o, d, triangles=triangle_tracer(package))
    flat = EmbreeOracle(load_asset(tmp_path / "scene.usda").scene).closest_hit(
        o.astype(np.float32), d.astype(np.float32)
    )
    assert 0.2 < got.hit.mean() < 0.95
    assert (got.hit == flat.hit).mean() > 0.999  # float32 rays in two frames: a grazing ray may differ
    both = got.hit & flat.hit
    np.testing.assert_allclose(got.t[both], flat.t[both], rtol=1e-4, atol=1e-5)
    agree = np.sum(got.normal[both] * flat.normal[both], axis=1)
    assert np.mean(agree > 0.999) > 0.995  # shading normals through the inverse transpose, mirrored ball included


def test_package_errors_are_specific(triangles_package, tmp_path):
    package = ScenePackage.open(triangles_package)
    o, d = camera_rays(*bounds(package), n=10)
    with pytest.raises(ValueError, match="triangles="):
        package.closest_hit(o, d)
    with pytest.raises(SceneManifestError, match="not a scene package"):
        ScenePackage.open(tmp_path / "nowhere")
    folder = tmp_path / "unpacked"
    with zipfile.ZipFile(triangles_package) as z:
        z.extractall(folder)
    manifest = json.loads((folder / MANIFEST_NAME).read_text())
    (folder / manifest["prototypes"][0]["file"]).unlink()
    with pytest.raises(SceneManifestError, match="is missing"):
        ScenePackage.open(folder)
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(evil, "w") as z:
        z.writestr("../outside.txt", "x")
        z.writestr(MANIFEST_NAME, "{}")
    with pytest.raises(SceneManifestError, match="outside the package"):
        ScenePackage.open(evil)


@pytest.mark.slow
def test_scene_tracer_equals_the_per_instance_reference(tmp_path):
    """A neural ball (5 instances, one mirrored) and a kept box (2 instances): the scene tracer, which culls by
    instance boxes and by the best hit so far, finds what tracing every instance alone and keeping the nearest
    finds."""
    asset = write_scene(tmp_path / "scene.usda", ball_subdivisions=4)
    config = preset("tiny")
    config.train.steps = 30
    config.targets.max_bytes = 250_000
    compress_scene(asset, tmp_path / "pkg", config)
    # The numpy tracer (transforms in the reference's float64 order); the native scene query is held to it in
    # test_scene_native_trace.py.
    package = ScenePackage.open(tmp_path / "pkg", native=False)
    neural = [p for p in range(len(package.manifest.prototypes)) if package.is_neural(p)]
    assert len(neural) == 1 and (package.instance_prototype == neural[0]).sum() == 5
    tracer = triangle_tracer(package)
    o, d = camera_rays(*bounds(package))
    got = package.closest_hit(o, d, triangles=tracer)

    best = np.full(len(o), np.inf)
    normal = np.zeros((len(o), 3))
    albedo = np.zeros((len(o), 3))
    for k in range(package.instance_count):
        inv = package.inverses[k]
        lo, ld = o @ inv[:3, :3].T + inv[:3, 3], d @ inv[:3, :3].T
        proto = int(package.instance_prototype[k])
        if package.is_neural(proto):
            h = package.bundle(proto).closest_hit(lo, ld)
        else:
            h = tracer(proto, lo, ld, np.zeros(len(o)), np.full(len(o), np.inf))
        t = np.where(h.hit, h.t, np.inf)
        closer = t < best
        best[closer] = t[closer]
        n = h.normal[closer] @ inv[:3, :3]
        normal[closer] = n / np.linalg.norm(n, axis=1, keepdims=True)
        albedo[closer] = h.albedo[closer]
    hit = np.isfinite(best)
    assert 0.2 < hit.mean() < 0.95
    assert (got.hit == hit).mean() > 0.999
    both = got.hit & hit
    np.testing.assert_allclose(got.t[both], best[both], rtol=1e-4, atol=1e-5)
    same = np.isclose(got.t[both], best[both], rtol=1e-6)
    np.testing.assert_allclose(got.normal[both][same], normal[both][same], atol=1e-4)
    np.testing.assert_allclose(got.albedo[both][same], albedo[both][same], atol=1e-5)


def test_evaluate_an_all_triangle_package_matches_its_asset(triangles_package, tmp_path):
    from nbvh.worker.fidelity.report import EvalConfig
    from nbvh.worker.scene.evaluate import evaluate_package

    config = EvalConfig(views=2, width=64, height=48, baseline=False)
    report = evaluate_package(triangles_package, tmp_path / "scene.usda", tmp_path / "eval", config)
    assert report["mean"]["hybrid"]["flip"] < 1e-3 and report["mean"]["hybrid"]["hit_mismatch"] < 0.01
    memory = report["memory"]
    assert memory["hybrid_bytes"] == memory["hybrid_triangle_bytes"] == memory["instanced_triangles_bytes"]
    assert memory["flattened_triangles_bytes"] > memory["instanced_triangles_bytes"]  # 5 balls and 2 boxes, once each
    assert (tmp_path / "eval" / "metrics.json").is_file() and (tmp_path / "eval" / "view00_hybrid.png").is_file()


def test_worker_cli_evaluates_a_scene_package(triangles_package, tmp_path, capsys):
    from nbvh.worker.cli import main

    out = tmp_path / "cli-eval"
    args = ["eval", "--scene", str(triangles_package), str(tmp_path / "scene.usda"), "--out", str(out)]
    assert main([*args, "--views", "1", "--width", "48", "--height", "32"]) == 0
    report = json.loads((out / "metrics.json").read_text())
    assert report["instances"] == 7 and report["mean"]["hybrid"]["flip"] < 1e-3
    assert "mean FLIP (package vs triangles)" in capsys.readouterr().out
    assert main(["eval", "--scene", str(triangles_package), "--out", str(out)]) != 0
    assert "needs the package's ASSET" in capsys.readouterr().err
