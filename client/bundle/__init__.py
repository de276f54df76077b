"""The .nbvh bundle codec: one file holding the manifest, the cut BVH, the fp16 weights and the ONNX graph."""
from nbvh.client.bundle.codec import Bundle, decode_bundle, read_bundle, write_bundle
from nbvh.client.bundle.errors import BundleError
from nbvh.client.bundle.model_header import ModelHeader, TensorEntry, weight_layout

__all__ = ["Bundle", "BundleError", "ModelHeader", "TensorEntry", "decode_bundle", "read_bundle", "weight_layout",
           "write_bundle"]
