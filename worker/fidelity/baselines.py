"""Classical baselines for nbvh's size / fidelity comparisons, measured with the paper's size accounting.

* :func:`runtime_bytes` -- the in-memory size of a triangle asset as the paper counts it (vertex arrays,
  triangles, decoded textures and the full BVH, whose nodes are counted by building it).
* :func:`decimate_to_bytes` -- quadric edge-collapse decimation (``fast_simplification``) of the scene, part by
  connected part with one shared reduction ratio (no part vanishes), to the largest mesh whose
  :func:`runtime_bytes` fits a byte budget, keeping albedo (materials, UVs, vertex colours) and giving it smooth
  recomputed normals.
* :func:`draco_bytes` -- the on-disk size of the asset compressed with Draco (geometry, UVs, vertex colours) plus
  its textures as PNG.

Everything here is CPU-only and deterministic. ``fast_simplification`` keeps the mesh in C++ module globals, so
do not call :func:`decimate_to_bytes` from several threads of one process at once (processes are fine).
"""

from __future__ import annotations

import dataclasses
import io
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from nbvh.worker.assets.scene import TriangleScene
from nbvh.worker.bvh import build_bvh

__all__ = ["Decimated", "decimate_to_bytes", "downsample_textures", "draco_bytes", "runtime_bytes", "texture_levels"]

_MAX_RUNS = 12
"""Most decimation runs one :func:`decimate_to_bytes` call makes in its search (2-4 are typical)."""
_PART_FLOOR = 12
"""Fewest triangles a connected part is decimated to while the budget allows (a part with fewer is kept whole).
12 is a closed box: a block, a bolt or a leaf stays recognisable instead of vanishing, as in production
decimators. Only a target too small for every part at its floor lowers the floors, all together, to
:data:`_MIN_TARGET_COUNT`."""
_MIN_TARGET_COUNT = 4
"""Smallest per-part floor (a tetrahedron): "the minimum" mesh keeps ``min(part triangles, 4)`` per part."""
_MAX_RESPLITS = 8
"""Most times one run re-splits its target after parts stalled above theirs (1-2 in practice)."""
_CANDIDATES = 8
"""Original triangles (nearest centroids) examined for each exact nearest-triangle query."""


def runtime_bytes(scene: TriangleScene) -> int:
    """The paper's in-memory size of ``scene`` including its full BVH.

    ``scene.in_memory_bytes(nodes)`` with ``nodes`` the node count of ``build_bvh(positions, triangles)``
    (binary SAH, <= 2 triangles per leaf): 12 B per position and normal, 8 B per UV, 12 B per triangle, 4 B
    per decoded texel, 32 B per BVH node. Vertex colours and materials are not counted (as in the paper).
    """
    return int(scene.in_memory_bytes(build_bvh(scene.positions, scene.triangles).node_count))


@dataclass
class Decimated:
    """The result of :func:`decimate_to_bytes`."""

    scene: TriangleScene
    """The decimated scene (the input object itself when it already fits the target)."""
    runtime_bytes: int
    """:func:`runtime_bytes` of :attr:`scene`."""
    target_bytes: int
    """The requested budget."""
    triangles: int
    """Triangle count of :attr:`scene`."""
    reduction: float
    """Fraction of the original triangles removed, ``1 - triangles / original triangles``."""
    warning: str | None = None
    """Set when the target could not be met (textures alone exceed it, or even the smallest decimated mesh
    does -- the result is then that minimum and ``runtime_bytes > target_bytes``) or when the best mesh found
    fits but lies more than ``tolerance`` below the target (triangle granularity)."""
    runs: int = 0
    """How many decimation runs the search made."""


# --------------------------------------------------------------------------------------------------------------
# Geometry helpers


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of each row of ``p`` on triangle (a, b, c), all (n, 3) float64.

    Returns ((n,) squared distance, (n, 3) barycentric weights of a, b, c, in [0, 1], summing to 1).
    Ericson, Real-Time Collision Detection, 5.1.5, vectorised: later assignments are the higher-priority
    (earlier-returning) Voronoi regions of the scalar algorithm. Degenerate triangles get sensible weights.
    """
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    def div(num, den):
        return np.divide(num, den, out=np.zeros_like(num), where=den != 0)

    n = p.shape[0]
    w = np.empty((n, 3), dtype=np.float64)
    # inside the face
    s = va + vb + vc
    v_in, w_in = div(vb, s), div(vc, s)
    w[:] = np.stack([1.0 - v_in - w_in, v_in, w_in], axis=1)
    bad = s == 0
    w[bad] = (1.0, 0.0, 0.0)
    # edge BC
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    t = div(d4 - d3, (d4 - d3) + (d5 - d6))[m]
    w[m] = np.stack([np.zeros_like(t), 1.0 - t, t], axis=1)
    # edge AC
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = div(d2, d2 - d6)[m]
    w[m] = np.stack([1.0 - t, np.zeros_like(t), t], axis=1)
    # vertex C
    m = (d6 >= 0) & (d5 <= d6)
    w[m] = (0.0, 0.0, 1.0)
    # edge AB
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = div(d1, d1 - d3)[m]
    w[m] = np.stack([1.0 - t, t, np.zeros_like(t)], axis=1)
    # vertex B
    m = (d3 >= 0) & (d4 <= d3)
    w[m] = (0.0, 1.0, 0.0)
    # vertex A
    m = (d1 <= 0) & (d2 <= 0)
    w[m] = (1.0, 0.0, 0.0)
    np.clip(w, 0.0, 1.0, out=w)
    w /= w.sum(axis=1, keepdims=True)
    q = w[:, 0:1] * a + w[:, 1:2] * b + w[:, 2:3] * c
    diff = p - q
    return dot(diff, diff), w


def _row_ids(*columns: np.ndarray) -> np.ndarray:
    """Dense ids of the distinct rows of the horizontally stacked float32 ``columns`` (bitwise, -0 == +0)."""
    bits = np.concatenate(
        [(np.asarray(col, dtype=np.float32) + np.float32(0.0)).view(np.uint32) for col in columns], axis=1
    )
    _, inverse = np.unique(bits, axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64)


@dataclass
class _Run:
    """One decimation run: the parts' fast_simplification outputs plus the split vertices and their byte count."""

    target_count: int  # nominal total triangle target, split over the parts by _Prepared.targets
    part_floor: int  # the per-part floor of this run (_PART_FLOOR unless the target forced it lower)
    at_minimum: bool  # every part at its smallest target: this run is the minimum mesh
    points: np.ndarray  # (J, 3) float64 decimated welded vertices, part by part in part order
    faces: np.ndarray  # (T', 3) int32 into points, part by part
    collapses: np.ndarray  # (K, 2) int64 collapse history of all parts, in _Prepared's sorted-vertex space
    source: np.ndarray  # (T',) index into _Prepared.kept: the original triangle behind each output one
    vertex_keys: np.ndarray  # (V',) sorted keys j * charts + chart of the output (split) vertices
    triangles: np.ndarray  # (T', 3) int32 into the split vertices
    bytes: int


class _Prepared:
    """Per-scene data shared by every run of one search: the welded mesh, its parts, charts and search trees."""

    def __init__(self, scene: TriangleScene) -> None:
        scene.validate()
        self.scene = scene
        pos32 = np.asarray(scene.positions, dtype=np.float32)
        tri = np.asarray(scene.triangles, dtype=np.int64)
        # 1. Weld by exact position: the decimator must see one connected surface, not islands cut at
        #    UV / normal seams (seams would otherwise be decimated independently on each side and crack).
        weld = _row_ids(pos32)
        self.weld_positions = np.zeros((int(weld.max()) + 1, 3), dtype=np.float64)
        self.weld_positions[weld] = pos32
        tri_w = weld[tri]
        distinct = (tri_w[:, 0] != tri_w[:, 1]) & (tri_w[:, 1] != tri_w[:, 2]) & (tri_w[:, 0] != tri_w[:, 2])
        self.kept = np.flatnonzero(distinct)
        if self.kept.size == 0:
            raise ValueError("the scene has no triangle with three distinct vertex positions to decimate")
        self.kept_tri = tri[self.kept]  # split-vertex indices
        self.kept_tri_w = np.ascontiguousarray(tri_w[self.kept], dtype=np.int32)
        self._init_parts()
        # 3. Charts: connected components of the triangles over vertices welded by (position, uv, colour).
        #    A decimated vertex gets one copy per chart it touches, so seams stay split and keep their albedo.
        attrs = [pos32] + [a for a in (scene.uvs, scene.vertex_colors) if a is not None]
        attr_ids = weld if len(attrs) == 1 else _row_ids(*attrs)
        a = attr_ids[self.kept_tri]
        n = int(attr_ids.max()) + 1
        rows = np.concatenate([a[:, 0], a[:, 1]])
        cols = np.concatenate([a[:, 1], a[:, 2]])
        graph = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n, n))
        self.chart_count, comp = connected_components(graph, directed=False)
        self.chart = comp[a[:, 0]].astype(np.int64)  # (Tk,) chart of each kept triangle
        # 4. Original kept triangles as float64 corner arrays and a centroid tree for nearest-triangle queries.
        p64 = pos32.astype(np.float64)
        self.corners = (p64[self.kept_tri[:, 0]], p64[self.kept_tri[:, 1]], p64[self.kept_tri[:, 2]])
        self.centroids = (self.corners[0] + self.corners[1] + self.corners[2]) / 3.0
        self.tree = cKDTree(self.centroids)
        lo, hi = self.weld_positions.min(axis=0), self.weld_positions.max(axis=0)
        self.chart_spacing = 4.0 * float(np.linalg.norm(hi - lo)) + 1.0
        self._chart_tree: cKDTree | None = None
        self._part_tree: cKDTree | None = None
        self.texture_bytes = int(sum(t.nbytes_decoded for t in scene.textures))
        self.has_uvs = scene.uvs is not None

    def _init_parts(self) -> None:
        """2. Parts: connected components of the kept triangles over the welded vertices, each decimated alone.

        Sets up the *sorted-vertex space*: the welded vertices used by kept triangles ordered by part, then by
        welded id, so part ``p`` owns the contiguous range ``part_vstart[p] : + part_vcount[p]`` (and its
        triangles, ordered by part stably, the range ``part_tstart[p] : + part_tri[p]``). A part's local vertex
        index is its offset in that range, which is what fast_simplification sees and reports collapses in.
        """
        tw = self.kept_tri_w.astype(np.int64)
        nw = self.weld_positions.shape[0]
        graph = coo_matrix(
            (
                np.ones(2 * tw.shape[0], dtype=np.int8),
                (np.concatenate([tw[:, 0], tw[:, 1]]), np.concatenate([tw[:, 1], tw[:, 2]])),
            ),
            shape=(nw, nw),
        )
        _, label = connected_components(graph, directed=False)
        used = np.unique(tw)  # ascending welded ids
        part_labels, v_part = np.unique(label[used], return_inverse=True)
        v_part = v_part.reshape(-1)
        self.part_count = int(part_labels.size)
        self.tri_part = np.searchsorted(part_labels, label[tw[:, 0]]).astype(np.int64)  # (Tk,) part, kept order
        perm = np.argsort(v_part, kind="stable")
        self.order_v = used[perm]  # sorted-vertex index -> welded id
        self.sv_part = v_part[perm]  # part of each sorted vertex
        sv_of_weld = np.full(nw, -1, dtype=np.int64)
        sv_of_weld[self.order_v] = np.arange(self.order_v.size)
        self.part_vcount = np.bincount(v_part, minlength=self.part_count).astype(np.int64)
        self.part_vstart = np.concatenate([[0], np.cumsum(self.part_vcount)[:-1]]).astype(np.int64)
        self.tri_order = np.argsort(self.tri_part, kind="stable")  # sorted-triangle index -> kept index
        self.st_part = self.tri_part[self.tri_order]
        self.part_tri = np.bincount(self.tri_part, minlength=self.part_count).astype(np.int64)
        self.part_tstart = np.concatenate([[0], np.cumsum(self.part_tri)[:-1]]).astype(np.int64)
        self.faces_sv = sv_of_weld[tw[self.tri_order]]  # (Tk, 3) in sorted-vertex space
        self.faces_local = np.ascontiguousarray(self.faces_sv - self.part_vstart[self.st_part][:, None], dtype=np.int32)
        self.weld_sorted = np.ascontiguousarray(self.weld_positions[self.order_v])
        self.min_count = int(np.minimum(self.part_tri, _MIN_TARGET_COUNT).sum())
        self.part_stall = np.zeros(self.part_count, dtype=np.int64)
        """Per part, the fewest triangles fast_simplification returned for a smaller target (0: never stalled):
        its iteration limit and flip test can leave a part far above a small target (a UV sphere's 288-valent
        pole fans stop it at 6-9 % of its triangles), so the part is held there and the ratio is solved over the
        others."""
        self.stall_piece: dict[int, tuple | None] = {}
        """The stalled result of each part in :attr:`part_stall`, reused for a target of exactly that count."""

    def targets(self, count: int) -> tuple[np.ndarray, int]:
        """Split a total triangle target over the parts: ``(per-part targets, per-part floor)``.

        Every part gets ``clip(r * n, lower, n)`` triangles (``n`` its triangle count, ``lower`` the larger of
        ``min(n, floor)`` and the part's known stall count) for one shared reduction ratio ``r``, rounded by
        largest remainder (ties to the lower part index) so the targets sum to ``count`` exactly (when the lower
        bounds leave room). ``floor`` is :data:`_PART_FLOOR`, or the largest smaller value (at least
        :data:`_MIN_TARGET_COUNT`) whose lower bounds alone fit ``count``. ``count`` is clipped to
        ``[min_count, kept triangles]``.
        """
        n = self.part_tri
        count = int(min(max(count, self.min_count), int(n.sum())))
        floor = _PART_FLOOR
        while floor > _MIN_TARGET_COUNT and int(np.maximum(np.minimum(n, floor), self.part_stall).sum()) > count:
            floor -= 1
        f = np.maximum(np.minimum(n, floor), self.part_stall)
        if int(f.sum()) >= count:
            return f, floor
        nf = n.astype(np.float64)
        lo_r, hi_r = 0.0, 1.0  # sum clip(r n, f, n) is monotone, continuous in r
        for _ in range(64):
            mid = 0.5 * (lo_r + hi_r)
            if np.clip(mid * nf, f, n).sum() < count:
                lo_r = mid
            else:
                hi_r = mid
        x = np.clip(hi_r * nf, f, n)
        t = np.minimum(np.maximum(np.floor(x).astype(np.int64), f), n)
        frac = x - t
        rem = count - int(t.sum())
        while rem > 0:  # one pass in practice (rem < number of fractional x)
            idx = np.flatnonzero(t < n)
            idx = idx[np.lexsort((idx, -frac[idx]))][:rem]
            t[idx] += 1
            frac[idx] = -1.0
            rem -= idx.size
        while rem < 0:  # only after float slop
            idx = np.flatnonzero(t > f)
            idx = idx[np.lexsort((-idx, frac[idx]))][:-rem]
            t[idx] -= 1
            rem += idx.size
        return t, floor

    # -- nearest original triangle -----------------------------------------------------------------------------

    def nearest_triangles(
        self, points: np.ndarray, charts: np.ndarray | None = None, parts: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index into ``kept`` of the original triangle nearest to each point (restricted to chart ``charts[i]``
        or part ``parts[i]`` when given), the squared distance and the barycentric weights of the closest
        point on it.

        The exact point-triangle distance is minimised over the triangles with the ``_CANDIDATES`` nearest
        centroids (of the point's chart / part when restricted). A restricted search asks the plain tree first
        and re-asks, for the points with a candidate outside their group, a tree with ``group * spacing`` as a
        4th coordinate, farther than any distance inside the scene, so the group's nearest centroids come first
        (where all plain candidates are in the group, both trees give the same ones).
        """
        k = min(_CANDIDATES, self.kept.size)
        groups: np.ndarray | None
        labels: np.ndarray | None
        if charts is not None:
            groups, labels = charts, self.chart
        elif parts is not None and self.part_count > 1:
            groups, labels = parts, self.tri_part
        else:
            groups = labels = None
        idx = self.tree.query(points, k=k)[1].reshape(points.shape[0], k)
        if groups is not None and labels is not None:
            redo = np.flatnonzero(np.any(labels[idx] != groups[:, None], axis=1))
            if redo.size:
                tree = self._group_tree(charts is not None)
                q = np.column_stack([points[redo], groups[redo].astype(np.float64) * self.chart_spacing])
                idx[redo] = tree.query(q, k=k)[1].reshape(redo.size, k)
        flat = idx.reshape(-1)
        rep = np.repeat(points, k, axis=0)
        d2, w = _closest_on_triangles(rep, self.corners[0][flat], self.corners[1][flat], self.corners[2][flat])
        d2 = d2.reshape(-1, k)
        if groups is not None and labels is not None:
            d2 = np.where(labels[idx] == groups[:, None], d2, np.inf)
        best = np.argmin(d2, axis=1)
        rows = np.arange(points.shape[0])
        return idx[rows, best], d2[rows, best], w.reshape(-1, k, 3)[rows, best]

    def _group_tree(self, by_chart: bool) -> cKDTree:
        """The (lazily built) centroid tree with ``chart * spacing`` or ``part * spacing`` as 4th coordinate."""
        tree = self._chart_tree if by_chart else self._part_tree
        if tree is None:
            labels = self.chart if by_chart else self.tri_part
            tree = cKDTree(np.column_stack([self.centroids, labels.astype(np.float64) * self.chart_spacing]))
            if by_chart:
                self._chart_tree = tree
            else:
                self._part_tree = tree
        return tree

    # -- one run -----------------------------------------------------------------------------------------------

    def run(self, target_count: int, agg: float) -> _Run:
        """Decimate every part to its share of ``target_count`` triangles, split per chart, count the bytes.

        A part whose target is its whole triangle count is copied, not decimated; a decimated part that comes
        back below its floor (fast_simplification can overshoot a target by a collapse or two) is redone with a
        correspondingly higher target, or kept whole once that reaches its triangle count. A part that stalls
        above its target records that count (``part_stall``) and the split is redone, so the other parts get
        the triangles it could not give up (parts whose target did not change are not decimated again).
        """
        n = self.part_tri
        done: dict[int, tuple[int, tuple | None]] = {}  # part -> (its target, its piece or None: whole)
        for _ in range(_MAX_RESPLITS):
            targets, floor = self.targets(target_count)
            stalled = False
            for p in np.flatnonzero(targets < n).tolist():
                target = int(targets[p])
                if p in done and done[p][0] == target:
                    continue
                if target == self.part_stall[p] and p in self.stall_piece:
                    done[p] = (target, self.stall_piece[p])
                    continue
                piece, stall = self._decimate_part(p, target, min(int(n[p]), floor), agg)
                done[p] = (target, piece)
                if stall and (self.part_stall[p] == 0 or stall < self.part_stall[p]):
                    self.part_stall[p] = stall
                    self.stall_piece[p] = piece  # also the part's result for a target of exactly `stall`
                    stalled = True
            if not stalled:
                break
        at_minimum = floor == _MIN_TARGET_COUNT and bool(
            np.all(targets == np.maximum(np.minimum(n, _MIN_TARGET_COUNT), self.part_stall))
        )
        whole = np.ones(self.part_count, dtype=bool)
        out_v, out_t = self.part_vcount.copy(), n.copy()
        pieces = []
        for p in np.flatnonzero(targets < n).tolist():
            piece = done[p][1]
            if piece is None:
                continue
            whole[p] = False
            out_v[p], out_t[p] = piece[1].shape[0], piece[2].shape[0]
            pieces.append(piece)

        # Assemble part by part in part order: whole parts vectorised, decimated ones piece by piece.
        vo = np.concatenate([[0], np.cumsum(out_v)[:-1]]).astype(np.int64)
        to = np.concatenate([[0], np.cumsum(out_t)[:-1]]).astype(np.int64)
        points = np.empty((int(out_v.sum()), 3), dtype=np.float64)
        faces = np.empty((int(out_t.sum()), 3), dtype=np.int64)
        sv = np.flatnonzero(whole[self.sv_part])
        pv = self.sv_part[sv]
        points[vo[pv] + sv - self.part_vstart[pv]] = self.weld_sorted[sv]
        st = np.flatnonzero(whole[self.st_part])
        pt = self.st_part[st]
        whole_rows = to[pt] + st - self.part_tstart[pt]
        faces[whole_rows] = self.faces_local[st] + vo[pt][:, None]
        for p, pts, fcs, _ in pieces:
            points[vo[p] : vo[p] + pts.shape[0]] = pts
            faces[to[p] : to[p] + fcs.shape[0]] = fcs + vo[p]
        collapses = (
            np.concatenate([c.reshape(-1, 2) for *_, c in pieces]) if pieces else np.zeros((0, 2), dtype=np.int64)
        )
        face_part = np.repeat(np.arange(self.part_count), out_t)

        # Material / chart source: a copied triangle is its own; a decimated one takes its part's nearest.
        source = np.empty(faces.shape[0], dtype=np.int64)
        source[whole_rows] = self.tri_order[st]
        decimated = np.ones(faces.shape[0], dtype=bool)
        decimated[whole_rows] = False
        if decimated.any():
            centroids = points[faces[decimated]].mean(axis=1)
            source[decimated] = self.nearest_triangles(centroids, parts=face_part[decimated])[0]
        keys = faces * self.chart_count + self.chart[source][:, None]
        vertex_keys, inverse = np.unique(keys.reshape(-1), return_inverse=True)
        triangles = inverse.reshape(-1, 3).astype(np.int32)
        positions = points[vertex_keys // self.chart_count].astype(np.float32)
        nodes = build_bvh(positions, triangles).node_count
        counting = TriangleScene(  # only counts and the presence of uvs matter to in_memory_bytes
            positions=positions,
            triangles=triangles,
            normals=positions,
            material_ids=np.zeros(triangles.shape[0], np.int32),
            materials=self.scene.materials,
            textures=self.scene.textures,
            uvs=np.zeros((positions.shape[0], 2), np.float32) if self.has_uvs else None,
        )
        return _Run(
            int(target_count),
            floor,
            at_minimum,
            points,
            faces.astype(np.int32),
            collapses,
            source,
            vertex_keys,
            triangles,
            int(counting.in_memory_bytes(nodes)),
        )

    def _decimate_part(self, p: int, target: int, need: int, agg: float) -> tuple[tuple | None, int]:
        """Part ``p`` simplified to ``target`` triangles, with at least ``need``: a result below it is redone
        with the target raised by the deficit. Returns ``((p, points, faces, collapses in sorted-vertex space)
        or None -- keep the part whole, once the target reaches its triangle count --, stall)``, ``stall`` the
        triangle count when fast_simplification stopped above the target it was given, else 0."""
        import fast_simplification

        vs, nv = int(self.part_vstart[p]), int(self.part_vcount[p])
        ts, nt = int(self.part_tstart[p]), int(self.part_tri[p])
        pts_in, faces_in = self.weld_sorted[vs : vs + nv], self.faces_local[ts : ts + nt]
        while target < nt:
            pts, fcs, col = fast_simplification.simplify(
                pts_in, faces_in, target_count=target, agg=agg, return_collapses=True
            )
            fcs = np.asarray(fcs).reshape(-1, 3)
            got = fcs.shape[0]
            if got >= need:
                piece = (p, np.asarray(pts, dtype=np.float64), fcs, np.asarray(col, dtype=np.int64) + vs)
                return piece, (got if got > target else 0)
            target += need - got
        return None, 0

    def vertex_mapping(self, run: _Run) -> np.ndarray | None:
        """(welded vertices,) index of the decimated vertex each original welded vertex collapsed into (-1 for
        none), from the collapse history; None if replaying it does not reproduce ``run.faces`` exactly.

        fast_simplification only deletes the triangles holding both ends of a collapse and compacts vertices
        and triangles in their original order, so following every vertex's collapses to its final vertex
        (pointer jumping), the original triangles that stay non-degenerate, renumbered over the final vertices
        in sorted-vertex order, must be ``run.faces`` -- which is checked (the same replay as
        ``fast_simplification.replay_simplification``, done for all parts at once).
        """
        parent = np.arange(self.order_v.size, dtype=np.int64)
        if run.collapses.size:
            parent[run.collapses[:, 1]] = run.collapses[:, 0]
        while True:
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
        m = parent[self.faces_sv]
        alive = (m[:, 0] != m[:, 1]) & (m[:, 1] != m[:, 2]) & (m[:, 0] != m[:, 2])
        final = np.unique(m[alive])
        if final.size != run.points.shape[0]:
            return None
        index = np.full(parent.size, -1, dtype=np.int64)
        index[final] = np.arange(final.size)
        if not np.array_equal(index[m[alive]], run.faces):
            return None
        mapping = np.full(self.weld_positions.shape[0], -1, dtype=np.int64)
        mapping[self.order_v] = index[parent]
        return mapping

    # -- attributes of the chosen run --------------------------------------------------------------------------

    def finish(self, run: _Run) -> TriangleScene:
        """Build the decimated scene of ``run``: positions, triangles, materials, uvs, colours, normals."""
        scene, charts = self.scene, self.chart_count
        vj = run.vertex_keys // charts  # decimated welded vertex of each split vertex
        vc = run.vertex_keys % charts  # its chart
        vpos = run.points[vj]
        nv = vj.size

        # Which original (welded) vertices collapsed into each decimated vertex: the replayed collapses.
        mapping = self.vertex_mapping(run)
        if mapping is None:  # pragma: no cover - nearest decimated vertex as the cluster proxy
            mapping = cKDTree(run.points).query(self.weld_positions)[1].astype(np.int64)

        # Candidates for split vertex (j, c): the original triangles of chart c touching a welded vertex that
        # collapsed into j. The attribute source is the one whose closest point to the vertex is nearest.
        tk = self.kept.size
        pj = mapping[self.kept_tri_w.astype(np.int64)]  # (Tk, 3)
        pair_tri = np.repeat(np.arange(tk), 3)
        pair_j = pj.reshape(-1)
        ok = pair_j >= 0
        pair_key = pair_j[ok] * charts + self.chart[pair_tri[ok]]
        pair_tri = pair_tri[ok]
        slot = np.searchsorted(run.vertex_keys, pair_key)
        slot = np.minimum(slot, nv - 1)
        ok = run.vertex_keys[slot] == pair_key
        combo = np.unique(slot[ok] * np.int64(tk) + pair_tri[ok])  # a triangle counts once per vertex
        slot, pair_tri = combo // tk, combo % tk
        d2, w = _closest_on_triangles(
            vpos[slot], self.corners[0][pair_tri], self.corners[1][pair_tri], self.corners[2][pair_tri]
        )
        order = np.lexsort((pair_tri, d2, slot))  # by vertex, then distance, then triangle (ties)
        slot_sorted = slot[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = slot_sorted[1:] != slot_sorted[:-1]
        src_tri = np.full(nv, -1, dtype=np.int64)
        src_d2 = np.full(nv, np.inf)
        src_w = np.zeros((nv, 3), dtype=np.float64)
        src_tri[slot_sorted[first]] = pair_tri[order[first]]
        src_d2[slot_sorted[first]] = d2[order[first]]
        src_w[slot_sorted[first]] = w[order[first]]
        # The decimated vertex may sit beyond the triangles of its collapsed-in vertices (quadric placement),
        # so the chart's triangles with the nearest centroids are candidates too; the closest point wins.
        t, dd, ww = self.nearest_triangles(vpos, vc)
        better = dd < src_d2
        src_tri[better], src_w[better] = t[better], ww[better]

        corner = self.kept_tri[src_tri]  # (V', 3) split-vertex indices of the source triangle

        def interpolate(attr: np.ndarray) -> np.ndarray:
            a = np.asarray(attr, dtype=np.float64)
            return np.einsum("vk,vkc->vc", src_w, a[corner])

        uvs = interpolate(scene.uvs).astype(np.float32) if scene.uvs is not None else None
        colors = interpolate(scene.vertex_colors).astype(np.float32) if scene.vertex_colors is not None else None
        orig_n = interpolate(scene.normals)
        orig_len = np.linalg.norm(orig_n, axis=1, keepdims=True)
        orig_n = np.where(orig_len > 1e-12, orig_n / np.where(orig_len > 1e-12, orig_len, 1.0), (0.0, 0.0, 1.0))

        # Smooth area-weighted normals over the decimated welded vertices (so UV seams do not show), oriented
        # like the original normals where they disagree with the winding.
        fp = run.points[run.faces]
        fn = np.cross(fp[:, 1] - fp[:, 0], fp[:, 2] - fp[:, 0])
        acc = np.zeros((run.points.shape[0], 3), dtype=np.float64)
        idx = run.faces.reshape(-1)
        for axis in range(3):
            acc[:, axis] = np.bincount(idx, weights=np.repeat(fn[:, axis], 3), minlength=run.points.shape[0])
        n = acc[vj]
        length = np.linalg.norm(n, axis=1, keepdims=True)
        good = (length > 1e-30) & np.isfinite(length)
        n = np.where(good, n / np.where(good, length, 1.0), orig_n)
        flip = np.einsum("ij,ij->i", n, orig_n) < 0
        n[flip] = -n[flip]

        material_ids = np.asarray(scene.material_ids)[self.kept[run.source]].astype(np.int32)
        out = TriangleScene(
            positions=vpos.astype(np.float32),
            triangles=run.triangles,
            normals=n.astype(np.float32),
            material_ids=material_ids,
            materials=list(scene.materials),
            textures=list(scene.textures),
            uvs=uvs,
            vertex_colors=colors,
        )
        out.validate()
        return out


# --------------------------------------------------------------------------------------------------------------
# Public API


def downsample_textures(scene: TriangleScene, halvings: int) -> TriangleScene:
    """``scene`` with every texture ``halvings`` mip levels smaller: 2 x 2 texels averaged per level, in linear
    light (a side of odd length drops its last row or column; a side of 1 stays 1). Texture coordinates address
    a texture by its extent, so the UVs stay valid. ``halvings`` 0 returns ``scene`` itself."""
    if halvings <= 0 or not scene.textures:
        return scene
    textures = [dataclasses.replace(t, pixels=_mip(t.pixels, halvings)) for t in scene.textures]
    return dataclasses.replace(scene, textures=textures)


def _halved(h: int, w: int) -> tuple[int, int]:
    """A mip level's size from the one above: each side halved (rounded down), a side of 1 kept."""
    return (h // 2 if h > 1 else 1), (w // 2 if w > 1 else 1)


def _mip(pixels: np.ndarray, halvings: int) -> np.ndarray:
    out = np.asarray(pixels, np.float64)
    for _ in range(halvings):
        h, w = out.shape[:2]
        if h == 1 and w == 1:
            break
        h2, w2 = _halved(h, w)
        fy, fx = (2 if h > 1 else 1), (2 if w > 1 else 1)
        out = out[: h2 * fy, : w2 * fx].reshape(h2, fy, w2, fx, -1).mean(axis=(1, 3))
    return out.astype(np.float32)


def texture_levels(scene: TriangleScene, target_bytes: int, smallest_share: float = 1 / 64) -> list[int]:
    """The mip levels worth trying for a decimated baseline of ``target_bytes``: from the first at which the
    textures leave room for geometry (under ``target_bytes``) down to the first at which they take at most
    ``smallest_share`` of it, or are 1 x 1. ``[0]`` for an untextured scene. A production decimator at a byte
    budget lowers texture resolution too; which split of the bytes renders best depends on the asset, so the
    caller scores each."""
    if not scene.textures:
        return [0]
    shapes = [t.pixels.shape[:2] for t in scene.textures]  # sizes only: no texel is filtered to choose levels
    levels: list[int] = []
    for level in range(32):
        texture_bytes = 4 * sum(h * w for h, w in shapes)  # Texture.nbytes_decoded: 8-bit RGBA
        if texture_bytes < target_bytes:
            levels.append(level)
        if texture_bytes <= smallest_share * target_bytes or all(s == (1, 1) for s in shapes):
            break
        shapes = [_halved(h, w) for h, w in shapes]
    return levels or [level]


def decimate_to_bytes(
    scene: TriangleScene, target_bytes: int, *, tolerance: float = 0.02, agg: float = 7.0
) -> Decimated:
    """Quadric-decimate ``scene`` to the largest mesh whose :func:`runtime_bytes` is ``<= target_bytes``.

    **Parts.** After welding vertices by exact position, the scene's connected parts (components over shared
    welded vertices) are decimated one by one with ``fast_simplification.simplify`` (Fast-Quadric-Mesh-
    Simplification; ``agg`` is its aggressiveness), all with one shared reduction ratio ``r``: a part of ``n``
    triangles gets the target ``clip(r * n, min(n, 12), n)`` (``_PART_FLOOR``; targets rounded by largest
    remainder so they sum to the run's total ``N``). So no part vanishes: a part of at most 12 triangles is
    copied as is, a larger one keeps at least 12 (a closed box) -- a 12-triangle block next to a 200k-triangle
    sphere stays a block, as in production decimators. (Decimating the whole scene as one mesh lets the
    collapse-error threshold, global to one ``simplify`` call, delete small parts entirely at small budgets;
    fast_simplification exposes no error threshold that several calls could share, so the ratio is what is
    shared.) Parts already at their target are not decimated at all and are copied vectorised, so scenes with
    many small parts (instances, foliage) cost one cheap ``simplify`` call per part that is actually reduced
    (calling them one by one measured faster than one merged call, and a merged call could starve a part).
    Only when a target is too small for every part at 12 triangles do the floors shrink, all together, down
    to ``min(n, 4)`` (a tetrahedron: "the minimum"), and :attr:`Decimated.warning` says so. A part that
    fast_simplification cannot bring down to its target (its iteration limit / flip test stall, e.g. on a UV
    sphere's high-valence poles) is held at the count it reached and the ratio is solved over the other parts,
    so they use the bytes it could not give up.

    **Search.** Each run splits a total target ``N`` over the parts as above, decimates them from the original
    and measures the result's exact runtime bytes (split vertices counted, BVH built). ``N`` is searched by
    regula falsi on a bracket -- the first guess from a bytes-linear-in-triangles model through the original,
    later ones interpolated between the largest fitting and smallest non-fitting run, bisection when
    interpolation stalls -- until a run lands in ``[target * (1 - tolerance), target]``, the bracket closes,
    or ``_MAX_RUNS`` runs. 2-4 runs are typical.

    * The scene already fits: it is returned unchanged (the same object), ``reduction`` 0.
    * Textures are kept as they are and their decoded bytes count. If they alone reach the target, or even
      the minimum does not fit, the minimum is returned with :attr:`Decimated.warning` set and
      ``runtime_bytes > target_bytes``.
    * Welding can make even the undecimated mesh smaller than the original (a flat-shaded mesh stores every
      corner separately); if that full-count mesh fits it is returned (``reduction`` 0) with a warning saying
      the target was not approached.

    **Topology.** Vertices are welded by exact position before decimation, so UV / normal seams do not become
    borders that would be decimated independently on each side and open cracks (and do not cut a surface into
    separate parts). Triangles degenerate after welding (two corners at one position) are dropped. Material
    boundaries are not constrained, so they become as coarse as the surrounding mesh.

    **Attributes** (albedo is kept):

    * material of an output triangle: that of the original triangle of the same part nearest to its centroid
      (exact point-triangle distance over the part's triangles with the 8 nearest centroids), so a part
      touching another (a block on the ground) keeps its own material; a part copied whole keeps its own;
    * UV charts: original triangles connected through vertices equal in (position, uv, colour) form charts;
      an output vertex gets one copy per chart of the triangles using it (chart = that of the triangle's
      material source), so UV / colour seams stay split and are counted in the bytes;
    * UV / vertex colour of an output vertex copy: interpolated (barycentric) at the closest point of the
      original surface of its chart. Candidates: (a) the chart's original triangles touching a vertex that
      collapsed into it, from the replayed collapse history (original -> decimated vertex, as
      ``fast_simplification.replay_simplification`` computes it; the replay reproduces ``simplify``'s faces
      exactly, which is checked), and (b) the chart's triangles with the 8 nearest centroids, because quadric
      placement can move a vertex beyond the triangles of its own collapse cluster (on a wavy grid (a) alone
      mis-assigned UVs by up to 0.015). (a) guarantees the topologically right triangles are considered even
      when they are large (centroid far); the chart restriction keeps seams apart. Why not the nearest
      original vertex (cKDTree): it can be up to an original edge away -- a visible albedo shift on coarse
      meshes, exactly wrong on linear UVs -- and it ignores charts (at a seam it picks either side). Why not
      the mapping alone: it names a collapsed-in vertex, not a point on the surface, and the choice among a
      cluster's vertices is arbitrary;
    * normals: recomputed area-weighted from the decimated geometry over welded vertices (smooth shading,
      hard edges and seams smoothed), flipped per vertex where they disagree with the original normal
      interpolated as above, so the source's orientation convention is kept.

    The result passes :meth:`TriangleScene.validate`; it is deterministic for a given input.
    """
    if isinstance(target_bytes, bool) or not isinstance(target_bytes, (int, np.integer)) or target_bytes <= 0:
        raise ValueError(f"target_bytes must be a positive int, got {target_bytes!r}")
    if not 0.0 <= float(tolerance) < 1.0:
        raise ValueError(f"tolerance must be in [0, 1), got {tolerance!r}")
    target = int(target_bytes)
    original_triangles = scene.triangle_count
    original_bytes = runtime_bytes(scene)
    if original_bytes <= target:
        return Decimated(scene, original_bytes, target, original_triangles, 0.0)

    prep = _Prepared(scene)
    total = int(prep.kept.size)
    window_low = target * (1.0 - float(tolerance))
    aim = target * (1.0 - 0.5 * float(tolerance)) if tolerance > 0 else target - 0.5
    runs = 0

    def minimum() -> _Run:
        nonlocal runs
        runs += 1
        return prep.run(prep.min_count, agg)

    def below_minimum(r: _Run) -> str:
        return (
            f"target {target} B is below the smallest decimated mesh ({r.faces.shape[0]} triangles, {r.bytes} "
            f"B, each of the {prep.part_count} parts kept at >= min(its triangles, {r.part_floor})); "
            f"returned that minimum"
        )

    def result(r: _Run, warning: str | None) -> Decimated:
        out = prep.finish(r)
        return Decimated(
            out, r.bytes, target, out.triangle_count, 1.0 - out.triangle_count / original_triangles, warning, runs
        )

    if prep.texture_bytes >= target:
        r = minimum()
        return result(
            r,
            f"the textures alone take {prep.texture_bytes} B >= target {target} B (textures are "
            f"not decimated); returned the minimum mesh ({r.faces.shape[0]} triangles, {r.bytes} B)",
        )

    lo: _Run | None = None  # largest fitting run so far
    # Smallest non-fitting count; the original is the first anchor, one past the largest count a run can use
    # (welding may make the full-count run smaller than the original, even small enough to fit).
    hi_count, hi_bytes = total + 1, float(original_bytes)
    floor = prep.min_count
    same_side = 0
    last_side = 0
    while runs < _MAX_RUNS:
        lo_count = lo.target_count if lo is not None else 0
        lo_bytes = float(lo.bytes) if lo is not None else float(prep.texture_bytes)
        if lo is not None and hi_count - lo_count <= 1:
            break
        if same_side >= 2 and lo is not None:
            guess = 0.5 * (lo_count + hi_count)
        elif hi_bytes > lo_bytes:
            guess = lo_count + (aim - lo_bytes) * (hi_count - lo_count) / (hi_bytes - lo_bytes)
        else:
            guess = 0.5 * (lo_count + hi_count)
        count = int(round(guess))
        count = min(max(count, lo_count + 1, floor), hi_count - 1)
        if lo is None and count <= floor:  # the minimum decides: it fits (search up from it) or nothing does
            r = minimum()
            if r.bytes > target:
                return result(r, below_minimum(r))
            lo, last_side, same_side = r, 1, 1
            if r.bytes >= window_low:
                break
            continue
        r = prep.run(count, agg)
        runs += 1
        side = 1 if r.bytes <= target else -1
        if side < 0 and r.at_minimum and lo is None:  # parts stalled: this already is the minimum, too large
            return result(r, below_minimum(r))
        same_side = same_side + 1 if side == last_side else 1
        last_side = side
        if side > 0:
            lo = r
            if r.bytes >= window_low:
                break
        else:
            hi_count, hi_bytes = count, float(r.bytes)

    if lo is None:
        r = minimum()
        if r.bytes > target:
            return result(r, below_minimum(r))
        lo = r
    notes = []
    if lo.bytes < window_low and lo.target_count >= total:
        notes.append(
            f"no decimation needed: the re-indexed full mesh (vertices welded by position, split only at "
            f"UV / colour seams, smooth normals) takes {lo.bytes} B, "
            f"{100.0 * (1.0 - lo.bytes / target):.2f}% below the target"
        )
    elif lo.bytes < window_low:
        notes.append(
            f"best fitting mesh ({lo.bytes} B) is {100.0 * (1.0 - lo.bytes / target):.2f}% below the "
            f"target, outside the {100.0 * tolerance:g}% tolerance, after {runs} runs"
        )
    if lo.part_floor < _PART_FLOOR and prep.part_count > 1:
        notes.append(
            f"the target leaves no room for {_PART_FLOOR} triangles in each of the {prep.part_count} "
            f"parts: parts were kept at >= min(their triangles, {lo.part_floor})"
        )
    return result(lo, "; ".join(notes) if notes else None)


def _linear_to_srgb8(rgb: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)
    return np.clip(np.rint(s * 255.0), 0, 255).astype(np.uint8)


def png_bytes(pixels: np.ndarray) -> int:
    """Size of a decoded texture re-encoded as an 8-bit sRGB RGB PNG (Pillow, zlib level 9)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(_linear_to_srgb8(pixels[..., :3]), mode="RGB").save(buf, format="PNG", compress_level=9)
    return len(buf.getvalue())


def draco_bytes(
    scene: TriangleScene,
    *,
    quantization_bits: int = 14,
    compression_level: int = 7,
    tex_coord_quantization_bits: int = 12,
    include_normals: bool = False,
    normal_quantization_bits: int = 10,
    include_vertex_colors: bool = True,
) -> int:
    """On-disk bytes of ``scene`` as Draco-compressed geometry plus PNG textures, as a glTF would store it.

    Counted, exactly:

    * one Draco mesh per material that has triangles (glTF stores one primitive per material; vertices
      shared by two materials are stored in both), each the output length of ``DracoPy.encode`` with
      ``compression_level`` (0-10, edgebreaker) and

      - positions quantised to ``quantization_bits`` over one quantisation cube shared by all primitives
        (the scene's bounds, so primitives stay crack-free), triangle connectivity (order not preserved);
      - UVs, when the scene has them, quantised to ``tex_coord_quantization_bits`` (default 12, as
        gltf-transform);
      - vertex colours, when present and ``include_vertex_colors``, as 8-bit RGB (clamped linear values,
        glTF COLOR_0 is linear);
      - normals only if ``include_normals`` (default off: the decimated baseline recomputes smooth normals
        from the geometry), quantised to ``normal_quantization_bits``;
    * every texture of ``scene.textures`` once, as an 8-bit sRGB RGB PNG (Pillow, zlib level 9), re-encoded
      from the decoded pixels (the source file's own image bytes, e.g. a JPEG, are not known here).

    Not counted: glTF JSON / container overhead, material parameters, the BVH (a loader builds it).
    """
    import DracoPy

    if not 1 <= int(quantization_bits) <= 30:
        raise ValueError(f"quantization_bits must be in [1, 30], got {quantization_bits}")
    if not 0 <= int(compression_level) <= 10:
        raise ValueError(f"compression_level must be in [0, 10], got {compression_level}")
    positions = np.asarray(scene.positions, dtype=np.float32)
    triangles = np.asarray(scene.triangles, dtype=np.int64)
    material_ids = np.asarray(scene.material_ids)
    lo, hi = scene.bounds() if scene.triangle_count else (np.zeros(3), np.ones(3))
    extent = float((hi - lo).max())
    if not extent > 0.0:
        extent = 1.0
    colors8 = None
    if scene.vertex_colors is not None and include_vertex_colors:
        colors8 = np.clip(np.rint(np.asarray(scene.vertex_colors, np.float64) * 255.0), 0, 255).astype(np.uint8)
    total = 0
    for m in np.unique(material_ids):
        tri = triangles[material_ids == m]
        used, local = np.unique(tri.reshape(-1), return_inverse=True)
        kwargs = dict(
            quantization_bits=int(quantization_bits),
            compression_level=int(compression_level),
            quantization_range=extent,
            quantization_origin=[float(x) for x in lo],
        )
        if scene.uvs is not None:
            kwargs.update(
                tex_coord=np.ascontiguousarray(scene.uvs[used], dtype=np.float64),  # float64 only
                tex_coord_quantization_bits=int(tex_coord_quantization_bits),
            )
        if colors8 is not None:
            kwargs.update(colors=np.ascontiguousarray(colors8[used]))
        if include_normals:
            kwargs.update(
                normals=np.ascontiguousarray(scene.normals[used], dtype=np.float64),
                normal_quantization_bits=int(normal_quantization_bits),
            )
        encoded = DracoPy.encode(
            np.ascontiguousarray(positions[used]),
            np.ascontiguousarray(local.reshape(-1, 3).astype(np.uint32)),
            **kwargs,
        )
        total += len(encoded)
    total += sum(png_bytes(t.pixels) for t in scene.textures)
    return int(total)
