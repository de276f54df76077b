"""Fan triangulation of polygon meshes given as (faceVertexCounts, faceVertexIndices), fully vectorised."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Triangulation:
    """Triangles expressed as *corner* ids (positions in the faceVertexIndices array), so that per-corner
    (faceVarying) data can be looked up directly and point ids are ``face_vertex_indices[corners]``."""

    corners: np.ndarray
    """(T, 3) int64 corner ids."""
    faces: np.ndarray
    """(T,) int64 source face of every triangle (for uniform primvars and GeomSubsets)."""
    degenerate_faces: int = 0
    """Faces with fewer than 3 vertices, dropped."""
    hole_faces: int = 0
    """Faces listed in holeIndices, dropped."""


def fan_triangulate(counts: np.ndarray, *, holes: np.ndarray | None = None, flip: bool = False) -> Triangulation:
    """Triangulate every face (v0, v1, ..., vn-1) as the fan (v0, vk, vk+1), k = 1 .. n-2.

    A fan is exact for convex polygons and is what USD's own triangulation (and Hydra) does for n-gons, so the
    triangle count is sum(n - 2). ``holes`` are face ids to skip; ``flip`` reverses the winding (USD
    ``orientation = "leftHanded"``), turning (v0, vk, vk+1) into (v0, vk+1, vk).
    """
    counts = np.asarray(counts, dtype=np.int64).reshape(-1)
    offsets = np.cumsum(counts) - counts  # first corner of every face
    keep = counts >= 3
    degenerate = int((~keep).sum())
    hole_count = 0
    if holes is not None and len(holes):
        holes = np.asarray(holes, dtype=np.int64).reshape(-1)
        holes = holes[(holes >= 0) & (holes < counts.size)]
        hole_mask = np.zeros(counts.size, dtype=bool)
        hole_mask[holes] = True
        hole_count = int((hole_mask & keep).sum())
        keep &= ~hole_mask
    face_ids = np.nonzero(keep)[0]
    per_face = counts[face_ids] - 2
    faces = np.repeat(face_ids, per_face)
    # k runs 1 .. n-2 inside every face: global triangle index minus the first triangle index of its face.
    first_tri = np.cumsum(per_face) - per_face
    k = np.arange(faces.size, dtype=np.int64) - np.repeat(first_tri, per_face) + 1
    a = offsets[faces]
    b, c = a + k, a + k + 1
    corners = np.stack([a, c, b] if flip else [a, b, c], axis=1)
    return Triangulation(corners=corners, faces=faces, degenerate_faces=degenerate, hole_faces=hole_count)
