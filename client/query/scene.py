"""Ray queries against a scene package (``nbvh-worker compress --scene-mode per-prototype``): every instance of
every prototype, closest hit wins.

    >>> scene = ScenePackage.open("layout.zip")
    >>> hits = scene.closest_hit(origins, directions)

Each bundle is opened once and queried under all of its instances: rays go into an instance's frame through the
inverse of its transform, unnormalised, so ``t`` is the same number in both frames, and normals come back through
the inverse transpose. Per prototype, only the (ray, instance) pairs whose ray crosses the instance's world box
before the best hit so far are traced, all in one batched query (``tmax`` = that best hit), so an instance costs a
transform and a box test, not a copy. Prototypes kept as triangles need a triangle tracer, which this SDK does not
have (no Embree in the base install): pass ``triangles`` (the engine's is ``nbvh.worker.scene.trace``), or the
query refuses a package that has them.

With the C++ runtime built (client/query/native.py finds it), the package is also opened there
(``nbvh_scene_open``, docs/runtime.md "Scenes") and queries go through its top-level BVH over the instances'
world boxes; the numpy path below stays the reference (``backend="onnxruntime"`` or ``native=False`` keeps it),
and a test holds the two equal."""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nbvh.client.query.runtime import QueryResult
from nbvh.proto.scene import (
    MANIFEST_NAME,
    PROTOTYPE_REPRESENTATION_NEURAL,
    SceneManifest,
    SceneManifestError,
    parse_manifest,
)

TriangleTracer = Callable[[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray], QueryResult]
"""(prototype index, origins, directions, tmin, tmax) in the prototype's frame -> its closest hits (t in units of
the given directions, normals in the prototype's frame)."""

BOX_MARGIN = 2e-3
"""Instance boxes are grown by this fraction of their prototype's diagonal before rays are tested against them."""
PAIRS_PER_BATCH = 1 << 20
"""(ray, instance) box tests done at once: bounds memory for many rays times many instances."""


@dataclass
class SceneResult(QueryResult):
    """A scene query's answer: a :class:`QueryResult` in the world frame, and what was hit."""

    instance: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(N,) int64 index of the instance hit, -1 where no hit."""
    prototype: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(N,) int64 index of its prototype, -1 where no hit."""


class ScenePackage:
    """An opened scene package: its manifest, its bundles (opened on first use) and its instances."""

    def __init__(
        self, root: Path, manifest: SceneManifest, *, keep: object = None, native: bool | None = None, **bundle_options
    ) -> None:
        self.root = root
        self.manifest = manifest
        self._keep = keep  # a temporary folder holding an unpacked .zip, removed with this object
        self._bundle_options = bundle_options
        self._bundles: dict[int, object] = {}
        self.instance_prototype = np.array([i.prototype for i in manifest.instances], np.int64)
        self.transforms = np.array([list(i.transform) for i in manifest.instances], np.float64).reshape(-1, 4, 4)
        self.inverses = np.linalg.inv(self.transforms) if len(self.transforms) else self.transforms
        self.instance_lods = np.array([i.lod if i.HasField("lod") else -1 for i in manifest.instances], np.int64)
        boxes = np.array(
            [
                [[b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]]
                for b in (p.bounds for p in manifest.prototypes)
            ]
        )
        # The bundles' cut boxes are dilated (5e-4 of the diagonal, docs/engine.md): test against boxes grown by
        # more than that, so no hit a bundle can report is culled.
        margin = BOX_MARGIN * np.linalg.norm(boxes[:, 1] - boxes[:, 0], axis=1)[:, None]
        boxes = np.stack([boxes[:, 0] - margin, boxes[:, 1] + margin], axis=1)
        self.instance_boxes = world_boxes(boxes[self.instance_prototype], self.transforms)
        self.native = self._open_native(native)

    def _open_native(self, native: bool | None):
        """The package in the C++ runtime: when ``native`` is True (an error when it is not built), or when it is
        None, the runtime is built and the bundles' backend is not pinned to onnxruntime."""
        from nbvh.client.query import native as native_runtime

        backend = self._bundle_options.get("backend", "auto")
        if native is False or (native is None and (backend == "onnxruntime" or not native_runtime.scene_available())):
            return None
        try:
            return native_runtime.NativeScene(self.root, int(self._bundle_options.get("threads", 0)))
        except native_runtime.NativeSceneError as exc:  # the Python reader accepted it: the two must agree
            raise SceneManifestError(f"{self.root}: the native runtime refuses the package: {exc}") from exc

    @classmethod
    def open(cls, path: str | os.PathLike, *, native: bool | None = None, **bundle_options) -> ScenePackage:
        """Open a package folder or .zip (``bundle_options`` go to every :class:`NeuralBVH`: threads, backend).
        ``native``: None uses the C++ runtime's scene query when it is built (and the backend is not
        onnxruntime), True insists on it, False keeps the numpy reference path."""
        path = Path(path)
        keep = None
        if path.is_file() and zipfile.is_zipfile(path):
            keep = tempfile.TemporaryDirectory(prefix="nbvh-scene-")
            with zipfile.ZipFile(path) as z:
                for member in z.namelist():  # manifest paths are checked relative; refuse any other member too
                    if member.startswith("/") or ".." in Path(member).parts:
                        raise SceneManifestError(f"{path}: member {member!r} is outside the package")
                z.extractall(keep.name)
            root = Path(keep.name)
        elif path.is_dir():
            root = path
        else:
            raise SceneManifestError(f"{path}: not a scene package (a folder or .zip holding {MANIFEST_NAME})")
        manifest_path = root / MANIFEST_NAME
        if not manifest_path.is_file():
            raise SceneManifestError(f"{path}: no {MANIFEST_NAME}")
        manifest = parse_manifest(manifest_path.read_bytes(), where=f"{path}: {MANIFEST_NAME}")
        for k, proto in enumerate(manifest.prototypes):
            if not (root / proto.file).is_file():
                raise SceneManifestError(f"{path}: prototype {k} ({proto.name}): {proto.file} is missing")
        return cls(root, manifest, keep=keep, native=native, **bundle_options)

    @property
    def instance_count(self) -> int:
        return len(self.instance_prototype)

    def is_neural(self, prototype: int) -> bool:
        return self.manifest.prototypes[prototype].representation == PROTOTYPE_REPRESENTATION_NEURAL

    def file(self, prototype: int) -> Path:
        """The prototype's bundle or mesh file."""
        return self.root / self.manifest.prototypes[prototype].file

    def bundle(self, prototype: int):
        """The prototype's :class:`NeuralBVH` (opened once)."""
        if prototype not in self._bundles:
            from nbvh.client.query.runtime import NeuralBVH

            self._bundles[prototype] = NeuralBVH.open(self.file(prototype), **self._bundle_options)
        return self._bundles[prototype]

    def closest_hit(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tmin: float | np.ndarray = 0.0,
        tmax: float | np.ndarray = np.inf,
        *,
        triangles: TriangleTracer | None = None,
        instances: np.ndarray | None = None,
    ) -> SceneResult:
        """Closest hit of every ray over all instances (or the ``instances`` given), world frame. Each instance is
        drawn at its manifest LoD (the finest when it has none). At an exactly equal t the native path reports the
        lower instance index; the numpy path the one it traced first."""
        o = np.asarray(origins, np.float64)
        d = np.asarray(directions, np.float64)
        if o.ndim != 2 or o.shape[1] != 3 or o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        n = len(o)
        lo = np.broadcast_to(np.asarray(tmin, np.float64), (n,)).copy()
        best = np.broadcast_to(np.asarray(tmax, np.float64), (n,)).copy()
        chosen = np.arange(self.instance_count) if instances is None else np.asarray(instances, np.int64)
        kept = [p for p in np.unique(self.instance_prototype[chosen]) if not self.is_neural(int(p))]
        if kept and triangles is None:
            names = ", ".join(self.manifest.prototypes[int(p)].name for p in kept[:3])
            raise ValueError(
                f"the package keeps {len(kept)} prototype(s) as triangles ({names}); pass triangles= (a triangle "
                "tracer, e.g. nbvh.worker.scene.trace.triangle_tracer(package)) to trace them"
            )
        if self.native is not None and instances is None:
            return self._closest_hit_native(o, d, lo, best, triangles)
        result = SceneResult(
            np.zeros(n, bool),
            np.full(n, np.inf, np.float32),
            np.zeros((n, 3), np.float32),
            np.zeros((n, 3), np.float32),
            instance=np.full(n, -1, np.int64),
            prototype=np.full(n, -1, np.int64),
        )
        inv_d = np.divide(1.0, d, out=np.full_like(d, np.inf), where=d != 0)
        per_batch = max(1, PAIRS_PER_BATCH // max(1, n))  # instances per batch of (ray, instance) pairs
        for proto in np.unique(self.instance_prototype[chosen]):
            mine = chosen[self.instance_prototype[chosen] == proto]
            for start in range(0, len(mine), per_batch):
                self._trace_instances(
                    int(proto), mine[start : start + per_batch], o, d, inv_d, lo, best, result, triangles
                )
        return result

    def occluded(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tmin: float | np.ndarray = 0.0,
        tmax: float | np.ndarray = np.inf,
        *,
        triangles: TriangleTracer | None = None,
    ) -> np.ndarray:
        """(N,) bool: whether each ray hits any instance within [tmin, tmax] (closest_hit's ``hit``; the native
        path stops each ray at its first hit)."""
        if self.native is None or (triangles is None and any(not self.is_neural(p) for p in self._placed())):
            return self.closest_hit(origins, directions, tmin, tmax, triangles=triangles).hit
        o = np.asarray(origins, np.float32)
        n = len(o)
        lo = np.broadcast_to(np.asarray(tmin, np.float32), (n,))
        hi = np.broadcast_to(np.asarray(tmax, np.float32), (n,))
        self.native.set_triangle_tracer(triangles)
        try:
            return self.native.occluded(o, directions, lo, hi)
        finally:
            self.native.set_triangle_tracer(None)

    def _placed(self) -> list[int]:
        return [int(p) for p in np.unique(self.instance_prototype)]

    def _closest_hit_native(self, o, d, lo, hi, triangles) -> SceneResult:
        assert self.native is not None
        self.native.set_triangle_tracer(triangles)
        try:
            out = self.native.closest_hit(o, d, lo, hi)
        finally:
            self.native.set_triangle_tracer(None)
        hit = out["hit"].astype(bool)
        instance = np.where(hit, out["instance"].astype(np.int64), -1)
        prototype = np.where(hit, out["prototype"].astype(np.int64), -1)
        return SceneResult(
            hit,
            np.ascontiguousarray(out["t"]),
            np.ascontiguousarray(out["normal"]),
            np.ascontiguousarray(out["albedo"]),
            instance=instance,
            prototype=prototype,
        )

    def _trace_instances(self, proto, group, o, d, inv_d, lo, best, result, triangles) -> None:
        boxes = self.instance_boxes[group]  # (K, 2, 3)
        with np.errstate(invalid="ignore"):  # 0 * inf where a ray lies in a box's face plane: no crossing
            a = (boxes[None, :, 0] - o[:, None]) * inv_d[:, None]
            b = (boxes[None, :, 1] - o[:, None]) * inv_d[:, None]
        ta, tb = np.minimum(a, b).max(axis=2), np.maximum(a, b).min(axis=2)  # (N, K)
        crossing = (ta <= tb) & (tb >= lo[:, None]) & (ta <= best[:, None])
        rays, which = np.nonzero(crossing)
        if not len(rays):
            return
        inst = group[which]
        inv = self.inverses[inst]
        lo_rays = np.einsum("pij,pj->pi", inv[:, :3, :3], o[rays]) + inv[:, :3, 3]
        ld = np.einsum("pij,pj->pi", inv[:, :3, :3], d[rays])
        if self.is_neural(proto):
            bvh = self.bundle(proto)
            lods = self.instance_lods[inst]
            lods = np.where(lods < 0, bvh.lod_count - 1, lods)
            h = bvh.closest_hit(lo_rays, ld, lo[rays], best[rays], lod=lods)
        else:
            h = triangles(proto, lo_rays, ld, lo[rays], best[rays])
        t = np.where(h.hit, h.t.astype(np.float64), np.inf)
        better = h.hit & (t <= best[rays])
        if not better.any():
            return
        # Several instances may hit one ray: keep each ray's nearest.
        cand = np.flatnonzero(better)
        order = cand[np.lexsort((t[cand], rays[cand]))]
        first = order[np.r_[True, rays[order][1:] != rays[order][:-1]]]
        r = rays[first]
        best[r] = t[first]
        result.hit[r] = True
        result.t[r] = t[first]
        normal = np.einsum("pj,pji->pi", h.normal[first].astype(np.float64), inv[first, :3, :3])  # inverse transpose
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
        result.normal[r] = normal
        result.albedo[r] = h.albedo[first]
        result.instance[r] = inst[first]
        result.prototype[r] = proto


def world_boxes(boxes: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(M, 2, 3) world bounds of (M, 2, 3) local boxes under (M, 4, 4) column-vector transforms."""
    if not len(boxes):
        return np.zeros((0, 2, 3))
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    local = boxes[:, corners, [0, 1, 2]]  # (M, 8, 3)
    world = np.einsum("mij,mcj->mci", transforms[:, :3, :3], local) + transforms[:, None, :3, 3]
    return np.stack([world.min(axis=1), world.max(axis=1)], axis=1)
