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


_CUBE_USDA = """def Mesh "Cube"
{
    int[] faceVertexCounts = [4, 4, 4, 4, 4, 4]
    int[] faceVertexIndices = [0, 1, 3, 2, 2, 3, 5, 4, 4, 5, 7, 6, 6, 7, 1, 0, 1, 7, 5, 3, 6, 0, 2, 4]
    point3f[] points = [(-0.5, -0.5, 0.5), (0.5, -0.5, 0.5), (-0.5, 0.5, 0.5), (0.5, 0.5, 0.5),
        (-0.5, 0.5, -0.5), (0.5, 0.5, -0.5), (-0.5, -0.5, -0.5), (0.5, -0.5, -0.5)]
    uniform token subdivisionScheme = "none"
}"""


def write_nested_instancer_usda(path: Path, fanout: int, depth: int) -> Path:
    """A memory bomb made of a legal asset: a cube (12 triangles) placed by ``depth`` nested PointInstancers of
    ``fanout`` points each, so ``fanout ** depth`` cubes from a file of a few kB (150 x 3 levels: 40.5M
    triangles, under the default import limits, from 10 kB)."""

    def level(k: int, indent: str) -> list[str]:
        if k == 0:
            return [indent + line for line in _CUBE_USDA.splitlines()]
        step = 2.0 * 1.5**k  # each level's grid spaced past the extent of the one it places
        points = ", ".join(f"({(i % 32) * step}, {(i // 32) * step}, {3.0 * k})" for i in range(fanout))
        return [
            f'{indent}def PointInstancer "Level{k}"',
            f"{indent}{{",
            f"{indent}    point3f[] positions = [{points}]",
            f"{indent}    int[] protoIndices = [{', '.join('0' * fanout)}]",
            f"{indent}    rel prototypes = <Prototypes{k}>",
            f'{indent}    def Scope "Prototypes{k}"',
            f"{indent}    {{",
            *level(k - 1, indent + "        "),
            f"{indent}    }}",
            f"{indent}}}",
        ]

    header = ["#usda 1.0", "(", '    defaultPrim = "World"', '    upAxis = "Y"', ")", "", 'def Xform "World"', "{"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join([*header, *level(depth, "    "), "}"]) + "\n")
    return path
