"""Fitting a configuration into a byte budget (``compress --max-bytes``).

A bundle is a fixed overhead (header, section table, manifest, MODL, ONNX graph: a few kB), 32 B per cut node and
the fp16 weights, whose size the table size sets. Table size mostly buys memory and node count mostly buys
quality (recipe), so the largest table is chosen that still leaves room for the preset's node count; only when
even the smallest table cannot, the node count shrinks."""
from __future__ import annotations

import copy
from dataclasses import dataclass

from nbvh.client.bundle import format as fmt
from nbvh.client.bundle import weight_layout
from nbvh.worker.engine.config import CompressConfig

MIN_LOG2_TABLE = 8
MAX_LOG2_TABLE = 22
OVERHEAD_MARGIN = 8192
"""Bytes reserved for the header, manifest, MODL and ONNX sections (measured: 4-6 kB for the paper's model)."""


@dataclass(frozen=True)
class BudgetChoice:
    config: CompressConfig
    predicted_bytes: int
    reason: str


def predicted_bytes(config: CompressConfig, nodes: int) -> int:
    """Upper bound of the bundle size for ``config`` with ``nodes`` cut nodes."""
    g, m = config.model.grid, config.model.mlp
    levels = fmt.grid_levels(g.levels, g.log2_table_size, g.base_resolution, g.per_level_scale)
    dims = [config.model.points_per_segment * g.levels * g.features_per_level] + [m.width] * m.hidden_layers + [8]
    shapes = [(sum(lv.entries for lv in levels), g.features_per_level)] + [
        (dims[i + 1], dims[i]) for i in range(len(dims) - 1)]
    _, weights = weight_layout(shapes)
    return OVERHEAD_MARGIN + fmt.align(32 * nodes) + weights


def fit_to_budget(config: CompressConfig, max_bytes: int) -> BudgetChoice:
    """A copy of ``config`` whose bundle is guaranteed to be at most ``max_bytes``."""
    cfg = copy.deepcopy(config)
    nodes = cfg.cut.target_nodes
    for log2 in range(MAX_LOG2_TABLE, MIN_LOG2_TABLE - 1, -1):
        cfg.model.grid.log2_table_size = log2
        if predicted_bytes(cfg, nodes) <= max_bytes:
            return BudgetChoice(cfg, predicted_bytes(cfg, nodes), f"table 2^{log2} with {nodes} nodes fits")
    cfg.model.grid.log2_table_size = MIN_LOG2_TABLE
    room = max_bytes - predicted_bytes(cfg, 0)
    affordable = (room // 32 - 1) | 1  # odd, as every binary cut
    while affordable >= 1 and predicted_bytes(cfg, affordable) > max_bytes:  # the node section is 64-byte aligned
        affordable -= 2
    if affordable < 1:
        raise ValueError(f"--max-bytes {max_bytes} is below the smallest possible bundle "
                         f"({predicted_bytes(cfg, 1)} bytes with table 2^{MIN_LOG2_TABLE} and one node)")
    cfg.cut.target_nodes = int(affordable)
    return BudgetChoice(cfg, predicted_bytes(cfg, affordable),
                        f"only table 2^{MIN_LOG2_TABLE} fits; nodes reduced to {affordable}")
