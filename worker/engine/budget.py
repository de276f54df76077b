"""Fitting a configuration into a byte budget (``compress --max-bytes``).

A bundle is a fixed overhead (header, section table, manifest, MODL, ONNX graph: a few kB), 32 B per cut node and
the weights (fp16, or int8 with float32 scales), whose size the table size sets. The search tries every table
size; for each, the node count takes whatever bytes the table leaves (up to the most nodes the asset's full BVH
has), and the pair with the best predicted quality wins. So the budget is spent, not just respected: the residual
a power-of-two table leaves goes to nodes. Levels of detail cost no bytes (every node stores its coarsest LoD), so
the LoD count is kept."""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
from dataclasses import dataclass, field

from nbvh.client.bundle import format as fmt
from nbvh.client.bundle import weight_layout
from nbvh.worker.engine.config import CompressConfig, bundle_model_header

MIN_LOG2_TABLE = 8
MAX_LOG2_TABLE = 22
HEADER_AND_TABLE = 256
"""The file header and the five-entry section table, aligned (docs/bundle-format.md §2)."""
SECTION_PADDING = 4 * 63
"""At most 63 bytes of alignment after each of the four sections that precede the last one."""
MANIFEST_BASE = 3072
"""Bytes reserved for the manifest without its configuration JSON, source description and budget note (measured:
2.4 kB with one LoD: heads, accuracy, quality, losses, timestamps)."""
PER_LOD = 128
"""Manifest bytes per level of detail (its cut summary and held-out accuracy)."""
BUDGET_NOTE = 512
"""Manifest bytes reserved for the budget note (the choice and why)."""


@dataclass(frozen=True)
class QualityModel:
    """Predicted quality of a (table size, node count) pair, as log FLIP relative to an arbitrary origin; only
    differences matter. ``score = table_gain * log2(table) + node_gain * log2(min(nodes, saturation))
    + node_gain_beyond * log2(max(nodes, saturation) / saturation)``: the higher, the lower the predicted FLIP.

    The gains are measured, not guessed (docs/fidelity.md, "Budget search"): table_gain from the paper's statuette
    (2^14 -> 2^18 at 10,903 nodes: FLIP 0.0122 -> 0.0065, 0.157 nats per doubling) and this project's CPU runs
    (2^8 -> 2^14 at 1,243 nodes: 0.0384 -> 0.0170, 0.136 per doubling); the node terms from the paper's remark
    that FLIP falls steeply up to ~10k nodes and then flattens, with the slope set by bench/fidelity.py runs."""

    table_gain: float = 0.145
    """Nats of FLIP gained per doubling of the hash table."""
    node_gain: float = 0.12
    """Nats of FLIP gained per doubling of the cut's node count below ``saturation``."""
    saturation: int = 10903
    """Node count beyond which more nodes help less."""
    node_gain_beyond: float = 0.04
    """Nats per doubling of the node count above ``saturation``."""

    def score(self, log2_table: int, nodes: int) -> float:
        n = max(1, nodes)
        return (
            self.table_gain * log2_table
            + self.node_gain * math.log2(min(n, self.saturation))
            + self.node_gain_beyond * math.log2(max(n, self.saturation) / self.saturation)
        )


@dataclass(frozen=True)
class Candidate:
    log2_table: int
    nodes: int
    predicted_bytes: int
    score: float


@dataclass(frozen=True)
class BudgetChoice:
    config: CompressConfig
    predicted_bytes: int
    reason: str
    """One line for the manifest and the CLI: the choice, the share of the budget it uses and why it won."""
    candidates: list[Candidate] = field(default_factory=list)
    """Every pair that fits, best first."""


def overhead_bytes(config: CompressConfig, source_bytes: int = 0) -> int:
    """Upper bound of everything but nodes and weights: header and section table, MODL, the ONNX graph (built
    and measured: its size depends on the configuration, the point-normal MLP doubles the grid's subgraph), the
    manifest, the configuration JSON it carries and ``source_bytes`` of source description."""
    onnx_bytes = _graph_bytes(json.dumps(dataclasses.asdict(config.model), sort_keys=True))
    return (
        HEADER_AND_TABLE
        + SECTION_PADDING
        + fmt.MODEL_SECTION_SIZE
        + onnx_bytes
        + MANIFEST_BASE
        + PER_LOD * max(1, config.cut.lods)
        + BUDGET_NOTE
        + len(config.to_json())
        + source_bytes
    )


@functools.lru_cache(maxsize=256)
def _graph_bytes(model_json: str) -> int:
    """Serialized size of the ONNX graph of a model configuration (the search asks for each table size often)."""
    from nbvh.worker.engine.export_onnx import build_graph

    config = CompressConfig.from_dict({"model": json.loads(model_json)})
    return len(build_graph(bundle_model_header(config.model)).SerializeToString())


def weight_bytes(config: CompressConfig) -> int:
    """Size of the WGHT section ``config`` gives (tensors in their storage precision, scales, alignment)."""
    _, weights = weight_layout(bundle_model_header(config.model).expected_tensor_specs())
    return weights


def predicted_bytes(config: CompressConfig, nodes: int, source_bytes: int = 0) -> int:
    """Upper bound of the bundle size for ``config`` with ``nodes`` cut nodes."""
    return overhead_bytes(config, source_bytes) + fmt.align(32 * nodes) + weight_bytes(config)


def _most_nodes(config: CompressConfig, max_bytes: int, cap: int, source_bytes: int) -> int:
    """The largest odd node count (every binary cut has one) that fits, at most ``cap``; 0 when none does."""
    room = max_bytes - predicted_bytes(config, 0, source_bytes)
    if room < 32:
        return 0
    nodes = min(cap, room // 32)
    nodes = nodes if nodes % 2 else nodes - 1
    while nodes >= 1 and predicted_bytes(config, nodes, source_bytes) > max_bytes:  # the node section is aligned
        nodes -= 2
    return max(0, nodes)


def fit_to_budget(
    config: CompressConfig,
    max_bytes: int,
    full_bvh_nodes: int | None = None,
    source_bytes: int = 0,
    model: QualityModel = QualityModel(),
) -> BudgetChoice:
    """A copy of ``config`` whose bundle is guaranteed to be at most ``max_bytes``, with the table size and node
    count of best predicted quality. ``full_bvh_nodes`` caps the node count (a cut cannot have more nodes than
    the full BVH it is cut from); ``source_bytes`` is the size of the source description the manifest will carry."""
    cap = full_bvh_nodes if full_bvh_nodes else 1 << 30
    cap = cap if cap % 2 else cap - 1
    found: list[Candidate] = []
    for log2 in range(MIN_LOG2_TABLE, MAX_LOG2_TABLE + 1):
        cfg = copy.deepcopy(config)
        cfg.model.grid.log2_table_size = log2
        cfg.cut.target_nodes = cap  # the manifest's configuration JSON at its longest
        nodes = _most_nodes(cfg, max_bytes, cap, source_bytes)
        if nodes >= 1:
            found.append(Candidate(log2, nodes, predicted_bytes(cfg, nodes, source_bytes), model.score(log2, nodes)))
    if not found:
        cfg = copy.deepcopy(config)
        cfg.model.grid.log2_table_size = MIN_LOG2_TABLE
        raise ValueError(
            f"--max-bytes {max_bytes} is below the smallest possible bundle "
            f"({predicted_bytes(cfg, 1, source_bytes)} bytes with table 2^{MIN_LOG2_TABLE} and one node)"
        )
    found.sort(key=lambda c: (-c.score, c.predicted_bytes))
    best = found[0]
    cfg = copy.deepcopy(config)
    cfg.model.grid.log2_table_size, cfg.cut.target_nodes = best.log2_table, best.nodes
    best = Candidate(best.log2_table, best.nodes, predicted_bytes(cfg, best.nodes, source_bytes), best.score)
    found[0] = best
    capped = " (every node of the full BVH)" if best.nodes == cap else ""
    reason = (
        f"table 2^{best.log2_table} x {best.nodes:,} nodes{capped}: predicted {best.predicted_bytes:,} of "
        f"{max_bytes:,} bytes ({best.predicted_bytes / max_bytes:.1%}), best predicted quality of "
        f"{len(found)} table sizes"
    )
    if len(found) > 1:
        runner = found[1]
        reason += (
            f" (runner-up 2^{runner.log2_table} x {runner.nodes:,} nodes, predicted FLIP "
            f"{math.exp(best.score - runner.score) - 1:.1%} higher)"
        )
    return BudgetChoice(cfg, best.predicted_bytes, reason[:BUDGET_NOTE], found)
