"""The file types an upload may be, by extension: the asset formats the importer reads, and .zip of a folder."""

from __future__ import annotations

TRIMESH_FORMATS = ("gltf", "glb", "obj", "ply", "stl")
"""Formats read through trimesh."""
USD_FORMATS = ("usda", "usdc", "usd", "usdz")
"""Formats read through usd-core."""
FORMATS = TRIMESH_FORMATS + USD_FORMATS
"""Every importable format, named by its extension (lower case, no dot)."""
ASSET_EXTENSIONS: frozenset[str] = frozenset(FORMATS)
"""Extensions (lower case, no dot) of the files an upload may be, or a .zip may be rooted at."""
ARCHIVE_EXTENSION = "zip"
USD_LAYER_EXTENSIONS = frozenset({"usd", "usda", "usdc"})


def extension(name: str) -> str:
    """Lower-case text after the last dot of the last component ('' when none); '.glb' alone counts as glb."""
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    return base.rpartition(".")[2].lower() if "." in base else ""


def extension_text(ext: str) -> str:
    return f"the extension .{ext}" if ext else "a name without an extension"


def asset_types() -> str:
    return ", ".join("." + f for f in FORMATS)
