"""The preview of a bundle: the surface points it answers to rays from the six axis directions (no bpy here).

Rays are traced with the SDK's ``NeuralBVH.closest_hit`` on a regular grid over each face of the bundle's root box,
so the points show what the network learnt (its hits, shading normals and albedo), not the exported mesh."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)

Y_UP_TO_Z_UP = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64)
"""Blender's glTF exporter writes +Y up (Blender x, y, z -> glTF x, z, -y): the preview object's matrix undoes it."""


def bundle_to_blender(export_format: str) -> np.ndarray:
    """The 4x4 matrix from the bundle's frame (the exported file's) to Blender's world: glTF is Y-up; the add-on
    writes USD Z-up, as Blender's scene is (its exporter's convert_orientation off)."""
    return Y_UP_TO_Z_UP.copy() if export_format == "GLTF" else np.eye(4)


@dataclass
class PreviewPoints:
    points: np.ndarray
    """(N, 3) float32 hit positions in the bundle's frame."""
    normals: np.ndarray
    """(N, 3) float32 unit shading normals."""
    albedo: np.ndarray
    """(N, 3) float32 linear albedo."""
    spacing: float
    """The grid's step: a point radius that closes the gaps between neighbours."""
    rays: int


def face_rays(bmin: np.ndarray, bmax: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A ``resolution`` x ``resolution`` grid of parallel rays into the box from outside each of its six faces."""
    lo, hi = np.asarray(bmin, np.float64), np.asarray(bmax, np.float64)
    pad = 0.02 * float(np.linalg.norm(hi - lo)) + 1e-6
    lo, hi = lo - pad, hi + pad
    spacing = float((hi - lo).max()) / resolution
    origins, directions = [], []
    u = (np.arange(resolution) + 0.5) / resolution
    for d in DIRECTIONS:
        axis = int(np.flatnonzero(d)[0])
        a, b = [k for k in range(3) if k != axis]
        ga, gb = np.meshgrid(lo[a] + u * (hi[a] - lo[a]), lo[b] + u * (hi[b] - lo[b]), indexing="ij")
        o = np.empty((ga.size, 3))
        o[:, a], o[:, b] = ga.ravel(), gb.ravel()
        o[:, axis] = lo[axis] if d[axis] > 0 else hi[axis]
        origins.append(o)
        directions.append(np.broadcast_to(d, o.shape))
    return np.concatenate(origins), np.concatenate(directions), spacing


def trace_preview(bundle_path: str | os.PathLike, resolution: int = 64, lod: int | None = None) -> PreviewPoints:
    """Trace the bundle at ``bundle_path`` (finest cut unless ``lod``) and keep the hits."""
    from nbvh.client.query.runtime import NeuralBVH

    nbvh = NeuralBVH.open(bundle_path)
    bmin, bmax = nbvh.tree.bmin[0], nbvh.tree.bmax[0]
    origins, directions, spacing = face_rays(bmin, bmax, resolution)
    result = nbvh.closest_hit(origins, directions, lod=lod)
    hit = result.hit
    points = origins[hit] + result.t[hit, None].astype(np.float64) * directions[hit]
    return PreviewPoints(
        points.astype(np.float32),
        result.normal[hit].astype(np.float32),
        np.clip(result.albedo[hit], 0, 1).astype(np.float32),
        spacing,
        len(origins),
    )
