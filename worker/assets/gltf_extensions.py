"""glTF extensions normalised away before trimesh parses the file.

trimesh reads core glTF but reads accessors as raw arrays: it drops ``normalized`` (KHR_mesh_quantization's
integer positions, normals and UVs, normalized COLOR_0 and TEXCOORD), ``sparse`` substitutions, meshopt-compressed
buffer views, KHR_texture_transform and a baseColorTexture's ``texCoord``, and it has no way to pick a
KHR_materials_variants variant. :func:`prepare` checks the extensions a file lists and, when the file needs any of
that, rewrites it as a GLB in memory whose every mesh accessor is plain float32 (indices uint32), Draco and meshopt
data decoded, the variant's materials and the base colour's UV choice baked in. Images keep their indices (their
bytes are copied along, URIs kept), so texture names and the confined resolver work as for the original file. A
file that needs none of it is handed to trimesh untouched.
"""

from __future__ import annotations

import copy
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nbvh.worker.intake import errors
from nbvh.worker.intake.errors import AssetError

from . import gltf_draco, gltf_meshopt, gltf_uv, gltf_variants
from .gltf_buffers import TYPE_SIZES, GltfBuffers, as_float
from .paths import AssetRoot
from .report import WarningLog

QUANTIZATION = "KHR_mesh_quantization"
NORMALISED_HERE = frozenset(
    {gltf_draco.EXTENSION, gltf_meshopt.EXTENSION, QUANTIZATION, gltf_uv.EXTENSION, gltf_variants.EXTENSION}
)
"""Extensions this module reads (and removes from the document trimesh sees)."""
READ_BY_TRIMESH = frozenset({"EXT_texture_webp", "KHR_materials_pbrSpecularGlossiness"})
"""Extensions trimesh reads itself: a WebP image source, specular-glossiness converted to a base colour."""
SUPPORTED = NORMALISED_HERE | READ_BY_TRIMESH

_FLOAT, _UINT32 = 5126, 5125
_GLB_JSON, _GLB_BIN = 0x4E4F534A, 0x004E4942


@dataclass
class PreparedGltf:
    """What :func:`prepare` decided for one file."""

    glb: bytes | None = None
    """A rewritten GLB for trimesh to parse instead of the file, or None: parse the file as it is."""
    variants: list[str] = field(default_factory=list)
    """The file's KHR_materials_variants names, in file order."""
    variant_set: dict[str, Any] | None = None
    """The report's ``variant_sets`` entry for them (see :func:`.gltf_variants.variant_set`), or None."""


def prepare(
    path: Path, doc: dict[str, Any], root: AssetRoot, log: WarningLog, *, material_variant: str | None = None
) -> PreparedGltf:
    """Check ``doc``'s extensions (an unsupported required one raises ``unsupported_feature``; an unsupported
    optional one is a warning) and rewrite the file when trimesh could not read it right (module docstring).
    ``material_variant`` picks a KHR_materials_variants variant (``unknown_variant`` when the file lacks it);
    None imports each primitive's own material."""
    source = str(path)
    check_extensions(doc, source, log)
    names = gltf_variants.variant_names(doc)
    out = PreparedGltf(variants=names, variant_set=gltf_variants.variant_set(doc, material_variant))
    variant = None if material_variant is None else gltf_variants.variant_index(doc, material_variant, source)
    if variant is None and not _needs_rewrite(doc):
        return out
    doc = copy.deepcopy(doc)
    if variant is not None:
        gltf_variants.apply_variant(doc, variant)
    buffers = GltfBuffers(doc, path, is_glb=path.suffix.lower() == ".glb", root=root)
    out.glb = _Rewriter(doc, buffers, log).run()
    return out


def check_extensions(doc: dict[str, Any], source: str, log: WarningLog) -> None:
    """Refuse a file that requires an extension this import cannot read; warn about optional ones it ignores."""
    required = [str(e) for e in _str_list(doc.get("extensionsRequired"))]
    missing = [e for e in required if e not in SUPPORTED]
    if gltf_meshopt.EXTENSION in required and not gltf_meshopt.available():
        missing.append(f"{gltf_meshopt.EXTENSION} (the meshopt decoder is not installed; it needs Python 3.11+)")
    if missing:
        raise AssetError(
            errors.UNSUPPORTED_FEATURE,
            f"{source}: requires glTF extension{'s' if len(missing) > 1 else ''} {', '.join(missing)}, which "
            f"this importer cannot read; supported: {', '.join(sorted(SUPPORTED))}",
            source=source,
            where=missing[0].split(" ")[0],
        )
    for ext in _str_list(doc.get("extensionsUsed")):
        if ext not in SUPPORTED and ext not in required:
            log.warn(f"{source}: glTF extension {ext} is not supported; ignored (the file does not require it)")


def _needs_rewrite(doc: dict[str, Any]) -> bool:
    used = set(_str_list(doc.get("extensionsUsed"))) | set(_str_list(doc.get("extensionsRequired")))
    if used & {gltf_draco.EXTENSION, gltf_meshopt.EXTENSION, QUANTIZATION}:
        return True
    if any(not gltf_uv.base_color_choice(m).is_identity for m in doc.get("materials") or []):
        return True
    accessors = doc.get("accessors") or []
    for prim in _primitives(doc):
        for index in (prim.get("attributes") or {}).values():
            a = accessors[index] if isinstance(index, int) and 0 <= index < len(accessors) else None
            if isinstance(a, dict) and (a.get("componentType") != _FLOAT or "sparse" in a):
                return True
        index = prim.get("indices")
        a = accessors[index] if isinstance(index, int) and 0 <= index < len(accessors) else None
        if isinstance(a, dict) and "sparse" in a:
            return True
    return False


class _Rewriter:
    """Builds the plain GLB: one buffer, one tightly packed view per accessor or image."""

    def __init__(self, doc: dict[str, Any], buffers: GltfBuffers, log: WarningLog):
        self.doc = doc
        self.buffers = buffers
        self.log = log
        self.source = buffers.source
        self.accessors: list[Any] = list(doc.get("accessors") or [])
        limits = buffers.limits
        self.max_vertices = limits.max_vertices
        self.max_indices = 3 * limits.max_triangles + 2  # a strip of T triangles has T + 2 indices
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict[str, Any]] = []
        self.new_accessors: list[dict[str, Any]] = [_placeholder(a) for a in self.accessors]
        self.done: set[int] = set()
        self.float_cache: dict[int, np.ndarray] = {}
        self.uv_cache: dict[tuple[int, gltf_uv.UvChoice], int] = {}

    def run(self) -> bytes:
        for mesh_index, mesh in enumerate(self.doc.get("meshes") or []):
            name = str((mesh or {}).get("name", f"mesh{mesh_index}"))
            for prim in (mesh or {}).get("primitives") or []:
                if isinstance(prim, dict):
                    self._primitive(prim, name)
        for image in self.doc.get("images") or []:
            if isinstance(image, dict) and isinstance(image.get("bufferView"), int):
                image["bufferView"] = self._view(self.buffers.view(image["bufferView"]))
        doc = self.doc
        doc["accessors"], doc["bufferViews"] = self.new_accessors, self.views
        doc["buffers"] = [{"byteLength": self.size}]
        for key in ("extensionsUsed", "extensionsRequired"):
            kept = [e for e in _str_list(doc.get(key)) if e not in NORMALISED_HERE]
            if kept:
                doc[key] = kept
            else:
                doc.pop(key, None)
        return _pack_glb(doc, b"".join(self.chunks))

    def _primitive(self, prim: dict[str, Any], mesh: str) -> None:
        found = prim.get("extensions")
        exts: dict[str, Any] = found if isinstance(found, dict) else {}
        decoded: dict[int, np.ndarray] = {}
        if gltf_draco.EXTENSION in exts:
            decoded = gltf_draco.decode_primitive(prim, self.accessors, self.buffers.view, self.source, mesh)
        prim["extensions"] = {k: v for k, v in exts.items() if k not in NORMALISED_HERE}
        if not prim["extensions"]:
            del prim["extensions"]
        prim.pop("targets", None)  # morph targets are not read; their accessors are not rewritten
        attributes = prim.get("attributes")
        if not isinstance(attributes, dict) or not isinstance(attributes.get("POSITION"), int):
            raise self.buffers.fail(f"mesh {mesh!r} has a primitive without a POSITION attribute")
        originals = dict(attributes)
        for index in originals.values():
            self._float_accessor(_index(index, self), decoded)
        indices = prim.get("indices")
        if indices is not None:
            index = _index(indices, self)
            if index not in self.done:
                raw = decoded.get(index)
                if raw is None:
                    raw = self.buffers.accessor(index, self.max_indices)
                self.new_accessors[index] = self._accessor(raw.reshape(-1).astype(np.uint32), _UINT32, "SCALAR")
                self.done.add(index)
        self._base_color_uv(prim, originals, decoded, mesh)

    def _float_accessor(self, index: int, decoded: dict[int, np.ndarray]) -> np.ndarray:
        if index not in self.float_cache:
            raw = decoded.get(index)
            if raw is None:
                raw = self.buffers.accessor(index, self.max_vertices)
            values = as_float(raw, self.accessors[index])
            self.float_cache[index] = values
            self.new_accessors[index] = self._accessor(values, _FLOAT, str(self.accessors[index]["type"]))
            self.done.add(index)
        return self.float_cache[index]

    def _base_color_uv(
        self, prim: dict[str, Any], attributes: dict[str, Any], decoded: dict[int, np.ndarray], mesh: str
    ) -> None:
        """Point TEXCOORD_0 at the coordinates the base colour texture samples (its set, transformed)."""
        materials = self.doc.get("materials") or []
        material = prim.get("material")
        if not isinstance(material, int) or not 0 <= material < len(materials):
            return
        choice = gltf_uv.base_color_choice(materials[material])
        if choice.is_identity:
            return
        source = attributes.get(f"TEXCOORD_{choice.tex_coord}")
        if not isinstance(source, int):
            self.log.warn(
                f"{self.source}: mesh {mesh!r}: the base colour texture reads TEXCOORD_{choice.tex_coord}, which "
                "the primitive lacks; the texture is sampled with TEXCOORD_0"
            )
            return
        key = (source, choice)
        if key not in self.uv_cache:
            uv = gltf_uv.apply(self._float_accessor(source, decoded), choice)
            self.new_accessors.append(self._accessor(uv, _FLOAT, "VEC2"))
            self.uv_cache[key] = len(self.new_accessors) - 1
        prim["attributes"]["TEXCOORD_0"] = self.uv_cache[key]

    def _accessor(self, values: np.ndarray, component_type: int, kind: str) -> dict[str, Any]:
        values = np.ascontiguousarray(values)
        acc: dict[str, Any] = {
            "bufferView": self._view(values.tobytes()),
            "componentType": component_type,
            "count": int(values.shape[0]),
            "type": kind,
        }
        return acc

    def _view(self, data: bytes) -> int:
        pad = b"\0" * (-len(data) % 4)  # every view starts 4-byte aligned, as float32 and uint32 data need
        self.views.append({"buffer": 0, "byteOffset": self.size, "byteLength": len(data)})
        self.chunks.append(data + pad)
        self.size += len(data) + len(pad)
        return len(self.views) - 1


def _placeholder(a: Any) -> dict[str, Any]:
    """An accessor no mesh primitive reads (animation, skin): kept so indices stay valid, without data."""
    kind = a.get("type") if isinstance(a, dict) and a.get("type") in TYPE_SIZES else "SCALAR"
    return {"componentType": _FLOAT, "type": kind, "count": 0}


def _index(value: Any, rewriter: _Rewriter) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < len(rewriter.accessors):
        raise rewriter.buffers.fail(f"a primitive references accessor {value!r}, which does not exist")
    return value


def _primitives(doc: dict[str, Any]) -> list[dict[str, Any]]:
    return [
        p
        for m in doc.get("meshes") or []
        if isinstance(m, dict)
        for p in m.get("primitives") or []
        if isinstance(p, dict)
    ]


def _str_list(value: Any) -> list[str]:
    return [v for v in value if isinstance(v, str)] if isinstance(value, list) else []


def _pack_glb(doc: dict[str, Any], binary: bytes) -> bytes:
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(js), _GLB_JSON) + js + struct.pack("<II", len(binary), _GLB_BIN) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body
