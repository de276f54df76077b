"""The .nbvh bundle codec: one file holding the manifest, the cut BVH, the weights (fp16 or int8) and the ONNX
graph; ``format`` has the layout constants, ``model_header`` the network's description and tensor table."""

from nbvh.client.bundle.codec import Bundle, decode_bundle, read_bundle, write_bundle
from nbvh.client.bundle.errors import BundleError
from nbvh.client.bundle.model_header import ModelHeader, TensorEntry, weight_layout

__all__ = [
    "Bundle",
    "BundleError",
    "ModelHeader",
    "TensorEntry",
    "decode_bundle",
    "read_bundle",
    "weight_layout",
    "write_bundle",
]
