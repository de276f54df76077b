"""nbvh-trace on a scene package whose prototypes are kept as triangles (GLB meshes, read with tinygltf): placed as
Embree instances of per-prototype scenes, the package renders as the flattened asset's triangles do."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def _glb_with_shared_meshes(path: Path) -> Path:
    """A box used by three nodes (turned and mirrored) and a sphere placed once: instancing by shared meshes."""
    import trimesh

    scene = trimesh.Scene()
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    scene.add_geometry(box, geom_name="box", node_name="box0")
    for k, (x, mirror) in enumerate(((1.6, False), (3.2, True)), start=1):
        m = trimesh.transformations.rotation_matrix(0.4 * k, (0, 1, 0))
        if mirror:
            m = m @ np.diag([-1.0, 1.0, 1.0, 1.0])
        m[:3, 3] = (x, 0.1 * k, 0.0)
        scene.graph.update(frame_to=f"box{k}", frame_from=scene.graph.base_frame, geometry="box", matrix=m)
    scene.add_geometry(trimesh.creation.icosphere(subdivisions=2, radius=0.5), geom_name="ball", node_name="ball")
    path.write_bytes(scene.export(file_type="glb"))
    return path


def _render(exe: Path, scene: dict, path: Path) -> np.ndarray:
    from nbvh.worker.fidelity.exr_io import read_exr

    path.with_suffix(".json").write_text(json.dumps(scene))
    done = subprocess.run([str(exe), str(path.with_suffix(".json")), str(path)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    channels = read_exr(path.with_suffix(".exr"), group=False)
    return np.stack([channels[c] for c in "RGB"], axis=-1), done.stdout


def test_kept_meshes_render_as_the_flattened_triangles(trace_exe, tmp_path):
    import trimesh

    from nbvh.proto.scene import PROTOTYPE_REPRESENTATION_TRIANGLES
    from nbvh.worker.assets import load_asset
    from nbvh.worker.engine.config import preset
    from nbvh.worker.scene.job import compress_scene

    asset = _glb_with_shared_meshes(tmp_path / "parts.glb")
    result = compress_scene(asset, tmp_path / "pkg", preset("tiny"))  # no budget: small meshes stay triangles
    manifest = result.manifest
    assert {p.representation for p in manifest.prototypes} == {PROTOTYPE_REPRESENTATION_TRIANGLES}
    assert len(manifest.instances) == 4 and len(manifest.prototypes) == 2

    flat = load_asset(asset).scene
    colours = {tuple(np.round(m.base_color, 3)) for m in flat.materials}
    assert len(colours) == 1
    trimesh.Trimesh(flat.positions, flat.triangles, process=False).export(tmp_path / "flat.obj")
    image = {"width": 96, "height": 72, "spp": 4, "bounces": 2, "seed": 3}
    lo, hi = flat.bounds()
    centre = (lo + hi) / 2
    eye = centre + np.array([0.0, 0.3, 0.75]) * float(np.linalg.norm(hi - lo))
    camera = {"position": eye.tolist(), "look_at": centre.tolist(), "up": [0, 1, 0], "fov_deg": 40}
    common = {"image": image, "camera": camera, "environment": [1.0, 1.0, 1.0]}
    package, log = _render(trace_exe, {**common, "objects": [{"scene_package": str(tmp_path / "pkg")}]}, tmp_path / "a")
    albedo = [float(c) for c in next(iter(colours))]
    triangles, _ = _render(
        trace_exe, {**common, "objects": [{"obj": str(tmp_path / "flat.obj"), "albedo": albedo}]}, tmp_path / "b"
    )
    assert "4 instances as Embree instances of 2 prototype scenes (4 instances of kept meshes)" in log, log
    covered = np.any(np.abs(triangles - 1.0) > 1e-6, axis=-1).mean()
    assert covered > 0.2  # the parts fill a good part of the view
    differ = np.abs(package - triangles) > 1e-3
    assert differ.mean() < 0.01, differ.mean()
