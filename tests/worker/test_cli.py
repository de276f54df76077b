"""The command lines as users run them: real entry points in subprocesses."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BIN = Path(sys.executable).parent


def run(*args, ok=True):
    proc = subprocess.run(
        [str(BIN / args[0]), *map(str, args[1:])],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "COLUMNS": "200"},
    )
    if ok:
        assert proc.returncode == 0, proc.stderr + proc.stdout
    return proc


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sample")
    run("nbvh-worker", "sample-asset", folder)
    return folder


@pytest.mark.slow
def test_compress_inspect_query(sample, tmp_path):
    bundle, summary = tmp_path / "s.nbvh", tmp_path / "s.json"
    run(
        "nbvh-worker",
        "-q",
        "compress",
        sample / "sample_scene.usda",
        "-o",
        bundle,
        "--preset",
        "tiny",
        "--steps",
        "80",
        "--nodes",
        "31",
        "--lods",
        "2",
        "--json",
        summary,
    )
    report = json.loads(summary.read_text())
    assert report["cut_nodes"] == 31 and report["bundle_bytes"] == bundle.stat().st_size
    assert len(report["accuracy"]) == 2
    inspect = run("nbvh", "inspect", bundle, "--json")
    manifest = json.loads(inspect.stdout)["manifest"]
    assert manifest["source"]["format"] == "usda" and manifest["node_count"] == 31
    assert set(json.loads(inspect.stdout)["sections"]) == {"MANI", "MODL", "NODE", "WGHT", "ONNX"}
    assert "all checks passed" in run("nbvh", "inspect", bundle).stdout
    rays = np.zeros((50, 8))
    rays[:, :3] = [0, -4, 0.5]
    rays[:, 3:6] = [0, 1, 0]
    rays[:, 7] = np.inf
    rays[25:, 7] = 1.0  # too short to reach anything
    np.save(tmp_path / "rays.npy", rays)
    run("nbvh", "query", bundle, "--rays", tmp_path / "rays.npy", "-o", tmp_path / "hits.npy")
    hits = np.load(tmp_path / "hits.npy")
    assert hits.dtype.names == ("hit", "t", "normal", "albedo") and len(hits) == 50
    assert not hits["hit"][25:].any()


@pytest.mark.slow  # four command-line processes, each importing the engine
def test_errors_are_reported_not_raised(sample, tmp_path):
    bad = tmp_path / "broken.glb"
    bad.write_bytes(b"glTF" + os.urandom(64))
    proc = run("nbvh-worker", "-q", "compress", bad, "-o", tmp_path / "x.nbvh", "--preset", "tiny", ok=False)
    assert proc.returncode == 2 and "error" in proc.stderr and "Traceback" not in proc.stderr
    (tmp_path / "junk.nbvh").write_bytes(b"\x89NBVH\r\n\x1a\x01\x00\x00\x00" + bytes(100))  # v1.0, CRC wrong
    proc = run("nbvh", "inspect", tmp_path / "junk.nbvh", ok=False)
    assert proc.returncode == 2 and "checksum" in proc.stderr
    proc = run(
        "nbvh-worker", "compress", sample / "sample_scene.glb", "-o", tmp_path / "y.nbvh", "--lods", "9", ok=False
    )
    assert proc.returncode == 2 and "--lods" in proc.stderr


@pytest.mark.slow  # writes and imports the 250k-triangle sample scene twice
def test_sample_asset_glb_and_usd_agree(sample):
    from nbvh.worker.assets import load_asset

    glb, usd = load_asset(sample / "sample_scene.glb"), load_asset(sample / "sample_scene.usda")
    assert glb.scene.triangle_count == usd.scene.triangle_count > 5000
    assert glb.report.textures and usd.report.textures and not usd.report.missing_textures
    np.testing.assert_allclose(glb.scene.bounds()[0], usd.scene.bounds()[0], atol=1e-5)


def test_quiet_flag_before_or_after_the_command():
    from nbvh.worker.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["-q", "demo"]).quiet and parser.parse_args(["demo", "-q"]).quiet
    assert not parser.parse_args(["demo"]).quiet


def test_inspect_asset_reports_without_training(tmp_path, capsys):
    from nbvh.worker.cli import main

    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\nf 1 1 2\n")
    assert main(["inspect-asset", str(tmp_path / "q.obj"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (report["format"], report["triangles"], report["degenerate_triangles"]) == ("obj", 2, 1)
    assert report["bounds"] == [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]] and report["bytes"] > 0
    assert any("zero-area" in w for w in report["warnings"])
    assert main(["inspect-asset", str(tmp_path / "q.obj")]) == 0
    assert "zero-area dropped" in capsys.readouterr().out
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n")
    assert main(["inspect-asset", str(tmp_path / "bad.ply")]) == 2  # an import error, reported, not raised


def test_inspect_asset_takes_variant_selections(tmp_path, capsys):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from nbvh.worker.cli import main

    path = tmp_path / "v.usda"
    stage = Usd.Stage.CreateNew(str(path))
    prim = UsdGeom.Xform.Define(stage, "/Asset").GetPrim()
    vset = prim.GetVariantSets().AddVariantSet("look")
    for name, faces in (("plain", 1), ("busy", 3)):
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            mesh = UsdGeom.Mesh.Define(stage, "/Asset/Geo")
            mesh.CreatePointsAttr([(i, j, 0) for i in range(faces + 1) for j in (0, 1)])
            mesh.CreateFaceVertexCountsAttr([4] * faces)
            mesh.CreateFaceVertexIndicesAttr(
                [k for f in range(faces) for k in (2 * f, 2 * f + 2, 2 * f + 3, 2 * f + 1)]
            )
    vset.SetVariantSelection("plain")
    stage.GetRootLayer().Save()
    assert main(["inspect-asset", str(path), "--json", "--variant", "look=busy"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["triangles"] == 6
    assert report["variant_sets"] == [
        {"prim": "/Asset", "set": "look", "selection": "busy", "variants": ["busy", "plain"]}
    ]
    assert main(["inspect-asset", str(path)]) == 0
    assert "/Asset{look} = plain; others: busy" in capsys.readouterr().out
    assert main(["inspect-asset", str(path), "--variant", "look=loud"]) == 2
    assert "no variant set 'look' has a variant 'loud'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["inspect-asset", str(path), "--variant", "look"])  # refused by the parser, before any import
    assert exit_.value.code == 2 and "expected SET=NAME" in capsys.readouterr().err
