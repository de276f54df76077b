"""Ground-truth ray queries against a :class:`TriangleScene`, through Embree (``embreex``).

Semantics
---------
A ray is ``p(t) = origin + t * direction`` and **t is measured in units of the given direction**: directions are
never normalised, so doubling a direction halves every reported ``t``. A query considers hits with
``tnear <= t <= tfar`` (defaults 0 and +inf); ``tnear`` may be negative (the segment then starts behind the
origin). ``t`` is always reported relative to the ORIGINAL origin.

Rays that cannot be traced are misses, never errors: any non-finite origin/direction/tnear component, a NaN
tfar, a zero direction, or an empty window (``tfar < tnear``).

Normals are not flipped towards the ray: ``geometric_normal`` follows the winding, ``(v1 - v0) x (v2 - v0)``
normalised (outward for the counter-clockwise front faces of :class:`TriangleScene`), and ``normal`` is the
barycentric interpolation of the per-vertex shading normals, renormalised (falling back to the geometric normal
where the interpolation cancels out). ``dot(direction, geometric_normal) > 0`` means the ray hit a back face.

embreex notes (4.4, measured; see the module tests)
---------------------------------------------------
* ``EmbreeScene.run`` hard-codes ``tnear = 0``; the oracle emulates a window by offsetting the origin of rays
  with ``tnear != 0`` to ``origin + tnear * direction`` (computed in float64, traced in float32) and tracing
  ``[0, tfar - tnear]``, then adds ``tnear`` back. Rays with ``tnear == 0`` are traced from their exact origin.
* ``dists`` (the tfar array) must be 1-D contiguous float32 and is overwritten in place with the hit distance
  (misses keep their tfar; the default is 1e37, not inf).
* ``output=1`` returns a dict ``{"u", "v", "tfar", "primID", "geomID", "Ng"}``; ``primID``/``geomID`` are -1 on
  a miss, ``u, v`` are Embree barycentrics (``p = (1-u-v) v0 + u v1 + v v2``) and ``Ng`` is unnormalised.
* ``query="OCCLUDED"`` returns int32 0 where occluded and -1 where not.
* ``run`` releases the GIL around the per-ray loop, so the oracle traces chunks on a thread pool.
* The scene is built with ``robust=True`` (RTC_SCENE_FLAG_ROBUST): at no measurable cost it removes most
  false misses for rays through shared vertices.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from nbvh.worker.assets.scene import TriangleScene
from nbvh.worker.oracle.texture_sampling import WRAP_MODES, as_rgb_texels, sample_bilinear

ArrayOrScalar = np.ndarray | float | None

DEFAULT_CHUNK = 1 << 16
"""Rays per Embree call and per post-processing step (bounds temporary memory)."""


@dataclass
class RayHits:
    """Closest-hit records for N rays. Miss entries: hit False, t inf, triangle -1, everything else 0."""

    hit: np.ndarray
    """(N,) bool."""
    t: np.ndarray
    """(N,) float32 ray parameter in units of the query's direction, inf where no hit."""
    triangle: np.ndarray
    """(N,) int32 triangle index into :attr:`TriangleScene.triangles`, -1 where no hit."""
    barycentric: np.ndarray
    """(N, 2) float32 (u, v), Embree convention: ``p = (1-u-v) v0 + u v1 + v v2``."""
    normal: np.ndarray
    """(N, 3) float32 unit interpolated shading normal."""
    geometric_normal: np.ndarray
    """(N, 3) float32 unit face normal from the winding ``(v1 - v0) x (v2 - v0)``."""
    albedo: np.ndarray
    """(N, 3) float32 linear RGB: base_color * texture(uv) * vertex_color."""

    def __len__(self) -> int:
        return int(self.hit.shape[0])

    @classmethod
    def misses(cls, n: int) -> RayHits:
        return cls(
            hit=np.zeros(n, bool),
            t=np.full(n, np.inf, np.float32),
            triangle=np.full(n, -1, np.int32),
            barycentric=np.zeros((n, 2), np.float32),
            normal=np.zeros((n, 3), np.float32),
            geometric_normal=np.zeros((n, 3), np.float32),
            albedo=np.zeros((n, 3), np.float32),
        )


def _normalize_rows(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit rows (float32) and a mask of rows that had a usable length (other rows come back 0)."""
    v = np.asarray(v, np.float32)
    length = np.sqrt(np.einsum("ij,ij->i", v, v))
    ok = np.isfinite(length) & (length > 0)
    if ok.all():
        return v / length[:, None], ok
    out = np.zeros_like(v)
    out[ok] = v[ok] / length[ok, None]
    return out, ok


class EmbreeOracle:
    """Closest-hit / occlusion queries and shading lookups on one :class:`TriangleScene`.

    Args:
        scene: the asset; it is read at construction (later edits to its arrays are not seen).
        threads: worker threads for tracing chunks of rays; 0 means ``os.cpu_count()``. Results do not depend
            on it.
        chunk_size: rays per chunk (memory bound for temporaries).
    """

    def __init__(self, scene: TriangleScene, threads: int = 0, *, chunk_size: int = DEFAULT_CHUNK):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        if threads < 0:
            raise ValueError("threads must be >= 0")
        if chunk_size <= 0:
            raise ValueError("chunk_size must be positive")
        self.threads = int(threads) or (os.cpu_count() or 1)
        self.chunk_size = int(chunk_size)
        self.scene = scene

        self._positions = np.ascontiguousarray(scene.positions, dtype=np.float32)
        self._triangles = np.ascontiguousarray(scene.triangles, dtype=np.int32).reshape(-1, 3)
        self._normals = np.ascontiguousarray(scene.normals, dtype=np.float32)
        self._material_ids = np.ascontiguousarray(scene.material_ids, dtype=np.int32)
        self._uvs = None if scene.uvs is None else np.ascontiguousarray(scene.uvs, dtype=np.float32)
        self._vertex_colors = (
            None if scene.vertex_colors is None else np.ascontiguousarray(scene.vertex_colors, dtype=np.float32)
        )
        n_mat = len(scene.materials)
        self._base_colors = np.ones((max(n_mat, 1), 3), np.float32)
        self._material_texture = np.full(max(n_mat, 1), -1, np.int64)
        for i, m in enumerate(scene.materials):
            self._base_colors[i] = np.asarray(m.base_color, np.float32).reshape(3)
            if m.texture is not None:
                self._material_texture[i] = int(m.texture)
        for t in scene.textures:
            if t.wrap not in WRAP_MODES:
                raise ValueError(f"texture {t.name!r}: unknown wrap mode {t.wrap!r}")
        # Converted once (contiguous float32 RGB), so lookups never copy texels.
        self._textures = [(as_rgb_texels(t.pixels), t.wrap) for t in scene.textures]

        tri = self._positions[self._triangles] if len(self._triangles) else np.zeros((0, 3, 3), np.float32)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).astype(np.float32)
        self._face_normals, _ = _normalize_rows(cross)

        self._embree = None
        if len(self._triangles):
            self._embree = rtcore_scene.EmbreeScene(robust=True)
            TriangleMesh(self._embree, self._positions, self._triangles)
            # run() commits lazily; do it here so concurrent chunks never race on the first commit.
            self._embree.run(np.zeros((1, 3), np.float32), np.array([[1, 0, 0]], np.float32), dists=0.0)

    # ------------------------------------------------------------------ public queries

    def closest_hit(self, origins, directions, tnear: ArrayOrScalar = None, tfar: ArrayOrScalar = None) -> RayHits:
        """Closest hit of each ray with ``tnear <= t <= tfar`` (t in units of ``directions``)."""
        o, d, lo, hi = self._prepare(origins, directions, tnear, tfar)
        n = o.shape[0]
        out = RayHits.misses(n)
        if n == 0 or self._embree is None:
            return out

        def work(s: int, e: int) -> None:
            tri, t, bary = self._trace(o[s:e], d[s:e], lo[s:e], hi[s:e])
            hit = tri >= 0
            out.hit[s:e] = hit
            out.triangle[s:e] = tri
            out.t[s:e] = t
            out.barycentric[s:e] = bary  # zeros on misses
            if hit.all():
                out.geometric_normal[s:e] = np.take(self._face_normals, tri, axis=0)
                out.normal[s:e] = self._shading_normal(tri, bary)
                out.albedo[s:e] = self._albedo(tri, bary)
            elif hit.any():
                idx = np.nonzero(hit)[0] + s
                th, bh = tri[hit], bary[hit]
                out.geometric_normal[idx] = np.take(self._face_normals, th, axis=0)
                out.normal[idx] = self._shading_normal(th, bh)
                out.albedo[idx] = self._albedo(th, bh)

        self._for_chunks(n, work)
        return out

    def occluded(self, origins, directions, tnear: ArrayOrScalar = None, tfar: ArrayOrScalar = None) -> np.ndarray:
        """(N,) bool: whether anything is hit with ``tnear <= t <= tfar`` (any-hit, cheaper than closest_hit)."""
        o, d, lo, hi = self._prepare(origins, directions, tnear, tfar)
        n = o.shape[0]
        out = np.zeros(n, bool)
        if n == 0 or self._embree is None:
            return out

        def work(s: int, e: int) -> None:
            out[s:e] = self._trace_occluded(o[s:e], d[s:e], lo[s:e], hi[s:e])

        self._for_chunks(n, work)
        return out

    def albedo_at(self, triangle, barycentric) -> np.ndarray:
        """(N, 3) float32 linear albedo at surface points; zeros where ``triangle < 0``."""
        tri, bary = self._surface_args(triangle, barycentric)
        out = np.zeros((tri.shape[0], 3), np.float32)
        ok = tri >= 0
        if ok.any():
            out[ok] = self._albedo(tri[ok], bary[ok])
        return out

    def shading_normal_at(self, triangle, barycentric) -> np.ndarray:
        """(N, 3) float32 unit interpolated shading normals; zeros where ``triangle < 0``."""
        tri, bary = self._surface_args(triangle, barycentric)
        out = np.zeros((tri.shape[0], 3), np.float32)
        ok = tri >= 0
        if ok.any():
            out[ok] = self._shading_normal(tri[ok], bary[ok])
        return out

    def geometric_normal_at(self, triangle) -> np.ndarray:
        """(N, 3) float32 unit face normals from the winding; zeros where ``triangle < 0``."""
        tri = np.asarray(triangle, np.int64).reshape(-1)
        self._check_triangles(tri)
        out = np.zeros((tri.shape[0], 3), np.float32)
        ok = tri >= 0
        out[ok] = self._face_normals[tri[ok]]
        return out

    def position_at(self, triangle, barycentric) -> np.ndarray:
        """(N, 3) float32 world positions ``(1-u-v) v0 + u v1 + v v2``; zeros where ``triangle < 0``."""
        tri, bary = self._surface_args(triangle, barycentric)
        out = np.zeros((tri.shape[0], 3), np.float32)
        ok = tri >= 0
        if ok.any():
            out[ok] = self._interpolate(self._positions, tri[ok], bary[ok])
        return out

    # ------------------------------------------------------------------ shading

    def _interpolate(self, attr: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Barycentric interpolation of a per-vertex attribute: (M, C) float32."""
        m = tri.shape[0]
        corners = np.take(self._triangles, tri, axis=0).reshape(-1)
        values = np.take(attr, corners, axis=0).reshape(m, 3, attr.shape[1])
        w = np.empty((m, 3), np.float32)
        w[:, 1:] = bary
        w[:, 0] = 1.0 - w[:, 1] - w[:, 2]
        return np.einsum("mk,mkc->mc", w, values)

    def _shading_normal(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        n, ok = _normalize_rows(self._interpolate(self._normals, tri, bary))
        if not ok.all():
            n[~ok] = self._face_normals[tri[~ok]]
        return n

    def _albedo(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        mat = np.take(self._material_ids, tri) if len(self.scene.materials) else np.zeros(tri.shape[0], np.int32)
        color = np.take(self._base_colors, mat, axis=0)
        if self._uvs is not None and self._textures:
            tex_of = self._material_texture[mat]
            textured = tex_of >= 0
            if textured.any():
                uv = self._interpolate(self._uvs, tri[textured], bary[textured])
                sub = tex_of[textured]
                rows = np.nonzero(textured)[0]
                for k in np.unique(sub):
                    sel = sub == k
                    pixels, wrap = self._textures[int(k)]
                    color[rows[sel]] *= sample_bilinear(pixels, uv[sel], wrap)
        if self._vertex_colors is not None:
            color *= self._interpolate(self._vertex_colors, tri, bary)
        return color

    # ------------------------------------------------------------------ tracing

    def _trace(self, o, d, lo, hi):
        """One chunk of closest-hit queries: (triangle int32, t float32, barycentric (M, 2) float32)."""
        m = o.shape[0]
        rays = self._embree_rays(o, d, lo, hi)
        if rays is None:
            return np.full(m, -1, np.int32), np.full(m, np.inf, np.float32), np.zeros((m, 2), np.float32)
        rows, org, dirs, span, shifted = rays
        res = self._embree.run(org, dirs, dists=span, output=1)
        prim = np.asarray(res["primID"], np.int32)
        prim[np.asarray(res["geomID"]) < 0] = -1
        t = np.asarray(res["tfar"], np.float32)  # the span array, overwritten with hit distances by run()
        t[prim < 0] = np.inf
        if shifted is not None:
            # Back to the caller's origin (float64 add), kept inside the window despite rounding.
            sh = shifted & (prim >= 0)
            lo_sh = lo[sh] if rows is None else lo[rows[sh]]
            hi_sh = hi[sh] if rows is None else hi[rows[sh]]
            t[sh] = np.clip(t[sh].astype(np.float64) + lo_sh, lo_sh, hi_sh)
        bary = np.column_stack([res["u"], res["v"]]).astype(np.float32, copy=False)
        bary[prim < 0] = 0.0
        if rows is None:
            return prim, t, bary
        tri_all = np.full(m, -1, np.int32)
        t_all = np.full(m, np.inf, np.float32)
        bary_all = np.zeros((m, 2), np.float32)
        tri_all[rows], t_all[rows], bary_all[rows] = prim, t, bary
        return tri_all, t_all, bary_all

    def _trace_occluded(self, o, d, lo, hi):
        m = o.shape[0]
        rays = self._embree_rays(o, d, lo, hi)
        if rays is None:
            return np.zeros(m, bool)
        rows, org, dirs, span, _ = rays
        occ = np.asarray(self._embree.run(org, dirs, dists=span, query="OCCLUDED")) >= 0
        if rows is None:
            return occ
        out = np.zeros(m, bool)
        out[rows] = occ
        return out

    @staticmethod
    def _embree_rays(o, d, lo, hi):
        # Overflowing casts/sums of absurd inputs are expected here and are caught by the finiteness checks.
        with np.errstate(over="ignore", invalid="ignore"):
            return EmbreeOracle._embree_rays_unchecked(o, d, lo, hi)

    @staticmethod
    def _embree_rays_unchecked(o, d, lo, hi):
        """Select the traceable rays of a chunk and express their window as [0, span] from a shifted origin.

        Args: o (M, 3) float32/float64 caller origins, d (M, 3) float32 directions, lo/hi (M,) float64 window.
        Returns None when no ray is traceable, else (rows, origins, directions, span, shifted): rows is None
        when every ray is traced (no copies then), else the traced row indices; origins/directions (K, 3)
        float32 contiguous; span (K,) float32 writable; shifted (K,) bool or None when no origin was moved.
        """
        o32 = np.ascontiguousarray(o, dtype=np.float32)
        # Cheap row checks first (sums and squared lengths); only rows that fail are re-checked exactly, so
        # overflowing-but-finite or tiny-but-nonzero vectors are not misjudged.
        ok = np.isfinite(o32[:, 0] + o32[:, 1] + o32[:, 2])
        dd = np.einsum("ij,ij->i", d, d)
        ok &= np.isfinite(dd) & (dd > 0)
        ok &= np.isfinite(lo) & (hi >= lo)  # hi >= lo is False for NaN
        if not ok.all():
            bad = np.nonzero(~ok)[0]
            ok[bad] = (
                np.isfinite(o32[bad]).all(axis=1)
                & np.isfinite(d[bad]).all(axis=1)
                & (d[bad] != 0).any(axis=1)
                & np.isfinite(lo[bad])
                & (hi[bad] >= lo[bad])
            )
        shifted = ok & (lo != 0)
        if shifted.any():
            if np.shares_memory(o32, o):
                o32 = o32.copy()
            o32[shifted] = (o[shifted].astype(np.float64) + lo[shifted, None] * d[shifted]).astype(np.float32)
            # An origin moved out of float32 range cannot be traced. (It must be dropped, not given a negative
            # span: embreex reports "occluded" as tfar < 0, so a negative input span reads as occluded.)
            idx = np.nonzero(shifted)[0]
            ok[idx] = np.isfinite(o32[idx]).all(axis=1)
            shifted &= ok
            span = (hi - lo).astype(np.float32)  # float64 inf stays inf
        else:
            shifted = None
            span = hi.astype(np.float32)
        rows = None
        if not ok.all():
            rows = np.nonzero(ok)[0]
            if rows.size == 0:
                return None
            o32, d, span = o32[rows], d[rows], span[rows]
            if shifted is not None:
                shifted = shifted[rows]
        return rows, np.ascontiguousarray(o32), np.ascontiguousarray(d), np.ascontiguousarray(span), shifted

    def _for_chunks(self, n: int, work: Callable[[int, int], None]) -> None:
        starts = range(0, n, self.chunk_size)
        bounds = [(s, min(s + self.chunk_size, n)) for s in starts]
        if self.threads <= 1 or len(bounds) <= 1:
            for s, e in bounds:
                work(s, e)
            return
        with ThreadPoolExecutor(max_workers=min(self.threads, len(bounds))) as pool:
            for f in [pool.submit(work, s, e) for s, e in bounds]:
                f.result()

    # ------------------------------------------------------------------ argument handling

    def _prepare(self, origins, directions, tnear, tfar):
        """Validate shapes; origins float32/float64 as given (N, 3), directions float32 (N, 3), windows float64."""
        o = np.asarray(origins)
        if o.dtype not in (np.float32, np.float64):
            o = o.astype(np.float64)
        d = np.asarray(directions, dtype=np.float32)
        if o.ndim != 2 or o.shape[1] != 3:
            raise ValueError(f"origins must be (N, 3), got {o.shape}")
        if d.shape != o.shape:
            raise ValueError(f"directions {d.shape} must match origins {o.shape}")
        n = o.shape[0]
        lo = self._window(tnear, n, 0.0, "tnear")
        hi = self._window(tfar, n, np.inf, "tfar")
        return o, np.ascontiguousarray(d), lo, hi

    @staticmethod
    def _window(value, n: int, default: float, name: str) -> np.ndarray:
        if value is None:
            return np.full(n, default, np.float64)
        a = np.asarray(value, dtype=np.float64)
        if a.ndim == 0:
            return np.full(n, float(a), np.float64)
        a = a.reshape(-1)
        if a.shape[0] != n:
            raise ValueError(f"{name} must be a scalar or have shape ({n},), got {np.shape(value)}")
        return a

    def _check_triangles(self, tri: np.ndarray) -> None:
        if tri.size and tri.max(initial=-1) >= self._triangles.shape[0]:
            raise IndexError("triangle index out of range")

    def _surface_args(self, triangle, barycentric):
        tri = np.asarray(triangle, np.int64).reshape(-1)
        bary = np.asarray(barycentric, np.float32).reshape(-1, 2)
        if bary.shape[0] != tri.shape[0]:
            raise ValueError(f"barycentric {bary.shape} must be (N, 2) for {tri.shape[0]} triangles")
        self._check_triangles(tri)
        return tri, bary


__all__ = ["DEFAULT_CHUNK", "EmbreeOracle", "RayHits"]
