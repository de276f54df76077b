"""`nbvh-worker eval` outputs, and hybrid scenes (neural + triangle assets, closest hit wins)."""

import json

import numpy as np
import pytest
import trimesh

from nbvh.worker.engine.config import preset
from nbvh.worker.engine.pipeline import compress_asset
from nbvh.worker.fidelity.exr_io import read_exr
from nbvh.worker.fidelity.hybrid import HybridScene
from nbvh.worker.fidelity.render import ClosestOf, NeuralTracer, Placed, orbit_cameras, render
from nbvh.worker.fidelity.report import EvalConfig, evaluate_bundle, evaluate_scene

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    folder = tmp_path_factory.mktemp("eval")
    sphere = trimesh.creation.icosphere(4)
    sphere_path, box_path = folder / "sphere.ply", folder / "box.obj"
    sphere.export(sphere_path)
    trimesh.creation.box((3.0, 0.2, 3.0)).export(box_path)
    config = preset("tiny")
    config.train.steps = 250
    compress_asset(sphere_path, folder / "sphere.nbvh", config)
    return folder


def test_eval_writes_exr_png_and_metrics(trained, tmp_path):
    report = evaluate_bundle(
        trained / "sphere.nbvh",
        trained / "sphere.ply",
        tmp_path,
        EvalConfig(views=2, width=64, height=48, held_out_rays=4096),
    )
    for i in range(2):
        for name in ("reference", "nbvh", "decimated", "nbvh_flip", "decimated_flip", "side_by_side"):
            assert (tmp_path / f"view{i:02d}_{name}.png").exists()
        exr = read_exr(tmp_path / f"view{i:02d}.exr")
        for who in ("reference", "nbvh", "decimated"):
            assert exr[f"{who}.shaded"].shape == (48, 64, 3)
            assert exr[f"{who}.normal"].shape == (48, 64, 3) and exr[f"{who}.depth"].shape == (48, 64)
        assert exr["nbvh.flip"].shape == (48, 64)
        assert np.isinf(exr["reference.depth"][exr["reference.hit"] == 0]).all()
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["mean"]["nbvh"]["flip"] == pytest.approx(report["mean"]["nbvh"]["flip"])
    assert 0 < saved["mean"]["nbvh"]["flip"] < 0.5
    assert saved["sizes"]["original_bytes"] > 0 and saved["sizes"]["draco_bytes"] > 0
    assert saved["decimation"]["runtime_bytes"] <= saved["sizes"]["bundle_bytes"]
    assert saved["held_out"]["nbvh"]["hit_agreement"] > 0.9
    framing = saved["framing"]
    assert framing["mode"] == "fill" and framing["fill"] == EvalConfig.fill and framing["resolutions"] == ["64x48"]
    assert len(framing["coverage"]) == 2 and all(0.3 < c < 0.9 for c in framing["coverage"])  # a filled sphere


def test_an_untextured_asset_keeps_its_one_albedo_exactly(trained):
    from nbvh.client.bundle import read_bundle
    from nbvh.client.query import NeuralBVH
    from nbvh.client.query.native import NativeBundle, load_library
    from nbvh.worker.assets import load_asset

    scene = load_asset(trained / "sphere.ply").scene
    expected = scene.constant_albedo()
    assert expected is not None
    bundle = read_bundle(trained / "sphere.nbvh")
    np.testing.assert_array_equal(bundle.model.constant_albedo, expected)
    assert bundle.manifest.format_minor == 1
    cam = orbit_cameras(scene.bounds(), "Y", views=1, width=48, height=36)[0]
    o, d = cam.rays()
    hits = NeuralBVH.open(trained / "sphere.nbvh").closest_hit(o, d)
    assert hits.hit.mean() > 0.1
    np.testing.assert_array_equal(hits.albedo[hits.hit], np.broadcast_to(expected, (int(hits.hit.sum()), 3)))
    if load_library() is not None:  # the C++ reader applies the flag itself (no Python override on this path)
        raw = NativeBundle(trained / "sphere.nbvh").closest_hit(
            o, d, np.zeros(len(o)), np.full(len(o), np.inf), np.zeros(len(o))
        )
        hit = raw["hit"].astype(bool)
        np.testing.assert_array_equal(raw["albedo"][hit], np.broadcast_to(expected, (int(hit.sum()), 3)))


def test_hybrid_equals_triangles_where_the_neural_asset_is_not_visible(trained, tmp_path):
    scene_file = trained / "scene.json"
    scene_file.write_text(
        json.dumps(
            {
                "entries": [
                    {"bundle": "sphere.nbvh", "asset": "sphere.ply", "translate": [0.0, 1.2, 0.0]},
                    {"asset": "box.obj", "translate": [0.0, -0.2, 0.0]},
                ]
            }
        )
    )
    hybrid = HybridScene.load(scene_file)
    cam = orbit_cameras(hybrid.bounds(), "Y", views=1, width=80, height=60)[0]
    mixed = render(hybrid.tracer(), cam)
    triangles_only = render(hybrid.triangle_only_tracer(), cam)
    neural_alone = render(
        ClosestOf([Placed(NeuralTracer(next(iter(hybrid._runtimes.values()))), hybrid.entries[0].transform)]), cam
    )
    neural_visible = neural_alone.hit & (neural_alone.depth < triangles_only.depth)
    assert neural_visible.any() and (~neural_visible & triangles_only.hit).any()
    np.testing.assert_array_equal(mixed.shaded[~neural_visible], triangles_only.shaded[~neural_visible])
    np.testing.assert_array_equal(mixed.hit[~neural_visible], triangles_only.hit[~neural_visible])
    report = evaluate_scene(scene_file, tmp_path, EvalConfig(views=1, width=64, height=48))
    memory = report["memory"]
    assert memory["neural_bytes"] == (trained / "sphere.nbvh").stat().st_size
    assert memory["total_bytes"] == memory["neural_bytes"] + memory["classical_bytes"]
    assert (tmp_path / "view00_hybrid.png").exists() and (tmp_path / "view00.exr").exists()
