"""Unit tests of the vectorised building blocks: fan triangulation, welding, normals."""

from __future__ import annotations

import numpy as np

from nbvh.worker.assets.mesh_part import weld
from nbvh.worker.assets.normals import area_weighted_vertex_normals, normal_matrices
from nbvh.worker.assets.triangulate import fan_triangulate


def test_fan_triangulation_corners_faces_holes_and_flip():
    t = fan_triangulate(np.array([3, 5, 2, 4]), holes=np.array([3]))
    # Face 0: corners 0-2; face 1: corners 3-7 as a fan from corner 3; face 2 degenerate; face 3 a hole.
    assert t.corners.tolist() == [[0, 1, 2], [3, 4, 5], [3, 5, 6], [3, 6, 7]]
    assert t.faces.tolist() == [0, 1, 1, 1]
    assert (t.degenerate_faces, t.hole_faces) == (1, 1)
    flipped = fan_triangulate(np.array([4]), flip=True)
    assert flipped.corners.tolist() == [[0, 2, 1], [0, 3, 2]]


def test_weld_merges_identical_corners_only():
    pid = np.array([0, 1, 2, 2, 1, 3])
    uv = np.array([[0, 0], [1, 0], [1, 1], [1, 1], [0.5, 0], [0, 1]])  # point 1 has two different UVs
    normal = np.array([[0, 0, 1], [0, 0, 1], [0, 0, -0.0], [0, 0, 0.0], [0, 0, 1], [0, 0, 1]])  # -0 == 0
    vertex_pid, (uv_out, _n_out), inverse = weld(pid, [uv, normal])
    assert len(vertex_pid) == 5
    np.testing.assert_array_equal(vertex_pid[inverse], pid)
    np.testing.assert_array_equal(uv_out[inverse], uv)
    assert inverse[2] == inverse[3] and inverse[1] != inverse[4]


def test_area_weighted_normals_and_isolated_vertices():
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5.0]])
    n = area_weighted_vertex_normals(pos, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(n[:3], [[0, 0, 1]] * 3)
    np.testing.assert_allclose(n[3], (0, 0, 1))  # unreferenced vertex: a unit default, never NaN


def test_normal_matrices_handle_mirror_nonuniform_scale_and_singular():
    a = np.diag([2.0, 1.0, 1.0])
    n = np.array([1.0, 1.0, 0.0]) @ normal_matrices(a)
    np.testing.assert_allclose(n / np.linalg.norm(n), np.array([0.5, 1, 0]) / np.linalg.norm([0.5, 1, 0]))
    mirrored = np.array([0.0, 0.0, 1.0]) @ normal_matrices(np.diag([-1.0, 1.0, 1.0]))
    np.testing.assert_allclose(mirrored, (0, 0, 1))  # mirroring x leaves a +z normal pointing +z
    assert np.isfinite(normal_matrices(np.zeros((3, 3)))).all()
