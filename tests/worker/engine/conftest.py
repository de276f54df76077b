import numpy as np
import pytest
import trimesh

from nbvh.worker.assets.scene import Material, TriangleScene


def scene_from_mesh(mesh: trimesh.Trimesh, color=(0.8, 0.3, 0.2)) -> TriangleScene:
    return TriangleScene(
        mesh.vertices.astype(np.float32),
        mesh.faces.astype(np.int32),
        mesh.vertex_normals.astype(np.float32),
        np.zeros(len(mesh.faces), np.int32),
        [Material("m", np.array(color, np.float32))],
    )


@pytest.fixture(scope="session")
def two_shapes_scene() -> TriangleScene:
    """A sphere and a cube side by side (curved and flat, axis-aligned faces)."""
    sphere = trimesh.creation.icosphere(3)
    cube = trimesh.creation.box((0.8, 0.8, 0.8))
    cube.apply_translation((1.6, 0, 0))
    return scene_from_mesh(trimesh.util.concatenate([sphere, cube]))


@pytest.fixture(scope="session")
def make_scene():
    return scene_from_mesh
