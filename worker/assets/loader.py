"""The import entry point: pick the importer by extension, confine it to the asset root, flatten, report."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

from nbvh.proto.variants import GLTF_VARIANT_SET
from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError
from nbvh.worker.intake.formats import FORMATS, TRIMESH_FORMATS, USD_FORMATS

from .finalize import assemble
from .limits import ImportLimits
from .materials import MaterialTable
from .mesh_part import ImportedParts
from .options import ImportOptions
from .paths import ENTRY, AssetRoot, check_file_size
from .report import ImportReport, WarningLog
from .scene import TriangleScene

PathLike = Union[str, "os.PathLike[str]"]


@dataclass
class ImportedAsset:
    """A flattened scene and the report describing how it was obtained."""

    scene: TriangleScene
    report: ImportReport

    def summary(self) -> dict[str, Any]:
        """The report plus the scene's bounds and in-memory bytes (without a BVH): what ``inspect-asset --json``
        prints and a dry-run job reports, JSON-serialisable."""
        return {
            **self.report.to_dict(),
            "bounds": [b.tolist() for b in self.scene.bounds()],
            "bytes": self.scene.in_memory_bytes(0),
        }


def detect_format(path: PathLike) -> str:
    """The format name for ``path``'s extension, or raise ``unsupported_format``."""
    ext = Path(os.fspath(path)).suffix.lower().lstrip(".")
    if ext not in FORMATS:
        raise AssetError(
            errors.UNSUPPORTED_FORMAT,
            f"{os.fspath(path)}: unsupported file type {('.' + ext) if ext else '(no extension)'}; "
            f"supported: {', '.join('.' + f for f in FORMATS)}",
            source=os.fspath(path),
        )
    return ext


@dataclass
class RawImport:
    """An import before it is flattened: the placed parts and the tables they index (:func:`read_parts`)."""

    entry: Path
    """The entry file (absolute)."""
    format: str
    parts: ImportedParts
    table: MaterialTable
    limits: ImportLimits
    log: WarningLog

    def flatten(self) -> ImportedAsset:
        """The world-space scene of every placement and its report (what :func:`load_asset` returns)."""
        scene, degenerate = assemble(self.parts.instances, self.table, self.limits, self.log, source=str(self.entry))
        textures = [t.name for t in scene.textures]
        return ImportedAsset(scene, self.report(scene.triangle_count, scene.vertex_count, degenerate, textures))

    def report(self, triangles: int, vertices: int, degenerate: int, textures: list[str]) -> ImportReport:
        """The import report of the scene these placements make (its counts, and the textures it decoded)."""
        parts = self.parts
        return ImportReport(
            source=str(self.entry),
            format=self.format,
            triangles=triangles,
            vertices=vertices,
            degenerate_triangles=degenerate,
            meshes=parts.meshes,
            instances=sum(i.count for i in parts.instances if i.part.triangle_count),
            meters_per_unit=float(parts.meters_per_unit),
            up_axis=parts.up_axis,
            warnings=self.log.as_list(),
            textures=textures,
            missing_textures=list(self.table.missing_textures),
            subdivision_cages=list(parts.subdivision_cages),
            subdivided=list(parts.subdivided),
            skipped_prims=list(parts.skipped_prims),
            variant_sets=list(parts.variant_sets),
        )


def load_asset(
    path: PathLike,
    *,
    asset_root: PathLike | None = None,
    limits: ImportLimits | None = None,
    options: ImportOptions | None = None,
) -> ImportedAsset:
    """Import a 3D asset file as a world-space triangle scene.

    ``asset_root`` (default: the folder containing ``path``) bounds every file the import may read: the entry
    file, glTF buffers and images, MTL files and textures, USD layers (sublayers, references, payloads) and
    textures. Anything resolving outside it, symlinks included, raises ``AssetError(code="outside_reference")``.
    Missing textures are not errors: the report lists them and their materials fall back to a constant colour.
    Every other failure raises :class:`AssetError` with a specific ``code``. ``options`` chooses what is read
    (variant selections).
    """
    return read_parts(path, asset_root=asset_root, limits=limits, options=options).flatten()


def read_parts(
    path: PathLike,
    *,
    asset_root: PathLike | None = None,
    limits: ImportLimits | None = None,
    options: ImportOptions | None = None,
) -> RawImport:
    """The import of :func:`load_asset` up to its placements, not yet flattened: what the instancing of a scene
    (:mod:`.instancing`) reads. Same arguments and errors."""
    limits = limits or ImportLimits()
    options = options or ImportOptions()
    entry = Path(os.path.abspath(os.fspath(path)))
    fmt = detect_format(entry)
    if not entry.is_file():
        raise AssetError(errors.NOT_FOUND, f"{entry}: file not found", source=str(entry))
    root = AssetRoot(asset_root if asset_root is not None else entry.parent, limits)
    root.check(entry, referrer=ENTRY, what="entry file")
    check_file_size(entry, limits)

    log = WarningLog()
    table = MaterialTable(limits, log)
    material_variant = _gltf_variant(entry, fmt, options)
    parts: ImportedParts
    if fmt == "ply":
        from .ply_import import import_ply  # plyfile: strips, any index type, the header's own layout

        parts = import_ply(entry, table, limits, log)
    elif fmt in TRIMESH_FORMATS:
        from .trimesh_import import import_trimesh

        parts = import_trimesh(entry, fmt, root, table, limits, log, material_variant=material_variant)
    else:
        from .usd_import import import_usd  # pxr is heavy to import; only pay for it when needed

        parts = import_usd(entry, fmt, root, table, limits, log, options)
    return RawImport(entry=entry, format=fmt, parts=parts, table=table, limits=limits, log=log)


def _gltf_variant(entry: Path, fmt: str, options: ImportOptions) -> str | None:
    """The KHR_materials_variants variant the choices select (the last one naming it), checking that a format
    without USD's variant sets gets no other choice."""
    if not options.variants or fmt in USD_FORMATS:
        return None
    chosen = None
    for choice in options.variants:
        if fmt in ("gltf", "glb") and choice.variant_set == GLTF_VARIANT_SET and not choice.prim_path:
            chosen = choice.variant
            continue
        if fmt in ("gltf", "glb"):
            what = f"a glTF's one variant set is {GLTF_VARIANT_SET} (select with {GLTF_VARIANT_SET}=NAME)"
        else:
            what = f"a .{fmt} file has no variant sets"
        raise AssetError(errors.UNKNOWN_VARIANT, f"{entry}: variant selection {choice}: {what}", source=str(entry))
    return chosen
