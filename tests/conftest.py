"""Fixtures shared by the whole test tree."""
import numpy as np
import pytest

from nbvh.client.query.traversal import CutTree


def _random_cut_tree(rng, splits: int, lod_starts=()) -> CutTree:
    """A random cut tree: parents before children, children consecutive, parent box = union of its children's;
    LoD k begins after split lod_starts[k-1]."""
    child, lod, leaves = [0], [0], [0]
    for k in range(splits):
        parent = leaves.pop(int(rng.integers(len(leaves))))
        child[parent] = len(child)
        level = sum(k >= s for s in lod_starts)
        leaves += [len(child), len(child) + 1]
        child += [0, 0]
        lod += [level, level]
    n = len(child)
    centre, half = rng.uniform(-1, 1, (n, 3)), rng.uniform(0.15, 0.6, (n, 3))
    bmin, bmax = centre - half, centre + half
    for i in range(n - 1, -1, -1):
        if child[i]:
            c = child[i]
            bmin[i], bmax[i] = np.minimum(bmin[c], bmin[c + 1]), np.maximum(bmax[c], bmax[c + 1])
    return CutTree(bmin.astype(np.float32), bmax.astype(np.float32), np.array(child, np.int64), np.array(lod, np.int64))


@pytest.fixture(scope="session")
def random_cut_tree():
    """Factory ``random_cut_tree(rng, splits, lod_starts=())`` of random, well-formed cut trees."""
    return _random_cut_tree
