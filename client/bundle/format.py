"""Binary layout of a .nbvh bundle (the normative description is docs/bundle-format.md).

All integers and floats are little-endian. Sections start on 64-byte boundaries so each can be memory-mapped
and handed to SIMD code without copying.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"\x89NBVH\r\n\x1a"
"""8 bytes. The high-bit first byte and the CR LF / Ctrl-Z tail catch 7-bit and text-mode transfers (as PNG)."""
FORMAT_MAJOR = 1
FORMAT_MINOR = 2
"""1.1: MODL may declare a constant albedo (MODEL_FLAG_CONSTANT_ALBEDO); 1.0 readers ignore it and use the network's.
1.2: the grid table and the MLP layers may be stored as int8 with float32 scales (DTYPE_INT8, see
:data:`TENSOR_ENTRY`); a 1.0/1.1 reader refuses such a file with "unsupported"."""
ALIGNMENT = 64

HEADER = struct.Struct("<8sHHIQIIII24x")
"""magic, format_major, format_minor, header_size, file_size, section_count, section_table_offset,
section_entry_size, header_crc32 (CRC-32 of the 64 header bytes with this field zeroed), 24 reserved bytes."""
assert HEADER.size == 64

SECTION_ENTRY = struct.Struct("<4sIQQII")
"""tag, flags, offset, size, crc32 (of the section's bytes), reserved."""
assert SECTION_ENTRY.size == 32

TAG_MANIFEST = b"MANI"
TAG_MODEL = b"MODL"
TAG_NODES = b"NODE"
TAG_WEIGHTS = b"WGHT"
TAG_ONNX = b"ONNX"
REQUIRED_SECTIONS = (TAG_MANIFEST, TAG_MODEL, TAG_NODES, TAG_WEIGHTS, TAG_ONNX)

MAX_LEVELS = 16
MAX_TENSORS = 16
MAX_SECTIONS = 64

MODEL_FIXED = struct.Struct("<16I10f2I")
"""The fixed part of MODL. 16 uint32:
  levels, features_per_level, log2_table_size, base_resolution, points_per_segment, mlp_width,
  mlp_hidden_layers, output_count, lod_count, node_count, grid_entries, tensor_count, flags, then 3 words that
  hold the constant albedo (float32 bits, linear RGB) when flags has MODEL_FLAG_CONSTANT_ALBEDO, zero otherwise;
then 10 float32:
  per_level_scale, norm_min[3], norm_max[3], depth_epsilon, normal_scale, self_hit_guard;
then 2 uint32 at offsets 104 and 108 (reserved zero before 1.2; meaningful only when flags has
MODEL_FLAG_POINT_NORMALS): point_normal_width, point_normal_layers."""
MODEL_FLAG_CONSTANT_ALBEDO = 1
"""MODL flag (format 1.1): the asset's albedo is one constant colour (one material, no texture, no vertex colours);
a runtime reports it for every hit instead of the network's albedo head, which is still trained and exported."""
MODEL_FLAG_POINT_NORMALS = 2
"""MODL flag (format 1.2): the normal is answered by a second MLP from the grid features at the predicted hit point
(continuous across leaf boxes), not by the chord network's normal head (docs/bundle-format.md §7.5). Its layers
follow the chord network's in the tensor table, so a 1.0/1.1 reader, which requires exactly H + 2 tensors, refuses
the file instead of reading the chord network's normal head (not trained in such bundles)."""
LEVEL_ENTRY = struct.Struct("<IIII")
"""Per level (MAX_LEVELS entries, unused ones zero): resolution, entries, entry_offset, dense (1/0)."""
TENSOR_ENTRY = struct.Struct("<IIII")
"""Per tensor (MAX_TENSORS entries, unused ones zero): byte offset in WGHT, rows, cols, dtype code.

The table lists the network's tensors first (grid table, then layer0 .. layer{H}, then with
MODEL_FLAG_POINT_NORMALS normal_layer0 .. normal_layer{K}), each fp16 or int8 (1.2; the layers all share one
dtype). Then the float32 scales of the int8 ones: (levels, features) for an int8 grid table
(level l's rows dequantize as q * scale[l, j] per feature j), then, for int8 layers, one (sum of their rows, 1)
column holding every layer's row scales in layer order (row o of a layer as q * scale[o]). Quantization is
symmetric: q in [-127, 127], zero maps to zero."""
MODEL_SECTION_SIZE = MODEL_FIXED.size + MAX_LEVELS * LEVEL_ENTRY.size + MAX_TENSORS * TENSOR_ENTRY.size
DTYPE_FP16 = 1
DTYPE_INT8 = 2
"""Format 1.2: symmetric int8 with a float32 scale tensor (see :data:`TENSOR_ENTRY`)."""
DTYPE_FP32 = 3
"""Format 1.2: only for the scale tensors of int8 tensors."""
DTYPES: dict[int, np.dtype] = {DTYPE_FP16: np.dtype("<f2"), DTYPE_INT8: np.dtype("i1"), DTYPE_FP32: np.dtype("<f4")}
"""Element type of every dtype code."""
DTYPE_NAMES = {DTYPE_FP16: "fp16", DTYPE_INT8: "int8", DTYPE_FP32: "fp32"}
INT8_MAX = 127

NODE_DTYPE = np.dtype(
    [("bmin", "<f4", 3), ("bmax", "<f4", 3), ("child", "<u4"), ("lod", "u1"), ("flags", "u1"), ("reserved", "<u2")]
)
"""One cut-BVH node, 32 bytes. ``child`` is the index of the first of two consecutive children (0: none, since
the root is never a child). ``lod`` is the coarsest level of detail the node belongs to; an inner node is a leaf
at LoD L when its children's lod > L."""
assert NODE_DTYPE.itemsize == 32

HASH_PRIMES = (1, 2654435761, 805459861)
"""Spatial hash of Instant-NGP: index = (x*p0 XOR y*p1 XOR z*p2) mod table size."""


def align(n: int, alignment: int = ALIGNMENT) -> int:
    return (n + alignment - 1) // alignment * alignment


@dataclass(frozen=True)
class GridLevel:
    resolution: int
    entries: int
    entry_offset: int
    dense: bool


def grid_levels(levels: int, log2_table_size: int, base_resolution: int, per_level_scale: float) -> list[GridLevel]:
    """The multiresolution grid's levels. Level l has ``floor(base * scale**l)`` vertices per axis (vertex i at
    normalised coordinate i / (res - 1)); a level is stored densely when res**3 fits the table, hashed otherwise."""
    table = 1 << log2_table_size
    # MODL stores the scale as float32: derive levels from that value so writer and reader always agree.
    per_level_scale = float(np.float32(per_level_scale))
    out: list[GridLevel] = []
    offset = 0
    for level in range(levels):
        res = max(2, int(np.floor(base_resolution * per_level_scale**level + 1e-9)))
        dense = res**3 <= table
        entries = res**3 if dense else table
        out.append(GridLevel(res, entries, offset, dense))
        offset += entries
    return out
