"""A prototype kept as triangles, written as a binary glTF (GLB) through trimesh: one primitive per material, with
normals, UVs and the base colour (factor and texture), or the albedo baked into COLOR_0 where the scene has vertex
colours. The importer reads it back as the same triangles (tested), so a kept mesh is an ordinary asset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from nbvh.worker.assets.scene import TriangleScene
from nbvh.worker.fidelity.metrics import linear_to_srgb


def glb_bytes(scene: TriangleScene) -> bytes:
    """``scene`` as a GLB. glTF stores colours linear; trimesh keeps factors and vertex colours at 8 bits per
    channel, so albedo comes back within 1/255. Textures are re-encoded as 8-bit sRGB PNG."""
    out = trimesh.Scene()
    images: dict[int, Image.Image] = {}
    for material_id in np.unique(scene.material_ids):
        faces = scene.triangles[scene.material_ids == material_id]
        used, local = np.unique(faces, return_inverse=True)
        material = scene.materials[int(material_id)]
        mesh = trimesh.Trimesh(
            vertices=scene.positions[used],
            faces=local.reshape(-1, 3),
            vertex_normals=scene.normals[used],
            process=False,
        )
        factor = np.clip(np.asarray(material.base_color, np.float64), 0, 1)
        if scene.vertex_colors is not None:  # the albedo is factor x colour: baked per vertex
            rgb = np.clip(scene.vertex_colors[used] * factor, 0, 1)
            rgba = np.concatenate([np.round(rgb * 255), np.full((len(used), 1), 255)], axis=1).astype(np.uint8)
            mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgba)
        else:
            texture = None
            if material.texture is not None and scene.uvs is not None:
                if material.texture not in images:
                    pixels = scene.textures[material.texture].pixels
                    images[material.texture] = Image.fromarray(np.round(linear_to_srgb(pixels) * 255).astype(np.uint8))
                texture = images[material.texture]
            pbr = trimesh.visual.material.PBRMaterial(
                name=material.name,
                baseColorFactor=[*factor.tolist(), 1.0],
                baseColorTexture=texture,
                metallicFactor=0.0,
            )
            uv = scene.uvs[used] if scene.uvs is not None else None
            mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=pbr)
        out.add_geometry(mesh, geom_name=f"material_{int(material_id)}", node_name=f"material_{int(material_id)}")
    return out.export(file_type="glb", include_normals=True)


def write_glb(scene: TriangleScene, path: Path) -> int:
    """Write ``scene`` to ``path`` as a GLB; returns its size in bytes."""
    data = glb_bytes(scene)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return len(data)
