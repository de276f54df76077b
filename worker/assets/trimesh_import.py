"""glTF 2.0 (.gltf/.glb), OBJ (+MTL) and STL import through trimesh (PLY has its own reader, ``ply_import``).

trimesh is asked for the raw data (``process=False``: no vertex merging, so counts match the file) and its scene
graph is flattened by hand: every graph node that carries a geometry becomes one placement of that geometry, so a
mesh instanced by several glTF nodes is converted once and appears once per node.
"""

from __future__ import annotations

import io
import logging
import os
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import trimesh
from trimesh.visual.color import ColorVisuals
from trimesh.visual.material import PBRMaterial, SimpleMaterial
from trimesh.visual.texture import TextureVisuals

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from . import gltf_extensions, gltf_header
from .limits import ImportLimits
from .materials import FALLBACK_GREY, MaterialTable
from .mesh_part import ImportedParts, MeshInstance, MeshPart, check_finite_positions, weld
from .normals import area_weighted_vertex_normals, normalize
from .paths import AssetRoot, check_file_size
from .report import WarningLog
from .textures import decode_image, srgb_to_linear

FORMATS = ("gltf", "glb", "obj", "ply", "stl")
_IMAGE_EXTS = {
    ".png",
    ".jpg",
    ".jpeg",
    ".bmp",
    ".tga",
    ".tif",
    ".tiff",
    ".gif",
    ".webp",
    ".ktx2",
    ".dds",
    ".exr",
    ".hdr",
}


@dataclass
class _ResolverState:
    """Shared by a resolver and its namespaced children: what was read, missing, or refused."""

    read: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    refused: list[AssetError] = field(default_factory=list)
    images: dict[str, Path] = field(default_factory=dict)
    """Image files trimesh asked for, by the name it used, and where they are: trimesh drops an image it cannot
    decode without a word, so the importer checks afterwards that each one became a texture or says why not."""


class _ConfinedResolver(trimesh.resolvers.Resolver):
    """A trimesh resolver that reads only files inside the asset root.

    trimesh swallows exceptions while loading optional pieces (MTL files, textures), so refusals are also
    recorded in the shared state and re-raised by the importer after trimesh returns.
    """

    def __init__(self, base_dir: Path, root: AssetRoot, referrer: str, state: _ResolverState | None = None):
        # trimesh's Resolver.__init__ only raises "use a subclass", so it is deliberately not called.
        self.base_dir = base_dir
        self.root = root
        self.referrer = referrer
        self.state = state or _ResolverState()
        self.file_name = os.path.basename(referrer)  # read by trimesh's OBJ loader to name the mesh
        self.parent = str(base_dir)

    def get(self, name: str) -> bytes:
        raw = name.strip()
        # glTF URIs are percent-encoded ("my%20texture.png"); try the literal name first.
        for candidate in dict.fromkeys([raw, urllib.parse.unquote(raw)]):
            path = self.base_dir / candidate  # an absolute candidate replaces base_dir, and is confined below
            if not self.root.contains(path):
                err = AssetError(
                    errors.OUTSIDE_REFERENCE,
                    f"{self.referrer} references {candidate!r}, which resolves to "
                    f"{os.path.realpath(path)!r}, outside the asset root {str(self.root.path)!r}",
                    source=self.referrer,
                    where=candidate,
                )
                self.state.refused.append(err)
                raise err
            if path.is_file():
                if path.suffix.lower() in _IMAGE_EXTS:
                    self.state.images[candidate] = path
                check_file_size(path, self.root.limits)
                self.state.read.append(candidate)
                return path.read_bytes()
        self.state.missing.append(raw)
        raise FileNotFoundError(raw)

    def namespaced(self, namespace: str) -> _ConfinedResolver:
        return _ConfinedResolver(self.base_dir / namespace, self.root, self.referrer, self.state)

    def keys(self) -> Iterator[str]:
        for dirpath, _, names in os.walk(self.base_dir):
            for n in names:
                full = Path(dirpath) / n
                if self.root.contains(full):
                    yield str(full.relative_to(self.base_dir))

    def write(self, name: str, data) -> None:
        raise PermissionError("asset import never writes files")


def import_trimesh(
    path: Path,
    fmt: str,
    root: AssetRoot,
    table: MaterialTable,
    limits: ImportLimits,
    log: WarningLog,
    *,
    material_variant: str | None = None,
) -> ImportedParts:
    """Load one trimesh-supported file into placements (see module docstring). ``material_variant`` picks a glTF
    KHR_materials_variants variant (see :func:`.gltf_extensions.prepare`)."""
    source = str(path)
    if fmt == "glb":
        gltf_header.check_glb(source)
    doc = gltf_header.read_gltf_json(source, fmt == "glb") if fmt in ("gltf", "glb") else None
    if fmt == "gltf" and doc is None:
        raise AssetError(errors.UNREADABLE, f"{source}: not a glTF file (not valid UTF-8 JSON)", source=source)
    # Extensions, quantized and sparse accessors trimesh cannot read are decoded first (gltf_extensions).
    prepared = gltf_extensions.prepare(path, doc, root, log, material_variant=material_variant) if doc else None
    resolver = _ConfinedResolver(path.parent, root, source)
    scene = _load(path, fmt, resolver, prepared.glb if prepared else None)
    if resolver.state.refused:
        raise resolver.state.refused[0]

    labels = gltf_header.image_labels(doc, path.name) if doc else gltf_header.GltfImages()
    for name in dict.fromkeys(resolver.state.missing):
        if Path(urllib.parse.unquote(name)).suffix.lower() in _IMAGE_EXTS:
            table.missing(name, "file not found")
        else:  # e.g. an OBJ's mtllib: the geometry still loads, with default materials
            log.warn(f"{source}: referenced file {name!r} not found; ignored")

    converter = _Converter(fmt=fmt, table=table, labels=labels, log=log, source=source)
    instances: list[MeshInstance] = []
    skipped: dict[str, int] = {}
    for node in scene.graph.nodes_geometry:
        matrix, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh):
            kind = type(geom).__name__
            skipped[kind] = skipped.get(kind, 0) + 1
            continue
        part, material_id = converter.part(str(geom_name), geom)
        # trimesh matrices are column-vector (p' = M @ p); MeshInstance uses row vectors (p' = p @ M.T).
        m = np.asarray(matrix, np.float64).T
        instances.append(
            MeshInstance(part=part, matrices=m[None], slot_materials=np.array([material_id], np.int32), path=str(node))
        )
    for kind, count in skipped.items():
        log.warn(f"{source}: skipped {count} non-mesh geometr{'y' if count == 1 else 'ies'} ({kind})")
    _report_dropped_images(resolver.state, table, limits)
    up = "Y"  # glTF is Y-up by spec; OBJ/PLY/STL carry no axis metadata and Y-up is their usual convention
    variant_sets = [prepared.variant_set] if prepared and prepared.variant_set else []
    return ImportedParts(
        instances=instances, meshes=len(converter.cache), meters_per_unit=1.0, up_axis=up, variant_sets=variant_sets
    )


def _report_dropped_images(state: _ResolverState, table: MaterialTable, limits: ImportLimits) -> None:
    """Name every image trimesh read but did not turn into a texture because it could not: over a limit or
    undecodable (what trimesh swallows), with the reason our own decoder gives. An image that decodes but no
    material uses is not a loss and stays unmentioned."""
    used = {t.name for t in table.textures} | set(table.missing_textures)
    for name, path in state.images.items():
        if name in used:
            continue
        try:
            check_file_size(path, limits)
            decode_image(path.read_bytes(), name=name, color_space="srgb", limits=limits)
        except AssetError as exc:
            table.missing(name, exc.message)


def _load(path: Path, fmt: str, resolver: _ConfinedResolver, glb: bytes | None = None) -> trimesh.Scene:
    """trimesh's scene for the file, or for ``glb``, the normalised GLB that stands for it."""
    source = str(path)
    trimesh_log = logging.getLogger("trimesh")
    level = trimesh_log.level
    trimesh_log.setLevel(logging.ERROR)  # trimesh logs every recoverable oddity; our report carries what matters
    try:
        if glb is not None:
            loaded = trimesh.load(io.BytesIO(glb), file_type="glb", process=False, force="scene", resolver=resolver)
        else:
            loaded = trimesh.load(source, file_type=fmt, process=False, force="scene", resolver=resolver)
    except AssetError:
        raise
    except Exception as exc:  # trimesh raises a zoo of types on bad input (IndexError, KeyError, struct.error...)
        if resolver.state.refused:
            raise resolver.state.refused[0] from exc
        if fmt == "obj" and isinstance(exc, IndexError):
            raise AssetError(
                errors.INDEX_OUT_OF_RANGE,
                f"{source}: a face references a vertex that does not exist ({exc})",
                source=source,
            ) from exc
        needed = [m for m in resolver.state.missing if Path(m).suffix.lower() not in _IMAGE_EXTS]
        if needed:
            raise AssetError(
                errors.NOT_FOUND, f"{source}: referenced file {needed[0]!r} not found", source=source, where=needed[0]
            ) from exc
        raise AssetError(
            errors.UNREADABLE,
            f"{source}: cannot parse {fmt.upper()} file (corrupt or truncated): {type(exc).__name__}: {exc}",
            source=source,
        ) from exc
    finally:
        trimesh_log.setLevel(level)
    if not isinstance(loaded, trimesh.Scene):  # force="scene" should guarantee this
        loaded = trimesh.Scene(loaded)
    return loaded


@dataclass
class _Converter:
    """Turns trimesh geometries into MeshParts (once per geometry name) and their materials into table entries."""

    fmt: str
    table: MaterialTable
    labels: gltf_header.GltfImages
    log: WarningLog
    source: str
    cache: dict[str, tuple[MeshPart, int]] = field(default_factory=dict)

    def _triples(self, name: str, values: Any, dtype: type, what: str) -> np.ndarray:
        """``values`` as an (N, 3) array. A damaged file (an OBJ ``v`` line with two numbers, found by fuzzing) can
        leave trimesh with a flat or ragged array, which is an unreadable file, not an internal error."""
        array: np.ndarray = np.asarray(values, dtype=dtype)
        if array.size == 0:
            return array.reshape(0, 3)
        if array.ndim != 2 or array.shape[1] != 3:
            raise AssetError(
                errors.UNREADABLE,
                f"{self.source}: mesh {name!r} has malformed {what} (an array of shape {array.shape}, not (N, 3)); "
                "the file's records are damaged or truncated",
                source=self.source,
                where=name,
            )
        return array

    def part(self, name: str, geom: trimesh.Trimesh) -> tuple[MeshPart, int]:
        hit = self.cache.get(name)
        if hit is None:
            hit = self.cache[name] = self._build(name, geom)
        return hit

    def _build(self, name: str, geom: trimesh.Trimesh) -> tuple[MeshPart, int]:
        positions = self._triples(name, geom.vertices, np.float64, "vertex positions")
        faces = self._triples(name, geom.faces, np.int64, "triangles")
        v = positions.shape[0]
        if faces.size and (faces.min() < 0 or faces.max() >= v):
            bad = int(faces.min()) if faces.min() < 0 else int(faces.max())
            raise AssetError(
                errors.INDEX_OUT_OF_RANGE,
                f"{self.source}: mesh {name!r} has a face referencing vertex {bad}, but only {v} vertices exist",
                source=self.source,
                where=name,
            )
        check_finite_positions(positions, source=self.source, mesh=name)

        computed = area_weighted_vertex_normals(positions, faces) if faces.size else np.tile((0.0, 0.0, 1.0), (v, 1))
        normals = computed
        if _has_authored_normals(geom):
            given = np.asarray(geom.vertex_normals, dtype=np.float64)
            if given.shape == positions.shape:
                normals = normalize(given, fallback=computed)

        visual = geom.visual
        uvs: np.ndarray | None = None
        colors: np.ndarray | None = None
        face_colors: np.ndarray | None = None
        if isinstance(visual, TextureVisuals):
            uv = getattr(visual, "uv", None)
            if uv is not None:
                uv = np.asarray(uv, dtype=np.float64)
                if uv.shape == (v, 2):
                    if not np.isfinite(uv).all():
                        self.log.warn(f"{self.source}: mesh {name!r} has NaN/inf texture coordinates, set to 0")
                        uv = np.where(np.isfinite(uv), uv, 0.0)
                    uvs = uv
                else:
                    self.log.warn(
                        f"{self.source}: mesh {name!r}: {uv.shape[0]} texture coordinates for {v} vertices, ignored"
                    )
            raw = visual.vertex_attributes.get("color") if hasattr(visual, "vertex_attributes") else None
            if raw is not None and len(raw) == v:
                colors = _normalized_color(np.asarray(raw))  # glTF COLOR_0: linear by spec
            material_id = self._material(visual.material, has_color=colors is not None)
        elif isinstance(visual, ColorVisuals) and visual.kind in ("vertex", "face"):
            if visual.kind == "vertex":
                colors = self._file_color(np.asarray(visual.vertex_colors))
            else:
                face_colors = self._file_color(np.asarray(visual.face_colors))
            material_id = self.table.material(("<vertex color>",), "vertex_color", (1.0, 1.0, 1.0))
        else:
            material_id = self.table.default_material()

        if face_colors is not None and len(face_colors) == len(faces):
            # Per-face colours: split vertices so every corner can carry its face's colour, then re-index.
            corner_points = faces.reshape(-1)
            per_corner = [normals[corner_points], face_colors.repeat(3, axis=0)]
            if uvs is not None:
                per_corner.append(uvs[corner_points])
            point_ids, attrs, inverse = weld(corner_points, per_corner)
            positions, normals, colors = positions[point_ids], cast(np.ndarray, attrs[0]), attrs[1]
            uvs = attrs[2] if uvs is not None else None
            faces = inverse.reshape(-1, 3)

        part = MeshPart(
            name=name,
            positions=positions,
            triangles=faces,
            normals=normals,
            slots=np.zeros(len(faces), np.int32),
            uvs=uvs,
            colors=colors,
            slot_has_color=[colors is not None],
        )
        return part, material_id

    def _file_color(self, rgba: np.ndarray) -> np.ndarray:
        """Colours as trimesh stores them (uint8 RGBA) to linear RGB. glTF colours are linear by spec; PLY/OBJ
        colours are display values written by scanners and DCC tools, i.e. sRGB-encoded."""
        c = _normalized_color(rgba)
        return c if self.fmt in ("gltf", "glb") else srgb_to_linear(c)

    def _material(self, mat, *, has_color: bool) -> int:
        if isinstance(mat, PBRMaterial):
            name = mat.name or "material"
            factor = mat.baseColorFactor
            authored = factor is not None  # trimesh leaves it None when the file has no baseColorFactor
            color = _normalized_color(np.asarray(factor))[0] if factor is not None else np.ones(3)
            image = mat.baseColorTexture
            label = self.labels.base_color_image.get(name)
            if image is not None:
                label = label or f"{os.path.basename(self.source)}#{name}.baseColorTexture"
                tid = self._texture(image, label, self.labels.base_color_wrap.get(name, "repeat"))
                if tid is not None:
                    return self.table.material(("pbr", id(mat)), name, color, tid)
            elif label is not None:
                self.table.missing(label, "not found or not decodable")
            # glTF's default factor is 1.0; a material whose only colour source was the lost texture gets grey.
            if (image is not None or label is not None) and not authored:
                color = np.asarray(FALLBACK_GREY)
            return self.table.material(("pbr", id(mat)), name, color)
        if isinstance(mat, SimpleMaterial):
            name = mat.name or "material"
            kd_authored = "kd" in getattr(mat, "kwargs", {})
            image = mat.image
            if image is not None and self.fmt == "obj" and "file_path" not in image.info:
                # trimesh invents a 2x2 grey image for OBJ files with UVs but no material; a real map_Kd image
                # always carries the file name it was read from.
                image = None
            if image is not None:
                label = image.info.get("file_path") or f"{os.path.basename(self.source)}#{name}.map_Kd"
                tid = self._texture(image, str(label))
                if tid is not None:
                    # MTL: map_Kd is multiplied by Kd; an unauthored Kd must not darken the texture.
                    color = _normalized_color(np.asarray(mat.diffuse))[0] if kd_authored else np.ones(3)
                    return self.table.material(("mtl", id(mat)), name, color, tid)
            color = _normalized_color(np.asarray(mat.diffuse))[0] if kd_authored else np.asarray(FALLBACK_GREY)
            return self.table.material(("mtl", id(mat)), name, color)
        if has_color:
            return self.table.material(("<vertex color>",), "vertex_color", (1.0, 1.0, 1.0))
        return self.table.default_material()

    def _texture(self, image, label: str, wrap: str = "repeat") -> int | None:
        limits = self.table.limits
        return self.table.texture(
            ("pil", id(image)),
            label,
            lambda: decode_image(image, name=label, color_space="srgb", limits=limits),
            wrap=wrap,
        )


def _has_authored_normals(geom: trimesh.Trimesh) -> bool:
    """Whether the file supplied vertex normals. trimesh keeps supplied normals in its cache and computes them
    lazily otherwise; asking ``geom.vertex_normals`` directly would always succeed."""
    try:
        return "vertex_normals" in geom._cache
    except Exception:  # private API: if it changes, fall back to computing normals
        return False


def _normalized_color(values: np.ndarray) -> np.ndarray:
    """(N, 3|4) integer or float colours -> (N, 3) float64 in [0, 1]."""
    a = np.atleast_2d(np.asarray(values))
    if a.dtype.kind in "ui":
        a = a.astype(np.float64) / float(np.iinfo(a.dtype).max)
    else:
        a = a.astype(np.float64)
    if a.shape[1] < 3:
        a = np.repeat(a[:, :1], 3, axis=1)
    return np.clip(np.nan_to_num(a[:, :3], nan=1.0), 0.0, None)
