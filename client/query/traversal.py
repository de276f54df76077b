"""Vectorised wavefront traversal of a cut BVH (numpy), shared by the runtime and the trainer.

Every ray owns a small stack of (node, t_near) entries; each iteration pops one entry per active ray. Children are
pushed far first, so the near child is popped next (near-child-first order), and entries whose t_near lies beyond
the ray's current best hit are culled when popped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CutTree:
    """The cut BVH as flat arrays, root at index 0, the two children of a node stored consecutively."""

    bmin: np.ndarray
    """(M, 3) float32 box minima."""
    bmax: np.ndarray
    """(M, 3) float32 box maxima."""
    child: np.ndarray
    """(M,) int64 index of the first child, 0 for a leaf of the finest cut."""
    lod: np.ndarray
    """(M,) int64 coarsest LoD at which the node belongs to the tree."""
    _depth: int | None = field(default=None, repr=False, compare=False)

    @property
    def node_count(self) -> int:
        return int(self.child.shape[0])

    @property
    def lod_count(self) -> int:
        return int(self.lod.max()) + 1 if self.node_count else 1

    def depth(self) -> int:
        """Depth of the deepest node (root = 0); computed once."""
        if self._depth is None:
            depth = np.zeros(self.node_count, np.int64)
            frontier = np.array([0])
            level = 0
            while len(frontier):  # breadth-first, one numpy step per level
                depth[frontier] = level
                c = self.child[frontier]
                c = c[c != 0]
                frontier = np.concatenate([c, c + 1])
                level += 1
            self._depth = int(depth.max())
        return self._depth

    def leaves(self, lod: int) -> np.ndarray:
        """Indices of the nodes that are leaves of the cut at ``lod``."""
        present = self.lod <= lod
        leaf = self.is_leaf(np.arange(self.node_count), np.full(self.node_count, lod))
        return np.nonzero(present & leaf)[0]

    def is_leaf(self, nodes: np.ndarray, lods: np.ndarray) -> np.ndarray:
        c = self.child[nodes]
        return (c == 0) | (self.lod[c] > lods)

    @classmethod
    def from_records(cls, records: np.ndarray) -> CutTree:
        """From the bundle's NODE records (format.NODE_DTYPE)."""
        return cls(
            np.ascontiguousarray(records["bmin"], np.float32),
            np.ascontiguousarray(records["bmax"], np.float32),
            records["child"].astype(np.int64),
            records["lod"].astype(np.int64),
        )


def safe_inverse(directions: np.ndarray) -> np.ndarray:
    """1/d with zero components replaced by a huge value of the right sign (slab test stays well defined)."""
    d = np.where(np.abs(directions) < 1e-30, np.copysign(1e-30, directions), directions)
    return 1.0 / d


def slab(
    origins: np.ndarray, inv_dirs: np.ndarray, bmin: np.ndarray, bmax: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit parameters of the line o + t d through each box (t may be negative); empty when t0 > t1."""
    a = (bmin - origins) * inv_dirs
    b = (bmax - origins) * inv_dirs
    t0 = np.minimum(a, b).max(axis=1)
    t1 = np.maximum(a, b).min(axis=1)
    return t0, t1


class Wavefront:
    """Per-ray stacks over a :class:`CutTree` for a batch of rays."""

    def __init__(
        self,
        tree: CutTree,
        origins: np.ndarray,
        directions: np.ndarray,
        lods: np.ndarray,
        tmin: np.ndarray,
        tmax: np.ndarray,
    ) -> None:
        self.tree = tree
        self.o = np.ascontiguousarray(origins, np.float64)
        self.d = np.ascontiguousarray(directions, np.float64)
        self.inv = safe_inverse(self.d)
        self.lods = lods.astype(np.int64)
        self.tmin = tmin.astype(np.float64)
        self.tmax = tmax.astype(np.float64)
        n = len(self.o)
        capacity = 2 * tree.depth() + 2
        self.stack_node = np.zeros((n, capacity), np.int64)
        self.stack_t = np.zeros((n, capacity), np.float64)
        self.sp = np.zeros(n, np.int64)
        rays = np.arange(n)
        t0, t1 = slab(self.o, self.inv, tree.bmin[np.zeros(n, np.int64)], tree.bmax[np.zeros(n, np.int64)])
        self._push(rays, np.zeros(n, np.int64), t0, t1)

    def _push(self, rays: np.ndarray, nodes: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> None:
        """Push the nodes whose interval overlaps [tmin, tmax] of their ray."""
        ok = (t0 <= t1) & (t1 >= self.tmin[rays]) & (t0 <= self.tmax[rays])
        rays, nodes, t0 = rays[ok], nodes[ok], t0[ok]
        sp = self.sp[rays]
        self.stack_node[rays, sp] = nodes
        self.stack_t[rays, sp] = np.maximum(t0, self.tmin[rays])
        self.sp[rays] = sp + 1

    def next_leaves(self, best_t: np.ndarray, rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Advance every ray (or ``rays``) to its next leaf not culled by ``best_t``.

        Returns (rays, leaves) for the rays that reached a leaf; rays with exhausted stacks are simply absent."""
        tree = self.tree
        pending = np.nonzero(self.sp > 0)[0] if rays is None else rays[self.sp[rays] > 0]
        out_rays, out_nodes = [], []
        while len(pending):
            sp = self.sp[pending] - 1
            nodes = self.stack_node[pending, sp]
            tnear = self.stack_t[pending, sp]
            self.sp[pending] = sp
            alive = tnear <= best_t[pending]
            culled = pending[~alive]
            pending, nodes = pending[alive], nodes[alive]
            leaf = tree.is_leaf(nodes, self.lods[pending])
            out_rays.append(pending[leaf])
            out_nodes.append(nodes[leaf])
            inner, parents = pending[~leaf], nodes[~leaf]
            if len(inner):
                c = tree.child[parents]
                o, inv = self.o[inner], self.inv[inner]
                ta0, ta1 = slab(o, inv, tree.bmin[c], tree.bmax[c])
                tb0, tb1 = slab(o, inv, tree.bmin[c + 1], tree.bmax[c + 1])
                a_first = np.maximum(ta0, self.tmin[inner]) <= np.maximum(tb0, self.tmin[inner])
                far = np.where(a_first, c + 1, c)
                near = np.where(a_first, c, c + 1)
                self._push(inner, far, np.where(a_first, tb0, ta0), np.where(a_first, tb1, ta1))
                self._push(inner, near, np.where(a_first, ta0, tb0), np.where(a_first, ta1, tb1))
            pending = np.concatenate([inner, culled])
            pending = pending[self.sp[pending] > 0]
        if not out_rays:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(out_rays), np.concatenate(out_nodes)


def first_leaf(
    tree: CutTree, origins: np.ndarray, directions: np.ndarray, lods: np.ndarray, tmin: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first leaf each ray reaches in near-child-first order, with the leaf box's full chord [t0, t1]
    (t0 may be negative when the origin is inside the box). leaf = -1 for rays that hit no leaf."""
    n = len(origins)
    wf = Wavefront(tree, origins, directions, lods, np.full(n, tmin), np.full(n, np.inf))
    rays, leaves = wf.next_leaves(np.full(n, np.inf))
    leaf = np.full(n, -1, np.int64)
    leaf[rays] = leaves
    t0 = np.full(n, np.nan)
    t1 = np.full(n, np.nan)
    if len(rays):
        a, b = slab(wf.o[rays], wf.inv[rays], tree.bmin[leaves], tree.bmax[leaves])
        t0[rays], t1[rays] = a, b
    return leaf, t0, t1
