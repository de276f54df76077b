"""The trainer's native first-leaf kernel must agree exactly with the client's numpy reference."""

import numpy as np
import trimesh

from nbvh.client.query.traversal import first_leaf as reference
from nbvh.worker.bvh import build_bvh
from nbvh.worker.engine.config import CutConfig
from nbvh.worker.engine.cut import CutState
from nbvh.worker.engine.first_leaf import _first_leaf_cpu, first_leaf


def test_native_first_leaf_matches_reference(make_scene):
    assert _first_leaf_cpu is not None, "native extension not built"
    scene = make_scene(trimesh.creation.icosphere(4))
    bvh = build_bvh(scene.positions, scene.triangles)
    cut = CutState(bvh, CutConfig(target_nodes=801, lods=2))
    cut.split(150, 1)
    cut.split(250, 2)
    tree, _ = cut.tree()
    rng = np.random.default_rng(3)
    n = 20000
    o = rng.uniform(-1.6, 1.6, (n, 3))
    d = rng.normal(size=(n, 3))
    d[:100, 1:] = 0.0  # axis-parallel rays
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lods = rng.integers(0, 2, n)
    for tmin in (0.0, 0.3):
        a, b = reference(tree, o, d, lods, tmin), first_leaf(tree, o, d, lods, tmin, threads=2)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_allclose(a[1], b[1], equal_nan=True)
        np.testing.assert_allclose(a[2], b[2], equal_nan=True)
    assert 0.1 < (b[0] >= 0).mean() < 0.9
