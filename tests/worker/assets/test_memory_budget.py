"""Flattening within bounded memory: chunked placement and geometry checks give the unchunked result, and a scene
the process cannot hold (a few kB of nested PointInstancers) is refused before anything is expanded."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
from asset_builders import QUAD_INDICES, QUAD_POSITIONS, write_gltf

from nbvh.worker.assets import finalize, load_asset, sanity
from nbvh.worker.assets.memory_budget import FLATTEN_OVERHEAD, flattened_bytes
from tests.support.assets import write_nested_instancer_usda


def test_placing_one_instance_at_a_time_gives_the_same_scene(tmp_path, monkeypatch):
    translate = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 0, 0, 1]  # column-major, as glTF stores it
    mirror = [-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    degenerate = [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]  # flattens y: zero-area copies, dropped
    path = write_gltf(
        tmp_path / "nodes.glb",
        QUAD_POSITIONS,
        QUAD_INDICES,
        node_matrices=[None, translate, mirror, degenerate, translate],
    )
    whole = load_asset(path).scene
    monkeypatch.setattr(finalize, "ASSEMBLE_CHUNK_VERTICES", 1)  # one placement per batch
    monkeypatch.setattr(sanity, "CHECK_CHUNK", 1)  # one triangle per area batch
    chunked = load_asset(path).scene
    assert len(chunked.triangles) == len(whole.triangles) == 8  # 5 copies x 2 triangles, the flattened 2 dropped
    for name in ("positions", "normals", "triangles", "material_ids"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name), err_msg=name)


def test_flattened_bytes_is_what_the_arrays_take():
    # float32 xyz positions + normals per vertex, 3 int32 corners + 1 int32 material per triangle.
    assert flattened_bytes(10, 4, uvs=False, colors=False) == 10 * 24 + 4 * 16
    assert flattened_bytes(10, 4, uvs=True, colors=True) == 10 * (24 + 8 + 12) + 4 * 16


def test_a_nested_instancer_bomb_is_refused_before_flattening(tmp_path):
    # 150 x 150 x 150 cubes: 40.5M triangles from 10 kB, inside the geometry limits but ~1.7 GB to flatten. Under
    # a memory limit 1 GiB above what the process holds it must fail with the figures, not inside numpy.
    bomb = write_nested_instancer_usda(tmp_path / "bomb.usda", fanout=150, depth=3)
    assert bomb.stat().st_size < 16_000
    script = textwrap.dedent(
        f"""
        import resource, sys
        from nbvh.worker.assets import load_asset
        from nbvh.worker.assets.memory_budget import _vm_data
        from nbvh.worker.jobs import sandbox
        resource.setrlimit(resource.RLIMIT_DATA, (_vm_data() + (1 << 30), resource.RLIM_INFINITY))
        try:
            load_asset({str(bomb)!r})
        except MemoryError as exc:
            print(type(exc).__name__)
            print(sandbox.limit_of_exception(exc, sandbox.Sandbox(memory_mb=1024)))
            sys.exit(0)
        sys.exit("loaded")
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    kind, message = done.stdout.strip().splitlines()[-2:]
    assert kind == "SceneMemoryError"
    need_mib = int(flattened_bytes(8 * 150**3, 12 * 150**3, uvs=False, colors=False) * FLATTEN_OVERHEAD) >> 20
    assert message.startswith("memory limit: ") and "40,500,000 triangles" in message, message
    assert f"about {need_mib:,} MiB" in message, message
