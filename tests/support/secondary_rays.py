"""What the secondary-ray tests and bench/runtime.py share: a bundle's held-out depth error in world units (what
nbvh-trace's bounce rule reads) and nbvh-trace's cosine-weighted bounce directions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nbvh.client.bundle import read_bundle


def held_out_depth_error(bundle: Path) -> float:
    """Mean |t - t_ref| of the bundle's held-out rays at the finest LoD, in world units (0 when the manifest has no
    accuracy record)."""
    manifest = read_bundle(bundle).manifest
    if not manifest.accuracy:
        return 0.0
    finest = max(manifest.accuracy, key=lambda a: a.lod)
    lo, hi = manifest.asset_bounds.min, manifest.asset_bounds.max
    diag = float(np.linalg.norm([hi.x - lo.x, hi.y - lo.y, hi.z - lo.z]))
    return float(finest.depth_error_rel_diag) * diag


def cosine_directions(rng: np.random.Generator, normals: np.ndarray) -> np.ndarray:
    """Cosine-weighted unit directions about each unit normal, as nbvh-trace samples them."""
    r1, r2 = rng.random(len(normals)), rng.random(len(normals))
    phi, sr = 2 * np.pi * r1, np.sqrt(r2)
    helper = np.where(np.abs(normals[:, :1]) > 0.5, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    t = np.cross(normals, helper)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(normals, t)
    return t * (np.cos(phi) * sr)[:, None] + b * (np.sin(phi) * sr)[:, None] + normals * np.sqrt(1 - r2)[:, None]
