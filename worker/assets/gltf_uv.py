"""Which texture coordinates a material's baseColorTexture samples: its ``texCoord`` set and KHR_texture_transform.

The scene keeps one UV set per vertex, used for the albedo only, so the normaliser bakes the base colour
texture's choice of set and its transform into the coordinates the primitive carries as TEXCOORD_0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

EXTENSION = "KHR_texture_transform"


@dataclass(frozen=True)
class UvChoice:
    """The UV set a base colour texture reads and the affine map applied to it (glTF UV space, v down)."""

    tex_coord: int = 0
    matrix: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """Rows of the 2x3 matrix ``translation x rotation x scale`` of the extension, or None for the identity."""

    @property
    def is_identity(self) -> bool:
        return self.tex_coord == 0 and self.matrix is None


def base_color_choice(material: Any) -> UvChoice:
    """The :class:`UvChoice` of ``material``'s baseColorTexture (identity when it has none, or for malformed
    entries: a wrong transform must not cost the texture)."""
    pbr = material.get("pbrMetallicRoughness") if isinstance(material, dict) else None
    info = pbr.get("baseColorTexture") if isinstance(pbr, dict) else None
    if not isinstance(info, dict):
        return UvChoice()
    tex_coord = info.get("texCoord", 0)
    ext = (info.get("extensions") or {}).get(EXTENSION)
    if not isinstance(ext, dict):
        return UvChoice(tex_coord=_set(tex_coord))
    tex_coord = ext.get("texCoord", tex_coord)  # the extension's texCoord overrides the textureInfo's
    try:
        ox, oy = (float(v) for v in ext.get("offset", (0.0, 0.0)))
        sx, sy = (float(v) for v in ext.get("scale", (1.0, 1.0)))
        r = float(ext.get("rotation", 0.0))
    except (TypeError, ValueError):
        return UvChoice(tex_coord=_set(tex_coord))
    if (ox, oy, sx, sy, r) == (0.0, 0.0, 1.0, 1.0, 0.0):
        return UvChoice(tex_coord=_set(tex_coord))
    c, s = math.cos(r), math.sin(r)
    # The extension's matrix: T * R * S, with R = [[cos, sin], [-sin, cos]] (rotation counter-clockwise in UV).
    matrix = ((c * sx, s * sy, ox), (-s * sx, c * sy, oy))
    return UvChoice(tex_coord=_set(tex_coord), matrix=matrix)


def apply(uv: np.ndarray, choice: UvChoice) -> np.ndarray:
    """(N, 2) glTF texture coordinates mapped through ``choice.matrix`` (float32)."""
    if choice.matrix is None:
        return uv.astype(np.float32, copy=False)
    m = np.asarray(choice.matrix, np.float64)
    return (uv.astype(np.float64) @ m[:, :2].T + m[:, 2]).astype(np.float32)


def _set(value: Any) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else 0
