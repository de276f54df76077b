"""The tree cut: which nodes of the full BVH form the shallow N-BVH, their levels of detail, and the per-node
error statistics that drive splitting and importance sampling."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nbvh.client.bundle import format as fmt
from nbvh.client.query.traversal import CutTree
from nbvh.worker.bvh import FullBVH
from nbvh.worker.engine.config import CutConfig


@dataclass(frozen=True)
class SplitEvent:
    step: int
    splits: int


def split_schedule(steps: int, config: CutConfig) -> list[SplitEvent]:
    """Split events that grow the cut from the root to ``config.target_nodes`` nodes.

    The interval between events doubles while the number of splits per event grows geometrically (the paper's
    coarse-to-fine schedule); the growth factor is solved so the splits add up to the target exactly."""
    total = max(0, (config.target_nodes - 1) // 2)
    if total == 0:
        return []
    end = max(1, int(steps * config.split_end_fraction))
    interval = max(1, config.min_interval)
    # As many events as fit between the first interval and the end of splitting, doubling each time.
    fit = max(1, int(math.floor(math.log2(end / interval + 1))))
    wanted = max(1, math.ceil(math.log(total * (config.growth - 1) + 1, config.growth)))
    events = min(fit, wanted)
    lo, hi = 1.0, 64.0
    for _ in range(100):  # bisection for the growth g with sum_{i<events} g^i = total
        g = 0.5 * (lo + hi)
        s = sum(g**i for i in range(events))
        lo, hi = (g, hi) if s < total else (lo, g)
    g = 0.5 * (lo + hi)
    interval = max(1, end // (2**events - 1))
    out, done, step = [], 0, 0
    for i in range(events):
        step += interval * 2**i
        k = total - done if i == events - 1 else min(total - done, max(1, int(round(g**i))))
        if k > 0:
            out.append(SplitEvent(min(step, end), k))
            done += k
    return out


def lod_targets(config: CutConfig) -> list[int]:
    """Node count of each level of detail, coarsest first; the finest is ``target_nodes`` and each coarser one is
    ``lod_ratio`` times smaller (a binary cut always has an odd node count; at least the root)."""
    k = max(1, min(7, config.lods))
    finest = max(1, config.target_nodes | 1)
    targets = [finest]
    for i in range(1, k):
        wanted = int(round(finest / config.lod_ratio**i)) | 1
        targets.insert(0, max(1, min(wanted, targets[0] - 2)))
    return targets


class CutState:
    """Mutable cut over a :class:`FullBVH`; node ids are full-BVH indices."""

    def __init__(self, bvh: FullBVH, config: CutConfig) -> None:
        self.bvh = bvh
        n = bvh.node_count
        self.in_cut = np.zeros(n, bool)
        self.in_cut[0] = True
        self.node_lod = np.zeros(n, np.int64)
        self.born = np.zeros(n, np.int64)
        self.loss_sum = np.zeros(n, np.float64)
        self.samples = np.zeros(n, np.float64)
        self.targets = lod_targets(config)
        self.current_lod = 0
        self._frontier = np.array([0], np.int64)
        lo, hi = bvh.bounds_min[0].astype(np.float64), bvh.bounds_max[0].astype(np.float64)
        self.dilation = float(config.box_dilation * np.linalg.norm(hi - lo))
        self._tree: CutTree | None = None
        self._compact_to_full: np.ndarray | None = None

    @property
    def node_count(self) -> int:
        return int(self.in_cut.sum())

    @property
    def lod_count(self) -> int:
        return len(self.targets)

    def frontier(self) -> np.ndarray:
        """Full-BVH ids of the leaves of the finest cut."""
        return self._frontier

    def error(self, nodes: np.ndarray, step: int) -> np.ndarray:
        """e = sum of losses / sqrt(samples * iterations alive); nodes never sampled get +inf."""
        alive = np.maximum(1, step - self.born[nodes])
        denom = np.sqrt(self.samples[nodes] * alive)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.samples[nodes] > 0, self.loss_sum[nodes] / np.maximum(denom, 1e-30), np.inf)

    def record(self, nodes: np.ndarray, losses: np.ndarray) -> None:
        np.add.at(self.loss_sum, nodes, losses)
        np.add.at(self.samples, nodes, 1.0)

    def split(self, count: int, step: int) -> int:
        """Split up to ``count`` splittable frontier nodes of largest error, honouring the LoD thresholds (a LoD
        is frozen as soon as its node count is reached). Returns the number of splits made."""
        done = 0
        while done < count:
            if self.current_lod < self.lod_count - 1 and self.node_count >= self.targets[self.current_lod]:
                self.current_lod += 1
            budget = (self.targets[self.current_lod] - self.node_count) // 2
            if budget <= 0:
                break
            frontier = self._frontier
            splittable = frontier[self.bvh.left[frontier] >= 0]
            if len(splittable) == 0:
                break
            k = min(count - done, budget, len(splittable))
            err = self.error(splittable, step)
            chosen = splittable[np.argsort(-err, kind="stable")[:k]]
            kids = np.concatenate([self.bvh.left[chosen], self.bvh.right[chosen]]).astype(np.int64)
            self.in_cut[kids] = True
            self.node_lod[kids] = self.current_lod
            self.born[kids] = step
            keep = np.ones(len(frontier), bool)
            keep[np.isin(frontier, chosen)] = False
            self._frontier = np.concatenate([frontier[keep], kids])
            done += k
            self._tree = None
        if self.current_lod < self.lod_count - 1 and self.node_count >= self.targets[self.current_lod]:
            self.current_lod += 1
        return done

    def finish(self) -> None:
        """After splitting: every LoD is learnt from now on (a LoD whose target could not be reached because the
        full BVH ran out of nodes simply equals the previous one)."""
        self.current_lod = self.lod_count - 1

    def tree(self) -> tuple[CutTree, np.ndarray]:
        """The cut as a runtime :class:`CutTree` (breadth-first, children consecutive) and compact -> full ids."""
        if self._tree is None:
            bvh = self.bvh
            order = [np.array([0], np.int64)]
            frontier = order[0]
            while len(frontier):
                left = bvh.left[frontier].astype(np.int64)
                inner = frontier[(left >= 0) & self.in_cut[np.maximum(left, 0)]]
                frontier = np.stack([bvh.left[inner], bvh.right[inner]], axis=1).reshape(-1).astype(np.int64)
                if len(frontier):
                    order.append(frontier)
            full_ids = np.concatenate(order)
            compact = np.full(bvh.node_count, -1, np.int64)
            compact[full_ids] = np.arange(len(full_ids))
            left = bvh.left[full_ids].astype(np.int64)
            has = (left >= 0) & self.in_cut[np.maximum(left, 0)]
            child = np.where(has, compact[np.maximum(left, 0)], 0)
            # Rounded outward so the float32 boxes still contain their triangles after dilation.
            bmin = np.nextafter((bvh.bounds_min[full_ids] - self.dilation).astype(np.float32), np.float32(-np.inf))
            bmax = np.nextafter((bvh.bounds_max[full_ids] + self.dilation).astype(np.float32), np.float32(np.inf))
            self._tree = CutTree(bmin, bmax, child.astype(np.int64), self.node_lod[full_ids].astype(np.int64))
            self._compact_to_full = full_ids
        assert self._compact_to_full is not None  # set together with _tree
        return self._tree, self._compact_to_full

    def node_records(self) -> np.ndarray:
        """The cut in the bundle's NODE layout."""
        tree, _ = self.tree()
        rec = np.zeros(tree.node_count, fmt.NODE_DTYPE)
        rec["bmin"], rec["bmax"] = tree.bmin, tree.bmax
        rec["child"] = tree.child.astype(np.uint32)
        rec["lod"] = tree.lod.astype(np.uint8)
        return rec
