"""Geometry nothing can be trained on is refused with its own code; zero-area triangles are dropped and counted;
an asset smaller than its bundle is said to be."""

from __future__ import annotations

import numpy as np
import pytest

from nbvh.worker.assets import AssetError, load_asset
from nbvh.worker.assets.sanity import MAX_COORDINATE, check_geometry


def obj(path, vertices, faces):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


QUAD = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 1.0, 0.0)]


def test_huge_coordinates_are_refused_with_their_own_code(tmp_path):
    far = [(x * 1e30, y, z) for x, y, z in QUAD]
    with pytest.raises(AssetError) as err:
        load_asset(obj(tmp_path / "far.obj", far, [(1, 2, 3), (1, 3, 4)]))
    assert err.value.code == "coordinate_range" and "1e+30" in err.value.message
    # a big but workable scene (a city in millimetres) is fine
    big = [(x * 1e9, y * 1e9, z) for x, y, z in QUAD]
    assert load_asset(obj(tmp_path / "big.obj", big, [(1, 2, 3), (1, 3, 4)])).scene.triangle_count == 2


@pytest.mark.parametrize(
    "vertices, needle",
    [
        ([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (3.0, 0.0, 0.0)], "zero area"),  # collinear
        ([(0.5, 0.5, 0.5)] * 4, "one point"),  # zero extent
    ],
)
def test_a_mesh_without_area_is_degenerate(tmp_path, vertices, needle):
    with pytest.raises(AssetError) as err:
        load_asset(obj(tmp_path / "flat.obj", vertices, [(1, 2, 3), (2, 3, 4)]))
    assert err.value.code == "degenerate" and needle in err.value.message


def test_zero_area_triangles_are_dropped_and_counted(tmp_path):
    faces = [(1, 2, 3), (1, 3, 4), (1, 1, 2), (1, 2, 2)]  # two real triangles, two with a repeated corner
    asset = load_asset(obj(tmp_path / "mixed.obj", QUAD, faces))
    assert asset.scene.triangle_count == 2 and asset.report.degenerate_triangles == 2
    assert asset.report.to_dict()["degenerate_triangles"] == 2
    assert any("2 zero-area triangle(s) dropped" in w for w in asset.report.warnings)


def test_the_check_reads_positions_the_triangles_use():
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [MAX_COORDINATE * 10, 0, 0]], np.float32)
    keep = check_geometry(positions, np.array([[0, 1, 2]]), source="s").keep  # the far vertex is unused
    assert keep.tolist() == [True]


@pytest.mark.slow  # trains (briefly)
def test_an_asset_smaller_than_its_bundle_gets_a_warning(tmp_path):
    from nbvh.worker.engine.config import preset
    from nbvh.worker.engine.pipeline import compress_asset

    config = preset("tiny")
    config.train.steps = 20
    result = compress_asset(obj(tmp_path / "one.obj", QUAD[:3], [(1, 2, 3)]), tmp_path / "one.nbvh", config)
    notes = [w for w in result.import_report.warnings if "saves no memory" in w]
    assert notes and f"{result.original_bytes:,} B" in notes[0]
    assert result.bundle_bytes > result.original_bytes


@pytest.mark.slow  # trains (briefly)
def test_the_bundle_names_files_relative_to_the_asset_root(tmp_path):
    from nbvh.client.bundle import read_bundle
    from nbvh.worker.engine.config import preset
    from nbvh.worker.engine.pipeline import compress_asset

    config = preset("tiny")
    config.train.steps = 20
    faces = [(1, 2, 3), (1, 3, 4), (1, 1, 2)]  # one zero-area triangle: a warning that names the file
    (tmp_path / "parts").mkdir()
    asset = obj(tmp_path / "parts" / "mixed.obj", QUAD, faces)
    result = compress_asset(asset, tmp_path / "mixed.nbvh", config, asset_root=tmp_path)
    assert any(str(tmp_path) in w for w in result.import_report.warnings)  # the local report keeps full paths
    warnings = list(read_bundle(tmp_path / "mixed.nbvh").manifest.source.import_warnings)
    assert any(w.startswith("parts/mixed.obj: ") and "zero-area" in w for w in warnings), warnings
    assert not [w for w in warnings if str(tmp_path) in w]
