"""Vertex normals: area-weighted computation, normalisation with fallbacks, and transforming by a matrix."""

from __future__ import annotations

import numpy as np

_EPS = 1e-20


def face_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3) unnormalised face normals; their length is twice the triangle area (counter-clockwise = front)."""
    p = positions[triangles]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def area_weighted_vertex_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals: the area-weighted mean of the adjacent faces' normals.

    Summing the raw cross products weights every face by its area, so slivers barely matter. bincount per
    component is an order of magnitude faster than np.add.at. Vertices on no (non-degenerate) face get +Z.
    """
    v = positions.shape[0]
    fn = face_normals(positions, triangles)
    idx = triangles.reshape(-1)
    acc = np.empty((v, 3), dtype=np.float64)
    for axis in range(3):
        acc[:, axis] = np.bincount(idx, weights=np.repeat(fn[:, axis], 3), minlength=v)
    return normalize(acc)


def normalize(normals: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    """Unit-length rows. Zero-length or non-finite rows take the matching ``fallback`` row (already unit), or +Z."""
    n = np.asarray(normals, dtype=np.float64)
    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    bad = ~np.isfinite(length) | (length < _EPS)
    out = n / np.where(bad, 1.0, length)[:, None]
    if bad.any():
        if fallback is not None:
            out[bad] = fallback[bad]
        else:
            out[bad] = (0.0, 0.0, 1.0)
        still_bad = ~np.isfinite(out).all(axis=1) | (np.abs(out).sum(axis=1) < _EPS)
        out[still_bad] = (0.0, 0.0, 1.0)
    return out


def normal_matrices(linear: np.ndarray) -> np.ndarray:
    """Matrices that carry normals through row-vector linear maps ``p' = p @ A`` (A: (..., 3, 3)).

    The exact map is ``n' = n @ inv(A).T``. The cofactor matrix ``det(A) * inv(A).T`` is the same up to a
    positive factor once multiplied by sign(det), and unlike the inverse it exists for singular A (a
    zero-scale instance), so it never produces NaN; the result is renormalised anyway.
    """
    a = np.asarray(linear, dtype=np.float64)
    r0, r1, r2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    cof = np.stack([np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)], axis=-2)
    det = np.einsum("...i,...i->...", r0, cof[..., 0, :])
    sign = np.where(det < 0, -1.0, 1.0)
    return cof * sign[..., None, None]
