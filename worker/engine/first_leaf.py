"""First-leaf traversal for sampling: the native kernel when built, else the numpy reference of the client."""

from __future__ import annotations

import os

import numpy as np

from nbvh.client.query.traversal import CutTree
from nbvh.client.query.traversal import first_leaf as first_leaf_reference

try:
    from nbvh.worker.engine import _first_leaf_cpu  # type: ignore[attr-defined]  # native, untyped
except ImportError:  # pragma: no cover - only on a tree whose native part was not built
    _first_leaf_cpu = None


def first_leaf(
    tree: CutTree, origins: np.ndarray, directions: np.ndarray, lods: np.ndarray, tmin: float = 0.0, threads: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Same contract as :func:`nbvh.client.query.traversal.first_leaf`."""
    if _first_leaf_cpu is None:
        return first_leaf_reference(tree, origins, directions, lods, tmin)
    return _first_leaf_cpu.first_leaf(
        tree.bmin,
        tree.bmax,
        tree.child,
        tree.lod,
        origins,
        directions,
        np.asarray(lods, np.int64),
        float(tmin),
        threads or os.cpu_count() or 1,
    )
