"""Which prototypes of a scene become bundles, and how one ``--max-bytes`` is split across them.

The rule is bytes: a prototype becomes a bundle only when its bundle would be smaller than its mesh (the mesh's
in-memory bytes, the paper's accounting with its full BVH, :meth:`TriangleScene.in_memory_bytes`); otherwise its
triangles are kept. Without a budget the bundle is the configuration's (its predicted size). With one, the budget
covers the whole scene, kept meshes included, and what the kept meshes leave is split across the bundles in
proportion to their weight

    weight = triangles x sqrt(instances)

Triangles stand for how much there is to learn; the instance count stands in for screen importance (every copy
shows the prototype's error), damped by the square root because copies share what they show and are rarely all in
view: a prototype placed 100 times gets 10 times the bytes of an equally detailed one placed once. Under the
budget search's quality model (log FLIP falls linearly in log bytes, ``worker/engine/budget.py``) an allocation
proportional to importance is the optimum, so the weight is that importance.

Shares are water-filled: a share below the smallest bundle the configuration can make is raised to it (taken from
the others), and a prototype whose share is not smaller than its mesh keeps its triangles (which then cost less
than the share, so the others gain), until nothing changes. A budget that cannot hold the kept meshes and the
smallest bundles is an error saying so."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

from nbvh.worker.engine.budget import MIN_LOG2_TABLE, predicted_bytes
from nbvh.worker.engine.config import CompressConfig

SOURCE_BYTES = 2048
"""Bytes reserved for a prototype bundle's source description in its manifest (the asset's name, hash, counts)."""

RULE = (
    "a prototype is a bundle only when its bundle would be smaller than its mesh (in-memory bytes with its BVH); "
    "the budget covers bundles and kept meshes, what the kept meshes leave goes to the bundles in proportion to "
    "triangles x sqrt(instances), each at least the smallest bundle"
)


@dataclass(frozen=True)
class PrototypeCost:
    """What the split needs to know of one prototype."""

    triangles: int
    instances: int
    mesh_bytes: int
    """In-memory bytes as triangles (with its full BVH)."""
    full_bvh_nodes: int
    """The most nodes its bundle's cut can have."""

    @property
    def weight(self) -> float:
        return float(self.triangles) * math.sqrt(max(1, self.instances))


@dataclass(frozen=True)
class Share:
    """The decision for one prototype."""

    neural: bool
    bytes: int
    """Its bundle's budget (neural), or its mesh's bytes (triangles)."""
    weight: float
    reason: str


def smallest_bundle(config: CompressConfig, full_bvh_nodes: int) -> int:
    """The smallest bundle ``config`` can make for a prototype (table 2^8, one node)."""
    cfg = copy.deepcopy(config)
    cfg.model.grid.log2_table_size = MIN_LOG2_TABLE
    cfg.cut.target_nodes = max(1, full_bvh_nodes)
    return predicted_bytes(cfg, 1, SOURCE_BYTES)


def configured_bundle(config: CompressConfig, full_bvh_nodes: int) -> int:
    """The predicted size of the bundle ``config`` makes for a prototype without a budget."""
    return predicted_bytes(config, min(config.cut.target_nodes, max(1, full_bvh_nodes)), SOURCE_BYTES)


def decide(config: CompressConfig, costs: list[PrototypeCost], max_bytes: int = 0) -> list[Share]:
    """A bundle or kept triangles for every prototype, and each bundle's bytes (see the module docstring)."""
    if not max_bytes:
        shares = []
        for c in costs:
            bundle = configured_bundle(config, c.full_bvh_nodes)
            neural = bundle < c.mesh_bytes
            verdict = "a bundle" if neural else "kept as triangles"
            shares.append(
                Share(
                    neural,
                    bundle if neural else c.mesh_bytes,
                    c.weight,
                    f"{verdict}: the configuration's bundle, ~{bundle:,} B, against its mesh's {c.mesh_bytes:,} B",
                )
            )
        return shares
    return _split(costs, max_bytes, [smallest_bundle(config, c.full_bvh_nodes) for c in costs])


def _split(costs: list[PrototypeCost], max_bytes: int, floors: list[int]) -> list[Share]:
    neural = {k for k, c in enumerate(costs) if floors[k] < c.mesh_bytes}  # else no bundle can be smaller
    while True:
        kept = sum(c.mesh_bytes for k, c in enumerate(costs) if k not in neural)
        room = max_bytes - kept
        need = sum(floors[k] for k in neural)
        if room < need:
            raise ValueError(
                f"--max-bytes {max_bytes:,} cannot hold the scene: its kept meshes take {kept:,} B and the "
                f"smallest bundles of the other {len(neural)} prototype(s) {need:,} B"
            )
        shares = _water_fill({k: costs[k].weight for k in neural}, {k: floors[k] for k in neural}, room)
        cheaper = {k for k in neural if shares[k] >= costs[k].mesh_bytes}
        if not cheaper:
            break
        neural -= cheaper
    out = []
    for k, c in enumerate(costs):
        if k in neural:
            b = int(shares[k])
            out.append(Share(True, b, c.weight, f"a bundle: its share {b:,} B is below its mesh's {c.mesh_bytes:,} B"))
        else:
            why = (
                f"its smallest bundle, {floors[k]:,} B, is not below"
                if floors[k] >= c.mesh_bytes
                else "its share of the budget is not below"
            )
            out.append(Share(False, c.mesh_bytes, c.weight, f"kept as triangles: {why} its mesh's {c.mesh_bytes:,} B"))
    return out


def _water_fill(weights: dict[int, float], floors: dict[int, int], room: int) -> dict[int, float]:
    """Shares proportional to weight, none below its floor, summing to ``room`` (given room >= sum of floors)."""
    free = dict(weights)
    fixed: dict[int, float] = {}
    while free:
        left = room - sum(fixed.values())
        total = sum(free.values())
        trial = {k: left * w / total for k, w in free.items()}
        low = {k for k, s in trial.items() if s < floors[k]}
        if not low:
            return {**fixed, **trial}
        for k in low:
            fixed[k] = float(floors[k])
            del free[k]
    return fixed
