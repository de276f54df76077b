"""Geometric sanity of an assembled scene, before anything trains on it: magnitudes float32 ray arithmetic can
carry, a surface with area, and the zero-area triangles that carry nothing dropped and counted."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

MAX_COORDINATE = 1e18
"""Largest accepted |coordinate|. Ray-box and ray-triangle tests square differences of coordinates and sum three
of them; past ~1.8e19 those overflow float32 (3.4e38) and every query degenerates to inf/NaN."""

CHECK_CHUNK = 1 << 18
"""Triangles whose areas are computed at once (float64 temporaries of about 100 bytes each)."""


@dataclass(frozen=True)
class Degenerates:
    """What the checks found on an acceptable scene."""

    keep: np.ndarray
    """(T,) bool: the triangles with non-zero area."""

    @property
    def dropped(self) -> int:
        return int(self.keep.size - np.count_nonzero(self.keep))


def check_geometry(positions: np.ndarray, triangles: np.ndarray, *, source: str) -> Degenerates:
    """Raise ``coordinate_range`` or ``degenerate`` for a scene nothing sensible can be trained on; otherwise say
    which triangles have zero area (repeated or collinear corners: they can never be hit)."""
    # In chunks, and the used vertices as a mask rather than np.unique: a scene of tens of millions of triangles
    # (a few kB of nested instancers can be one) must not need several times its own size in temporaries here.
    used_mask = np.zeros(positions.shape[0], bool)
    used_mask[triangles.reshape(-1)] = True
    used = positions[used_mask]
    biggest = float(np.abs(used).max()) if used.size else 0.0
    if biggest > MAX_COORDINATE:
        raise AssetError(
            errors.COORDINATE_RANGE,
            f"{source}: a vertex coordinate has magnitude {biggest:.3g}, beyond {MAX_COORDINATE:.0e}, where float32 "
            "ray arithmetic overflows; rescale the asset (or fix its units)",
            source=source,
        )
    keep = np.empty(triangles.shape[0], bool)
    for start in range(0, triangles.shape[0], CHECK_CHUNK):
        tri = triangles[start : start + CHECK_CHUNK]
        a, b, c = (positions[tri[:, k]].astype(np.float64) for k in range(3))
        twice_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        keep[start : start + CHECK_CHUNK] = twice_area > 0.0
    if not keep.any():
        extent = float(np.ptp(used, axis=0).max()) if used.size else 0.0
        what = (
            "all its vertices lie at one point"
            if extent == 0.0
            else f"all {triangles.shape[0]} of its triangles have zero area (repeated or collinear corners)"
        )
        raise AssetError(errors.DEGENERATE, f"{source}: no surface to learn: {what}", source=source)
    return Degenerates(keep)
