"""The add-on's zip and its Blender-free parts, in the main environment (no bpy): fast."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
BUILD = ROOT / "client/dcc/blender/build_addon.py"


def build(tmp_path: Path, *flags: str) -> zipfile.ZipFile:
    out = tmp_path / "addon.zip"
    subprocess.run([sys.executable, str(BUILD), "-o", str(out), *flags], check=True, timeout=60)
    return zipfile.ZipFile(out)


def test_legacy_zip_holds_the_package_folder_and_is_reproducible(tmp_path):
    zf = build(tmp_path)
    names = zf.namelist()
    assert "nbvh_blender/__init__.py" in names and "nbvh_blender/ui.py" in names
    assert all(n.startswith("nbvh_blender/") and n.endswith(".py") for n in names), names
    assert b"bl_info" in zf.read("nbvh_blender/__init__.py")
    first = (tmp_path / "addon.zip").read_bytes()
    build(tmp_path)
    assert (tmp_path / "addon.zip").read_bytes() == first


def test_extension_zip_has_the_manifest_at_its_root(tmp_path):
    names = build(tmp_path, "--extension").namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and not any("/" in n for n in names)


def test_face_rays_cover_the_box_from_six_sides_and_paths_sit_next_to_the_blend():
    from nbvh.client.dcc.blender.nbvh_blender import jobs, preview_points

    o, d, spacing = preview_points.face_rays(np.zeros(3), np.array([2.0, 1.0, 1.0]), 8)
    assert o.shape == d.shape == (6 * 64, 3) and spacing > 2.0 / 8
    assert {tuple(v) for v in d} == {tuple(v) for v in preview_points.DIRECTIONS}
    inside = o + 1.5 * d  # every ray enters the box
    assert (inside > -0.5).all() and (inside < 2.5).all()
    m = preview_points.bundle_to_blender("GLTF")
    assert np.allclose(m[:3, :3] @ [0, 1, 0], [0, 0, 1])  # glTF up is Blender's +Z
    bundle, report = jobs.output_paths("/shots/sq1/shot.blend", "Hero rock")
    assert bundle == Path("/shots/sq1/shot_Hero_rock.nbvh") and report == Path("/shots/sq1/shot_Hero_rock_report")
    fields = jobs.JobOptions(preset="tiny", max_bytes=65536, steps=10).spec_fields()
    assert fields["max_bytes"] == 65536 and fields["steps"] == 10 and "server" not in fields


def test_sdk_folders_come_from_the_preference_then_the_environment(monkeypatch, tmp_path):
    from nbvh.client.dcc.blender.nbvh_blender import sdk

    monkeypatch.setenv(sdk.ENV, f"{tmp_path / 'b'}:{tmp_path / 'a'}")
    assert sdk.sdk_folders(str(tmp_path / "a")) == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert sdk.ensure_sdk() == ""  # nbvh is importable here
