"""Scene builders for the oracle tests: small analytic shapes made in code."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from nbvh.worker.assets.scene import Material, Texture, TriangleScene


def make_scene(
    positions,
    triangles,
    normals=None,
    *,
    material_ids=None,
    materials=None,
    uvs=None,
    vertex_colors=None,
    textures=None,
) -> TriangleScene:
    positions = np.asarray(positions, np.float32)
    triangles = np.asarray(triangles, np.int32).reshape(-1, 3)
    if normals is None:
        mesh = trimesh.Trimesh(positions, triangles, process=False)
        normals = mesh.vertex_normals
    normals = np.asarray(normals, np.float32)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    materials = materials if materials is not None else [Material("default")]
    if material_ids is None:
        material_ids = np.zeros(len(triangles), np.int32)
    scene = TriangleScene(
        positions=positions,
        triangles=triangles,
        normals=normals.astype(np.float32),
        material_ids=np.asarray(material_ids, np.int32),
        materials=materials,
        textures=list(textures or []),
        uvs=None if uvs is None else np.asarray(uvs, np.float32),
        vertex_colors=None if vertex_colors is None else np.asarray(vertex_colors, np.float32),
    )
    scene.validate()
    return scene


def sphere_scene(center=(0.0, 0.0, 0.0), radius=1.0, subdivisions=4) -> TriangleScene:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    positions = mesh.vertices + np.asarray(center)
    normals = mesh.vertices / radius  # exact sphere normals at the vertices
    return make_scene(positions, mesh.faces, normals)


def quad(z: float, half: float = 1.0):
    """Two triangles covering [-half, half]^2 at height z, facing +z (counter-clockwise seen from +z)."""
    p = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], np.float32)
    t = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    return p, t


@pytest.fixture(scope="session")
def unit_sphere() -> TriangleScene:
    return sphere_scene()


@pytest.fixture(scope="session")
def build():
    """The builders as one namespace (tests take them from a fixture, so no test imports conftest)."""
    return SimpleNamespace(scene=make_scene, sphere=sphere_scene, quad=quad, Material=Material, Texture=Texture)
