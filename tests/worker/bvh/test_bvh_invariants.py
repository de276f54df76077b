"""Structural invariants of nbvh.worker.bvh.build_bvh on procedural meshes (each case well under a second)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from nbvh.worker.bvh import BVHConfig, FullBVH, build_bvh


def check_invariants(bvh: FullBVH, positions: np.ndarray, triangles: np.ndarray, max_leaf: int) -> None:
    """Asserts every structural property the tree-cut optimisation relies on."""
    pos = np.asarray(positions, np.float32)
    tri = np.asarray(triangles)
    t, n = tri.shape[0], bvh.node_count

    # dtypes and shapes
    assert bvh.bounds_min.dtype == np.float32 and bvh.bounds_min.shape == (n, 3)
    assert bvh.bounds_max.dtype == np.float32 and bvh.bounds_max.shape == (n, 3)
    for name in ("left", "right", "first", "count", "depth", "parent"):
        arr = getattr(bvh, name)
        assert arr.dtype == np.int32 and arr.shape == (n,), name
    assert bvh.tri_order.dtype == np.int32 and bvh.tri_order.shape == (t,)

    # every triangle exactly once
    np.testing.assert_array_equal(np.sort(bvh.tri_order), np.arange(t))

    leaf = bvh.leaf_mask
    inner = ~leaf
    idx = np.arange(n)
    # a binary tree over 'leaves' leaves has exactly 2 * leaves - 1 nodes
    assert n == 2 * int(leaf.sum()) - 1
    assert np.all(bvh.right[leaf] == -1)

    # leaves: 1..max_leaf triangles; root covers everything
    assert np.all(bvh.count[leaf] >= 1) and np.all(bvh.count[leaf] <= max_leaf)
    assert bvh.first[0] == 0 and bvh.count[0] == t
    assert bvh.parent[0] == -1 and bvh.depth[0] == 0

    # parent / child / depth consistency
    i_in = idx[inner]
    lc, rc = bvh.left[inner], bvh.right[inner]
    np.testing.assert_array_equal(lc, i_in + 1)  # pre-order: left child follows its parent
    assert np.all(rc > lc) and np.all(rc < n)
    np.testing.assert_array_equal(bvh.parent[lc], i_in)
    np.testing.assert_array_equal(bvh.parent[rc], i_in)
    np.testing.assert_array_equal(bvh.depth[lc], bvh.depth[i_in] + 1)
    np.testing.assert_array_equal(bvh.depth[rc], bvh.depth[i_in] + 1)
    children = np.concatenate([lc, rc])
    np.testing.assert_array_equal(np.sort(children), np.arange(1, n))  # every non-root node has one parent
    assert np.all(bvh.parent[1:] >= 0) and np.all(bvh.parent[1:] < idx[1:])

    # inner (first, count) = union of the children's contiguous ranges
    np.testing.assert_array_equal(bvh.first[lc], bvh.first[i_in])
    np.testing.assert_array_equal(bvh.first[rc], bvh.first[i_in] + bvh.count[lc])
    np.testing.assert_array_equal(bvh.count[i_in], bvh.count[lc] + bvh.count[rc])
    assert np.all(bvh.count[lc] >= 1) and np.all(bvh.count[rc] >= 1)

    # leaves partition tri_order in depth-first order
    lf, lcnt = bvh.first[leaf], bvh.count[leaf]
    np.testing.assert_array_equal(lf, np.concatenate([[0], np.cumsum(lcnt)[:-1]]))

    # boxes: an inner box is exactly the union of its children's (so it contains them)...
    np.testing.assert_array_equal(bvh.bounds_min[i_in], np.minimum(bvh.bounds_min[lc], bvh.bounds_min[rc]))
    np.testing.assert_array_equal(bvh.bounds_max[i_in], np.maximum(bvh.bounds_max[lc], bvh.bounds_max[rc]))
    # ...and a leaf box is exactly the float32 min/max of its triangles' vertices (tight and conservative)
    verts = pos[tri[bvh.tri_order]]  # (T, 3 vertices, 3)
    tmin, tmax = verts.min(axis=1), verts.max(axis=1)  # per-triangle boxes in tri_order
    np.testing.assert_array_equal(bvh.bounds_min[leaf], np.minimum.reduceat(tmin, lf, axis=0))
    np.testing.assert_array_equal(bvh.bounds_max[leaf], np.maximum.reduceat(tmax, lf, axis=0))
    # hence every node's box contains every vertex under it; spot-check that directly on the root and a few nodes
    rng = np.random.default_rng(0)
    for node in [0, *rng.integers(0, n, size=min(n, 16))]:
        under = pos[tri[bvh.triangles_under(int(node))]].reshape(-1, 3)
        assert np.all(under >= bvh.bounds_min[node]) and np.all(under <= bvh.bounds_max[node])


def _icosphere(subdivisions: int, noise: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices, np.float64)
    if noise:
        v = v * (1.0 + noise * np.random.default_rng(seed).standard_normal((len(v), 1)))
    return v.astype(np.float32), np.asarray(m.faces, np.int32)


def _soup(t: int, seed: int, spread: float = 10.0, size: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-spread, spread, (t, 1, 3))
    v = (centers + rng.normal(0.0, size, (t, 3, 3))).reshape(-1, 3).astype(np.float32)
    return v, np.arange(3 * t, dtype=np.int32).reshape(t, 3)


def _identical(t: int) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    return v, np.tile(np.arange(3, dtype=np.int32), (t, 1))


MESHES = {
    "icosphere3": lambda: _icosphere(3),
    "noisy_icosphere4": lambda: _icosphere(4, noise=0.05, seed=1),
    "soup_2000": lambda: _soup(2000, seed=2),
    "soup_clustered": lambda: (
        lambda a, b: (np.concatenate([a[0], b[0] * 0.01 + 50]), np.concatenate([a[1], b[1] + len(a[0])]))
    )(_soup(700, 3), _soup(700, 4)),
    "identical_100": lambda: _identical(100),
    "identical_7": lambda: _identical(7),
    "one_triangle": lambda: _identical(1),
    "three_triangles": lambda: _soup(3, seed=5),
    "two_triangles": lambda: _soup(2, seed=6),
}


@pytest.mark.parametrize("mesh", sorted(MESHES))
@pytest.mark.parametrize("max_leaf", [1, 2, 4])
def test_invariants(mesh: str, max_leaf: int) -> None:
    pos, tri = MESHES[mesh]()
    bvh = build_bvh(pos, tri, BVHConfig(max_leaf_triangles=max_leaf))
    check_invariants(bvh, pos, tri, max_leaf)


@pytest.mark.parametrize("bins", [2, 3, 8, 32, 256])
def test_invariants_bin_counts(bins: int) -> None:
    pos, tri = _soup(3000, seed=7)
    check_invariants(build_bvh(pos, tri, BVHConfig(bins=bins)), pos, tri, 2)


def test_large_leaves() -> None:
    pos, tri = _icosphere(4)
    for max_leaf in (7, 16, 40):
        check_invariants(build_bvh(pos, tri, BVHConfig(max_leaf_triangles=max_leaf)), pos, tri, max_leaf)
    # a max_leaf at least T gives a single leaf
    bvh = build_bvh(pos, tri, BVHConfig(max_leaf_triangles=len(tri)))
    assert bvh.node_count == 1 and bvh.leaf_count == 1


def test_single_triangle_is_one_leaf() -> None:
    pos, tri = _identical(1)
    bvh = build_bvh(pos, tri)
    assert bvh.node_count == 1 and bvh.left[0] == -1 and bvh.count[0] == 1
    np.testing.assert_array_equal(bvh.bounds_min[0], [0, 0, 0])
    np.testing.assert_array_equal(bvh.bounds_max[0], [1, 1, 0])


def test_identical_triangles_split_by_halves() -> None:
    pos, tri = _identical(64)
    bvh = build_bvh(pos, tri)
    check_invariants(bvh, pos, tri, 2)
    assert bvh.max_depth == 5  # 64 -> 32 -> ... -> 2: a perfectly balanced tree
    assert np.all(bvh.count[bvh.leaf_mask] == 2)


def test_degenerate_geometry() -> None:
    # zero-area triangles: all vertices on one axis-aligned line, plus a few collapsed to a point
    t = 300
    x = np.random.default_rng(8).uniform(0, 1, 3 * t).astype(np.float32)
    pos = np.zeros((3 * t, 3), np.float32)
    pos[:, 0] = x
    tri = np.arange(3 * t, dtype=np.int32).reshape(t, 3)
    tri[:10] = 0
    bvh = build_bvh(pos, tri)
    check_invariants(bvh, pos, tri, 2)
    assert np.isnan(bvh.sah_cost())  # root box has zero surface area


def test_extreme_coordinates() -> None:
    # huge magnitudes (near float32 max), tiny extents (denormal spacing) and exponentially spaced centroids
    rng = np.random.default_rng(9)
    big = rng.uniform(-3.0e38, 3.0e38, (600, 3)).astype(np.float32)
    tiny = (rng.uniform(0, 1, (600, 3)) * 1e-43).astype(np.float32)
    expo = np.stack([2.0 ** np.arange(-120, 120, 0.4)[:600], np.zeros(600), np.zeros(600)], 1).astype(np.float32)
    expo[:, 1] = rng.uniform(0, 1, 600)
    for pos in (big, tiny, expo):
        tri = rng.integers(0, len(pos), (200, 3)).astype(np.int32)
        bvh = build_bvh(pos, tri)
        check_invariants(bvh, pos, tri, 2)


def test_chain_of_exponential_spacing() -> None:
    # centroids 2^i apart: binned SAH can only peel one triangle per level -> a deep tree; must stay valid
    t = 2000
    base = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0]], np.float32)
    offs = np.zeros((t, 1, 3), np.float32)
    offs[:, 0, 0] = np.float32(1.04) ** np.arange(t, dtype=np.float32)
    pos = (base[None] + offs).reshape(-1, 3).astype(np.float32)
    tri = np.arange(3 * t, dtype=np.int32).reshape(t, 3)
    check_invariants(build_bvh(pos, tri), pos, tri, 2)


def test_shared_vertices_and_unused_vertices() -> None:
    pos, tri = _icosphere(2)
    extra = np.full((10, 3), 1e6, np.float32)  # unreferenced far-away vertices do not enlarge boxes
    pos2 = np.concatenate([pos, extra])
    bvh = build_bvh(pos2, tri)
    check_invariants(bvh, pos2, tri, 2)
    np.testing.assert_array_equal(bvh.bounds_min[0], pos.min(axis=0))
    np.testing.assert_array_equal(bvh.bounds_max[0], pos.max(axis=0))
