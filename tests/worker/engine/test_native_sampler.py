"""The trainer's fused native sampler: counter-based rays of the training distribution, each kept segment the
first cut leaf its ray enters (exactly the reference traversal), kept with the node's survival probability, and
a result that depends on the seed and the stream position only, never on the thread count."""

import numpy as np
import pytest
import trimesh

from nbvh.worker.bvh import build_bvh
from nbvh.worker.engine.config import CutConfig
from nbvh.worker.engine.cut import CutState
from nbvh.worker.engine.first_leaf import _first_leaf_cpu, first_leaf

pytestmark = pytest.mark.skipif(_first_leaf_cpu is None, reason="native extension not built")
LO, HI = np.array([-1.0, -0.5, -2.0]), np.array([1.0, 0.5, 2.0])


@pytest.fixture(scope="module")
def tree(make_scene):
    scene = make_scene(trimesh.creation.icosphere(4))
    bvh = build_bvh(scene.positions, scene.triangles)
    cut = CutState(bvh, CutConfig(target_nodes=401, lods=2))
    cut.split(60, 1)
    cut.split(140, 2)
    return cut.tree()[0]


def draw(tree, survival, batch, start=0, threads=2, max_lod=1, seed=5, outside=0.0, hint=0.2):
    return _first_leaf_cpu.draw_segments(
        tree.bmin,
        tree.bmax,
        tree.child,
        tree.lod,
        survival,
        LO,
        HI,
        1.5,
        max_lod,
        batch,
        seed,
        start,
        hint,
        threads,
        outside,
        2.0,
    )


def test_training_rays_follow_the_distribution():
    o, d, lods, keep = _first_leaf_cpu.training_rays(LO, HI, 1.5, 2, 11, 0, 200_000)
    centre, half = (LO + HI) / 2, (HI - LO) / 2 * 1.5
    assert (np.abs(o - centre) <= half + 1e-12).all()
    np.testing.assert_allclose(((o - centre) / half).mean(axis=0), 0, atol=0.01)  # uniform in the box
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(d.mean(axis=0), 0, atol=0.01)  # uniform on the sphere
    np.testing.assert_allclose(d.T @ d / len(d), np.eye(3) / 3, atol=0.01)
    assert set(np.unique(lods)) == {0, 1, 2} and abs((lods == 2).mean() - 1 / 3) < 0.01
    assert 0 <= keep.min() and keep.max() < 1 and abs(keep.mean() - 0.5) < 0.01
    again = _first_leaf_cpu.training_rays(LO, HI, 1.5, 2, 11, 1000, 10)  # any ray regenerates alone
    np.testing.assert_array_equal(again[0], o[1000:1010])


def test_every_kept_segment_is_its_rays_first_leaf_and_every_other_ray_was_rejected(tree):
    rng = np.random.default_rng(0)
    survival = rng.uniform(0.05, 1.0, tree.node_count)
    entry, exit_, leaf, lods, rays, drawn, next_ray, _ = draw(tree, survival, 3000)
    assert len(entry) == 3000 and next_ray == drawn and (np.diff(rays.astype(np.int64)) > 0).all()
    last = int(rays[-1]) + 1
    o, d, all_lods, keep = _first_leaf_cpu.training_rays(LO, HI, 1.5, 1, 5, 0, last)
    ref_leaf, t0, t1 = first_leaf(tree, o, d, all_lods)
    idx = rays.astype(np.int64)
    np.testing.assert_array_equal(leaf, ref_leaf[idx])
    np.testing.assert_array_equal(lods, all_lods[idx])
    np.testing.assert_allclose(entry, o[idx] + t0[idx, None] * d[idx], atol=1e-5)
    np.testing.assert_allclose(exit_, o[idx] + t1[idx, None] * d[idx], atol=1e-5)
    accepted = ref_leaf >= 0
    accepted[accepted] &= (t1[accepted] - t0[accepted] > 0) & (keep[accepted] < survival[ref_leaf[accepted]])
    np.testing.assert_array_equal(np.nonzero(accepted)[0], idx)  # exactly the accepted rays, in order


def test_the_batch_depends_on_the_stream_not_on_threads(tree):
    survival = np.full(tree.node_count, 0.3)
    one, two = draw(tree, survival, 5000, threads=1), draw(tree, survival, 5000, threads=2)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
    following = draw(tree, survival, 5000, start=one[6])
    assert following[4].min() >= one[6]  # the next batch continues the stream


def test_the_batch_is_the_streams_first_accepted_rays_however_rounds_are_sized(tree):
    # A hint of 0.9 draws many small rounds, 0.01 a few large ones: the same segments.
    survival = np.full(tree.node_count, 0.5)
    small, large = draw(tree, survival, 4000, hint=0.9), draw(tree, survival, 4000, hint=0.01)
    for a, b in zip(small[:5], large[:5]):
        np.testing.assert_array_equal(a, b)
    assert large[6] >= small[6]  # the stream moves past the whole last round


def test_survival_shapes_where_samples_land(tree):
    survival = np.ones(tree.node_count)
    leaves = tree.leaves(1)
    survival[leaves[: len(leaves) // 2]] = 0.0
    leaf = draw(tree, survival, 4000)[2]
    assert not np.isin(leaf, leaves[: len(leaves) // 2]).any()
    with pytest.raises(ValueError, match="one value per cut node"):
        draw(tree, survival[:-1], 10)


def test_outside_rays_come_from_the_sphere_and_aim_at_the_box():
    o, d, _, _ = _first_leaf_cpu.training_rays(LO, HI, 1.5, 0, 3, 0, 100_000, 0.25, 3.0)
    centre, half = (LO + HI) / 2, (HI - LO) / 2
    radius = 3.0 * np.linalg.norm(half)
    outside = np.isclose(np.linalg.norm(o - centre, axis=1), radius)
    assert abs(outside.mean() - 0.25) < 0.01
    # Aimed into the box: the ray's closest approach to the centre is within the box's bounding sphere...
    rel = centre - o[outside]
    along = np.sum(rel * d[outside], axis=1)
    assert (along > 0).all()
    assert (np.linalg.norm(rel - along[:, None] * d[outside], axis=1) <= np.linalg.norm(half) + 1e-9).all()
    # ...and the others are the recipe's rays, bit for bit the stream without outside rays where no mode is drawn.
    inside = ~outside
    assert (np.abs(o[inside] - centre) <= half * 1.5 + 1e-12).all()
    recipe = _first_leaf_cpu.training_rays(LO, HI, 1.5, 0, 3, 0, 1000)
    again = _first_leaf_cpu.training_rays(LO, HI, 1.5, 0, 3, 0, 1000, 0.0, 3.0)
    np.testing.assert_array_equal(recipe[0], again[0])
    with pytest.raises(ValueError, match="outside_distance"):
        _first_leaf_cpu.training_rays(LO, HI, 1.5, 0, 3, 0, 10, 0.5, 0.9)


def test_outside_rays_hit_the_outer_leaves_more(tree):
    survival = np.ones(tree.node_count)
    recipe, outside = draw(tree, survival, 6000), draw(tree, survival, 6000, outside=1.0)
    # Camera-like rays enter from outside the cut: their chords start on the cut's outer boundary, farther from
    # the centre on average than the recipe's, whose origins are often inside boxes already.
    assert np.linalg.norm(outside[0], axis=1).mean() > np.linalg.norm(recipe[0], axis=1).mean()


def test_reference_rays_mix_outside_rays_the_same_way():
    from nbvh.worker.engine.sampling import random_rays

    o, d = random_rays(np.random.default_rng(0), 50_000, LO, HI, 1.5, 0.4, 3.0)
    centre, half = (LO + HI) / 2, (HI - LO) / 2
    outside = np.isclose(np.linalg.norm(o - centre, axis=1), 3.0 * np.linalg.norm(half))
    assert abs(outside.mean() - 0.4) < 0.01
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)
    assert (np.sum((centre - o[outside]) * d[outside], axis=1) > 0).all()
