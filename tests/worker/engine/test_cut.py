import numpy as np
import pytest

from nbvh.worker.bvh import build_bvh
from nbvh.worker.engine.config import CutConfig
from nbvh.worker.engine.cut import CutState, lod_targets, split_schedule


@pytest.mark.parametrize("target,steps", [(7, 100), (155, 1000), (1243, 1500), (10903, 10000)])
def test_schedule_reaches_the_target_with_growing_splits(target, steps):
    events = split_schedule(steps, CutConfig(target_nodes=target))
    assert sum(e.splits for e in events) == (target - 1) // 2
    assert all(e.step <= int(steps * 0.3) for e in events)
    assert [e.step for e in events] == sorted({e.step for e in events})
    gaps = np.diff([0] + [e.step for e in events])
    assert (np.diff(gaps) >= 0).all()  # intervals never shrink


def test_lod_targets_are_nested():
    assert lod_targets(CutConfig(target_nodes=1243, lods=3)) == [79, 311, 1243]
    small = lod_targets(CutConfig(target_nodes=7, lods=4))
    assert small[-1] == 7 and small == sorted(small) and all(t % 2 == 1 for t in small)


def _cut(two_shapes_scene, config):
    bvh = build_bvh(two_shapes_scene.positions, two_shapes_scene.triangles)
    return bvh, CutState(bvh, config)


def test_cut_reaches_node_budget_and_tree_is_well_formed(two_shapes_scene):
    config = CutConfig(target_nodes=301, lods=3)
    bvh, cut = _cut(two_shapes_scene, config)
    rng = np.random.default_rng(0)
    for _step, event in enumerate(split_schedule(1000, config), start=1):
        frontier = cut.frontier()
        cut.record(frontier, rng.random(len(frontier)))
        cut.split(event.splits, event.step)
    assert cut.node_count == 301
    tree, full_ids = cut.tree()
    assert tree.node_count == 301
    inner = np.nonzero(tree.child)[0]
    assert (tree.child[inner] > inner).all()
    for i in inner:  # children consecutive, boxes nested, LoD never coarser than the parent's
        for c in (tree.child[i], tree.child[i] + 1):
            assert (tree.bmin[c] >= tree.bmin[i]).all() and (tree.bmax[c] <= tree.bmax[i]).all()
            assert tree.lod[c] >= tree.lod[i]
        assert {bvh.left[full_ids[i]], bvh.right[full_ids[i]]} == {full_ids[tree.child[i]], full_ids[tree.child[i] + 1]}
    targets = lod_targets(config)
    for lod, target in enumerate(targets):
        assert int((tree.lod <= lod).sum()) == target
    # Every leaf box contains its triangles (boxes are dilated, never shrunk).
    for leaf in tree.leaves(2):
        f = full_ids[leaf]
        tris = bvh.tri_order[bvh.first[f] : bvh.first[f] + bvh.count[f]]
        pts = two_shapes_scene.positions[two_shapes_scene.triangles[tris]].reshape(-1, 3)
        assert (pts >= tree.bmin[leaf]).all() and (pts <= tree.bmax[leaf]).all()


def test_splitting_prefers_high_error_nodes(two_shapes_scene):
    _bvh, cut = _cut(two_shapes_scene, CutConfig(target_nodes=101))
    cut.split(1, 0)
    a, b = cut.frontier()
    cut.record(np.array([a] * 10 + [b] * 10), np.array([1.0] * 10 + [0.01] * 10))
    cut.split(1, 5)
    assert a not in cut.frontier() and b in cut.frontier()


def test_cut_stops_at_full_bvh_leaves(make_scene):
    import trimesh

    scene = make_scene(trimesh.creation.box())  # 12 triangles: full BVH has 11 nodes at 2 per leaf
    bvh, cut = _cut(scene, CutConfig(target_nodes=999))
    cut.split(500, 1)
    assert cut.node_count == bvh.node_count
