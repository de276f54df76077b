"""Hybrid scenes: neural bundles and ordinary triangle assets in one scene, closest hit wins.

A scene file is JSON, paths relative to it::

    {"entries": [
      {"bundle": "car.nbvh", "asset": "car.usda", "translate": [0, 0, 0]},
      {"asset": "ground.obj", "scale": 2.0, "rotate_deg": [0, 45, 0]},
      {"bundle": "car.nbvh", "asset": "car.usda", "matrix": [[1,0,0,3],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}
    ]}

A bundle entry names its source asset too: the reference render traces every entry as triangles. Memory counts
each distinct bundle or asset once (instancing shares it)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from nbvh.client.query import NeuralBVH
from nbvh.worker.assets import load_asset
from nbvh.worker.assets.scene import TriangleScene
from nbvh.worker.fidelity.baselines import runtime_bytes
from nbvh.worker.fidelity.render import ClosestOf, NeuralTracer, Placed, TriangleTracer
from nbvh.worker.oracle import EmbreeOracle


@dataclass
class Entry:
    asset: Path
    bundle: Path | None
    transform: np.ndarray

    @property
    def neural(self) -> bool:
        return self.bundle is not None


def parse_transform(entry: dict, where: str) -> np.ndarray:
    if "matrix" in entry:
        m = np.asarray(entry["matrix"], float)
        if m.shape != (4, 4) or not np.isfinite(m).all() or abs(np.linalg.det(m[:3, :3])) < 1e-12:
            raise ValueError(f"{where}: 'matrix' must be an invertible finite 4x4 matrix")
        return m
    m = np.eye(4)
    scale = np.broadcast_to(np.asarray(entry.get("scale", 1.0), float), (3,))
    rot = Rotation.from_euler("xyz", entry.get("rotate_deg", [0, 0, 0]), degrees=True).as_matrix()
    m[:3, :3] = rot * scale
    m[:3, 3] = entry.get("translate", [0, 0, 0])
    if not np.isfinite(m).all() or (scale == 0).any():
        raise ValueError(f"{where}: translate/scale/rotate_deg must be finite and scale non-zero")
    return m


@dataclass
class HybridScene:
    entries: list[Entry]
    _scenes: dict = field(default_factory=dict, repr=False)

    @classmethod
    def load(cls, path: str | os.PathLike) -> HybridScene:
        path = Path(path)
        data = json.loads(path.read_text())
        items = data.get("entries") if isinstance(data, dict) else None
        if not isinstance(items, list) or not items:
            raise ValueError(f'{path}: expected {{"entries": [...]}} with at least one entry')
        entries = []
        for i, item in enumerate(items):
            where = f"{path} entry {i}"
            if not isinstance(item, dict) or "asset" not in item:
                raise ValueError(f"{where}: every entry needs an 'asset' (and a 'bundle' when it is neural)")
            bundle = path.parent / item["bundle"] if "bundle" in item else None
            entries.append(Entry(path.parent / item["asset"], bundle, parse_transform(item, where)))
        return cls(entries)

    def scene_of(self, asset: Path) -> TriangleScene:
        if asset not in self._scenes:
            self._scenes[asset] = load_asset(asset).scene
        return self._scenes[asset]

    @cached_property
    def _oracles(self) -> dict[Path, EmbreeOracle]:
        return {e.asset: EmbreeOracle(self.scene_of(e.asset)) for e in self.entries}

    @cached_property
    def _runtimes(self) -> dict[Path, NeuralBVH]:
        return {e.bundle: NeuralBVH.open(e.bundle) for e in self.entries if e.bundle is not None}

    def tracer(self, neural: bool = True) -> ClosestOf:
        """Neural entries through their bundles (``neural=True``) or everything as triangles (the reference)."""
        parts = []
        for e in self.entries:
            inner = (
                NeuralTracer(self._runtimes[e.bundle])
                if (neural and e.bundle is not None)
                else TriangleTracer(self._oracles[e.asset])
            )
            parts.append(Placed(inner, e.transform))
        return ClosestOf(parts)

    def triangle_only_tracer(self) -> ClosestOf:
        """Only the classical entries (to check that neural entries leave the rest of the image untouched)."""
        return ClosestOf(
            [Placed(TriangleTracer(self._oracles[e.asset]), e.transform) for e in self.entries if not e.neural]
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        corners = []
        for e in self.entries:
            lo, hi = self.scene_of(e.asset).bounds()
            box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            corners.append(box @ e.transform[:3, :3].T + e.transform[:3, 3])
        pts = np.concatenate(corners)
        return pts.min(0), pts.max(0)

    def memory(self) -> dict[str, int]:
        """Bytes of the neural part (bundles), the classical part (triangles + BVH) and the whole; plus what the
        scene would take with every entry as triangles."""
        neural = sum(b.stat().st_size for b in {e.bundle for e in self.entries if e.bundle is not None})
        classical = sum(runtime_bytes(self.scene_of(a)) for a in {e.asset for e in self.entries if not e.neural})
        all_triangles = sum(runtime_bytes(self.scene_of(a)) for a in {e.asset for e in self.entries})
        return {
            "neural_bytes": neural,
            "classical_bytes": classical,
            "total_bytes": neural + classical,
            "all_triangles_bytes": all_triangles,
        }
