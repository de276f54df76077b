"""Accuracy of a bundle against the original asset on held-out rays from the training distribution."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbvh.client.query import NeuralBVH
from nbvh.proto.manifest import Accuracy
from nbvh.worker.engine.sampling import random_rays
from nbvh.worker.oracle import EmbreeOracle

HELD_OUT_SEED_OFFSET = 1_000_003
"""Held-out rays use a seed far from the training sampler's, so no training ray is reused."""


@dataclass
class AccuracyReport:
    rays: int
    lod: int
    hit_agreement: float
    depth_error_rel_diag: float
    normal_error_deg: float
    albedo_mae: float
    both_hit: int

    def to_proto(self) -> Accuracy:
        return Accuracy(
            rays=self.rays,
            hit_agreement=self.hit_agreement,
            depth_error_rel_diag=self.depth_error_rel_diag,
            normal_error_deg=self.normal_error_deg,
            albedo_mae=self.albedo_mae,
            lod=self.lod,
        )


def held_out_rays(bounds: tuple[np.ndarray, np.ndarray], n: int, box_scale: float, seed: int):
    rng = np.random.default_rng(seed + HELD_OUT_SEED_OFFSET)
    return random_rays(rng, n, np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64), box_scale)


def compare(
    runtime: NeuralBVH,
    oracle: EmbreeOracle,
    origins: np.ndarray,
    directions: np.ndarray,
    diag: float,
    lod: int | None = None,
) -> AccuracyReport:
    """Closest-hit queries through the bundle vs Embree on the original triangles."""
    ref = oracle.closest_hit(origins.astype(np.float32), directions.astype(np.float32))
    got = runtime.closest_hit(origins, directions, lod=lod)
    return compare_hits(ref, got, diag, runtime.lod_count - 1 if lod is None else lod)


def compare_hits(ref, got, diag: float, lod: int = 0) -> AccuracyReport:
    """Agreement of two answers to the same rays (anything with hit, t, normal, albedo arrays)."""
    both = ref.hit & got.hit
    depth = float(np.mean(np.abs(got.t[both] - ref.t[both])) / diag) if both.any() else float("nan")
    cos = np.clip(np.sum(got.normal[both] * ref.normal[both], axis=1), -1, 1)
    normal = float(np.degrees(np.arccos(cos)).mean()) if both.any() else float("nan")
    albedo = float(np.abs(got.albedo[both] - ref.albedo[both]).mean()) if both.any() else float("nan")
    return AccuracyReport(len(ref.hit), lod, float(np.mean(ref.hit == got.hit)), depth, normal, albedo, int(both.sum()))
