"""Ray queries against a bundle in Python, through onnxruntime (the reference path).

Traversal per the N-BVH recipe: near child first, one leaf segment per ray per batched network call, culling of
entries beyond the best hit, and for rays starting inside a leaf box the reversed chord with its
self-intersection guard."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from nbvh.client.bundle import Bundle, read_bundle
from nbvh.client.query.traversal import CutTree, Wavefront, slab

DEFAULT_CHUNK = 1 << 15
"""Rays traced together; bounds memory whatever the batch size (the traversal stacks and network activations
scale with it)."""


@dataclass
class QueryResult:
    hit: np.ndarray
    """(N,) bool."""
    t: np.ndarray
    """(N,) float32 distance along the ray in units of the direction's length; inf where no hit."""
    normal: np.ndarray
    """(N, 3) float32 unit shading normal (0 where no hit)."""
    albedo: np.ndarray
    """(N, 3) float32 linear albedo (0 where no hit)."""
    segments_evaluated: int = 0
    """Leaf segments sent to the network (cost statistics)."""


BACKENDS = ("auto", "native", "onnxruntime")


class NeuralBVH:
    """An opened bundle that answers closest-hit and any-hit ray queries.

    ``backend``: "native" is the C++ runtime through its C API (the fast path; needs the bundle's file and a built
    runtime), "onnxruntime" the reference path here, "auto" the native one whenever it can be used."""

    def __init__(
        self, bundle: Bundle | str | os.PathLike, *, threads: int = 0, chunk: int = DEFAULT_CHUNK, backend: str = "auto"
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}")
        self.bundle = bundle if isinstance(bundle, Bundle) else read_bundle(bundle)
        self.model = self.bundle.model
        self.tree = CutTree.from_records(self.bundle.nodes)
        self.chunk = int(chunk)
        self.native = None
        if backend != "onnxruntime":
            from nbvh.client.query import native

            if native.available() and self.bundle.path is not None:
                self.native = native.NativeBundle(self.bundle.path, threads)
            elif backend == "native":
                raise RuntimeError(
                    "the native backend needs a built runtime (scripts/build_runtime.sh) and a bundle "
                    "opened from a file"
                )
        self.backend = "native" if self.native is not None else "onnxruntime"
        self._threads = threads
        self._session = None

    @property
    def session(self) -> ort.InferenceSession:
        """The onnxruntime session of the reference path (created on first use)."""
        if self._session is None:
            self._session = self._create_session(self._threads)
        return self._session

    def _create_session(self, threads: int) -> ort.InferenceSession:
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or os.cpu_count() or 1
        options.inter_op_num_threads = 1
        names = self.model.tensor_names()
        values = [ort.OrtValue.ortvalue_from_numpy(np.array(self.bundle.tensor(i))) for i in range(len(names))]
        options.add_external_initializers(names, values)
        return ort.InferenceSession(self.bundle.onnx, options, providers=["CPUExecutionProvider"])

    @classmethod
    def open(cls, path: str | os.PathLike, **kwargs) -> NeuralBVH:
        return cls(read_bundle(Path(path)), **kwargs)

    @property
    def lod_count(self) -> int:
        return self.model.lod_count

    def segment_query(self, entry: np.ndarray, exit_: np.ndarray) -> dict[str, np.ndarray]:
        """Raw network answers for chords: visibility probability, depth fraction, unit normal, albedo."""
        if self.native is not None:
            return self.native.segment_query(entry, exit_)
        vis, depth, normal, albedo = self.session.run(
            None, {"entry": np.ascontiguousarray(entry, np.float32), "exit": np.ascontiguousarray(exit_, np.float32)}
        )
        return {"visibility": vis[:, 0], "depth": depth[:, 0], "normal": normal, "albedo": albedo}

    def _lods(self, lod: int | np.ndarray | None, n: int) -> np.ndarray:
        finest = self.lod_count - 1
        if lod is None:
            return np.full(n, finest, np.int64)
        lods = np.broadcast_to(np.asarray(lod, np.int64), (n,))
        if (lods < 0).any() or (lods > finest).any():
            raise ValueError(f"lod must be in 0..{finest}")
        return lods

    def closest_hit(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tmin: float | np.ndarray = 0.0,
        tmax: float | np.ndarray = np.inf,
        lod: int | np.ndarray | None = None,
    ) -> QueryResult:
        """Closest hit of every ray within [tmin, tmax]. ``lod`` (scalar or per ray) picks the cut; default finest."""
        return self._trace(origins, directions, tmin, tmax, lod, any_hit=False)

    def occluded(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tmin: float | np.ndarray = 0.0,
        tmax: float | np.ndarray = np.inf,
        lod: int | np.ndarray | None = None,
    ) -> np.ndarray:
        """Any-hit (shadow) query: stops at the first leaf that reports a hit in range."""
        return self._trace(origins, directions, tmin, tmax, lod, any_hit=True).hit

    def _trace(self, origins, directions, tmin, tmax, lod, any_hit: bool) -> QueryResult:
        if self.native is not None:
            return self._trace_native(origins, directions, tmin, tmax, lod, any_hit)
        o = np.asarray(origins, np.float64)
        d = np.asarray(directions, np.float64)
        if o.ndim != 2 or o.shape[1] != 3 or o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        n = len(o)
        tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
        tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
        lods = self._lods(lod, n)
        result = QueryResult(
            np.zeros(n, bool),
            np.full(n, np.inf, np.float32),
            np.zeros((n, 3), np.float32),
            np.zeros((n, 3), np.float32),
        )
        for start in range(0, n, self.chunk):
            sl = slice(start, min(n, start + self.chunk))
            result.segments_evaluated += self._trace_chunk(
                o[sl], d[sl], tmin[sl], tmax[sl], lods[sl], any_hit, result, start
            )
        return result

    def _trace_native(self, origins, directions, tmin, tmax, lod, any_hit: bool) -> QueryResult:
        """The C++ runtime's answer with as few copies as the C API allows: float32 rays passed as they are when
        they already are, the defaults (tmin 0, tmax +inf, finest LoD) passed as NULL instead of full arrays, and
        the hit records split without masking (the runtime writes t = +inf and zero vectors on misses)."""
        o = np.ascontiguousarray(origins, np.float32)
        d = np.ascontiguousarray(directions, np.float32)
        if o.ndim != 2 or o.shape[1] != 3 or o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        n = len(o)
        assert self.native is not None
        lo = None if np.ndim(tmin) == 0 and float(tmin) == 0.0 else np.broadcast_to(np.asarray(tmin, np.float32), (n,))
        hi = (
            None
            if np.ndim(tmax) == 0 and float(tmax) == np.inf
            else np.broadcast_to(np.asarray(tmax, np.float32), (n,))
        )
        lods = None if lod is None else self._lods(lod, n)
        if any_hit:
            hit = self.native.occluded(o, d, lo, hi, lods)
            zeros = np.zeros((n, 3), np.float32)
            return QueryResult(hit, np.where(hit, 0, np.inf).astype(np.float32), zeros, zeros.copy())
        out = self.native.closest_hit(o, d, lo, hi, lods)
        hit = out["hit"].astype(bool)
        albedo = np.ascontiguousarray(out["albedo"])
        if self.model.constant_albedo is not None:  # a 1.0 native library would not apply it
            albedo[hit] = self.model.constant_albedo
        return QueryResult(hit, np.ascontiguousarray(out["t"]), np.ascontiguousarray(out["normal"]), albedo)

    def _trace_chunk(self, o, d, tmin, tmax, lods, any_hit, result: QueryResult, offset: int) -> int:
        valid = np.isfinite(o).all(1) & np.isfinite(d).all(1) & (np.abs(d).sum(1) > 0)
        tmax = np.where(valid, tmax, -np.inf)  # invalid rays overlap nothing and simply miss
        wf = Wavefront(self.tree, np.where(valid[:, None], o, 0), np.where(valid[:, None], d, 1), lods, tmin, tmax)
        best = tmax.copy()
        hit = np.zeros(len(o), bool)
        eps, guard = self.model.depth_epsilon, self.model.self_hit_guard
        evaluated = 0
        while True:
            rays, leaves = wf.next_leaves(best)
            if len(rays) == 0:
                break
            ro, rd = wf.o[rays], wf.d[rays]
            ta, tb = slab(ro, wf.inv[rays], self.tree.bmin[leaves], self.tree.bmax[leaves])
            inside = ta < tmin[rays]
            t_from = np.where(inside, tb, ta)
            t_to = np.where(inside, ta, tb)
            out = self.segment_query(ro + t_from[:, None] * rd, ro + t_to[:, None] * rd)
            evaluated += len(rays)
            length = tb - ta
            # depth_epsilon is a world length; t is in units of the direction's length.
            step = out["depth"].astype(np.float64) * (length + eps / np.linalg.norm(rd, axis=1))
            t_hit = np.where(inside, tb - step, ta + step)
            accept = (
                (out["visibility"] > 0.5)
                & (t_hit >= tmin[rays])
                & (t_hit <= best[rays])
                & (~inside | (t_hit - tmin[rays] >= guard * length))
            )
            r = rays[accept]
            best[r] = t_hit[accept]
            hit[r] = True
            result.normal[offset + r] = out["normal"][accept]
            result.albedo[offset + r] = (
                out["albedo"][accept] if self.model.constant_albedo is None else self.model.constant_albedo
            )
            if any_hit:
                wf.sp[r] = 0
        result.hit[offset : offset + len(o)] = hit
        result.t[offset : offset + len(o)] = np.where(hit, best, np.inf)
        return evaluated
