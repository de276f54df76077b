"""Training end to end on a procedural asset, measured through the Python runtime against the Embree oracle."""

import numpy as np
import pytest

from nbvh.client.bundle import read_bundle
from nbvh.client.query import NeuralBVH
from nbvh.worker.bvh import build_bvh
from nbvh.worker.engine.config import preset
from nbvh.worker.engine.cut import lod_targets
from nbvh.worker.engine.evaluate import compare, held_out_rays
from nbvh.worker.engine.export_bundle import export_bundle
from nbvh.worker.engine.trainer import train_nbvh
from nbvh.worker.oracle import EmbreeOracle


def tiny_config(steps: int, **cut):
    config = preset("tiny")
    config.train.steps = steps
    config.train.threads = 2
    for k, v in cut.items():
        setattr(config.cut, k, v)
    return config


@pytest.mark.slow
def test_trained_bundle_agrees_with_the_oracle(two_shapes_scene, tmp_path):
    scene = two_shapes_scene
    bvh = build_bvh(scene.positions, scene.triangles)
    oracle = EmbreeOracle(scene)
    config = tiny_config(400, target_nodes=255, lods=2)
    seen = []
    trained = train_nbvh(scene, bvh, oracle, config, progress=seen.append, progress_every=50)
    assert seen[-1].step == 400 and seen[-1].nodes == 255 and seen[-1].eta_s == 0
    assert seen[0].losses["visibility"] > seen[-1].losses["visibility"]
    path = tmp_path / "two.nbvh"
    export_bundle(path, trained, config, {"name": "two"}, scene.bounds())
    bundle = read_bundle(path)
    assert [c.node_count for c in bundle.manifest.lods] == lod_targets(config.cut) == [65, 255]
    runtime = NeuralBVH(bundle)
    lo, hi = scene.bounds()
    origins, dirs = held_out_rays((lo, hi), 8000, 1.5, seed=7)
    diag = float(np.linalg.norm(hi - lo))
    fine = compare(runtime, oracle, origins, dirs, diag)
    assert fine.hit_agreement > 0.98, fine
    assert fine.depth_error_rel_diag < 0.01, fine
    assert fine.normal_error_deg < 20, fine
    coarse = compare(runtime, oracle, origins, dirs, diag, lod=0)
    assert coarse.hit_agreement > 0.9, coarse
    # Shadow rays agree with closest-hit queries of the same bundle.
    occluded = runtime.occluded(origins[:2000], dirs[:2000])
    np.testing.assert_array_equal(occluded, runtime.closest_hit(origins[:2000], dirs[:2000]).hit)


@pytest.mark.slow
@pytest.mark.parametrize("bf16", ["0", "1"], ids=["fp32", "bf16-autocast"])
def test_training_is_reproducible(two_shapes_scene, monkeypatch, bf16):
    # Both CPU paths: fp32, and bf16 autocast (native on AMX/AVX512_BF16 CPUs, emulated elsewhere, still exact).
    monkeypatch.setenv("NBVH_CPU_BF16", bf16)
    scene = two_shapes_scene
    bvh = build_bvh(scene.positions, scene.triangles)
    oracle = EmbreeOracle(scene)
    runs = [train_nbvh(scene, bvh, oracle, tiny_config(25)) for _ in range(2)]
    for a, b in zip(runs[0].model.stored_tensors(), runs[1].model.stored_tensors()):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(runs[0].cut.node_records(), runs[1].cut.node_records())
