"""The numpy wavefront traversal against a plain recursive reference and brute force on random cut trees."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nbvh.client.bundle import format as fmt
from nbvh.client.query.traversal import CutTree, Wavefront, first_leaf, safe_inverse, slab

INF = math.inf


# --- trees and rays ---------------------------------------------------------------------------------------------


def random_tree(rng: np.random.Generator, splits: int, lod_starts: tuple[int, ...] = ()) -> CutTree:
    """Random binary tree grown by splitting random leaves; children are appended as consecutive pairs (so parents
    precede children). Split k creates children of LoD = number of entries of ``lod_starts`` <= k. Leaf boxes are
    random; every parent box is the union of its children's."""
    child, lod, leaves = [0], [0], [0]
    for k in range(splits):
        parent = leaves.pop(int(rng.integers(len(leaves))))
        first = len(child)
        child[parent] = first
        level = sum(k >= s for s in lod_starts)
        child += [0, 0]
        lod += [level, level]
        leaves += [first, first + 1]
    n = len(child)
    centre = rng.uniform(-1, 1, (n, 3))
    half = rng.uniform(0.15, 0.7, (n, 3))
    bmin, bmax = centre - half, centre + half
    child = np.array(child, np.int64)
    for i in range(n - 1, -1, -1):
        c = child[i]
        if c:
            bmin[i] = np.minimum(bmin[c], bmin[c + 1])
            bmax[i] = np.maximum(bmax[c], bmax[c + 1])
    return CutTree(bmin.astype(np.float32), bmax.astype(np.float32), child, np.array(lod, np.int64))


def small_tree() -> CutTree:
    """Root 0 -> (1, 2) at LoD 0 side by side in x; node 2 -> (3, 4) at LoD 1 split in y."""
    bmin = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0]], np.float32)
    bmax = np.array([[2, 2, 1], [1, 2, 1], [2, 2, 1], [2, 1, 1], [2, 2, 1]], np.float32)
    return CutTree(bmin, bmax, np.array([1, 0, 3, 0, 0], np.int64), np.array([0, 0, 0, 1, 1], np.int64))


def random_rays(rng: np.random.Generator, n: int, axis_parallel: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    o = rng.uniform(-1.6, 1.6, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # Some rays get one or two zero components (both signs of zero), i.e. run parallel to box faces.
    k = int(n * axis_parallel)
    zero = rng.random((k, 3)) < 0.5
    zero[zero.all(1), 0] = False
    d[:k][zero] = np.where(rng.random(int(zero.sum())) < 0.5, 0.0, -0.0)
    d[:k] /= np.linalg.norm(d[:k], axis=1, keepdims=True)
    return o, d


# --- the reference ----------------------------------------------------------------------------------------------


def ref_slab(o, d, lo, hi) -> tuple[float, float]:
    """The chord [t0, t1] of the line o + t d through the closed box; (inf, -inf) when it misses."""
    t0, t1 = -INF, INF
    for k in range(3):
        if d[k] == 0.0:
            if not lo[k] <= o[k] <= hi[k]:
                return INF, -INF
            continue
        a, b = (lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t0, t1


def ref_is_leaf(tree: CutTree, node: int, lod: int) -> bool:
    c = int(tree.child[node])
    return c == 0 or int(tree.lod[c]) > lod


def ref_dfs(tree: CutTree, o, d, lod: int, tmin: float = 0.0, tmax: float = INF) -> list[int]:
    """Leaves in near-child-first depth-first order: a child is entered when its chord overlaps [tmin, tmax]; the
    child with the smaller max(t0, tmin) goes first, the first child on a tie."""
    out: list[int] = []

    def chord(n):
        return ref_slab(o, d, tree.bmin[n].astype(float), tree.bmax[n].astype(float))

    def overlaps(n):
        t0, t1 = chord(n)
        return t0 <= t1 and t1 >= tmin and t0 <= tmax

    def visit(n):
        if ref_is_leaf(tree, n, lod):
            out.append(n)
            return
        c = int(tree.child[n])
        key_a, key_b = max(chord(c)[0], tmin), max(chord(c + 1)[0], tmin)
        for k in (c, c + 1) if key_a <= key_b else (c + 1, c):
            if overlaps(k):
                visit(k)

    if overlaps(0):
        visit(0)
    return out


def ref_leaves(tree: CutTree, lod: int) -> list[int]:
    """Leaves of the cut at ``lod``: walk down from the root, stopping at nodes that are leaves at ``lod``."""
    out, stack = [], [0]
    while stack:
        n = stack.pop()
        if ref_is_leaf(tree, n, lod):
            out.append(n)
        else:
            stack += [int(tree.child[n]), int(tree.child[n]) + 1]
    return sorted(out)


def ref_depth(tree: CutTree, node: int = 0) -> int:
    c = int(tree.child[node])
    return 0 if c == 0 else 1 + max(ref_depth(tree, c), ref_depth(tree, c + 1))


def enumerate_leaves(tree, o, d, lods, tmin, tmax, best=None) -> list[list[int]]:
    """Call next_leaves until every stack is empty; per ray, the leaves in the order they came."""
    n = len(o)
    wf = Wavefront(tree, o, d, lods, tmin, tmax)
    best = np.full(n, np.inf) if best is None else best
    seen: list[list[int]] = [[] for _ in range(n)]
    for _ in range(tree.node_count + 1):
        rays, leaves = wf.next_leaves(best)
        if len(rays) == 0:
            break
        assert len(np.unique(rays)) == len(rays)  # at most one leaf per ray per call
        for r, leaf in zip(rays, leaves):
            seen[r].append(int(leaf))
    else:
        pytest.fail("traversal did not terminate")
    assert (wf.sp == 0).all()
    return seen


TREES = [(0, 40, (12, 26)), (1, 60, (5,)), (2, 25, ()), (3, 1, ())]


@pytest.fixture(params=TREES, ids=lambda p: f"seed{p[0]}-{2 * p[1] + 1}nodes")
def tree_and_rays(request):
    seed, splits, lod_starts = request.param
    rng = np.random.default_rng(seed)
    tree = random_tree(rng, splits, lod_starts)
    o, d = random_rays(rng, 200)
    return tree, o, d


# --- CutTree ----------------------------------------------------------------------------------------------------


def test_depth_and_leaves_of_the_small_tree():
    tree = small_tree()
    assert tree.node_count == 5 and tree.lod_count == 2 and tree.depth() == 2
    assert tree.leaves(0).tolist() == [1, 2]
    assert tree.leaves(1).tolist() == [1, 3, 4]
    single = CutTree(
        np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), np.zeros(1, np.int64), np.zeros(1, np.int64)
    )
    assert single.depth() == 0 and single.leaves(0).tolist() == [0] and single.lod_count == 1


def test_depth_and_leaves_of_random_trees(tree_and_rays):
    tree = tree_and_rays[0]
    assert tree.depth() == ref_depth(tree)
    assert tree.depth() == ref_depth(tree)  # cached value
    for lod in range(tree.lod_count):
        assert tree.leaves(lod).tolist() == ref_leaves(tree, lod)
    # The finest cut's leaves are exactly the nodes without children.
    assert tree.leaves(tree.lod_count - 1).tolist() == np.nonzero(tree.child == 0)[0].tolist()


def test_from_records():
    rec = np.zeros(5, fmt.NODE_DTYPE)
    t = small_tree()
    rec["bmin"], rec["bmax"], rec["child"], rec["lod"] = t.bmin, t.bmax, t.child, t.lod
    tree = CutTree.from_records(rec)
    assert tree.child.dtype == np.int64 and tree.lod.dtype == np.int64 and tree.bmin.dtype == np.float32
    np.testing.assert_array_equal(tree.bmin, t.bmin)
    np.testing.assert_array_equal(tree.child, t.child)
    assert tree.leaves(0).tolist() == [1, 2]


# --- first_leaf -------------------------------------------------------------------------------------------------


def test_first_leaf_matches_the_recursive_reference(tree_and_rays):
    tree, o, d = tree_and_rays
    for lod in range(tree.lod_count):
        leaf, t0, t1 = first_leaf(tree, o, d, np.full(len(o), lod))
        for r in range(len(o)):
            ref = ref_dfs(tree, o[r], d[r], lod)
            assert leaf[r] == (ref[0] if ref else -1), r
            if leaf[r] < 0:
                assert np.isnan(t0[r]) and np.isnan(t1[r])
                continue
            assert leaf[r] in ref_leaves(tree, lod)
            a, b = ref_slab(o[r], d[r], tree.bmin[leaf[r]].astype(float), tree.bmax[leaf[r]].astype(float))
            assert a <= b and b >= 0  # the line really crosses the leaf, and not only behind the origin
            assert t0[r] == pytest.approx(a, abs=1e-9) and t1[r] == pytest.approx(b, abs=1e-9)
            assert t0[r] <= t1[r] and t1[r] >= 0


def test_first_leaf_with_tmin(tree_and_rays):
    tree, o, d = tree_and_rays
    lod = tree.lod_count - 1
    leaf, _, t1 = first_leaf(tree, o, d, np.full(len(o), lod), tmin=0.7)
    for r in range(len(o)):
        ref = ref_dfs(tree, o[r], d[r], lod, tmin=0.7)
        assert leaf[r] == (ref[0] if ref else -1)
        if leaf[r] >= 0:
            assert t1[r] >= 0.7


def test_lod_rule_on_the_small_tree():
    """Node 2 is a leaf at LoD 0 (its children are LoD 1) and an inner node at LoD 1."""
    tree = small_tree()
    o = np.array([[1.5, 0.5, -1], [1.5, 1.5, -1], [0.5, 0.5, -1], [3, 3, 3]], float)
    d = np.array([[0, 0, 1]] * 4, float)
    leaf0, t0, t1 = first_leaf(tree, o, d, np.zeros(4, np.int64))
    leaf1, _, _ = first_leaf(tree, o, d, np.ones(4, np.int64))
    assert leaf0.tolist() == [2, 2, 1, -1]
    assert leaf1.tolist() == [3, 4, 1, -1]
    assert t0[:3].tolist() == [1, 1, 1] and t1[:3].tolist() == [2, 2, 2]
    mixed, _, _ = first_leaf(tree, o, d, np.array([0, 1, 0, 1]))  # per-ray LoD
    assert mixed.tolist() == [2, 4, 1, -1]


def test_near_child_first_and_tie_rule_on_the_small_tree():
    tree = small_tree()
    o = np.array([[-1, 0.5, 0.5], [3, 0.5, 0.5], [1, 0.5, 0.5], [1.5, 1.5, 0.5]], float)
    d = np.array([[1, 0, 0], [-1, 0, 0], [1, 0, 0], [0, -1, 0]], float)
    leaf, _, _ = first_leaf(tree, o, d, np.ones(4, np.int64))
    # From -x child 1 is nearer; from +x node 3 (inside node 2) is; an origin on the shared face x = 1 lies in
    # both children (tie at tmin, first child wins); going -y from y = 1.5 node 4 comes before node 3.
    assert leaf.tolist() == [1, 3, 1, 4]


def test_first_leaf_origin_inside_and_behind(tree_and_rays):
    """Every ray that starts inside the root either reports a leaf or runs only through gaps between leaves."""
    tree, o, d = tree_and_rays
    lod = tree.lod_count - 1
    inside = ((o >= tree.bmin[0]) & (o <= tree.bmax[0])).all(1)
    leaf, _t0, _t1 = first_leaf(tree, o, d, np.full(len(o), lod))
    for r in np.nonzero(inside)[0]:
        chords = [
            ref_slab(o[r], d[r], tree.bmin[n].astype(float), tree.bmax[n].astype(float)) for n in ref_leaves(tree, lod)
        ]
        assert (leaf[r] >= 0) == any(a <= b and b >= 0 for a, b in chords)
    # A ray pointing away from the whole tree misses.
    far = np.array([[5.0, 5.0, 5.0]])
    assert first_leaf(tree, far, np.array([[1.0, 0.0, 0.0]]), np.zeros(1, np.int64))[0].tolist() == [-1]


# --- Wavefront.next_leaves --------------------------------------------------------------------------------------


def test_next_leaves_enumerates_every_leaf_in_dfs_order(tree_and_rays):
    tree, o, d = tree_and_rays
    n = len(o)
    rng = np.random.default_rng(5)
    lods = rng.integers(0, tree.lod_count, n)
    tmin = np.where(rng.random(n) < 0.3, rng.uniform(0, 1, n), 0.0)
    tmax = np.where(rng.random(n) < 0.3, rng.uniform(0.5, 2, n), np.inf)
    seen = enumerate_leaves(tree, o, d, lods, tmin, tmax)
    for r in range(n):
        ref = ref_dfs(tree, o[r], d[r], int(lods[r]), tmin[r], tmax[r])
        assert seen[r] == ref, r
        brute = set()
        for leaf in ref_leaves(tree, int(lods[r])):
            a, b = ref_slab(o[r], d[r], tree.bmin[leaf].astype(float), tree.bmax[leaf].astype(float))
            if a <= b and b >= tmin[r] and a <= tmax[r]:
                brute.add(leaf)
        assert set(seen[r]) == brute and len(seen[r]) == len(brute), r


def test_next_leaves_culls_by_best_t(tree_and_rays):
    tree, o, d = tree_and_rays
    n = len(o)
    rng = np.random.default_rng(6)
    lod = tree.lod_count - 1
    best = rng.uniform(-0.5, 3, n)
    seen = enumerate_leaves(tree, o, d, np.full(n, lod), np.zeros(n), np.full(n, np.inf), best=best)
    for r in range(n):
        expect = set()
        for leaf in ref_leaves(tree, lod):
            a, b = ref_slab(o[r], d[r], tree.bmin[leaf].astype(float), tree.bmax[leaf].astype(float))
            if a <= b and b >= 0 and max(a, 0.0) <= best[r]:
                expect.add(leaf)
        assert set(seen[r]) == expect, r


def test_next_leaves_with_a_shrinking_best_finds_the_minimum(tree_and_rays):
    """Closest-hit style: after each leaf the ray's best drops to the leaf chord's middle. Culled entries can never
    beat the best, so the final best equals the brute-force minimum over all leaves."""
    tree, o, d = tree_and_rays
    n = len(o)
    lod = tree.lod_count - 1
    wf = Wavefront(tree, o, d, np.full(n, lod), np.zeros(n), np.full(n, np.inf))
    best = np.full(n, np.inf)
    while True:
        rays, leaves = wf.next_leaves(best)
        if len(rays) == 0:
            break
        a, b = slab(wf.o[rays], wf.inv[rays], tree.bmin[leaves], tree.bmax[leaves])
        assert (np.maximum(a, 0) <= best[rays]).all()  # nothing beyond the best comes back
        best[rays] = np.minimum(best[rays], (np.maximum(a, 0) + b) / 2)
    for r in range(n):
        mids = []
        for leaf in ref_leaves(tree, lod):
            a, b = ref_slab(o[r], d[r], tree.bmin[leaf].astype(float), tree.bmax[leaf].astype(float))
            if a <= b and b >= 0:
                mids.append((max(a, 0.0) + b) / 2)
        assert best[r] == pytest.approx(min(mids, default=INF), abs=1e-9), r


def test_next_leaves_for_a_subset_of_rays():
    tree = small_tree()
    o = np.array([[-1, 0.5, 0.5], [-1, 0.5, 0.5]], float)
    d = np.array([[1, 0, 0], [1, 0, 0]], float)
    wf = Wavefront(tree, o, d, np.ones(2, np.int64), np.zeros(2), np.full(2, np.inf))
    best = np.full(2, np.inf)
    rays, leaves = wf.next_leaves(best, rays=np.array([1]))
    assert rays.tolist() == [1] and leaves.tolist() == [1]
    rays, leaves = wf.next_leaves(best, rays=np.array([1]))
    assert rays.tolist() == [1] and leaves.tolist() == [3]
    rays, leaves = wf.next_leaves(best)  # ray 0 starts from the beginning
    assert rays.tolist() == [0] and leaves.tolist() == [1]
    assert wf.next_leaves(best, rays=np.array([1]))[0].tolist() == []


def test_empty_batch():
    tree = small_tree()
    wf = Wavefront(tree, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    rays, leaves = wf.next_leaves(np.zeros(0))
    assert rays.shape == leaves.shape == (0,)
    leaf, t0, t1 = first_leaf(tree, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64))
    assert leaf.shape == t0.shape == t1.shape == (0,)


# --- zero direction components ----------------------------------------------------------------------------------


def test_safe_inverse_keeps_the_sign_of_zero():
    inv = safe_inverse(np.array([[0.0, -0.0, 2.0]]))
    assert inv[0, 0] > 1e29 and inv[0, 1] < -1e29 and inv[0, 2] == 0.5
    assert np.isfinite(inv).all()


def test_axis_parallel_rays():
    tree = small_tree()
    o = np.array([[0.5, 0.5, -1], [0.5, 0.5, 3], [1.5, 1.5, -1], [2.5, 0.5, -1], [0.5, -1, 0.5], [1.5, 0.25, 0.5]])
    d = np.array([[0, 0, 1], [-0.0, 0.0, -1], [0.0, -0.0, 1], [0, 0, 1], [0, 1, 0], [0.0, 1.0, -0.0]], float)
    leaf, t0, t1 = first_leaf(tree, o, d, np.ones(6, np.int64))
    assert leaf.tolist() == [1, 1, 4, -1, 1, 3]
    np.testing.assert_allclose(t0[[0, 1, 2, 4]], [1, 2, 1, 1])
    np.testing.assert_allclose(t1[[0, 1, 2, 4]], [2, 3, 2, 3])
    assert t0[5] == pytest.approx(-0.25) and t1[5] == pytest.approx(0.75)  # origin inside node 3
    seen = enumerate_leaves(tree, o, d, np.ones(6, np.int64), np.zeros(6), np.full(6, np.inf))
    assert seen[4] == [1] and seen[5] == [3, 4]
    # x-parallel ray through node 1 then node 3 (LoD 1) or node 2 (LoD 0).
    ox, dx = np.array([[-1, 0.5, 0.5]]), np.array([[1.0, 0, 0]])
    assert enumerate_leaves(tree, ox, dx, np.ones(1, np.int64), np.zeros(1), np.full(1, np.inf)) == [[1, 3]]
    assert enumerate_leaves(tree, ox, dx, np.zeros(1, np.int64), np.zeros(1), np.full(1, np.inf)) == [[1, 2]]
