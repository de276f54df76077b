"""The MODL section: everything a runtime needs to evaluate the network, as a fixed binary struct."""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from nbvh.client.bundle import format as fmt
from nbvh.client.bundle.errors import BundleError


@dataclass(frozen=True)
class TensorEntry:
    """One fp16 matrix inside WGHT: the grid table (entries x features) or an MLP layer (out x in)."""

    offset: int
    rows: int
    cols: int

    @property
    def nbytes(self) -> int:
        return self.rows * self.cols * 2


@dataclass
class ModelHeader:
    levels: int
    features_per_level: int
    log2_table_size: int
    base_resolution: int
    per_level_scale: float
    points_per_segment: int
    mlp_width: int
    mlp_hidden_layers: int
    output_count: int
    lod_count: int
    node_count: int
    norm_min: np.ndarray
    norm_max: np.ndarray
    depth_epsilon: float
    normal_scale: float
    self_hit_guard: float
    tensors: list[TensorEntry] = field(default_factory=list)
    constant_albedo: Optional[np.ndarray] = None
    """(3,) float32 linear RGB when the asset's albedo is one constant colour (format 1.1), else None."""

    @property
    def grid(self) -> list[fmt.GridLevel]:
        return fmt.grid_levels(self.levels, self.log2_table_size, self.base_resolution, self.per_level_scale)

    @property
    def grid_entries(self) -> int:
        return sum(level.entries for level in self.grid)

    @property
    def input_width(self) -> int:
        return self.points_per_segment * self.levels * self.features_per_level

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of every MLP layer, input layer first."""
        dims = [self.input_width] + [self.mlp_width] * self.mlp_hidden_layers + [self.output_count]
        return [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]

    def expected_tensor_shapes(self) -> list[tuple[int, int]]:
        return [(self.grid_entries, self.features_per_level)] + self.layer_shapes()

    def pack(self) -> bytes:
        if len(self.tensors) > fmt.MAX_TENSORS:
            raise ValueError(f"{len(self.tensors)} tensors do not fit the MODL table ({fmt.MAX_TENSORS})")
        grid = self.grid
        flags, albedo_words = 0, (0, 0, 0)
        if self.constant_albedo is not None:
            flags |= fmt.MODEL_FLAG_CONSTANT_ALBEDO
            albedo_words = struct.unpack("<3I", struct.pack("<3f", *map(float, self.constant_albedo)))
        fixed = fmt.MODEL_FIXED.pack(
            self.levels, self.features_per_level, self.log2_table_size, self.base_resolution,
            self.points_per_segment, self.mlp_width, self.mlp_hidden_layers, self.output_count, self.lod_count,
            self.node_count, self.grid_entries, len(self.tensors), flags, *albedo_words,
            self.per_level_scale, *map(float, self.norm_min), *map(float, self.norm_max),
            self.depth_epsilon, self.normal_scale, self.self_hit_guard, 0.0, 0.0)
        levels = b"".join(fmt.LEVEL_ENTRY.pack(g.resolution, g.entries, g.entry_offset, int(g.dense)) for g in grid)
        levels += bytes(fmt.LEVEL_ENTRY.size * (fmt.MAX_LEVELS - len(grid)))
        tensors = b"".join(fmt.TENSOR_ENTRY.pack(t.offset, t.rows, t.cols, fmt.DTYPE_FP16) for t in self.tensors)
        tensors += bytes(fmt.TENSOR_ENTRY.size * (fmt.MAX_TENSORS - len(self.tensors)))
        return fixed + levels + tensors

    @classmethod
    def unpack(cls, data: bytes, weights_size: int) -> "ModelHeader":
        """Parse and validate a MODL section against the size of the WGHT section."""
        if len(data) != fmt.MODEL_SECTION_SIZE:
            raise BundleError("corrupt", f"MODL section is {len(data)} bytes, expected {fmt.MODEL_SECTION_SIZE}")
        v = fmt.MODEL_FIXED.unpack_from(data, 0)
        (levels, features, log2_table, base_res, points, width, hidden, outputs, lods, nodes, grid_entries,
         tensor_count) = v[:12]
        flags = v[12]
        constant_albedo = None
        if flags & fmt.MODEL_FLAG_CONSTANT_ALBEDO:
            constant_albedo = np.array(struct.unpack("<3f", struct.pack("<3I", *v[13:16])), np.float32)
            if not (np.isfinite(constant_albedo).all() and (constant_albedo >= 0).all()
                    and (constant_albedo <= 1).all()):
                raise BundleError("corrupt", f"MODL: constant albedo {constant_albedo.tolist()} is not in [0, 1]")
        scale = v[16]
        norm_min, norm_max = np.array(v[17:20], np.float32), np.array(v[20:23], np.float32)
        depth_eps, normal_scale, guard = v[23:26]
        checks = [
            (1 <= levels <= fmt.MAX_LEVELS, f"levels = {levels} (1..{fmt.MAX_LEVELS})"),
            (1 <= features <= 16, f"features_per_level = {features} (1..16)"),
            (4 <= log2_table <= 26, f"log2_table_size = {log2_table} (4..26)"),
            (2 <= base_res <= 1 << 16, f"base_resolution = {base_res}"),
            (1.0 <= scale <= 4.0, f"per_level_scale = {scale}"),
            (2 <= points <= 64, f"points_per_segment = {points} (2..64)"),
            (1 <= width <= 1024 and 1 <= hidden <= fmt.MAX_TENSORS - 2, f"MLP {hidden} x {width} "
                                                                          f"(at most {fmt.MAX_TENSORS - 2} layers)"),
            (outputs == 8, f"output_count = {outputs} (this version reads 8)"),
            (1 <= lods <= 16, f"lod_count = {lods} (1..16)"),
            (nodes >= 1, f"node_count = {nodes}"),
            (tensor_count == hidden + 2, f"tensor_count = {tensor_count}, expected {hidden + 2}"),
            (np.isfinite(norm_min).all() and np.isfinite(norm_max).all() and (norm_max > norm_min).all(),
             "normalisation box is empty or not finite"),
            (np.isfinite([depth_eps, normal_scale, guard]).all() and depth_eps > 0 and normal_scale > 0,
             "depth epsilon / normal scale invalid"),
        ]
        for ok, what in checks:
            if not ok:
                raise BundleError("corrupt", f"MODL: invalid {what}")
        off = fmt.MODEL_FIXED.size + fmt.MAX_LEVELS * fmt.LEVEL_ENTRY.size
        tensors = []
        for i in range(tensor_count):
            t_off, rows, cols, dtype = fmt.TENSOR_ENTRY.unpack_from(data, off + i * fmt.TENSOR_ENTRY.size)
            if dtype != fmt.DTYPE_FP16:
                raise BundleError("unsupported", f"MODL: tensor {i} has dtype code {dtype}; only fp16 (1) is read")
            tensors.append(TensorEntry(t_off, rows, cols))
        header = cls(levels, features, log2_table, base_res, scale, points, width, hidden, outputs, lods, nodes,
                     norm_min, norm_max, depth_eps, normal_scale, guard, tensors, constant_albedo)
        if header.grid_entries != grid_entries:
            raise BundleError("corrupt", f"MODL: grid has {grid_entries} entries, its configuration implies "
                                         f"{header.grid_entries}")
        for i, g in enumerate(header.grid):
            stored = fmt.LEVEL_ENTRY.unpack_from(data, fmt.MODEL_FIXED.size + i * fmt.LEVEL_ENTRY.size)
            if stored != (g.resolution, g.entries, g.entry_offset, int(g.dense)):
                raise BundleError("corrupt", f"MODL: level {i} table {stored} disagrees with the configuration")
        for i, (t, shape) in enumerate(zip(tensors, header.expected_tensor_shapes())):
            if (t.rows, t.cols) != shape:
                raise BundleError("corrupt", f"MODL: tensor {i} is {t.rows}x{t.cols}, expected {shape[0]}x{shape[1]}")
            if t.offset % 2 or t.offset + t.nbytes > weights_size:
                raise BundleError("corrupt", f"MODL: tensor {i} [{t.offset}, +{t.nbytes}) lies outside WGHT "
                                             f"({weights_size} bytes)")
        return header


def weight_layout(shapes: list[tuple[int, int]]) -> tuple[list[TensorEntry], int]:
    """Place fp16 tensors one after another in WGHT, each 64-byte aligned; returns entries and total size."""
    entries, offset = [], 0
    for rows, cols in shapes:
        entries.append(TensorEntry(offset, rows, cols))
        offset = fmt.align(offset + rows * cols * 2)
    return entries, offset
