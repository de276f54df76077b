"""What an import found, as a JSON-serialisable record (shown to users and stored beside the trained model)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

MAX_WARNINGS = 200
"""Beyond this many distinct warnings the log only counts; a broken asset can otherwise emit one per prim."""


@dataclass
class ImportReport:
    """Summary of one import. Counts describe the flattened :class:`TriangleScene` that was produced."""

    source: str
    """The entry file, as given (absolute path)."""
    format: str
    """One of "gltf", "glb", "obj", "ply", "stl", "usda", "usdc", "usd", "usdz" (from the file extension)."""
    triangles: int = 0
    vertices: int = 0
    degenerate_triangles: int = 0
    """Zero-area triangles (repeated or collinear corners) dropped from the scene; not counted in ``triangles``."""
    meshes: int = 0
    """Distinct source meshes (a glTF primitive / trimesh geometry; a USD mesh prim, each prototype once)."""
    instances: int = 0
    """Placed mesh instances in the flattened scene (>= meshes when geometry is instanced)."""
    meters_per_unit: float = 1.0
    """Scene units in meters (USD metersPerUnit; glTF is meters by spec; OBJ/PLY/STL carry none, 1.0 assumed)."""
    up_axis: str = "Y"
    """"Y" or "Z" (USD upAxis; glTF is Y-up by spec; OBJ/PLY/STL assumed Y). The scene is not re-oriented."""
    warnings: list[str] = field(default_factory=list)
    textures: list[str] = field(default_factory=list)
    """Textures decoded into the scene (file path inside the asset, or an embedded image's label)."""
    missing_textures: list[str] = field(default_factory=list)
    """Referenced textures that could not be found or decoded; their materials use a constant colour instead."""
    subdivision_cages: list[str] = field(default_factory=list)
    """USD prim paths of subdivision surfaces imported as their control cage: ``--subdivision cage``, or where
    they could not be refined (a warning says why)."""
    subdivided: list[dict[str, Any]] = field(default_factory=list)
    """USD subdivision surfaces refined with OpenSubdiv: ``{"prim": path, "scheme": "catmullClark" | "loop" |
    "bilinear", "level": the uniform refinement level the tolerance chose}``."""
    skipped_prims: list[str] = field(default_factory=list)
    """USD prim paths pruned from the scene: invisible, or purpose guide/proxy (their subtrees are skipped too)."""
    variant_sets: list[dict[str, Any]] = field(default_factory=list)
    """Every variant set the import saw, after the requested selections: ``{"prim": USD prim path ("" for a
    glTF's KHR_materials_variants), "set": name, "selection": the variant imported ("" when none is selected),
    "variants": [every variant's name]}``."""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of builtins, ready for ``json.dumps``."""
        d = asdict(self)
        for k in ("triangles", "vertices", "degenerate_triangles", "meshes", "instances"):
            d[k] = int(d[k])
        d["meters_per_unit"] = float(d["meters_per_unit"])
        return d


class WarningLog:
    """Collects import warnings, dropping exact duplicates and capping the list at :data:`MAX_WARNINGS`."""

    def __init__(self) -> None:
        self._items: list[str] = []
        self._seen: set[str] = set()
        self._dropped = 0

    def warn(self, message: str) -> None:
        if message in self._seen:
            return
        if len(self._items) >= MAX_WARNINGS:
            self._dropped += 1
            return
        self._seen.add(message)
        self._items.append(message)

    def as_list(self) -> list[str]:
        out = list(self._items)
        if self._dropped:
            out.append(f"... and {self._dropped} more warnings")
        return out
