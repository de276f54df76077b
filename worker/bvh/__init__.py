"""nbvh.worker.bvh: the asset's full BVH, which the N-BVH tree-cut optimisation descends.

A binary SAH BVH over triangles, built by the native extension :mod:`nbvh.worker.bvh._sah` (C++17, binned SAH
over 3 axes, exact sweep SAH for nodes of at most 16 triangles, object-median / index-half fallbacks, parallel
over subtrees with the GIL released). The output is bit-identical for every thread count.

Layout: nodes in depth-first pre-order, root = 0; an inner node's left child is ``index + 1``; ``right`` is
explicit. Every node (inner or leaf) owns the contiguous range ``tri_order[first : first + count]`` of the
triangles under it, so the triangles under any cut node are one slice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BVHConfig", "FullBVH", "build_bvh", "hardware_threads"]

_MAX_TRIANGLES = 1 << 30
_MAX_BINS = 1024


@dataclass(frozen=True)
class BVHConfig:
    """How :func:`build_bvh` builds the tree."""

    max_leaf_triangles: int = 2
    """Largest number of triangles in a leaf (>= 1). Nodes with at most this many triangles become leaves and
    every larger node is split, so no leaf ever exceeds it (identical-centroid triangles are split by index
    halves)."""
    bins: int = 32
    """SAH bins per axis over a node's centroid bounds, in [2, 1024]. Nodes of at most 16 triangles use an
    exact sweep over every split position instead."""
    threads: int = 0
    """Worker threads; 0 uses every hardware thread. The tree does not depend on it."""

    def __post_init__(self) -> None:
        for name in ("max_leaf_triangles", "bins", "threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"BVHConfig.{name} must be an int, got {type(value).__name__}")
        if self.max_leaf_triangles < 1:
            raise ValueError(f"BVHConfig.max_leaf_triangles must be >= 1, got {self.max_leaf_triangles}")
        if not 2 <= self.bins <= _MAX_BINS:
            raise ValueError(f"BVHConfig.bins must be in [2, {_MAX_BINS}], got {self.bins}")
        if self.threads < 0:
            raise ValueError(f"BVHConfig.threads must be >= 0 (0 = all cores), got {self.threads}")


@dataclass
class FullBVH:
    """A binary BVH over a triangle mesh, structure-of-arrays, nodes in depth-first pre-order (root 0)."""

    bounds_min: np.ndarray
    """(N, 3) float32 node AABB minimum: the exact minimum of the vertices of the node's triangles."""
    bounds_max: np.ndarray
    """(N, 3) float32 node AABB maximum: the exact maximum of the vertices of the node's triangles."""
    left: np.ndarray
    """(N,) int32 left child index (always ``index + 1`` for inner nodes), -1 for leaves."""
    right: np.ndarray
    """(N,) int32 right child index, -1 for leaves."""
    first: np.ndarray
    """(N,) int32 start of the node's triangles in :attr:`tri_order` (inner nodes: of the whole subtree)."""
    count: np.ndarray
    """(N,) int32 number of triangles under the node (leaf: its own; inner: the whole subtree)."""
    tri_order: np.ndarray
    """(T,) int32 triangle indices (rows of the input ``triangles``); every node's triangles are contiguous."""
    depth: np.ndarray
    """(N,) int32 depth of each node, root 0."""
    parent: np.ndarray
    """(N,) int32 parent index, -1 for the root."""

    @property
    def node_count(self) -> int:
        """Number of nodes, N."""
        return int(self.left.shape[0])

    @property
    def triangle_count(self) -> int:
        """Number of triangles, T."""
        return int(self.tri_order.shape[0])

    @property
    def leaf_mask(self) -> np.ndarray:
        """(N,) bool, True for leaves."""
        return self.left < 0

    @property
    def leaf_count(self) -> int:
        """Number of leaves."""
        return int(np.count_nonzero(self.left < 0))

    @property
    def max_depth(self) -> int:
        """Depth of the deepest node."""
        return int(self.depth.max())

    def triangles_under(self, node: int) -> np.ndarray:
        """The triangle indices under ``node`` (a view into :attr:`tri_order`)."""
        f, c = int(self.first[node]), int(self.count[node])
        return self.tri_order[f : f + c]

    def surface_areas(self) -> np.ndarray:
        """(N,) float64 surface area of every node's box."""
        d = self.bounds_max.astype(np.float64) - self.bounds_min.astype(np.float64)
        return 2.0 * (d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0])

    def sah_cost(self, traversal_cost: float = 1.0, intersection_cost: float = 1.0) -> float:
        """Surface area heuristic cost of the tree, relative to the root box:

        ``sum_inner(traversal_cost * A(n)) + sum_leaves(intersection_cost * count(n) * A(n))``, divided by
        ``A(root)``. NaN when the root box has zero surface area (all geometry on one axis-aligned line/point).
        """
        area = self.surface_areas()
        leaf = self.leaf_mask
        root = float(area[0])
        if root <= 0.0:
            return float("nan")
        total = traversal_cost * float(area[~leaf].sum()) + intersection_cost * float(
            (area[leaf] * self.count[leaf]).sum()
        )
        return total / root


def hardware_threads() -> int:
    """Threads that ``BVHConfig(threads=0)`` uses."""
    return int(_native().hardware_threads())


def _native():
    try:
        from nbvh.worker.bvh import _sah
    except ImportError as exc:  # pragma: no cover - depends on the build
        raise ImportError(
            "nbvh.worker.bvh._sah is not compiled; run `pip install --no-build-isolation -e .` in the repository root"
        ) from exc
    return _sah


def _validate(positions: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(positions)
    tri = np.asarray(triangles)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions must have shape (V, 3), got {pos.shape}")
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"triangles must have shape (T, 3), got {tri.shape}")
    if not (np.issubdtype(pos.dtype, np.floating) or np.issubdtype(pos.dtype, np.integer)) or pos.dtype == bool:
        raise ValueError(f"positions must be a real numeric array, got dtype {pos.dtype}")
    if not np.issubdtype(tri.dtype, np.integer) or tri.dtype == bool:
        raise ValueError(f"triangles must be an integer array, got dtype {tri.dtype}")
    if tri.shape[0] == 0:
        raise ValueError("triangles is empty: a BVH needs at least one triangle")
    if tri.shape[0] > _MAX_TRIANGLES:
        raise ValueError(f"too many triangles: {tri.shape[0]} > {_MAX_TRIANGLES}")
    with np.errstate(over="ignore", invalid="ignore"):
        pos32 = np.ascontiguousarray(pos, dtype=np.float32)
    finite = np.isfinite(pos32).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise ValueError(
            f"positions contain non-finite values (in float32): vertex {bad} is {pos[bad].tolist()} "
            f"({int((~finite).sum())} bad vertices)"
        )
    lo, hi = int(tri.min()), int(tri.max())
    v = pos32.shape[0]
    if lo < 0 or hi >= v:
        bad_rows = np.flatnonzero(((tri < 0) | (tri >= v)).any(axis=1))
        raise ValueError(
            f"triangle vertex indices must be in [0, {v}); triangle {int(bad_rows[0])} is "
            f"{tri[bad_rows[0]].tolist()} ({bad_rows.size} bad triangles)"
        )
    tri32 = np.ascontiguousarray(tri, dtype=np.int32)
    return pos32, tri32


def build_bvh(positions: np.ndarray, triangles: np.ndarray, config: BVHConfig = BVHConfig()) -> FullBVH:
    """Build the full binary SAH BVH of a triangle mesh.

    ``positions``: (V, 3) vertex positions (converted to float32; must be finite in float32).
    ``triangles``: (T, 3) integer vertex indices in [0, V), T >= 1 (converted to int32).
    Raises ValueError for malformed input.
    """
    if not isinstance(config, BVHConfig):
        raise ValueError(f"config must be a BVHConfig, got {type(config).__name__}")
    pos32, tri32 = _validate(positions, triangles)
    out = _native().build(pos32, tri32, int(config.max_leaf_triangles), int(config.bins), int(config.threads))
    return FullBVH(**out)
