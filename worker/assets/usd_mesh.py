"""One UsdGeom.Mesh prim -> one MeshPart in the prim's local frame.

Handles fan triangulation with holes, leftHanded winding, subdivision surfaces (refined with OpenSubdiv when asked,
see subdivision.py; otherwise taken as their control cage), GeomSubset material slots, and primvars of every
interpolation (constant, uniform, vertex, varying, faceVarying, indexed or not). Per-corner or per-face data splits
vertices exactly where values differ.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from pxr import Usd, UsdGeom

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from .mesh_part import MeshPart, check_finite_positions, weld
from .normals import area_weighted_vertex_normals, normalize
from .report import WarningLog
from .subdivision import SubdivisionOptions, Surface, choose_level, level_errors, read_topology
from .triangulate import fan_triangulate

DEFAULT = Usd.TimeCode.Default()


@dataclass
class _Attr:
    """A primvar mapped onto the mesh topology: ``mode`` says what one row of ``values`` belongs to."""

    mode: str  # "constant" | "point" | "corner" | "face"
    values: np.ndarray  # (n, k) float64


@dataclass
class MeshRead:
    part: MeshPart
    subdivision: bool
    """The prim is a subdivision surface (subdivisionScheme is not none)."""
    level: int | None = None
    """The level it was refined to; None when it was imported as its control cage."""


def value_at_default(attr: Usd.Attribute):
    """The attribute's value at the default time; for attributes that are only time-sampled (animated or
    skinned geometry) the first sample, so that they still import in their initial pose."""
    if not attr or not attr.HasAuthoredValue():
        return attr.Get(DEFAULT) if attr else None
    value = attr.Get(DEFAULT)
    if value is None and attr.GetNumTimeSamples():
        value = attr.Get(Usd.TimeCode.EarliestTime())
    return value


def _numbers(attr: Usd.Attribute, dtype: type, width: int, source: str, name: str) -> np.ndarray:
    """An array attribute as (N, width) numbers. An attribute authored with a type usd-core does not know
    (``int6[] faceVertexIndices``, found by fuzzing) holds an UnregisteredValue, and a wrong-width one numbers
    that do not group: both are an unreadable mesh, not an internal error."""
    value = value_at_default(attr)
    array: np.ndarray | None
    try:
        array = np.asarray(value if value is not None else [], dtype=dtype)
    except (TypeError, ValueError):
        array = None
    if array is None or (array.size and array.size % width):
        raise AssetError(
            errors.UNREADABLE,
            f"{source}: mesh {name}: {attr.GetName()} is not an array of {width}-component numbers "
            f"(authored as {attr.GetTypeName() or 'an unknown type'})",
            source=source,
            where=name,
        )
    return array.reshape(-1, width)


def _primvar_time(pv: UsdGeom.Primvar) -> Usd.TimeCode:
    attr = pv.GetAttr()
    if attr.Get(DEFAULT) is None and attr.GetNumTimeSamples():
        return Usd.TimeCode.EarliestTime()
    return DEFAULT


def read_mesh(
    prim: Usd.Prim,
    subsets: Sequence[UsdGeom.Subset],
    *,
    uv_primvar: str | None,
    color_primvars: Sequence[str | None],
    name: str,
    source: str,
    log: WarningLog,
    refine: tuple[SubdivisionOptions, float] | None = None,
) -> MeshRead | None:
    """Read ``prim`` as a welded triangle mesh; None (with a warning) when it has no points or faces.

    ``refine`` = (options, tolerance): refine a subdivision surface to the level whose estimated distance to the
    limit surface is within ``tolerance`` (in the prim's own units), at most ``options.max_level``. Without it, or
    where OpenSubdiv cannot refine the mesh (a warning says why), the control cage is read as polygons.

    ``subsets`` are the materialBind GeomSubsets: slot 0 is the mesh's own material, slot k+1 is subsets[k].
    ``color_primvars`` (one per slot) name the primvar each slot's material wants as vertex colour; triangles of
    slots that want none get white, so a per-slot colour source never tints other slots.
    """
    mesh = UsdGeom.Mesh(prim)
    points = _numbers(mesh.GetPointsAttr(), np.float64, 3, source, name)
    counts = _numbers(mesh.GetFaceVertexCountsAttr(), np.int64, 1, source, name).reshape(-1)
    indices = _numbers(mesh.GetFaceVertexIndicesAttr(), np.int64, 1, source, name).reshape(-1)
    if not len(points) or not len(counts):
        log.warn(f"{source}: mesh {name} has no points or faces; skipped")
        return None
    if counts.min() < 0 or int(counts.sum()) != len(indices):
        raise AssetError(
            errors.INVALID_TOPOLOGY,
            f"{source}: mesh {name}: faceVertexCounts sum to "
            f"{int(counts.sum())} but faceVertexIndices has {len(indices)} entries",
            source=source,
            where=name,
        )
    if indices.min() < 0 or indices.max() >= len(points):
        bad = int(indices.min()) if indices.min() < 0 else int(indices.max())
        raise AssetError(
            errors.INDEX_OUT_OF_RANGE,
            f"{source}: mesh {name}: faceVertexIndices references point {bad}, but only {len(points)} points exist",
            source=source,
            where=name,
        )
    check_finite_positions(points, source=source, mesh=name)

    scheme = mesh.GetSubdivisionSchemeAttr().Get()
    subdivision = scheme not in (None, UsdGeom.Tokens.none)
    left_handed = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    holes = value_at_default(mesh.GetHoleIndicesAttr())
    base_sizes = len(counts), len(indices), len(points)
    surface = _refine(mesh, points, counts, indices, refine, name, source, log) if subdivision and refine else None
    if surface is not None:  # from here on the mesh is the refined one: triangles, holes already left out
        points, indices, holes = surface.positions, surface.triangles.reshape(-1), None
        counts = np.full(len(surface.triangles), 3, np.int64)
    tri = fan_triangulate(
        counts, holes=np.asarray(holes, np.int64) if holes is not None and len(holes) else None, flip=left_handed
    )
    if tri.degenerate_faces:
        log.warn(f"{source}: mesh {name}: {tri.degenerate_faces} faces with fewer than 3 vertices ignored")
    n_points = len(points)
    point_tris = indices[tri.corners]

    primvars = UsdGeom.PrimvarsAPI(prim)

    def mapped(values, interpolation: str, what: str) -> _Attr | None:
        attr = _map_interpolation(values, interpolation, *base_sizes, what=f"{source}: mesh {name}: {what}", log=log)
        return attr if attr is None or surface is None else _refined(attr, str(interpolation), surface)

    # Normals. USD ignores authored normals on subdivision surfaces (the limit surface defines them), and so do
    # we; primvars:normals wins over the normals attribute, as in UsdGeomMesh.
    computed = area_weighted_vertex_normals(points, point_tris)
    normal_attr: _Attr | None = None
    if not subdivision:
        pv = primvars.GetPrimvar("normals")
        if pv and pv.HasAuthoredValue():
            normal_attr = mapped(pv.ComputeFlattened(_primvar_time(pv)), pv.GetInterpolation(), "primvars:normals")
        elif mesh.GetNormalsAttr().HasAuthoredValue():
            normal_attr = mapped(value_at_default(mesh.GetNormalsAttr()), mesh.GetNormalsInterpolation(), "normals")

    uv_attr: _Attr | None = None
    uv_pv = _find_uv_primvar(primvars, uv_primvar)
    if uv_pv is not None:
        uv_attr = mapped(
            uv_pv.ComputeFlattened(_primvar_time(uv_pv)), uv_pv.GetInterpolation(), f"primvars:{uv_pv.GetPrimvarName()}"
        )
        if uv_attr is not None and uv_attr.values.shape[1] != 2:
            log.warn(f"{source}: mesh {name}: primvars:{uv_pv.GetPrimvarName()} is not 2-component; ignored")
            uv_attr = None

    # Material slots per face: the mesh's own material, overridden by the first subset listing the face.
    face_slot = np.zeros(base_sizes[0], dtype=np.int32)
    for k, subset in enumerate(subsets):
        ids = np.asarray(subset.GetIndicesAttr().Get(DEFAULT) or [], dtype=np.int64).reshape(-1)
        valid = ids[(ids >= 0) & (ids < len(face_slot))]
        if len(valid) != len(ids):
            log.warn(
                f"{source}: mesh {name}: GeomSubset {subset.GetPrim().GetName()} lists faces that do not exist; ignored"
            )
        free = valid[face_slot[valid] == 0]
        if len(free) != len(valid):
            log.warn(f"{source}: mesh {name}: GeomSubsets overlap; the first subset listing a face wins")
        face_slot[free] = k + 1
    if surface is not None:
        face_slot = face_slot[surface.base_faces]
    tri_slot = face_slot[tri.faces]

    color_attr, slot_has_color = _colors(primvars, color_primvars, tri_slot, mapped, name, source, log)

    attrs = [normal_attr, uv_attr, color_attr]
    if any(a is not None and a.mode in ("corner", "face") for a in attrs):
        # Some data is per corner or per face: build one row per triangle corner and weld equal rows.
        tc = tri.corners.reshape(-1)
        pid = indices[tc]
        per_corner = [_gather(a, pid, tc, np.repeat(tri.faces, 3)) for a in attrs]
        per_corner[0] = computed[pid] if per_corner[0] is None else per_corner[0]
        vertex_pid, welded, inverse = weld(pid, per_corner)
        positions = points[vertex_pid]
        normals = normalize(cast(np.ndarray, welded[0]), fallback=computed[vertex_pid])  # given for every corner
        uvs, colors = welded[1], welded[2]
        triangles = inverse.reshape(-1, 3)
    else:
        positions, triangles = points, point_tris
        normals = computed if normal_attr is None else normalize(_per_point(normal_attr, n_points), fallback=computed)
        uvs = _per_point(uv_attr, n_points) if uv_attr is not None else None
        colors = _per_point(color_attr, n_points) if color_attr is not None else None

    if uvs is not None and not np.isfinite(uvs).all():
        log.warn(f"{source}: mesh {name}: NaN/inf texture coordinates set to 0")
        uvs = np.where(np.isfinite(uvs), uvs, 0.0)
    if colors is not None:
        colors = np.clip(np.nan_to_num(colors, nan=1.0), 0.0, None)

    part = MeshPart(
        name=name,
        positions=positions,
        triangles=triangles,
        normals=normals,
        slots=tri_slot,
        uvs=uvs,
        colors=colors,
        slot_has_color=slot_has_color,
    )
    return MeshRead(part=part, subdivision=subdivision, level=surface.level if surface is not None else None)


def _refine(
    mesh: UsdGeom.Mesh,
    points: np.ndarray,
    counts: np.ndarray,
    indices: np.ndarray,
    refine: tuple[SubdivisionOptions, float],
    name: str,
    source: str,
    log: WarningLog,
) -> Surface | None:
    """The cage refined to the level ``refine`` asks for; None (with a warning) where it cannot be."""
    options, tolerance = refine

    def warn(message: str) -> None:
        log.warn(f"{source}: mesh {name}: {message}")

    topology = read_topology(mesh, len(points), len(counts), value_at_default, warn)
    try:
        level = choose_level(level_errors(topology, points, counts, indices), tolerance, options.max_level)
        return Surface(topology, points, counts, indices, level, limit=options.limit)
    except ValueError as e:  # OpenSubdiv refuses the topology (Loop on quads, a face of 2 vertices, ...)
        warn(f"subdivisionScheme {topology.scheme} cannot be refined ({e}); imported as its control cage")
        return None


def _refined(a: _Attr, interpolation: str, surface: Surface) -> _Attr:
    """A primvar mapped onto the cage, carried onto the refined surface's vertices, corners or triangles."""
    if a.mode == "point":
        values = surface.varying(a.values) if interpolation == "varying" else surface.vertex(a.values)
        return _Attr(mode="point", values=values)
    if a.mode == "corner":
        return _Attr(mode="corner", values=surface.face_varying(a.values))
    if a.mode == "face":
        return _Attr(mode="face", values=a.values[surface.base_faces])
    return a


def _find_uv_primvar(primvars: UsdGeom.PrimvarsAPI, wanted: str | None) -> UsdGeom.Primvar | None:
    """The material's texture-coordinate primvar, else "st", else the first texCoord2f-typed primvar."""
    for candidate in (wanted, "st"):
        if candidate:
            pv = primvars.GetPrimvar(candidate)
            if pv and pv.HasAuthoredValue():
                return pv
    if wanted:  # the material names a set that is absent: no UVs rather than the wrong ones
        return None
    for pv in primvars.GetPrimvarsWithAuthoredValues():
        if pv.GetTypeName().role == "TextureCoordinate":
            return pv
    return None


def _colors(
    primvars: UsdGeom.PrimvarsAPI,
    wanted: Sequence[str | None],
    tri_slot: np.ndarray,
    mapped,
    name: str,
    source: str,
    log: WarningLog,
) -> tuple[_Attr | None, list[bool]]:
    """Vertex colours for the slots whose material reads a primvar as albedo; white on the other slots.

    Returns the colour attribute and, per slot, whether its primvar was found (a slot whose primvar is missing
    uses its material's fallback colour instead, chosen by the caller).
    """
    has = [False] * len(wanted)
    used = set(np.unique(tri_slot).tolist())
    found: dict[str, _Attr | None] = {}
    for slot, pv_name in enumerate(wanted):
        if not pv_name or slot not in used:
            continue
        if pv_name not in found:
            found[pv_name] = _color_primvar(primvars, pv_name, mapped)
        has[slot] = found[pv_name] is not None
    sources = {n: a for n, a in found.items() if a is not None}
    if not sources:
        return None, has
    if len(sources) == 1 and all(has[s] for s in used):
        return next(iter(sources.values())), has  # the common case: one primvar colours the whole mesh
    # Several primvars, or some slots without one: choose per triangle by its slot, white where none applies.
    pieces = [
        (sources[pv_name], tri_slot == slot) for slot, pv_name in enumerate(wanted) if has[slot] and pv_name in sources
    ]
    return _SlotColors(pieces), has


def _color_primvar(primvars: UsdGeom.PrimvarsAPI, pv_name: str, mapped) -> _Attr | None:
    pv = primvars.GetPrimvar(pv_name)
    if not (pv and pv.HasAuthoredValue()):
        return None
    attr = mapped(pv.ComputeFlattened(_primvar_time(pv)), pv.GetInterpolation(), f"primvars:{pv_name}")
    if attr is None:
        return None
    if attr.values.shape[1] >= 3:
        attr.values = attr.values[:, :3]
    elif attr.values.shape[1] == 1:
        attr.values = np.repeat(attr.values, 3, axis=1)
    else:
        return None
    return attr


class _SlotColors(_Attr):
    """Colour chosen per triangle from several attributes (each with a (T,) triangle mask); forces per-corner."""

    def __init__(self, pieces: list[tuple[_Attr, np.ndarray]]):
        super().__init__(mode="corner", values=np.empty((0, 3)))
        self.pieces = pieces


def _gather(a: _Attr | None, pid: np.ndarray, corner: np.ndarray, face: np.ndarray) -> np.ndarray | None:
    """Rows of ``a`` for every triangle corner, given the corner's point id, corner id and face id."""
    if a is None:
        return None
    if isinstance(a, _SlotColors):
        rows = np.ones((len(pid), 3))
        for inner, tri_mask in a.pieces:
            m = np.repeat(tri_mask, 3)
            rows[m] = _gather(inner, pid[m], corner[m], face[m])
        return rows
    if a.mode == "constant":
        return np.broadcast_to(a.values[:1], (len(pid), a.values.shape[1]))
    if a.mode == "point":
        return a.values[pid]
    if a.mode == "corner":
        return a.values[corner]
    return a.values[face]


def _per_point(a: _Attr, n_points: int) -> np.ndarray:
    if a.mode == "constant":
        return np.repeat(a.values[:1], n_points, axis=0)
    return a.values


def _map_interpolation(
    values, interpolation: str, n_faces: int, n_corners: int, n_points: int, *, what: str, log: WarningLog
) -> _Attr | None:
    """Check a flattened primvar's length against its interpolation; a mismatch is a warning, not an error,
    because a broken optional attribute should not reject the geometry."""
    if values is None:
        return None
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):  # a type usd-core does not know (found by fuzzing): an UnregisteredValue
        log.warn(f"{what} does not hold numbers ({type(values).__name__}); ignored")
        return None
    if a.ndim == 1:
        a = a.reshape(-1, 1)
    n = len(a)
    expected = {
        "constant": 1,
        "uniform": n_faces,
        "vertex": n_points,
        "varying": n_points,
        "faceVarying": n_corners,
    }.get(str(interpolation))
    mode = {
        "constant": "constant",
        "uniform": "face",
        "vertex": "point",
        "varying": "point",
        "faceVarying": "corner",
    }.get(str(interpolation))
    if mode is None or n < 1 or (mode != "constant" and n != expected):
        log.warn(f"{what} has {n} values for interpolation {interpolation!r} (expected {expected}); ignored")
        return None
    return _Attr(mode=mode, values=a)
