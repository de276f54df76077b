"""USD subdivision surfaces (``catmullClark``, ``loop``, ``bilinear``), refined the way USD's renderers draw them.

A mesh whose ``subdivisionScheme`` is not ``none`` describes a smooth limit surface; its points are the control
cage. :class:`Surface` refines the cage uniformly with OpenSubdiv (the native extension
``nbvh.worker.assets._subdivision``, built where Debian's ``libosd-dev`` is installed), honouring creases, corners,
``interpolateBoundary``, ``faceVaryingLinearInterpolation``, ``triangleSubdivisionRule`` and holes, and refines
primvars of every interpolation over it (face-varying UVs with their own seams).

The level comes from a tolerance: :func:`choose_level` picks the smallest level whose estimated distance to the
limit surface is within ``SubdivisionOptions.tolerance`` times the asset's bounding-box diagonal (see
:func:`level_errors` for the estimate). Where the extension is not built, refinement is unavailable
(:func:`available`): the importer then keeps the control cage and says so in a warning (docs/assets.md,
"Subdivision surfaces").
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nbvh.proto import subdivision_choice

if TYPE_CHECKING:  # pxr is heavy; this module is imported by every import (options.py), USD or not
    from pxr import UsdGeom

_native: Any  # the native extension, untyped; None where it was not built (no libosd-dev: setup.py leaves it out)
try:
    _native = importlib.import_module("nbvh.worker.assets._subdivision")
except ImportError:
    _native = None

MODES = tuple(subdivision_choice.MODES)
SCHEMES = ("catmullClark", "loop", "bilinear")
CONVERGENCE = 4.0
"""How much closer to the limit surface each level comes: refined points of all three schemes converge
quadratically in the edge length, which halves per level."""


@dataclass(frozen=True)
class SubdivisionOptions:
    """How USD subdivision surfaces are imported."""

    mode: str = "refine"
    """"refine": subdivide with OpenSubdiv to the level the tolerance asks for; "cage": import the control cage
    as polygons (faster, fewer triangles, the shape a renderer would not draw)."""
    tolerance: float = subdivision_choice.DEFAULT_TOLERANCE
    """Largest distance to the limit surface, as a fraction of the asset's bounding-box diagonal (world space,
    after instancing): 0.002 of a 1 m asset is 2 mm. Smaller values choose finer levels."""
    max_level: int = 3
    """The finest level chosen (each level has 4x the triangles of the one before), whatever the tolerance."""
    limit: bool = True
    """Place refined vertices (and their face-varying data) on the limit surface, not at the refined cage's
    points: closer to the surface at the same level."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"SubdivisionOptions.mode must be one of {MODES}, not {self.mode!r}")
        if not (self.tolerance > 0 and math.isfinite(self.tolerance)):
            raise ValueError("SubdivisionOptions.tolerance must be a positive number")
        if not 0 <= int(self.max_level) <= 6:
            raise ValueError("SubdivisionOptions.max_level must be in 0..6")


def available() -> bool:
    """Whether OpenSubdiv refinement was built (the ``_subdivision`` extension exists)."""
    return _native is not None


@dataclass
class Topology:
    """A mesh's USD subdivision attributes, checked, in the form :class:`Surface` passes to OpenSubdiv."""

    scheme: str
    interpolate_boundary: str = "edgeAndCorner"
    face_varying_linear_interpolation: str = "cornersPlus1"
    triangle_subdivision_rule: str = "catmullClark"
    crease_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    crease_lengths: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    crease_sharpnesses: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    corner_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    corner_sharpnesses: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    hole_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))


def read_topology(
    mesh: UsdGeom.Mesh, n_points: int, n_faces: int, value: Callable, warn: Callable[[str], None]
) -> Topology:
    """The subdivision attributes of ``mesh`` (``value(attr)`` reads one at the import's time). Malformed crease or
    corner data is dropped with a warning (``warn``) rather than failing the mesh."""

    def ints(attr) -> np.ndarray:
        return np.asarray(value(attr) or [], np.int64).reshape(-1)

    def floats(attr) -> np.ndarray:
        return np.asarray(value(attr) or [], np.float64).reshape(-1)

    topo = Topology(scheme=str(mesh.GetSubdivisionSchemeAttr().Get()))
    for name, attr in (
        ("interpolate_boundary", mesh.GetInterpolateBoundaryAttr()),
        ("face_varying_linear_interpolation", mesh.GetFaceVaryingLinearInterpolationAttr()),
        ("triangle_subdivision_rule", mesh.GetTriangleSubdivisionRuleAttr()),
    ):
        token = attr.Get()
        if token:
            setattr(topo, name, str(token))
    ci, cl, cs = (
        ints(mesh.GetCreaseIndicesAttr()),
        ints(mesh.GetCreaseLengthsAttr()),
        floats(mesh.GetCreaseSharpnessesAttr()),
    )
    if len(cl):
        edges = int((cl - 1).sum())
        if (
            cl.min() < 2
            or int(cl.sum()) != len(ci)
            or len(cs) not in (len(cl), edges)
            or (len(ci) and (ci.min() < 0 or ci.max() >= n_points))
        ):
            warn("creaseIndices/creaseLengths/creaseSharpnesses disagree; creases ignored")
        else:
            topo.crease_indices, topo.crease_lengths = ci.astype(np.int32), cl.astype(np.int32)
            topo.crease_sharpnesses = cs.astype(np.float32)
    ki, ks = ints(mesh.GetCornerIndicesAttr()), floats(mesh.GetCornerSharpnessesAttr())
    if len(ki):
        if len(ki) != len(ks) or ki.min() < 0 or ki.max() >= n_points:
            warn("cornerIndices/cornerSharpnesses disagree; corners ignored")
        else:
            topo.corner_indices, topo.corner_sharpnesses = ki.astype(np.int32), ks.astype(np.float32)
    holes = ints(mesh.GetHoleIndicesAttr())
    topo.hole_indices = np.unique(holes[(holes >= 0) & (holes < n_faces)]).astype(np.int32)
    return topo


class Surface:
    """A control cage refined uniformly to ``level``: triangles, their vertices and primvars over them.

    Triangles are counter-clockwise in the cage's own winding, the last level's quads split along their 0-2
    diagonal, faces in holes (and boundary faces under ``interpolateBoundary = none``) left out. Raises
    ``ValueError`` when OpenSubdiv cannot refine the mesh (the Loop scheme on a non-triangle, a face with fewer
    than 3 vertices) and ``RuntimeError`` when the extension is not built.
    """

    def __init__(
        self,
        topology: Topology,
        points: np.ndarray,
        counts: np.ndarray,
        indices: np.ndarray,
        level: int,
        *,
        limit: bool = True,
    ):
        if _native is None:
            raise RuntimeError("OpenSubdiv refinement is not built (install libosd-dev, then reinstall nbvh)")
        if topology.scheme not in SCHEMES:
            raise ValueError(f"unknown subdivisionScheme {topology.scheme!r}")
        self.topology = topology
        self.level = int(level)
        self.limit = limit
        self._points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        self._counts = np.ascontiguousarray(counts, np.int32).reshape(-1)
        self._indices = np.ascontiguousarray(indices, np.int32).reshape(-1)
        self._refiner = self._make([])
        self.triangles: np.ndarray = self._refiner.triangles()
        """(T, 3) int64 indices into :attr:`positions`."""
        self.base_faces: np.ndarray = self._refiner.base_faces()
        """(T,) int64 the cage face each triangle refines (for uniform primvars and GeomSubsets)."""
        self.positions: np.ndarray = self._refiner.vertex(self._points, limit)
        """(V, 3) float64 refined points (on the limit surface when ``limit``)."""

    def _make(self, face_varying: list[np.ndarray]):
        t = self.topology
        return _native.Refiner(
            t.scheme,
            len(self._points),
            self._counts,
            self._indices,
            t.crease_indices,
            t.crease_lengths,
            t.crease_sharpnesses,
            t.corner_indices,
            t.corner_sharpnesses,
            t.hole_indices,
            t.interpolate_boundary,
            t.face_varying_linear_interpolation,
            t.triangle_subdivision_rule,
            face_varying,
            self.level,
        )

    def vertex(self, values: np.ndarray) -> np.ndarray:
        """(V, k) refined per-point data interpolated with the scheme (USD ``vertex``)."""
        return self._refiner.vertex(_rows(values), self.limit)

    def varying(self, values: np.ndarray) -> np.ndarray:
        """(V, k) refined per-point data interpolated linearly (USD ``varying``)."""
        return self._refiner.varying(_rows(values))

    def face_varying(self, values: np.ndarray) -> np.ndarray:
        """(T * 3, k) refined per-corner data (USD ``faceVarying``), one row per triangle corner in
        :attr:`triangles` order. ``values`` has one row per cage corner; corners of one point with equal values
        are one face-varying value, so the data stays continuous there and has seams where it differs."""
        values = _rows(values)
        key = np.concatenate([self._indices[:, None].astype(np.float64), values], axis=1)
        unique, inverse = np.unique(key, axis=0, return_inverse=True)
        refiner = self._make([np.ascontiguousarray(inverse.reshape(-1), np.int32)])
        out = refiner.face_varying(0, np.ascontiguousarray(unique[:, 1:]), self.limit)
        return out.reshape(-1, values.shape[1])


def _rows(values: np.ndarray) -> np.ndarray:
    a = np.asarray(values, np.float64)
    return np.ascontiguousarray(a.reshape(len(a), -1))


def level_errors(topology: Topology, points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> tuple:
    """(e0, e1): estimated distances to the limit surface of the cage and of the level-1 refinement; level L >= 1
    is estimated at ``e1 / 4 ** (L - 1)``.

    Catmull-Clark and Loop: the largest distance between a refined point and its limit position (what OpenSubdiv's
    limit masks give), measured on the cage and on level 1. Bilinear: the limit is the refined points themselves;
    the error is that of splitting each non-planar quad in two triangles, a quarter of its twist
    ``|p0 - p1 + p2 - p3|`` (halved edges quarter it per level).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    counts = np.asarray(counts, np.int64).reshape(-1)
    indices = np.asarray(indices, np.int64).reshape(-1)
    if topology.scheme == "bilinear":
        starts = (np.cumsum(counts) - counts)[counts == 4]
        if not len(starts):
            return 0.0, 0.0
        q = points[indices[starts[:, None] + np.arange(4)]]
        e0 = float(np.linalg.norm(q[:, 0] - q[:, 1] + q[:, 2] - q[:, 3], axis=1).max()) / 4.0
        return e0, e0 / CONVERGENCE
    errors = []
    for level in (0, 1):
        s = Surface(topology, points, counts, indices, level, limit=False)
        refined = s.positions
        at_limit = s._refiner.vertex(s._points, True)
        errors.append(float(np.linalg.norm(at_limit - refined, axis=1).max()) if len(refined) else 0.0)
    return errors[0], errors[1]


def choose_level(errors: tuple, tolerance: float, max_level: int) -> int:
    """The smallest level in 0..max_level whose estimated error (:func:`level_errors`) is within ``tolerance``
    (an absolute distance in the mesh's units)."""
    e0, e1 = errors
    if e0 <= tolerance or max_level == 0:
        return 0
    if e1 <= tolerance:
        return 1
    return int(min(max_level, 1 + math.ceil(math.log(e1 / tolerance, CONVERGENCE) - 1e-9)))
