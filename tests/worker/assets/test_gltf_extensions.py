"""glTF files as exporters write them in the field: Draco and meshopt compression, quantized and sparse accessors,
texture transforms, material variants, vertex colours of every encoding, and extension lists.

Every fixture is written byte by byte here (JSON + buffers with numpy/struct, Draco data by DracoPy.encode, meshopt
data by the meshopt encoder), and every check goes through ``load_asset``: triangle counts, world positions, and
the albedo at a vertex (material colour x texture at its UV x vertex colour, as the scene defines it).
"""

from __future__ import annotations

import base64
import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from asset_builders import (
    BOTTOM_LEFT,
    BOTTOM_RIGHT,
    TOP_LEFT,
    TOP_RIGHT,
    linear,
    png_bytes,
    quadrant_image,
    sample,
)

from nbvh.worker.assets import gltf_extensions, load_asset
from nbvh.worker.assets.gltf_buffers import GltfBuffers
from nbvh.worker.assets.limits import ImportLimits
from nbvh.worker.assets.paths import AssetRoot
from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

BYTE, UBYTE, SHORT, USHORT, UINT, FLOAT = 5120, 5121, 5122, 5123, 5125, 5126
QUAD = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], np.float32)
QUAD_UV = np.array([(0, 1), (1, 1), (1, 0), (0, 0)], np.float32)  # glTF UV space: v down, so (0, 0) is top-left
QUAD_TRIS = np.array([0, 1, 2, 0, 2, 3], np.uint32)
# Texel centres of the quadrant texture, in glTF UV space (v down).
UV_TOP_LEFT, UV_TOP_RIGHT, UV_BOTTOM_LEFT, UV_BOTTOM_RIGHT = (0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)


class Gltf:
    """A glTF document under construction: views into one buffer, accessors, one mesh per call to ``mesh``."""

    def __init__(self) -> None:
        self.doc: dict[str, Any] = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}]}
        self.binary = bytearray()

    def _list(self, key: str) -> list:
        return self.doc.setdefault(key, [])

    def view(self, data: bytes, **extra) -> int:
        self.binary += b"\0" * (-len(self.binary) % 4)
        self._list("bufferViews").append(
            {"buffer": 0, "byteOffset": len(self.binary), "byteLength": len(data), **extra}
        )
        self.binary += data
        return len(self.doc["bufferViews"]) - 1

    def accessor(
        self, values, component: int, kind: str, *, normalized: bool = False, view: int | None = None, **extra
    ) -> int:
        arr = np.asarray(values)
        acc: dict[str, Any] = {"componentType": component, "count": int(len(arr)), "type": kind, **extra}
        if view is None and arr.size:
            view = self.view(np.ascontiguousarray(arr).tobytes())
        if view is not None:
            acc["bufferView"] = view
        if normalized:
            acc["normalized"] = True
        if kind == "VEC3" and arr.size and "sparse" not in extra:
            acc["min"], acc["max"] = arr.min(axis=0).tolist(), arr.max(axis=0).tolist()
        self._list("accessors").append(acc)
        return len(self.doc["accessors"]) - 1

    def material(
        self, name: str = "mat", *, factor=None, texture: dict | None = None, image: bytes | None = None
    ) -> int:
        pbr: dict[str, Any] = {"metallicFactor": 0.0}
        if factor is not None:
            pbr["baseColorFactor"] = list(factor)
        if image is not None:
            if not self.doc.get("images"):
                self._list("images").append({"bufferView": self.view(image), "mimeType": "image/png"})
                self._list("textures").append({"source": 0, "sampler": 0})
                self._list("samplers").append({})
            pbr["baseColorTexture"] = {"index": 0, **(texture or {})}
        self._list("materials").append({"name": name, "pbrMetallicRoughness": pbr})
        return len(self.doc["materials"]) - 1

    def mesh(self, attributes: dict[str, int], indices: int | None, *, node: dict | None = None, **prim) -> dict:
        p = {"attributes": attributes, **prim}
        if indices is not None:
            p["indices"] = indices
        self._list("meshes").append({"name": f"mesh{len(self.doc['meshes'])}", "primitives": [p]})
        self._list("nodes").append({"mesh": len(self.doc["meshes"]) - 1, **(node or {})})
        self.doc["scenes"][0]["nodes"].append(len(self.doc["nodes"]) - 1)
        return p

    def quad(self, **prim) -> dict:
        return self.mesh(
            {"POSITION": self.accessor(QUAD, FLOAT, "VEC3")}, self.accessor(QUAD_TRIS, UINT, "SCALAR"), **prim
        )

    def extension(self, name: str, required: bool = False) -> None:
        if name not in self._list("extensionsUsed"):
            self.doc["extensionsUsed"].append(name)
        if required and name not in self._list("extensionsRequired"):
            self.doc["extensionsRequired"].append(name)

    def save(self, path: Path) -> Path:
        data = bytes(self.binary) + b"\0" * (-len(self.binary) % 4)
        if path.suffix == ".glb":
            self.doc["buffers"] = [{"byteLength": len(data)}]
            js = json.dumps(self.doc).encode()
            js += b" " * (-len(js) % 4)
            body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(data), 0x004E4942) + data
            path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
        else:
            uri = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
            self.doc["buffers"] = [{"byteLength": len(data), "uri": uri}]
            path.write_text(json.dumps(self.doc))
        return path


def albedo(scene, vertex: int) -> np.ndarray:
    """The albedo the scene defines at ``vertex``: base colour x texture(uv) x vertex colour."""
    tri = int(np.nonzero((scene.triangles == vertex).any(axis=1))[0][0])
    m = scene.materials[scene.material_ids[tri]]
    color = np.asarray(m.base_color, np.float64).copy()
    if m.texture is not None:
        tex = scene.textures[m.texture]
        uv = scene.uvs[vertex].astype(np.float64)
        if tex.wrap == "repeat":  # [0, 1] itself samples as clamped, so that UV 1.0 is the last texel
            uv = np.where((uv >= 0) & (uv <= 1), uv, uv % 1.0)
        color *= sample(tex.pixels, uv)
    if scene.vertex_colors is not None:
        color *= scene.vertex_colors[vertex]
    return color


def vertex_at(scene, point) -> int:
    """The scene vertex at ``point`` (world space)."""
    d = np.linalg.norm(scene.positions - np.asarray(point, np.float32), axis=1)
    assert d.min() < 1e-4, f"no vertex at {point}"
    return int(d.argmin())


def textured_quad(uv, *, texture: dict | None = None, extra_uv: dict[str, np.ndarray] | None = None) -> Gltf:
    g = Gltf()
    attrs = {"POSITION": g.accessor(QUAD, FLOAT, "VEC3"), "TEXCOORD_0": g.accessor(np.float32(uv), FLOAT, "VEC2")}
    for name, values in (extra_uv or {}).items():
        attrs[name] = g.accessor(np.float32(values), FLOAT, "VEC2")
    mat = g.material(image=png_bytes(quadrant_image()), texture=texture)
    g.mesh(attrs, g.accessor(QUAD_TRIS, UINT, "SCALAR"), material=mat)
    return g


# --- KHR_draco_mesh_compression -----------------------------------------------------------------------------------


def test_draco_mesh_decodes_positions_uvs_colours_and_indices(tmp_path):
    import DracoPy

    colors = np.array([(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255)], np.uint8)
    blob = DracoPy.encode(
        QUAD,
        QUAD_TRIS.reshape(-1, 3),
        quantization_bits=16,
        tex_coord=QUAD_UV.astype(np.float64),
        colors=colors,
        preserve_order=True,
    )
    g = Gltf()
    g.extension("KHR_draco_mesh_compression", required=True)
    draco_view = g.view(blob)
    pos = g.accessor(np.zeros((4, 3)), FLOAT, "VEC3", view=None)
    uv = g.accessor(np.zeros((4, 2)), FLOAT, "VEC2", view=None)
    col = g.accessor(np.zeros((4, 3)), UBYTE, "VEC3", normalized=True, view=None)
    idx = g.accessor(np.zeros(6), UINT, "SCALAR", view=None)
    ids = {a["unique_id"]: a["attribute_type"] for a in DracoPy.decode(blob).attributes}
    by_type = {t: i for i, t in ids.items()}  # Draco attribute types: 0 position, 2 colour, 3 tex coord
    g.mesh(
        {"POSITION": pos, "TEXCOORD_0": uv, "COLOR_0": col},
        idx,
        material=g.material(image=png_bytes(quadrant_image())),
        extensions={
            "KHR_draco_mesh_compression": {
                "bufferView": draco_view,
                "attributes": {"POSITION": by_type[0], "COLOR_0": by_type[2], "TEXCOORD_0": by_type[3]},
            }
        },
    )
    asset = load_asset(g.save(tmp_path / "draco.glb"))
    s, r = asset.scene, asset.report
    assert (r.triangles, r.warnings) == (2, [])
    np.testing.assert_allclose(np.sort(s.positions, axis=0), np.sort(QUAD, axis=0), atol=1e-4)
    # Vertex (1, 0, 0) has UV (1, 1): the texture's bottom-right (white), and vertex colour green.
    np.testing.assert_allclose(albedo(s, vertex_at(s, (1, 0, 0))), linear(BOTTOM_RIGHT) * (0, 1, 0), atol=2e-3)
    # Vertex (0, 1, 0) has UV (0, 0): top-left (red) times red.
    np.testing.assert_allclose(albedo(s, vertex_at(s, (0, 1, 0))), linear(TOP_LEFT) * (1, 1, 1), atol=2e-3)


def test_corrupt_draco_data_is_unreadable(tmp_path):
    g = Gltf()
    g.extension("KHR_draco_mesh_compression", required=True)
    view = g.view(b"DRACO\x02\x02\x01\x01\x00\xff\xff\xff\xff" * 3)
    pos = g.accessor(np.zeros((4, 3)), FLOAT, "VEC3", view=None)
    g.mesh(
        {"POSITION": pos},
        None,
        extensions={"KHR_draco_mesh_compression": {"bufferView": view, "attributes": {"POSITION": 0}}},
    )
    with pytest.raises(AssetError) as err:
        load_asset(g.save(tmp_path / "bad.glb"))
    assert err.value.code == errors.UNREADABLE and "KHR_draco_mesh_compression" in err.value.message


# --- EXT_meshopt_compression --------------------------------------------------------------------------------------


def _meshopt_view(g: Gltf, rows: np.ndarray, mode: str, filt: str = "NONE", **view) -> int:
    """A compressed bufferView of ``rows`` (count x stride bytes) with the extension pointing at its data."""
    import meshopt

    if mode == "ATTRIBUTES":
        encoded = meshopt.encode_gltf_buffer(rows, mode)
        count, stride = rows.shape[0], rows.view(np.uint8).reshape(rows.shape[0], -1).shape[1]
    else:
        encoded = meshopt.encode_gltf_buffer(rows.astype(np.uint32), mode)
        count, stride = rows.size, rows.dtype.itemsize
    data = g.view(encoded)
    src = g.doc["bufferViews"].pop()
    ext = {
        "buffer": 0,
        "byteOffset": src["byteOffset"],
        "byteLength": src["byteLength"],
        "byteStride": stride,
        "count": count,
        "mode": mode,
    }
    if filt != "NONE":
        ext["filter"] = filt
    # The view itself points at a fallback buffer that holds no data, as gltfpack writes it.
    g.doc["bufferViews"].append(
        {"buffer": 1, "byteLength": count * stride, "extensions": {"EXT_meshopt_compression": ext}, **view}
    )
    assert data == len(g.doc["bufferViews"]) - 1
    return data


def _meshopt_file(g: Gltf, path: Path) -> Path:
    g.extension("EXT_meshopt_compression", required=True)
    g.save(path)
    if path.suffix == ".glb":  # add the fallback buffer after save wrote buffers[0]
        raw = path.read_bytes()
        js_len = struct.unpack_from("<I", raw, 12)[0]
        doc = json.loads(raw[20 : 20 + js_len])
        size = sum(v["byteLength"] for v in doc["bufferViews"])
        doc["buffers"].append({"byteLength": size, "extensions": {"EXT_meshopt_compression": {"fallback": True}}})
        g.doc = doc
        g.save(path)
    return path


@pytest.mark.parametrize("index_mode", ["TRIANGLES", "INDICES"])
def test_meshopt_attributes_and_index_modes(tmp_path, index_mode):
    g = Gltf()
    pos = np.hstack([QUAD, np.zeros((4, 1), np.float32)])  # meshopt rows are multiples of 4 bytes: VEC3 padded to 16
    pos_view = _meshopt_view(g, pos, "ATTRIBUTES", byteStride=16)
    uv_view = _meshopt_view(g, QUAD_UV, "ATTRIBUTES", byteStride=8)
    idx_view = _meshopt_view(g, QUAD_TRIS, index_mode)
    attrs = {
        "POSITION": g.accessor(QUAD, FLOAT, "VEC3", view=pos_view),
        "TEXCOORD_0": g.accessor(QUAD_UV, FLOAT, "VEC2", view=uv_view),
    }
    g.mesh(
        attrs,
        g.accessor(QUAD_TRIS, UINT, "SCALAR", view=idx_view),
        material=g.material(image=png_bytes(quadrant_image())),
    )
    asset = load_asset(_meshopt_file(g, tmp_path / "meshopt.glb"))
    s = asset.scene
    assert asset.report.triangles == 2 and asset.report.warnings == []
    np.testing.assert_allclose(s.positions[s.triangles.reshape(-1)], QUAD[QUAD_TRIS], atol=1e-6)
    np.testing.assert_allclose(albedo(s, vertex_at(s, (1, 1, 0))), linear(TOP_RIGHT), atol=2e-3)


def test_meshopt_octahedral_normals_and_exponential_positions(tmp_path):
    import meshopt

    g = Gltf()
    normals = np.tile(np.float32([0.6, 0.0, 0.8, 1.0]), (4, 1))  # w is the sign slot the filter keeps
    oct_rows = meshopt.encode_filter_oct(normals, 4, 8)
    big = QUAD * np.float32(1000.0) + np.float32(0.5)
    exp_rows = meshopt.encode_filter_exp(big, 20, "Separate")
    attrs = {
        "POSITION": g.accessor(
            big, FLOAT, "VEC3", view=_meshopt_view(g, exp_rows, "ATTRIBUTES", "EXPONENTIAL", byteStride=12)
        ),
        "NORMAL": g.accessor(
            np.zeros((4, 3)),
            BYTE,
            "VEC3",
            normalized=True,
            view=_meshopt_view(g, oct_rows, "ATTRIBUTES", "OCTAHEDRAL", byteStride=4),
        ),
    }
    g.extension("KHR_mesh_quantization", required=True)  # BYTE normals are quantization's
    g.mesh(attrs, g.accessor(QUAD_TRIS, UINT, "SCALAR"))
    s = load_asset(_meshopt_file(g, tmp_path / "filters.glb")).scene
    np.testing.assert_allclose(s.positions[s.triangles.reshape(-1)], big[QUAD_TRIS], rtol=1e-5)
    np.testing.assert_allclose(s.normals, np.tile([0.6, 0.0, 0.8], (len(s.normals), 1)), atol=2e-2)


def test_meshopt_quaternion_filter_decodes(tmp_path):
    # Quaternions only appear in animation data, which the scene does not keep: the view is checked directly.
    import meshopt

    g = Gltf()
    q = np.float32([[0.0, 0.0, math.sin(0.5), math.cos(0.5)], [1.0, 0.0, 0.0, 0.0]])
    view = _meshopt_view(g, meshopt.encode_filter_quat(q, 8, 16), "ATTRIBUTES", "QUATERNION", byteStride=8)
    acc = g.accessor(q, SHORT, "VEC4", normalized=True, view=view)
    g.quad()
    path = _meshopt_file(g, tmp_path / "quat.glb")
    assert load_asset(path).report.triangles == 2
    buffers = GltfBuffers(g.doc, path, True, AssetRoot(tmp_path, ImportLimits()))
    got = buffers.accessor(acc, 10).astype(np.float64) / 32767.0
    np.testing.assert_allclose(np.abs((got * q).sum(axis=1)), 1.0, atol=1e-3)  # same rotation up to sign


def test_corrupt_meshopt_view_is_unreadable(tmp_path):
    g = Gltf()
    view = _meshopt_view(g, np.hstack([QUAD, np.zeros((4, 1), np.float32)]), "ATTRIBUTES", byteStride=16)
    start = g.doc["bufferViews"][view]["extensions"]["EXT_meshopt_compression"]["byteOffset"]
    g.binary[start] = 0x00  # the header byte: no longer a vertex codec stream
    g.mesh({"POSITION": g.accessor(QUAD, FLOAT, "VEC3", view=view)}, g.accessor(QUAD_TRIS, UINT, "SCALAR"))
    with pytest.raises(AssetError) as err:
        load_asset(_meshopt_file(g, tmp_path / "bad.glb"))
    assert err.value.code == errors.UNREADABLE and "EXT_meshopt_compression" in err.value.message


def test_meshopt_view_decompressing_past_the_file_limit_is_too_large(tmp_path):
    g = Gltf()
    view = _meshopt_view(g, np.hstack([QUAD, np.zeros((4, 1), np.float32)]), "ATTRIBUTES", byteStride=16)
    g.doc["bufferViews"][view]["extensions"]["EXT_meshopt_compression"]["count"] = 10**9
    g.mesh({"POSITION": g.accessor(QUAD, FLOAT, "VEC3", view=view)}, g.accessor(QUAD_TRIS, UINT, "SCALAR"))
    with pytest.raises(AssetError) as err:
        load_asset(_meshopt_file(g, tmp_path / "bomb.glb"), limits=ImportLimits(max_file_bytes=1 << 20))
    assert err.value.code == errors.TOO_LARGE


# --- KHR_mesh_quantization ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("component,normalized", [(SHORT, False), (USHORT, False), (BYTE, True), (UBYTE, True)])
def test_quantized_positions_with_the_dequantizing_node_transform(tmp_path, component, normalized):
    g = Gltf()
    g.extension("KHR_mesh_quantization", required=True)
    dtype = {SHORT: np.int16, USHORT: np.uint16, BYTE: np.int8, UBYTE: np.uint8}[component]
    q = np.array([(0, 0, 0), (100, 0, 0), (100, 100, 0), (0, 100, 0)], dtype)
    scale = 0.02 if not normalized else 0.02 * {BYTE: 127, UBYTE: 255}[component]
    pos = np.zeros((4, 4), dtype)  # quantized VEC3 attributes are padded to 4-byte rows
    pos[:, :3] = q
    view = g.view(pos.tobytes(), byteStride=4 * pos.itemsize)
    attrs = {"POSITION": g.accessor(q, component, "VEC3", normalized=normalized, view=view)}
    g.mesh(attrs, g.accessor(QUAD_TRIS, UINT, "SCALAR"), node={"scale": [scale] * 3, "translation": [1, 0, 0]})
    s = load_asset(g.save(tmp_path / "quant.gltf")).scene
    np.testing.assert_allclose(s.positions[s.triangles.reshape(-1)], (QUAD * 2 + (1, 0, 0))[QUAD_TRIS], atol=1e-5)


def test_quantized_normals_and_normalized_uvs(tmp_path):
    g = Gltf()
    g.extension("KHR_mesh_quantization", required=True)
    n = np.zeros((4, 4), np.int8)
    n[:, 2] = 127  # +Z, BYTE normalized, padded to 4 bytes
    uv16 = np.round(QUAD_UV * 65535).astype(np.uint16)
    attrs = {
        "POSITION": g.accessor(QUAD, FLOAT, "VEC3"),
        "NORMAL": g.accessor(n[:, :3], BYTE, "VEC3", normalized=True, view=g.view(n.tobytes(), byteStride=4)),
        "TEXCOORD_0": g.accessor(uv16, USHORT, "VEC2", normalized=True),
    }
    g.mesh(attrs, g.accessor(QUAD_TRIS, UINT, "SCALAR"), material=g.material(image=png_bytes(quadrant_image())))
    s = load_asset(g.save(tmp_path / "quant.glb")).scene
    np.testing.assert_allclose(s.normals, np.tile([0, 0, 1], (len(s.normals), 1)), atol=1e-6)
    np.testing.assert_allclose(albedo(s, vertex_at(s, (0, 0, 0))), linear(BOTTOM_LEFT), atol=2e-3)
    np.testing.assert_allclose(albedo(s, vertex_at(s, (1, 1, 0))), linear(TOP_RIGHT), atol=2e-3)


# --- KHR_texture_transform and texCoord ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "transform,expected",
    [
        ({"offset": [0.5, 0.0]}, TOP_RIGHT),  # (0.25, 0.25) -> (0.75, 0.25)
        ({"offset": [0.0, 0.5]}, BOTTOM_LEFT),
        ({"scale": [3.0, 1.0]}, TOP_RIGHT),  # u 0.25 -> 0.75
        # rotation r maps (u, v) to (cos r u + sin r v, -sin r u + cos r v): pi/2 takes (0.25, 0.25) to (0.25,
        # -0.25), which repeats to (0.25, 0.75)
        ({"rotation": math.pi / 2}, BOTTOM_LEFT),
        ({"rotation": math.pi / 2, "offset": [0.5, 0.5]}, TOP_RIGHT),
    ],
)
def test_texture_transform_moves_the_sampled_texel(tmp_path, transform, expected):
    g = textured_quad([UV_TOP_LEFT] * 4, texture={"extensions": {"KHR_texture_transform": transform}})
    g.extension("KHR_texture_transform")
    s = load_asset(g.save(tmp_path / "tt.glb")).scene
    np.testing.assert_allclose(albedo(s, 0), linear(expected), atol=2e-3)


def test_tex_coord_override_picks_the_second_uv_set(tmp_path):
    second = [UV_BOTTOM_RIGHT] * 4
    g = textured_quad([UV_TOP_LEFT] * 4, texture={"texCoord": 1}, extra_uv={"TEXCOORD_1": second})
    s = load_asset(g.save(tmp_path / "set1.glb")).scene
    np.testing.assert_allclose(albedo(s, 0), linear(BOTTOM_RIGHT), atol=2e-3)
    # The extension's own texCoord overrides the textureInfo's, and its offset applies to that set.
    ext = {"KHR_texture_transform": {"texCoord": 1, "offset": [-0.5, 0.0]}}
    g = textured_quad([UV_TOP_LEFT] * 4, texture={"texCoord": 0, "extensions": ext}, extra_uv={"TEXCOORD_1": second})
    s = load_asset(g.save(tmp_path / "set1t.glb")).scene
    np.testing.assert_allclose(albedo(s, 0), linear(BOTTOM_LEFT), atol=2e-3)


# --- KHR_materials_variants ---------------------------------------------------------------------------------------


def _variant_file(tmp_path) -> Path:
    g = Gltf()
    g.extension("KHR_materials_variants")
    g.doc["extensions"] = {"KHR_materials_variants": {"variants": [{"name": "red"}, {"name": "blue"}]}}
    grey, red, blue = (
        g.material("grey", factor=(0.5, 0.5, 0.5, 1)),
        g.material("red", factor=(1, 0, 0, 1)),
        g.material("blue", factor=(0, 0, 1, 1)),
    )
    mappings = [{"material": red, "variants": [0]}, {"material": blue, "variants": [1]}]
    g.quad(material=grey, extensions={"KHR_materials_variants": {"mappings": mappings}})
    return g.save(tmp_path / "variants.glb")


def test_variants_default_is_each_primitives_own_material_and_names_are_reported(tmp_path):
    asset = load_asset(_variant_file(tmp_path))
    np.testing.assert_allclose(albedo(asset.scene, 0), (0.5, 0.5, 0.5), atol=3e-3)  # trimesh: 8-bit factors
    assert asset.report.variant_sets == [
        {"prim": "", "set": "KHR_materials_variants", "selection": "", "variants": ["red", "blue"]}
    ]
    assert asset.report.warnings == []


def test_a_chosen_variant_uses_its_mapping(tmp_path):
    from nbvh.worker.assets import ImportOptions

    path = _variant_file(tmp_path)
    blue = load_asset(path, options=ImportOptions.with_variants(["KHR_materials_variants=blue"]))
    np.testing.assert_allclose(albedo(blue.scene, 0), (0, 0, 1), atol=3e-3)
    assert blue.report.variant_sets[0]["selection"] == "blue"
    later = load_asset(
        path, options=ImportOptions.with_variants(["KHR_materials_variants=blue", "KHR_materials_variants=red"])
    )
    np.testing.assert_allclose(albedo(later.scene, 0), (1, 0, 0), atol=3e-3)  # the later choice wins
    for choice, message in (
        ("KHR_materials_variants=green", "no material variant named 'green'; the file's variants: 'red', 'blue'"),
        ("look=red", "a glTF's one variant set is KHR_materials_variants"),
        ("/Node{KHR_materials_variants=red}", "a glTF's one variant set is KHR_materials_variants"),
    ):
        with pytest.raises(AssetError) as err:
            load_asset(path, options=ImportOptions.with_variants([choice]))
        assert err.value.code == errors.UNKNOWN_VARIANT and message in err.value.message, err.value.message


# --- sparse accessors ---------------------------------------------------------------------------------------------


def test_sparse_accessor_substitutes_into_its_base_data(tmp_path):
    g = Gltf()
    ids, values = np.array([2], np.uint16), np.float32([[1, 3, 0]])
    sparse = {
        "count": 1,
        "indices": {"bufferView": g.view(ids.tobytes()), "componentType": USHORT},
        "values": {"bufferView": g.view(values.tobytes())},
    }
    pos = g.accessor(QUAD, FLOAT, "VEC3", sparse=sparse)
    g.mesh({"POSITION": pos}, g.accessor(QUAD_TRIS, UINT, "SCALAR"))
    s = load_asset(g.save(tmp_path / "sparse.glb")).scene
    expected = QUAD.copy()
    expected[2] = (1, 3, 0)
    np.testing.assert_allclose(s.positions[s.triangles.reshape(-1)], expected[QUAD_TRIS])


def test_bufferless_sparse_accessor_starts_from_zeros(tmp_path):
    g = Gltf()
    ids, values = np.array([1, 2, 3], np.uint8), QUAD[1:]
    sparse = {
        "count": 3,
        "indices": {"bufferView": g.view(ids.tobytes()), "componentType": UBYTE},
        "values": {"bufferView": g.view(values.tobytes())},
    }
    pos = g.accessor(np.zeros((4, 3), np.float32), FLOAT, "VEC3", view=None, sparse=sparse)
    g.mesh({"POSITION": pos}, g.accessor(QUAD_TRIS, UINT, "SCALAR"))
    s = load_asset(g.save(tmp_path / "sparse0.gltf")).scene
    np.testing.assert_allclose(s.positions[s.triangles.reshape(-1)], QUAD[QUAD_TRIS])


def test_sparse_index_past_the_accessor_is_index_out_of_range(tmp_path):
    g = Gltf()
    sparse = {
        "count": 1,
        "indices": {"bufferView": g.view(np.uint32([9]).tobytes()), "componentType": UINT},
        "values": {"bufferView": g.view(np.float32([0, 0, 0]).tobytes())},
    }
    g.mesh({"POSITION": g.accessor(QUAD, FLOAT, "VEC3", sparse=sparse)}, g.accessor(QUAD_TRIS, UINT, "SCALAR"))
    with pytest.raises(AssetError) as err:
        load_asset(g.save(tmp_path / "bad.glb"))
    assert err.value.code == errors.INDEX_OUT_OF_RANGE


# --- COLOR_0 x baseColorFactor x baseColorTexture -----------------------------------------------------------------


@pytest.mark.parametrize(
    "component,kind",
    [(FLOAT, "VEC3"), (FLOAT, "VEC4"), (UBYTE, "VEC3"), (UBYTE, "VEC4"), (USHORT, "VEC3"), (USHORT, "VEC4")],
)
def test_vertex_colour_times_factor_times_texture(tmp_path, component, kind):
    linear_rgb = np.array([0.5, 0.25, 1.0])
    width = 3 if kind == "VEC3" else 4
    rgba = np.tile(np.append(linear_rgb, 0.5)[:width], (4, 1))
    if component == FLOAT:
        data = rgba.astype(np.float32)
        rows = data
    else:
        top = 255 if component == UBYTE else 65535
        data = np.round(rgba * top).astype(np.uint8 if component == UBYTE else np.uint16)
        # Vertex attribute rows are 4-byte aligned: RGB of bytes/shorts is padded.
        rows = np.zeros((4, -(-data.itemsize * width // 4) * 4 // data.itemsize), data.dtype)
        rows[:, :width] = data
    g = Gltf()
    view = g.view(rows.tobytes(), byteStride=rows.itemsize * rows.shape[1])
    attrs = {
        "POSITION": g.accessor(QUAD, FLOAT, "VEC3"),
        "TEXCOORD_0": g.accessor(np.float32([UV_BOTTOM_RIGHT] * 4), FLOAT, "VEC2"),
        "COLOR_0": g.accessor(data, component, kind, normalized=component != FLOAT, view=view),
    }
    factor = (0.5, 1.0, 0.8, 1.0)
    g.mesh(
        attrs,
        g.accessor(QUAD_TRIS, UINT, "SCALAR"),
        material=g.material(factor=factor, image=png_bytes(quadrant_image())),
    )
    s = load_asset(g.save(tmp_path / "colors.glb")).scene
    # COLOR_0 is linear (no sRGB decode); the texture is sRGB-encoded; the factor is linear.
    expected = linear_rgb * np.array(factor[:3]) * linear(BOTTOM_RIGHT)
    # trimesh keeps vertex colours at 8 bits per channel, whatever the file's encoding: within 1/255 of exact.
    np.testing.assert_allclose(albedo(s, 0), expected, atol=4e-3)


def test_vertex_colour_without_material_is_linear(tmp_path):
    g = Gltf()
    colors = np.float32([[0.2, 0.4, 0.6]] * 4)
    g.mesh(
        {"POSITION": g.accessor(QUAD, FLOAT, "VEC3"), "COLOR_0": g.accessor(colors, FLOAT, "VEC3")},
        g.accessor(QUAD_TRIS, UINT, "SCALAR"),
    )
    s = load_asset(g.save(tmp_path / "vc.glb")).scene
    np.testing.assert_allclose(albedo(s, 0), (0.2, 0.4, 0.6), atol=3e-3)  # trimesh keeps 8 bits per channel here


# --- extension lists ----------------------------------------------------------------------------------------------


def test_unsupported_required_extension_is_refused_naming_it(tmp_path):
    g = Gltf()
    g.extension("KHR_materials_variants", required=True)
    g.extension("EXT_mesh_gpu_instancing", required=True)
    g.quad()
    with pytest.raises(AssetError) as err:
        load_asset(g.save(tmp_path / "inst.glb"))
    assert err.value.code == errors.UNSUPPORTED_FEATURE == "unsupported_feature"
    assert "EXT_mesh_gpu_instancing" in err.value.message and err.value.where == "EXT_mesh_gpu_instancing"
    assert "KHR_materials_variants" not in err.value.message.split(";")[0]


def test_unsupported_optional_extension_is_a_warning(tmp_path):
    g = Gltf()
    g.extension("KHR_materials_emissive_strength")
    g.extension("KHR_texture_transform")  # supported: no warning
    g.quad()
    r = load_asset(g.save(tmp_path / "opt.glb")).report
    assert r.triangles == 2
    assert len(r.warnings) == 1 and "KHR_materials_emissive_strength" in r.warnings[0]


def test_every_error_code_maps_to_a_distinct_service_code():
    # The server and the job runner report AssetError codes as "ASSET_" + code.upper(): every code constant must
    # be in ALL_CODES (AssetError refuses others) and give a distinct service code.
    constants = {v for k, v in vars(errors).items() if k.isupper() and isinstance(v, str) and k != "ALL_CODES"}
    assert constants == set(errors.ALL_CODES)
    service = {f"ASSET_{c.upper()}" for c in errors.ALL_CODES}
    assert len(service) == len(errors.ALL_CODES) and "ASSET_UNSUPPORTED_FEATURE" in service
    assert all(c.replace("_", "").isalpha() and c.islower() for c in errors.ALL_CODES)


# --- untouched files ----------------------------------------------------------------------------------------------


def test_plain_files_reach_trimesh_untouched(tmp_path):
    g = textured_quad(QUAD_UV)
    path = g.save(tmp_path / "plain.glb")
    prepared = gltf_extensions.prepare(path, g.doc, AssetRoot(tmp_path, ImportLimits()), _log())
    assert prepared.glb is None and prepared.variants == []


def test_external_buffer_outside_the_root_is_refused_when_normalising(tmp_path):
    outside = tmp_path / "outside.bin"
    outside.write_bytes(QUAD.tobytes() + QUAD_TRIS.tobytes())
    root = tmp_path / "asset"
    root.mkdir()
    doc = {
        "asset": {"version": "2.0"},
        "extensionsUsed": ["KHR_mesh_quantization"],
        "buffers": [{"uri": "../outside.bin", "byteLength": 72}],
        "bufferViews": [{"buffer": 0, "byteLength": 48}, {"buffer": 0, "byteOffset": 48, "byteLength": 24}],
        "accessors": [
            {"bufferView": 0, "componentType": FLOAT, "count": 4, "type": "VEC3"},
            {"bufferView": 1, "componentType": UINT, "count": 6, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
    }
    (root / "a.gltf").write_text(json.dumps(doc))
    with pytest.raises(AssetError) as err:
        load_asset(root / "a.gltf")
    assert err.value.code == errors.OUTSIDE_REFERENCE


def _log():
    from nbvh.worker.assets.report import WarningLog

    return WarningLog()
