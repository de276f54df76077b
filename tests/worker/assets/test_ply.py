"""PLY as scanners and tools write it, every file built here with plyfile: triangle strips with restarts, face
lists of any integer type, polygons, colours, texture coordinates, the three encodings, and broken files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from nbvh.worker.assets import AssetError, load_asset
from nbvh.worker.assets.ply_import import strip_triangles
from nbvh.worker.assets.textures import srgb_to_linear

GRID = np.array([[x, y, 0.0] for y in range(2) for x in range(4)], np.float32)  # 2 rows x 4 columns, z = 0
"""Vertices 0-3 along y = 0, 4-7 along y = 1: a strip 0 4 1 5 2 6 3 7 covers the 3 quads with 6 triangles."""


def vertices(positions: np.ndarray, **extra: tuple[str, np.ndarray]) -> PlyElement:
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")] + [(name, arr.dtype.str) for name, arr in extra.values()]
    data = np.empty(len(positions), dtype=fields)
    data["x"], data["y"], data["z"] = positions.T
    for name, arr in extra.values():
        data[name] = arr
    return PlyElement.describe(data, "vertex")


def index_lists(name: str, rows: list[list[int]], index: str = "i4", count: str = "u1") -> PlyElement:
    data = np.empty(len(rows), dtype=[("vertex_indices", "O")])
    data["vertex_indices"] = [np.asarray(r, dtype=index) for r in rows]
    return PlyElement.describe(
        data, name, len_types={"vertex_indices": count}, val_types={"vertex_indices": index[-2:]}
    )


def write(path: Path, *elements: PlyElement, text: bool = False, byte_order: str = "<") -> Path:
    PlyData(list(elements), text=text, byte_order=byte_order).write(str(path))
    return path


def test_strips_alternate_winding_and_restart():
    tris = strip_triangles(np.array([0, 1, 2, 3, -1, 4, 5, 6, 6, 7]))
    np.testing.assert_array_equal(tris, [[0, 1, 2], [2, 1, 3], [4, 5, 6]])  # (5, 6, 6) and (6, 6, 7) are joins
    assert strip_triangles(np.array([-1, 0, 1, -1])).shape == (0, 3)


@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_binary_tristrips_with_restart_import_as_triangles(tmp_path, byte_order):
    strip = [0, 4, 1, 5, -1, 1, 5, 2, 6, 3, 7]  # two strips joined by a restart, as scanner archives do
    path = write(tmp_path / "s.ply", vertices(GRID), index_lists("tristrips", [strip]), byte_order=byte_order)
    scene = load_asset(path).scene
    assert scene.triangle_count == 6
    a, b, c = (scene.positions[scene.triangles[:, i]] for i in range(3))
    facing = np.cross(b - a, c - a)[:, 2]
    assert (facing < 0).all() or (facing > 0).all(), "the alternating winding must face one way"


@pytest.mark.parametrize("index, count", [("u1", "u1"), ("i2", "u2"), ("u2", "i4"), ("u4", "u1"), ("i4", "i4")])
def test_face_lists_of_any_integer_type(tmp_path, index, count):
    quads = [[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6]]
    path = write(tmp_path / "q.ply", vertices(GRID), index_lists("face", quads, index=index, count=count))
    assert load_asset(path).scene.triangle_count == 6


def test_polygons_fan_and_short_faces_are_dropped_with_a_warning(tmp_path):
    faces = [[0, 1, 2, 3, 7, 6, 5, 4], [0, 1]]  # one octagon (a fan of 6 triangles) and a two-vertex "face"
    asset = load_asset(write(tmp_path / "p.ply", vertices(GRID), index_lists("face", faces), text=True))
    # The octagon's corners 1 and 2 lie on its edge 0-3, so two fan triangles have zero area: dropped, counted.
    assert asset.scene.triangle_count == 4 and asset.report.degenerate_triangles == 2
    assert any("1 face(s) with fewer than 3 vertices dropped" in w for w in asset.report.warnings)


def test_vertex_colours_are_srgb_and_reach_the_albedo(tmp_path):
    red = np.array([200, 0, 255, 10, 200, 0, 255, 10], np.uint8)
    zeros = np.zeros(8, np.uint8)
    element = vertices(GRID, r=("red", red), g=("green", zeros), b=("blue", zeros))
    scene = load_asset(write(tmp_path / "c.ply", element, index_lists("face", [[0, 1, 5, 4]]))).scene
    assert scene.vertex_colors is not None
    reds = {round(float(v), 6) for v in scene.vertex_colors[:, 0]}
    assert round(float(srgb_to_linear(200 / 255)), 6) in reds and round(float(srgb_to_linear(1.0)), 6) in reds


def test_float_colours_and_st_coordinates(tmp_path):
    grey = np.full(8, 0.5, np.float32)
    s, t = GRID[:, 0] / 3.0, GRID[:, 1]
    element = vertices(GRID, r=("red", grey), g=("green", grey), b=("blue", grey), s=("s", s), t=("t", t))
    scene = load_asset(write(tmp_path / "f.ply", element, index_lists("face", [[0, 1, 5, 4]]))).scene
    assert scene.uvs is not None
    expected = np.stack([scene.positions[:, 0] / 3.0, scene.positions[:, 1]], axis=1)
    np.testing.assert_allclose(scene.uvs, expected, atol=1e-6)  # (s, t) as written, t up like glTF's v
    np.testing.assert_allclose(scene.vertex_colors, srgb_to_linear(0.5), rtol=1e-5)


def test_broken_files_get_their_own_codes(tmp_path):
    good = write(tmp_path / "g.ply", vertices(GRID), index_lists("face", [[0, 1, 5, 4]]))
    cut = tmp_path / "cut.ply"
    cut.write_bytes(good.read_bytes()[:-7])
    with pytest.raises(AssetError) as err:
        load_asset(cut)
    assert err.value.code in ("truncated", "unreadable") and "cut.ply" in err.value.message
    points = write(tmp_path / "points.ply", vertices(GRID))  # a point cloud: nothing to render
    with pytest.raises(AssetError) as err:
        load_asset(points)
    assert err.value.code == "empty"
    bad = write(tmp_path / "bad.ply", vertices(GRID), index_lists("face", [[0, 1, 99]]))
    with pytest.raises(AssetError) as err:
        load_asset(bad)
    assert err.value.code == "index_out_of_range" and "99" in err.value.message
