"""The MODL section: everything a runtime needs to evaluate the network, as a fixed binary struct."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from nbvh.client.bundle import format as fmt
from nbvh.client.bundle.errors import BundleError


@dataclass(frozen=True)
class TensorEntry:
    """One matrix inside WGHT: the grid table (entries x features), an MLP layer (out x in), or the float32
    scales of an int8 one (format 1.2)."""

    offset: int
    rows: int
    cols: int
    dtype: int = fmt.DTYPE_FP16

    @property
    def nbytes(self) -> int:
        return self.rows * self.cols * fmt.DTYPES[self.dtype].itemsize


TensorSpec = tuple[int, int, int]
"""(rows, cols, dtype code) of one tensor."""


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
    constant_albedo: np.ndarray | None = None
    """(3,) float32 linear RGB when the asset's albedo is one constant colour (format 1.1), else None."""
    grid_dtype: int = fmt.DTYPE_FP16
    """Storage of the grid table: DTYPE_FP16, or DTYPE_INT8 with per-level, per-feature scales (format 1.2)."""
    mlp_dtype: int = fmt.DTYPE_FP16
    """Storage of every MLP layer: DTYPE_FP16, or DTYPE_INT8 with per-row scales (format 1.2)."""
    point_normal_width: int = 0
    """Neurons per hidden layer of the point-normal MLP (format 1.2, MODEL_FLAG_POINT_NORMALS); 0 without one."""
    point_normal_layers: int = 0
    """Hidden layers of the point-normal MLP; 0 when the normal comes from the chord network."""

    @property
    def point_normals(self) -> bool:
        return self.point_normal_layers > 0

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
        """(out, in) of every layer of the chord network, input layer first."""
        dims = [self.input_width] + [self.mlp_width] * self.mlp_hidden_layers + [self.output_count]
        return [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]

    def normal_layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of every layer of the point-normal MLP (grid features of one point -> 3 logits)."""
        if not self.point_normals:
            return []
        dims = [self.levels * self.features_per_level] + [self.point_normal_width] * self.point_normal_layers + [3]
        return [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]

    def all_layer_shapes(self) -> list[tuple[int, int]]:
        """The layers in tensor-table order: the chord network's, then the point-normal MLP's."""
        return self.layer_shapes() + self.normal_layer_shapes()

    def expected_tensor_shapes(self) -> list[tuple[int, int]]:
        """(rows, cols) of the network's tensors: grid table, then the layers (scale tensors not included)."""
        return [(self.grid_entries, self.features_per_level), *self.all_layer_shapes()]

    def expected_tensor_specs(self) -> list[TensorSpec]:
        """Every tensor of the table in order: the network's in their dtypes, then the scales of the int8 ones
        (the grid's (levels, F); one (sum of the layers' rows, 1) column for all int8 layers)."""
        layers = self.all_layer_shapes()
        specs = [(self.grid_entries, self.features_per_level, self.grid_dtype)]
        specs += [(rows, cols, self.mlp_dtype) for rows, cols in layers]
        if self.grid_dtype == fmt.DTYPE_INT8:
            specs.append((self.levels, self.features_per_level, fmt.DTYPE_FP32))
        if self.mlp_dtype == fmt.DTYPE_INT8:
            specs.append((sum(rows for rows, _ in layers), 1, fmt.DTYPE_FP32))
        return specs

    @property
    def network_tensor_count(self) -> int:
        return 1 + len(self.all_layer_shapes())

    def scale_index(self, tensor: int) -> int | None:
        """Index of the scale tensor of network tensor ``tensor`` (0 grid, 1.. layers) when that one is int8."""
        grid8 = self.grid_dtype == fmt.DTYPE_INT8
        if tensor == 0:
            return self.network_tensor_count if grid8 else None
        return self.network_tensor_count + int(grid8) if self.mlp_dtype == fmt.DTYPE_INT8 else None

    def scale_rows(self, tensor: int) -> slice:
        """Rows of layer ``tensor``'s scales within the layers' scale column."""
        rows = [r for r, _ in self.all_layer_shapes()]
        start = sum(rows[: tensor - 1])
        return slice(start, start + rows[tensor - 1])

    def tensor_names(self) -> list[str]:
        """The ONNX graph's initializer name of every tensor, in table order."""
        names = ["grid_table"] + [f"layer{i}" for i in range(self.mlp_hidden_layers + 1)]
        names += [f"normal_layer{i}" for i in range(len(self.normal_layer_shapes()))]
        if self.grid_dtype == fmt.DTYPE_INT8:
            names.append("grid_table_scale")
        if self.mlp_dtype == fmt.DTYPE_INT8:
            names.append("layer_scales")
        return names

    @property
    def minimum_minor(self) -> int:
        """The lowest format minor version that describes this model."""
        if fmt.DTYPE_INT8 in (self.grid_dtype, self.mlp_dtype) or self.point_normals:
            return 2
        return 1 if self.constant_albedo is not None else 0

    def pack(self) -> bytes:
        if len(self.tensors) > fmt.MAX_TENSORS:
            raise ValueError(f"{len(self.tensors)} tensors do not fit the MODL table ({fmt.MAX_TENSORS})")
        grid = self.grid
        flags, albedo_words = 0, (0, 0, 0)
        if self.constant_albedo is not None:
            flags |= fmt.MODEL_FLAG_CONSTANT_ALBEDO
            albedo_words = struct.unpack("<3I", struct.pack("<3f", *map(float, self.constant_albedo)))
        if self.point_normals:
            flags |= fmt.MODEL_FLAG_POINT_NORMALS
        fixed = fmt.MODEL_FIXED.pack(
            self.levels,
            self.features_per_level,
            self.log2_table_size,
            self.base_resolution,
            self.points_per_segment,
            self.mlp_width,
            self.mlp_hidden_layers,
            self.output_count,
            self.lod_count,
            self.node_count,
            self.grid_entries,
            len(self.tensors),
            flags,
            *albedo_words,
            self.per_level_scale,
            *map(float, self.norm_min),
            *map(float, self.norm_max),
            self.depth_epsilon,
            self.normal_scale,
            self.self_hit_guard,
            self.point_normal_width if self.point_normals else 0,
            self.point_normal_layers,
        )
        levels = b"".join(fmt.LEVEL_ENTRY.pack(g.resolution, g.entries, g.entry_offset, int(g.dense)) for g in grid)
        levels += bytes(fmt.LEVEL_ENTRY.size * (fmt.MAX_LEVELS - len(grid)))
        tensors = b"".join(fmt.TENSOR_ENTRY.pack(t.offset, t.rows, t.cols, t.dtype) for t in self.tensors)
        tensors += bytes(fmt.TENSOR_ENTRY.size * (fmt.MAX_TENSORS - len(self.tensors)))
        return fixed + levels + tensors

    @classmethod
    def unpack(cls, data: bytes, weights_size: int) -> ModelHeader:
        """Parse and validate a MODL section against the size of the WGHT section."""
        if len(data) != fmt.MODEL_SECTION_SIZE:
            raise BundleError("corrupt", f"MODL section is {len(data)} bytes, expected {fmt.MODEL_SECTION_SIZE}")
        v = fmt.MODEL_FIXED.unpack_from(data, 0)
        (
            levels,
            features,
            log2_table,
            base_res,
            points,
            width,
            hidden,
            outputs,
            lods,
            nodes,
            grid_entries,
            tensor_count,
        ) = v[:12]
        flags = v[12]
        constant_albedo = None
        if flags & fmt.MODEL_FLAG_CONSTANT_ALBEDO:
            constant_albedo = np.array(struct.unpack("<3f", struct.pack("<3I", *v[13:16])), np.float32)
            if not (
                np.isfinite(constant_albedo).all() and (constant_albedo >= 0).all() and (constant_albedo <= 1).all()
            ):
                raise BundleError("corrupt", f"MODL: constant albedo {constant_albedo.tolist()} is not in [0, 1]")
        scale = v[16]
        norm_min, norm_max = np.array(v[17:20], np.float32), np.array(v[20:23], np.float32)
        depth_eps, normal_scale, guard = v[23:26]
        point_width, point_layers = (v[26], v[27]) if flags & fmt.MODEL_FLAG_POINT_NORMALS else (0, 0)
        network_count = hidden + 2 + (point_layers + 1 if point_layers else 0)
        checks = [
            (1 <= levels <= fmt.MAX_LEVELS, f"levels = {levels} (1..{fmt.MAX_LEVELS})"),
            (1 <= features <= 16, f"features_per_level = {features} (1..16)"),
            (4 <= log2_table <= 26, f"log2_table_size = {log2_table} (4..26)"),
            (2 <= base_res <= 1 << 16, f"base_resolution = {base_res}"),
            (1.0 <= scale <= 4.0, f"per_level_scale = {scale}"),
            (2 <= points <= 64, f"points_per_segment = {points} (2..64)"),
            (
                1 <= width <= 1024 and 1 <= hidden <= fmt.MAX_TENSORS - 2,
                f"MLP {hidden} x {width} (at most {fmt.MAX_TENSORS - 2} layers)",
            ),
            (outputs == 8, f"output_count = {outputs} (this version reads 8)"),
            (1 <= lods <= 16, f"lod_count = {lods} (1..16)"),
            (nodes >= 1, f"node_count = {nodes}"),
            (
                not flags & fmt.MODEL_FLAG_POINT_NORMALS or (1 <= point_width <= 1024 and 1 <= point_layers <= 13),
                f"point-normal MLP {point_layers} x {point_width}",
            ),
            (
                network_count <= tensor_count <= fmt.MAX_TENSORS,
                f"tensor_count = {tensor_count}, expected at least {network_count}",
            ),
            (
                np.isfinite(norm_min).all() and np.isfinite(norm_max).all() and (norm_max > norm_min).all(),
                "normalisation box is empty or not finite",
            ),
            (
                np.isfinite([depth_eps, normal_scale, guard]).all() and depth_eps > 0 and normal_scale > 0,
                "depth epsilon / normal scale invalid",
            ),
        ]
        for ok, what in checks:
            if not ok:
                raise BundleError("corrupt", f"MODL: invalid {what}")
        off = fmt.MODEL_FIXED.size + fmt.MAX_LEVELS * fmt.LEVEL_ENTRY.size
        tensors = []
        for i in range(tensor_count):
            t_off, rows, cols, dtype = fmt.TENSOR_ENTRY.unpack_from(data, off + i * fmt.TENSOR_ENTRY.size)
            if dtype not in fmt.DTYPES:
                raise BundleError(
                    "unsupported",
                    f"MODL: tensor {i} has dtype code {dtype}; this reader knows "
                    f"{', '.join(f'{n} ({c})' for c, n in fmt.DTYPE_NAMES.items())}",
                )
            tensors.append(TensorEntry(t_off, rows, cols, dtype))
        network = [t.dtype for t in tensors[:network_count]]
        if (
            network[0] not in (fmt.DTYPE_FP16, fmt.DTYPE_INT8)
            or len(set(network[1:])) != 1
            or network[1] not in (fmt.DTYPE_FP16, fmt.DTYPE_INT8)
        ):
            raise BundleError(
                "unsupported",
                "MODL: the grid table and the layers must each be fp16 or int8, the "
                f"layers all alike (got {[fmt.DTYPE_NAMES[d] for d in network]})",
            )
        header = cls(
            levels,
            features,
            log2_table,
            base_res,
            scale,
            points,
            width,
            hidden,
            outputs,
            lods,
            nodes,
            norm_min,
            norm_max,
            depth_eps,
            normal_scale,
            guard,
            tensors,
            constant_albedo,
            grid_dtype=network[0],
            mlp_dtype=network[1],
            point_normal_width=point_width,
            point_normal_layers=point_layers,
        )
        if tensor_count != len(header.expected_tensor_specs()):
            raise BundleError(
                "corrupt",
                f"MODL: tensor_count = {tensor_count}, expected "
                f"{len(header.expected_tensor_specs())} for grid "
                f"{fmt.DTYPE_NAMES[network[0]]} and layers {fmt.DTYPE_NAMES[network[1]]}",
            )
        if header.grid_entries != grid_entries:
            raise BundleError(
                "corrupt", f"MODL: grid has {grid_entries} entries, its configuration implies {header.grid_entries}"
            )
        for i, g in enumerate(header.grid):
            stored = fmt.LEVEL_ENTRY.unpack_from(data, fmt.MODEL_FIXED.size + i * fmt.LEVEL_ENTRY.size)
            if stored != (g.resolution, g.entries, g.entry_offset, int(g.dense)):
                raise BundleError("corrupt", f"MODL: level {i} table {stored} disagrees with the configuration")
        for i, (t, spec) in enumerate(zip(tensors, header.expected_tensor_specs())):
            if (t.rows, t.cols, t.dtype) != spec:
                raise BundleError(
                    "corrupt",
                    f"MODL: tensor {i} is {t.rows}x{t.cols} {fmt.DTYPE_NAMES[t.dtype]}, "
                    f"expected {spec[0]}x{spec[1]} {fmt.DTYPE_NAMES[spec[2]]}",
                )
            if t.offset % fmt.DTYPES[t.dtype].itemsize or t.offset + t.nbytes > weights_size:
                raise BundleError(
                    "corrupt", f"MODL: tensor {i} [{t.offset}, +{t.nbytes}) lies outside WGHT ({weights_size} bytes)"
                )
        return header


def weight_layout(specs: list[tuple[int, int]] | list[TensorSpec]) -> tuple[list[TensorEntry], int]:
    """Place tensors one after another in WGHT, each 64-byte aligned; returns entries and total size.
    ``specs``: (rows, cols) for fp16 or (rows, cols, dtype code)."""
    entries, offset = [], 0
    for spec in specs:
        rows, cols = spec[0], spec[1]
        dtype = spec[2] if len(spec) > 2 else fmt.DTYPE_FP16
        entry = TensorEntry(offset, rows, cols, dtype)
        entries.append(entry)
        offset = fmt.align(offset + entry.nbytes)
    return entries, offset
