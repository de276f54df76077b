"""Procedural assets: every file generated, none on disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_test_glb(path: Path, seed: int = 0, subdivisions: int = 3) -> Path:
    """A small two-part scene (sphere + box, a few thousand triangles) that a tiny job trains in seconds.
    ``seed`` moves the parts, so different seeds give different asset bytes (no cache hits between them)."""
    import trimesh

    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.6)
    sphere.apply_translation(rng.uniform(-0.2, 0.2, 3))
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.7))
    box.apply_translation(np.array([1.0, 0.0, 0.0]) + rng.uniform(-0.1, 0.1, 3))
    scene = trimesh.Scene([sphere, box])
    path.parent.mkdir(parents=True, exist_ok=True)
    scene.export(path)
    return path
