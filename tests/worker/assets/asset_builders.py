"""Procedural fixtures for the asset-import tests: everything is generated in tmp_path, nothing is copied.

Named distinctively (not ``helpers.py``) because test folders here have no ``__init__.py`` and pytest puts each
test folder on sys.path, so module names must be unique across the test tree.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

# Quadrant colours of the orientation texture, as 8-bit sRGB. Row 0 of the image is its top.
TOP_LEFT, TOP_RIGHT = (255, 0, 0), (0, 255, 0)
BOTTOM_LEFT, BOTTOM_RIGHT = (0, 0, 255), (255, 255, 255)


def srgb_to_linear(c: float) -> float:
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def quadrant_image(size: int = 8) -> Image.Image:
    """An image whose four quadrants have distinct colours, for checking UV orientation end to end."""
    a = np.zeros((size, size, 3), np.uint8)
    h = size // 2
    a[:h, :h], a[:h, h:], a[h:, :h], a[h:, h:] = TOP_LEFT, TOP_RIGHT, BOTTOM_LEFT, BOTTOM_RIGHT
    return Image.fromarray(a)


def png_bytes(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def sample(pixels: np.ndarray, uv: Sequence[float]) -> np.ndarray:
    """Nearest-texel lookup with the convention documented in scene.Texture."""
    h, w = pixels.shape[:2]
    x = int(np.clip(np.floor(uv[0] * w), 0, w - 1))
    y = int(np.clip(np.floor((1.0 - uv[1]) * h), 0, h - 1))
    return pixels[y, x]


def linear(rgb8: Sequence[int]) -> np.ndarray:
    return np.array([srgb_to_linear(c / 255.0) for c in rgb8], np.float32)


def write_gltf(
    path: Path,
    positions,
    indices,
    *,
    uvs=None,
    normals=None,
    colors=None,
    image: bytes | None = None,
    image_uri: str | None = None,
    base_color_factor=None,
    buffer_uri: str | None = None,
    node_matrices: list | None = None,
) -> Path:
    """A minimal glTF 2.0 written byte by byte (not by trimesh), so the import's handling of glTF conventions
    (UV origin top-left, column-major node matrices) is tested against the spec rather than against trimesh.

    ``path`` ending in .glb gives a binary container; .gltf gives JSON with ``buffer_uri`` (external .bin) or an
    embedded data URI. ``image`` bytes go in the buffer (GLB) unless ``image_uri`` names an external file.
    """
    positions = np.asarray(positions, np.float32)
    indices = np.asarray(indices, np.uint32).reshape(-1)
    blobs: list[bytes] = []
    views, accessors = [], []

    def add(data: bytes, target: int | None = None) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target:
            view["target"] = target
        views.append(view)
        return len(views) - 1

    def accessor(arr: np.ndarray, kind: str, comp: int, target: int, minmax: bool = False) -> int:
        acc = {"bufferView": add(arr.tobytes(), target), "componentType": comp, "count": len(arr), "type": kind}
        if minmax:
            acc["min"] = arr.min(axis=0).tolist()
            acc["max"] = arr.max(axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    attributes = {"POSITION": accessor(positions, "VEC3", 5126, 34962, minmax=True)}
    if normals is not None:
        attributes["NORMAL"] = accessor(np.asarray(normals, np.float32), "VEC3", 5126, 34962)
    if uvs is not None:
        attributes["TEXCOORD_0"] = accessor(np.asarray(uvs, np.float32), "VEC2", 5126, 34962)
    if colors is not None:
        attributes["COLOR_0"] = accessor(np.asarray(colors, np.float32), "VEC3", 5126, 34962)
    prim = {"attributes": attributes, "indices": accessor(indices, "SCALAR", 5125, 34963), "material": 0}
    pbr: dict = {"metallicFactor": 0.0}
    if base_color_factor is not None:
        pbr["baseColorFactor"] = list(base_color_factor)
    doc: dict = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "meshes": [{"name": "quad", "primitives": [prim]}],
        "materials": [{"name": "mat", "pbrMetallicRoughness": pbr}],
    }
    if image is not None or image_uri is not None:
        img = {"uri": image_uri} if image_uri else {"bufferView": add(image), "mimeType": "image/png"}
        doc["images"] = [img]
        doc["samplers"] = [{}]
        doc["textures"] = [{"source": 0, "sampler": 0}]
        pbr["baseColorTexture"] = {"index": 0}
    matrices = node_matrices or [None]
    doc["nodes"] = [{"mesh": 0, **({"matrix": list(map(float, m))} if m is not None else {})} for m in matrices]
    doc["scenes"] = [{"nodes": list(range(len(matrices)))}]
    doc["accessors"], doc["bufferViews"] = accessors, views
    binary = b"".join(blobs)
    path = Path(path)
    if path.suffix == ".glb":
        doc["buffers"] = [{"byteLength": len(binary)}]
        js = json.dumps(doc).encode()
        js += b" " * (-len(js) % 4)
        body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    else:
        if buffer_uri:
            (path.parent / buffer_uri).write_bytes(binary)
            doc["buffers"] = [{"byteLength": len(binary), "uri": buffer_uri}]
        else:
            import base64

            doc["buffers"] = [
                {
                    "byteLength": len(binary),
                    "uri": "data:application/octet-stream;base64," + base64.b64encode(binary).decode(),
                }
            ]
        path.write_text(json.dumps(doc))
    return path


# A unit quad in the XY plane facing +Z, as two counter-clockwise triangles.
QUAD_POSITIONS = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
QUAD_INDICES = [0, 1, 2, 0, 2, 3]


def geometric_normals(scene) -> np.ndarray:
    p = scene.positions.astype(np.float64)[scene.triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# --- USD -------------------------------------------------------------------------------------------------------


def usd_mesh(stage, path: str, points, counts, indices, **attrs):
    """Define a UsdGeom.Mesh; ``attrs`` may set subdivisionScheme, orientation, holeIndices, normals."""
    from pxr import Gf, UsdGeom

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in points])
    mesh.CreateFaceVertexCountsAttr(list(map(int, counts)))
    mesh.CreateFaceVertexIndicesAttr(list(map(int, indices)))
    mesh.CreateSubdivisionSchemeAttr(attrs.pop("subdivisionScheme", "none"))
    if "orientation" in attrs:
        mesh.CreateOrientationAttr(attrs.pop("orientation"))
    if "holeIndices" in attrs:
        mesh.CreateHoleIndicesAttr(attrs.pop("holeIndices"))
    if "normals" in attrs:
        normals, interp = attrs.pop("normals")
        mesh.CreateNormalsAttr([Gf.Vec3f(*map(float, n)) for n in normals])
        mesh.SetNormalsInterpolation(interp)
    assert not attrs, attrs
    return mesh


def usd_quad(stage, path: str, **attrs):
    return usd_mesh(stage, path, QUAD_POSITIONS, [4], [0, 1, 2, 3], **attrs)


def preview_material(
    stage, path: str, *, diffuse=None, texture: str | None = None, st_name: str = "st", fallback_diffuse=None
):
    """A UsdPreviewSurface material, constant or textured through UsdUVTexture + UsdPrimvarReader_float2."""
    from pxr import Gf, Sdf, UsdShade

    mat = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    diffuse_in = shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if diffuse is not None:
        diffuse_in.Set(Gf.Vec3f(*diffuse))
    if texture is not None:
        if fallback_diffuse is not None:
            diffuse_in.Set(Gf.Vec3f(*fallback_diffuse))
        tex = UsdShade.Shader.Define(stage, f"{path}/Tex")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture)
        reader = UsdShade.Shader.Define(stage, f"{path}/St")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set(st_name)
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        diffuse_in.ConnectToSource(tex.ConnectableAPI(), "rgb")
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return mat


def bind(prim, material) -> None:
    from pxr import UsdShade

    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)
