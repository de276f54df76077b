"""The engine's one in-memory asset representation: a world-space triangle scene.

Every importer (glTF/OBJ/PLY/STL through trimesh, USD through usd-core) produces a :class:`TriangleScene`;
everything downstream (oracle, BVH, training, size accounting) reads only this.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Texture:
    """A decoded base-colour texture."""

    name: str
    """Where it came from (file path inside the asset, or an embedded image's name)."""
    pixels: np.ndarray
    """(H, W, 3) float32 linear RGB in [0, 1] (sRGB already decoded). Row 0 is the TOP of the image, so a
    texture coordinate (u, v) samples pixel (x = u * W - 0.5, y = (1 - v) * H - 0.5)."""
    wrap: str = "repeat"
    """Wrap mode for coordinates outside [0, 1]: "repeat" or "clamp"."""

    @property
    def nbytes_decoded(self) -> int:
        """In-memory bytes as the paper counts them: 8-bit RGBA decoded texels."""
        h, w = self.pixels.shape[:2]
        return int(h * w * 4)


@dataclass
class Material:
    """Where a triangle's albedo comes from: ``base_color * texture(uv) * vertex_color``."""

    name: str
    base_color: np.ndarray = field(default_factory=lambda: np.full(3, 0.8, np.float32))
    """(3,) float32 linear RGB factor (glTF baseColorFactor, USD diffuseColor, or the fallback colour)."""
    texture: int | None = None
    """Index into :attr:`TriangleScene.textures`, or None for a constant colour."""


@dataclass
class TriangleScene:
    """A flattened, world-space, triangulated asset.

    Vertices are unique (position, normal, uv, colour) combinations, as in glTF: seams are split.
    """

    positions: np.ndarray
    """(V, 3) float32 world-space positions."""
    triangles: np.ndarray
    """(T, 3) int32 vertex indices, counter-clockwise front faces (left-handed sources already flipped)."""
    normals: np.ndarray
    """(V, 3) float32 unit shading normals (computed, area-weighted, where the source has none)."""
    material_ids: np.ndarray
    """(T,) int32 index into :attr:`materials` for every triangle."""
    materials: list[Material]
    textures: list[Texture] = field(default_factory=list)
    uvs: np.ndarray | None = None
    """(V, 2) float32 texture coordinates (glTF convention: v up, origin bottom-left), or None."""
    vertex_colors: np.ndarray | None = None
    """(V, 3) float32 linear RGB multiplied into the albedo (USD displayColor, PLY/OBJ colours), or None."""

    @property
    def triangle_count(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def vertex_count(self) -> int:
        return int(self.positions.shape[0])

    def referenced_positions(self) -> np.ndarray:
        """(U, 3) the positions the triangles use (all of them when there are no triangles)."""
        return self.positions[np.unique(self.triangles)] if self.triangle_count else self.positions

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of the referenced vertices, (3,) min and (3,) max, float64."""
        used = self.referenced_positions()
        return used.min(axis=0).astype(np.float64), used.max(axis=0).astype(np.float64)

    def validate(self) -> None:
        """Raise ValueError when the arrays are inconsistent (shapes, index ranges, non-finite values)."""
        v = self.vertex_count
        if self.positions.ndim != 2 or self.positions.shape[1] != 3:
            raise ValueError(f"positions must be (V, 3), got {self.positions.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"triangles must be (T, 3), got {self.triangles.shape}")
        if self.normals.shape != self.positions.shape:
            raise ValueError(f"normals {self.normals.shape} do not match positions {self.positions.shape}")
        if self.triangle_count and (self.triangles.min() < 0 or self.triangles.max() >= v):
            raise ValueError("triangle indices out of range")
        if self.material_ids.shape != (self.triangle_count,):
            raise ValueError("material_ids must have one entry per triangle")
        if self.triangle_count and (self.material_ids.min() < 0 or self.material_ids.max() >= len(self.materials)):
            raise ValueError("material_ids out of range")
        if not np.isfinite(self.positions).all():
            raise ValueError("positions contain NaN or inf")
        if self.uvs is not None and self.uvs.shape != (v, 2):
            raise ValueError(f"uvs must be (V, 2), got {self.uvs.shape}")
        if self.vertex_colors is not None and self.vertex_colors.shape != (v, 3):
            raise ValueError(f"vertex_colors must be (V, 3), got {self.vertex_colors.shape}")
        for m in self.materials:
            if m.texture is not None and not 0 <= m.texture < len(self.textures):
                raise ValueError(f"material {m.name!r} references missing texture {m.texture}")

    def in_memory_bytes(self, full_bvh_nodes: int) -> int:
        """The paper's size of the original: 12 B per position and normal, 8 B per UV, 12 B per triangle,
        decoded textures, 32 B per node of the full BVH."""
        v = self.vertex_count
        total = 12 * v + 12 * v + 12 * self.triangle_count + 32 * full_bvh_nodes
        if self.uvs is not None:
            total += 8 * v
        total += sum(t.nbytes_decoded for t in self.textures)
        return int(total)

    def constant_albedo(self) -> np.ndarray | None:
        """The one linear RGB albedo of every triangle when there is one (the materials the triangles use share
        one base colour, none is textured, no vertex colours), else None. Untextured scans are the common case;
        the bundle then stores the colour exactly instead of relying on the network's albedo head."""
        if self.triangle_count == 0 or self.vertex_colors is not None or not self.materials:
            return None
        used = [self.materials[i] for i in np.unique(self.material_ids)]
        if any(m.texture is not None for m in used):
            return None
        colors = np.array([np.asarray(m.base_color, np.float32) for m in used])
        if not np.all(colors == colors[0]) or not np.isfinite(colors[0]).all():
            return None
        return np.clip(colors[0], 0.0, 1.0).astype(np.float32)
