"""PLY import through ``plyfile``: the forms scanners and tools actually write, read from the header's own
declarations rather than from one expected layout.

* Encodings: ASCII, binary little- and big-endian (``plyfile`` reads all three).
* Faces: element ``face`` with a list property ``vertex_indices`` or ``vertex_index`` of any integer type (signed
  or not, 8 to 32 bit, with any integer count type); polygons are fan-triangulated, faces of fewer than 3
  vertices dropped and counted in a warning.
* Triangle strips: element ``tristrips`` with a list property ``vertex_indices`` (the Stanford scanner archives'
  form: one long strip, restart index -1). Winding alternates within a strip and starts over after a restart;
  triangles with a repeated vertex (the strips' joins) are dropped.
* Vertex attributes: positions ``x y z`` of any numeric type; normals ``nx ny nz``; colours ``red green blue``
  (or ``diffuse_red ...``), integers over their type's full range or floats in [0, 1], taken as sRGB display
  values (what scanners and DCC tools write) and multiplied into the albedo; texture coordinates ``u v``,
  ``s t``, ``texture_u texture_v`` or ``texture_s texture_t``.
* Anything else (edges, materials, range grids, extra properties) is ignored; an element of faces or strips that
  is present but unusable is a warning, and a file left without any triangle is ``empty``.

PLY carries no units, axis or hierarchy: one mesh at the origin, Y up, metres by convention.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement, PlyListProperty, PlyParseError

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .limits import ImportLimits
from .materials import MaterialTable
from .mesh_part import ImportedParts, MeshInstance, MeshPart, check_finite_positions
from .normals import area_weighted_vertex_normals, normalize
from .report import WarningLog
from .textures import srgb_to_linear
from .triangulate import fan_triangulate

_INDEX_LISTS = ("vertex_indices", "vertex_index")
_COLOURS = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_UVS = (("u", "v"), ("s", "t"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))


def import_ply(path: Path, table: MaterialTable, limits: ImportLimits, log: WarningLog) -> ImportedParts:
    """Read one PLY file as a single mesh placed at the origin."""
    source = str(path)
    try:
        ply = PlyData.read(source)
    except (PlyParseError, ValueError, EOFError, IndexError, UnicodeDecodeError) as exc:
        # plyfile reports a short binary body as a parse error ("early end-of-file") or a numpy ValueError.
        code = errors.TRUNCATED if "end-of-file" in str(exc) or "early" in str(exc) else errors.UNREADABLE
        raise AssetError(code, f"{source}: cannot read PLY: {exc}", source=source) from exc
    elements = {e.name: e for e in ply.elements}
    if "vertex" not in elements:
        raise AssetError(errors.EMPTY, f"{source}: the PLY has no vertex element", source=source)
    vertex = elements["vertex"]
    positions = _columns(vertex, ("x", "y", "z"), source)
    if positions is None:
        raise AssetError(errors.UNREADABLE, f"{source}: the vertex element has no x, y, z properties", source=source)
    check_finite_positions(positions, source=source, mesh=path.name)
    v = positions.shape[0]

    pieces = []
    if "face" in elements:
        pieces.append(_faces(elements["face"], source, log))
    if "tristrips" in elements:
        pieces.append(_strips(elements["tristrips"], source, log))
    triangles = np.concatenate(pieces) if pieces else np.zeros((0, 3), np.int64)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= v):
        bad = int(triangles.min()) if triangles.min() < 0 else int(triangles.max())
        raise AssetError(
            errors.INDEX_OUT_OF_RANGE,
            f"{source}: a face references vertex {bad}, but only {v} vertices exist",
            source=source,
        )
    if triangles.shape[0] > limits.max_triangles:
        raise AssetError(
            errors.TOO_LARGE,
            f"{source}: {triangles.shape[0]} triangles, over the limit of {limits.max_triangles}",
            source=source,
        )

    computed = (
        area_weighted_vertex_normals(positions, triangles) if triangles.size else np.tile((0.0, 0.0, 1.0), (v, 1))
    )
    given = _columns(vertex, ("nx", "ny", "nz"), source)
    normals = normalize(given, fallback=computed) if given is not None else computed
    colors = _colours(vertex)
    uvs = next((uv for names in _UVS if (uv := _columns(vertex, names, source)) is not None), None)
    if uvs is not None and not np.isfinite(uvs).all():
        log.warn(f"{source}: NaN/inf texture coordinates, set to 0")
        uvs = np.where(np.isfinite(uvs), uvs, 0.0)
    if colors is not None:
        material = table.material(("<vertex color>",), "vertex_color", (1.0, 1.0, 1.0))
    else:
        material = table.default_material()
    part = MeshPart(
        name=path.name,
        positions=positions,
        triangles=triangles,
        normals=normals,
        slots=np.zeros(len(triangles), np.int32),
        uvs=uvs,
        colors=colors,
        slot_has_color=[colors is not None],
    )
    instance = MeshInstance(part=part, matrices=np.eye(4)[None], slot_materials=np.array([material], np.int32))
    return ImportedParts(instances=[instance], meshes=1, meters_per_unit=1.0, up_axis="Y")


def _columns(element: PlyElement, names: tuple[str, ...], source: str) -> np.ndarray | None:
    """(N, len(names)) float64 of scalar properties, or None when the element lacks any of them."""
    available = {p.name for p in element.properties}
    if not set(names) <= available:
        return None
    data = element.data
    try:
        return np.stack([np.asarray(data[n], dtype=np.float64) for n in names], axis=1)
    except (TypeError, ValueError) as exc:  # a list property where a scalar is expected
        raise AssetError(
            errors.UNREADABLE, f"{source}: vertex properties {', '.join(names)} are not numbers: {exc}", source=source
        ) from exc


def _colours(vertex: PlyElement) -> np.ndarray | None:
    available = {p.name: p for p in vertex.properties}
    for names in _COLOURS:
        if set(names) <= set(available):
            raw = np.stack([np.asarray(vertex.data[n]) for n in names], axis=1)
            if raw.dtype.kind in "ui":
                values = raw.astype(np.float64) / float(np.iinfo(raw.dtype).max)
            else:
                values = np.clip(raw.astype(np.float64), 0.0, 1.0)
            return srgb_to_linear(np.nan_to_num(values, nan=0.0))
    return None


def _index_lists(element: PlyElement, source: str, log: WarningLog) -> tuple[np.ndarray, np.ndarray] | None:
    """(counts, all indices concatenated) of the element's vertex index lists, or None (warned) without one."""
    prop = next((p for p in element.properties if p.name in _INDEX_LISTS), None)
    if prop is None:
        log.warn(
            f"{source}: element {element.name!r} has no vertex_indices list "
            f"(properties: {', '.join(p.name for p in element.properties)}); ignored"
        )
        return None
    name = prop.name
    if not isinstance(prop, PlyListProperty):  # "property int vertex_indices" (found by fuzzing): not a face list
        raise AssetError(
            errors.UNREADABLE,
            f"{source}: element {element.name!r} declares {name} as one number per {element.name}, not a list "
            f"(the header needs `property list <count type> <index type> {name}`)",
            source=source,
            where=element.name,
        )
    column = element.data[name]
    counts = np.fromiter((len(row) for row in column), np.int64, len(column))
    flat = np.concatenate(column).astype(np.int64) if len(column) else np.zeros(0, np.int64)
    return counts, flat


def _faces(element: PlyElement, source: str, log: WarningLog) -> np.ndarray:
    lists = _index_lists(element, source, log)
    if lists is None:
        return np.zeros((0, 3), np.int64)
    counts, flat = lists
    tri = fan_triangulate(counts)
    if tri.degenerate_faces:
        log.warn(f"{source}: {tri.degenerate_faces} face(s) with fewer than 3 vertices dropped")
    return flat[tri.corners]


def strip_triangles(strip: np.ndarray) -> np.ndarray:
    """(T, 3) triangles of one index list of triangle strips with -1 restarts. Within a strip the winding
    alternates (triangle k is (s[k], s[k+1], s[k+2]) for even k, (s[k+1], s[k], s[k+2]) for odd k) and starts
    over after each restart; triangles repeating a vertex, the zero-area joins of a stitched strip, are dropped."""
    strip = np.asarray(strip, dtype=np.int64).reshape(-1)
    out = []
    for run in np.split(strip, np.flatnonzero(strip < 0)):
        run = run[run >= 0]
        if run.size < 3:
            continue
        a, b, c = run[:-2], run[1:-1], run[2:]
        odd = (np.arange(a.size) % 2).astype(bool)
        tris = np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=1)
        keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
        out.append(tris[keep])
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def _strips(element: PlyElement, source: str, log: WarningLog) -> np.ndarray:
    lists = _index_lists(element, source, log)
    if lists is None:
        return np.zeros((0, 3), np.int64)
    counts, flat = lists
    if not counts.size:
        return np.zeros((0, 3), np.int64)
    return np.concatenate([strip_triangles(strip) for strip in np.split(flat, np.cumsum(counts)[:-1])])
