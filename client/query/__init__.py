"""Ray queries against .nbvh bundles (Python runtime through onnxruntime)."""
from nbvh.client.query.runtime import NeuralBVH, QueryResult
from nbvh.client.query.traversal import CutTree, first_leaf

__all__ = ["CutTree", "NeuralBVH", "QueryResult", "first_leaf"]
