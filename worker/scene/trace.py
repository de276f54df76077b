"""The triangle side of tracing a scene package: its kept meshes through Embree, for the SDK's scene tracer
(:class:`nbvh.client.query.scene.ScenePackage`, whose base install has no triangle tracer)."""

from __future__ import annotations

import numpy as np

from nbvh.client.query.runtime import QueryResult
from nbvh.client.query.scene import ScenePackage, TriangleTracer
from nbvh.worker.assets import load_asset
from nbvh.worker.oracle import EmbreeOracle


def triangle_tracer(package: ScenePackage, threads: int = 0) -> TriangleTracer:
    """A tracer of the package's kept meshes (each GLB imported and given to Embree once, on first use)."""
    oracles: dict[int, EmbreeOracle] = {}

    def trace(prototype: int, o: np.ndarray, d: np.ndarray, tmin: np.ndarray, tmax: np.ndarray) -> QueryResult:
        if prototype not in oracles:
            oracles[prototype] = EmbreeOracle(load_asset(package.file(prototype)).scene, threads=threads)
        r = oracles[prototype].closest_hit(o.astype(np.float32), d.astype(np.float32), tmin, tmax)
        return QueryResult(r.hit, r.t, r.normal, r.albedo)

    return trace
