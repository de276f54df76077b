"""Training samples: rays from the training distribution, the first cut leaf each one enters, and the ground
truth of the WHOLE asset inside that leaf's chord."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from nbvh.client.query.traversal import CutTree
from nbvh.worker.engine.first_leaf import _first_leaf_cpu, first_leaf
from nbvh.worker.oracle import EmbreeOracle


@dataclass
class SegmentBatch:
    entry: np.ndarray
    """(B, 3) float32 chord entry points (world space)."""
    exit: np.ndarray
    """(B, 3) float32 chord exit points."""
    visibility: np.ndarray
    """(B,) float32 1 when the chord hits the asset."""
    depth: np.ndarray
    """(B,) float32 (t_hit - t_enter) / (length + eps), 0 where no hit."""
    normal01: np.ndarray
    """(B, 3) float32 shading normal mapped to (n + 1) / 2."""
    albedo: np.ndarray
    """(B, 3) float32 linear albedo."""
    nodes: np.ndarray
    """(B,) int64 compact cut-node index of each segment's leaf."""
    lods: np.ndarray
    """(B,) int64 LoD each sample was drawn for."""
    rays_drawn: int = 0
    """Rays generated to fill the batch (acceptance statistics)."""


def random_rays(
    rng: np.random.Generator,
    n: int,
    lo: np.ndarray,
    hi: np.ndarray,
    box_scale: float,
    outside_fraction: float = 0.0,
    outside_distance: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Origins uniform in the box scaled by ``box_scale`` about its centre, directions uniform on the sphere; or,
    for ``outside_fraction`` of the rays, origins uniform on a sphere of ``outside_distance`` bounding-sphere
    radii aimed at a point uniform in the box (camera-like, outside-in)."""
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * box_scale
    origins = centre + (rng.random((n, 3)) * 2 - 1) * half
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True).clip(1e-12)
    if outside_fraction > 0:
        out = rng.random(n) < outside_fraction
        k = int(out.sum())
        s = rng.normal(size=(k, 3))
        s /= np.linalg.norm(s, axis=1, keepdims=True).clip(1e-12)
        origins[out] = centre + outside_distance * float(np.linalg.norm((hi - lo) / 2)) * s
        target = centre + (rng.random((k, 3)) * 2 - 1) * (hi - lo) / 2
        aim = target - origins[out]
        d[out] = aim / np.linalg.norm(aim, axis=1, keepdims=True).clip(1e-12)
    return origins, d


def chord_ground_truth(
    oracle: EmbreeOracle, entry: np.ndarray, exit_: np.ndarray, depth_epsilon: float
) -> tuple[np.ndarray, ...]:
    """Targets for chords: first hit of the whole asset between entry and exit."""
    seg = exit_ - entry
    length = np.linalg.norm(seg, axis=1)
    d = seg / np.maximum(length, 1e-30)[:, None]
    hits = oracle.closest_hit(
        entry.astype(np.float32),
        d.astype(np.float32),
        tnear=np.zeros(len(entry), np.float32),
        tfar=length.astype(np.float32),
    )
    vis = hits.hit.astype(np.float32)
    depth = np.where(hits.hit, hits.t / (length + depth_epsilon), 0.0).astype(np.float32)
    normal01 = np.where(hits.hit[:, None], (hits.normal + 1) * 0.5, 0.5).astype(np.float32)
    albedo = np.where(hits.hit[:, None], hits.albedo, 0.0).astype(np.float32)
    return vis, depth.clip(0, 1), normal01, albedo


class SegmentSampler:
    """Draws batches of leaf segments with per-node survival (importance) sampling.

    With the native kernels (the normal build) ray generation, first-leaf traversal and the survival test run in
    one multi-threaded pass that returns only the kept segments, from a counter-based random stream (any ray can
    be regenerated from the seed and its index, whatever the thread count). Without them, the numpy reference
    draws from the same distribution with numpy's generator (different rays, same statistics)."""

    def __init__(
        self,
        oracle: EmbreeOracle,
        bounds: tuple[np.ndarray, np.ndarray],
        box_scale: float,
        depth_epsilon: float,
        seed: int,
        native: bool = True,
        threads: int = 0,
        outside_fraction: float = 0.0,
        outside_distance: float = 2.0,
    ) -> None:
        self.oracle = oracle
        self.lo, self.hi = (np.asarray(b, np.float64) for b in bounds)
        self.box_scale = box_scale
        self.depth_epsilon = depth_epsilon
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self.native = native and _first_leaf_cpu is not None
        """Use the fused native sampler (switch off to run the numpy reference)."""
        self.threads = threads or os.cpu_count() or 1
        self.outside_fraction = float(outside_fraction)
        self.outside_distance = float(outside_distance)
        if not 0.0 <= self.outside_fraction <= 1.0:
            raise ValueError(f"outside_rays must be in [0, 1], got {outside_fraction}")
        if self.outside_fraction > 0 and not self.outside_distance > 1.0:
            raise ValueError(f"outside_ray_distance must be > 1, got {outside_distance}")
        self._next_ray = 0
        self._acceptance = 0.25

    def sample(self, tree: CutTree, max_lod: int, survival: np.ndarray, batch: int) -> SegmentBatch:
        """``survival[i]`` is the keep probability of a sample landing in compact node i."""
        if self.native:
            entry, exit_, nodes, lods, _rays, drawn, self._next_ray, self._acceptance = _first_leaf_cpu.draw_segments(
                tree.bmin,
                tree.bmax,
                tree.child,
                tree.lod,
                np.ascontiguousarray(survival, np.float64),
                self.lo,
                self.hi,
                float(self.box_scale),
                int(max_lod),
                int(batch),
                self.seed,
                self._next_ray,
                float(self._acceptance),
                self.threads,
                self.outside_fraction,
                self.outside_distance,
            )
        else:
            entry, exit_, nodes, lods, drawn = self._sample_reference(tree, max_lod, survival, batch)
        vis, depth, normal01, albedo = chord_ground_truth(self.oracle, entry, exit_, self.depth_epsilon)
        return SegmentBatch(
            np.asarray(entry, np.float32),
            np.asarray(exit_, np.float32),
            vis,
            depth,
            normal01,
            albedo,
            nodes,
            lods,
            int(drawn),
        )

    def _sample_reference(
        self, tree: CutTree, max_lod: int, survival: np.ndarray, batch: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        parts: list[tuple[np.ndarray, ...]] = []
        have, drawn = 0, 0
        while have < batch:
            n = int(min(4 * batch, max(1024, (batch - have) / max(self._acceptance, 0.02) * 1.1)))
            o, d = random_rays(
                self.rng, n, self.lo, self.hi, self.box_scale, self.outside_fraction, self.outside_distance
            )
            lods = self.rng.integers(0, max_lod + 1, size=n)
            leaf, t0, t1 = first_leaf(tree, o, d, lods)
            ok = leaf >= 0
            ok[ok] &= (t1[ok] - t0[ok]) > 0
            ok[ok] &= self.rng.random(int(ok.sum())) < survival[leaf[ok]]
            drawn += n
            idx = np.nonzero(ok)[0]
            parts.append((o[idx] + t0[idx, None] * d[idx], o[idx] + t1[idx, None] * d[idx], leaf[idx], lods[idx]))
            have += len(idx)
            self._acceptance = 0.8 * self._acceptance + 0.2 * (len(idx) / n)
        entry = np.concatenate([p[0] for p in parts])[:batch]
        exit_ = np.concatenate([p[1] for p in parts])[:batch]
        nodes = np.concatenate([p[2] for p in parts])[:batch]
        lods = np.concatenate([p[3] for p in parts])[:batch]
        return entry, exit_, nodes, lods, drawn
