"""Ray queries against .nbvh bundles: ``runtime`` (:class:`NeuralBVH`: the native C++ library when built, the
onnxruntime reference path otherwise), ``native`` (its ctypes binding), ``traversal`` (the cut tree and the
wavefront first-leaf walk)."""

from nbvh.client.query.runtime import NeuralBVH, QueryResult
from nbvh.client.query.traversal import CutTree, first_leaf

__all__ = ["CutTree", "NeuralBVH", "QueryResult", "first_leaf"]
