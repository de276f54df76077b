"""Upper bounds an import enforces, so that a hostile or accidental upload fails fast instead of exhausting memory."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ImportLimits:
    """Resource limits for :func:`~nbvh.worker.assets.load_asset`. Exceeding a geometry limit (triangles,
    vertices, instances) or the size of the entry file or a geometry file raises ``AssetError("too_large")``. A
    texture over a limit (its pixels, its file's bytes, the total) is dropped instead, with a warning and an
    entry in ``missing_textures``: its material falls back to its constant colour.

    Triangle and instance limits are checked *before* instanced geometry is expanded, so a small file that
    instances a mesh millions of times is rejected without allocating the expanded arrays.
    """

    max_triangles: int = 50_000_000
    """Triangles in the flattened scene, after triangulation and instance expansion."""
    max_vertices: int = 100_000_000
    """Vertices in the flattened scene, after seam splitting and instance expansion."""
    max_instances: int = 5_000_000
    """Placed mesh instances (glTF nodes with a mesh, USD mesh prims, PointInstancer instances)."""
    max_file_bytes: int = 4 * 1024**3
    """Size of any single file read: the entry file, a USD layer, a glTF buffer, a texture."""
    max_texture_pixels: int = 16384 * 16384
    """Pixels (width x height) of a single texture, checked before the image is decoded."""
    max_total_texture_pixels: int = 1024 * 1024 * 1024
    """Pixels summed over all decoded textures (each pixel costs 12 bytes as float32 RGB)."""

    def __post_init__(self) -> None:
        for name in (
            "max_triangles",
            "max_vertices",
            "max_instances",
            "max_file_bytes",
            "max_texture_pixels",
            "max_total_texture_pixels",
        ):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"ImportLimits.{name} must be positive")
